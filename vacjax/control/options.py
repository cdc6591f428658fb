"""The law's code-selecting options — ``mode``, ``surface``, ``gain``, ``bound``, ``switching``,
``afc`` and its ``filter`` — either static or traced.

A static option (the Setup's field a plain value: a string, or a bool for ``afc``) traces only
its own branch: the compiled step is the one written for that choice. A **traced** option (the
field set to :data:`TRACED`) computes every branch and selects per row by the code in
``Params.law_options``, so scenarios that differ only in these options — the paper's Figs. 1–3,
Figs. 5–8, Figs. 9–18 — run in one compiled program (each row its own choice). Every branch is a
handful of element-wise operations (AFC: two filter chains and a matrix-vector product), and a
select returns exactly the chosen branch's value. AFC and its filter stay static where the
accelerometer is read ``exact``: that loop is solved in the step for the chosen filter (an
affine one) alone.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Any, Callable, Iterable

import jax
import jax.numpy as jnp
import numpy as np

from vacjax import choices

TRACED = "traced"

CHOICES: dict[str, tuple] = {
    "mode": choices.values(choices.Mode),
    "surface": choices.values(choices.Surface),
    "gain": choices.values(choices.Gain),
    "bound": choices.values(choices.Bound),
    "switching": choices.values(choices.Switching),
    "afc": (False, True),
    "filter": choices.values(choices.Filter),
}
NAMES = tuple(CHOICES)
CONFIG_KEYS = {"mode": "sim.mode", "surface": "controller.surface", "gain": "controller.gain",
               "bound": "controller.bound", "switching": "controller.switching",
               "afc": "controller.afc", "filter": "controller.filter"}
# options solved in closed form with the exact accelerometer (sim/step.py: _close_accel_loop)
EXACT_STATIC = ("afc", "filter")


def codes(values: dict[str, str], dtype=np.float32) -> np.ndarray:
    """(len(NAMES),) codes of the options ``values`` names, in :data:`NAMES` order (a host
    array: Params are assembled on the host)."""
    out = []
    for name in NAMES:
        value = values[name]
        if (value not in CHOICES[name]
                or isinstance(value, bool) != isinstance(CHOICES[name][0], bool)):
            raise ValueError(f"{CONFIG_KEYS[name]} = {value!r}: expected "
                             f"{'|'.join(map(str, CHOICES[name]))}")
        out.append(CHOICES[name].index(value))
    return np.asarray(out, dtype)


def choose(setup, params, names: str | tuple[str, ...], branch: Callable[..., Any]) -> Any:
    """``branch(*values)`` for the options ``names``: called once with the Setup's values where
    they are static; where some are traced, called for every combination of their choices and
    the row's combination selected (a pytree of arrays; branches broadcast to a common shape)."""
    names = (names,) if isinstance(names, str) else tuple(names)
    traced = [n for n in names if getattr(setup, n) == TRACED]
    if not traced:
        return branch(*(getattr(setup, n) for n in names))
    if getattr(params, "law_options", None) is None:
        raise ValueError(f"Setup.{traced[0]} = {TRACED!r}: expected Params.law_options, the "
                         "rows' option codes (vacjax.setup.assemble.params_from_config sets "
                         "them; vacjax.control.options.codes makes them)")
    combos = list(itertools.product(*(CHOICES[n] for n in traced)))
    outs = []
    for combo in combos:
        chosen = dict(zip(traced, combo))
        outs.append(branch(*(chosen.get(n, getattr(setup, n)) for n in names)))
    # the row's combination, as a mixed-radix index over the traced options' choices
    which = jnp.zeros((), jnp.int32)
    for n in traced:
        code = params.law_options[NAMES.index(n)].astype(jnp.int32)
        which = which * len(CHOICES[n]) + code
    return jax.tree.map(lambda *xs: _select(which, xs), *outs)


def _select(which: jax.Array, xs) -> jax.Array:
    dtype = jnp.result_type(*xs)
    xs = jnp.broadcast_arrays(*(jnp.asarray(x, dtype) for x in xs))
    return jax.lax.select_n(jnp.broadcast_to(which, xs[0].shape) if xs[0].ndim else which, *xs)


def static(setup, name: str) -> Any:
    """The Setup's value of option ``name``, which must not be traced there."""
    value = getattr(setup, name)
    if value == TRACED:
        raise ValueError(f"Setup.{name} = {TRACED!r}: expected a static choice here (one of "
                         f"{CHOICES[name]})")
    return value


def traceable(setup) -> tuple[str, ...]:
    """The options ``setup``'s program can trace."""
    if setup.fidelity.accel == "exact":
        return tuple(n for n in NAMES if n not in EXACT_STATIC)
    return NAMES


def merged(setups: Iterable) -> Any:
    """The one Setup that serves every Setup of ``setups``: the options in which they differ
    traced, every other field the same. ValueError where another field differs."""
    setups = list(setups)
    first = setups[0]
    over = {}
    for name in traceable(first):
        if len({getattr(s, name) for s in setups}) > 1:
            over[name] = TRACED
    out = dataclasses.replace(first, **over)
    for s in setups[1:]:
        if dataclasses.replace(s, **over) != out:
            raise ValueError("setups differ in more than the law options "
                             f"{', '.join(traceable(first))}")
    return out


def shape_key(setup) -> Any:
    """The Setup with every law option traced: Setups with the same key can share a program."""
    return dataclasses.replace(setup, **{n: TRACED for n in traceable(setup)})


def serves(program, setup) -> bool:
    """Whether the ``program`` Setup runs ``setup``'s rows: the same but for options that
    ``program`` traces."""
    return shape_key(program) == shape_key(setup) and all(
        getattr(program, n) == TRACED or getattr(program, n) == getattr(setup, n)
        for n in NAMES)


def group(setups: dict[str, Any], known=()) -> dict[Any, list[str]]:
    """{program Setup: names} for ``setups`` (name → Setup): names whose Setups differ only in
    the law options share one Setup with those options traced; a Setup alone stays static. A
    ``known`` program Setup (one already compiled) that serves a group is used for it."""
    by_key: dict[Any, list[str]] = {}
    for name, s in setups.items():
        by_key.setdefault(shape_key(s), []).append(name)
    out: dict[Any, list[str]] = {}
    for names in by_key.values():
        m = merged(setups[n] for n in names)
        if m not in known:
            m = next((k for k in known if serves(k, m)), m)
        out.setdefault(m, []).extend(names)
    return out
