"""Compiled programs: one cache for every jitted program the package builds (the batched closed
loop of :func:`vacjax.sim.rollout.batched_run`, tuning's gradient step, the AOT compiles of
:mod:`vacjax.compile_progress`).

A program is keyed by what selects its code (the :class:`vacjax.types.Setup`, which fields are
batched, the device count), so a second call with new numbers never retraces.
"""

from __future__ import annotations

import threading
from typing import Any, Callable, Hashable

import jax

_CACHE: dict[Hashable, Any] = {}
_LOCK = threading.Lock()
_BUILDING: dict[Hashable, threading.Lock] = {}


def cached(key: Hashable, build: Callable[[], Any]) -> Any:
    """``build()`` once per ``key`` for the life of the process (threads asking for the same
    key wait for the one that builds it)."""
    if key in _CACHE:
        return _CACHE[key]
    with _LOCK:
        lock = _BUILDING.setdefault(key, threading.Lock())
    with lock:
        if key not in _CACHE:
            _CACHE[key] = build()
    return _CACHE[key]


def get(key: Hashable) -> Any:
    """The program kept under ``key``, or None."""
    return _CACHE.get(key)


def clear() -> None:
    """Forget every compiled program (tests; a changed x64 flag retraces anyway)."""
    with _LOCK:
        _CACHE.clear()
        _BUILDING.clear()


class AxesKey:
    """Hashable wrapper of an ``in_axes`` pytree (by its flattened structure and leaves)."""

    def __init__(self, value):
        self.value = value
        leaves, treedef = jax.tree.flatten(value, is_leaf=lambda x: x is None)
        self._h = (treedef, tuple(leaves))

    def __hash__(self):
        return hash(self._h)

    def __eq__(self, other):
        return isinstance(other, AxesKey) and self._h == other._h
