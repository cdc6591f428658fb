"""Visible waits shared by the commands: compile a program with a message and its timing, and a
progress bar with the project's settings.

XLA compiles of the closed loop take seconds to minutes and, left silent, look like a hang. Each
command compiles ahead of time through :func:`compile_program` (``jit(f).lower(*args).compile()``
— the same program a first call would build, so the numbers are the same bits) and prints
``compiling closed loop for batch 4096 (…) …`` before and the seconds it took after; a compile
served by the persistent cache shows up as a short time. :func:`collect_less` makes the waits
shorter: the garbage collector's settings for the processes that trace programs and draw figures.
"""

from __future__ import annotations

import contextlib
import gc
import sys
import threading
import time
from typing import Any, Callable, Hashable, Iterator

def log(message: str) -> None:
    """One line on stderr that does not tear an active tqdm bar."""
    from tqdm import tqdm

    tqdm.write(message, file=sys.stderr)
    sys.stderr.flush()


# Python's cyclic collector scans its youngest generation every 700 net allocations and the older
# ones every 10 scans of the one below. Tracing a closed loop allocates millions of short-lived
# objects (tracers, equations, avals) beside ~230 k long-lived ones, and drawing a figure
# Matplotlib's artists. At the defaults the scans took 12.6 % of the CPU time of tracing and
# lowering the paper's Figs. 9-18 program and 11.4 % of drawing the quick gallery; at these
# thresholds 1.0 % and 2.8 % (gc.callbacks timing, the 2-core CPU).
GC_THRESHOLD = (50_000, 20, 20)


def collect_less() -> None:
    """Raise the cyclic garbage collector's thresholds to :data:`GC_THRESHOLD` for this process
    (the CLI's, the gallery's workers', the tests'). A threshold already higher stays, and a
    collector switched off (``gc.disable()`` or a first threshold of 0) stays off. Reference
    counting still frees every object that is not in a cycle at once; cycles wait a little
    longer."""
    now = gc.get_threshold()
    if now[0] == 0:
        return
    gc.set_threshold(*(max(a, b) for a, b in zip(now, GC_THRESHOLD)))


def signature(args) -> tuple:
    """The pytree structure, shapes and dtypes of ``args``: what a compiled program is specialised
    to beside its code."""
    import jax

    leaves, treedef = jax.tree.flatten(args)
    return treedef, tuple((getattr(x, "shape", ()), str(getattr(x, "dtype", type(x))))
                          for x in leaves)


_compile_s = 0.0
_active = 0  # compiles in flight (draw programs compile on worker threads)
_since = 0.0
_lock = threading.Lock()


def compile_seconds() -> float:
    """Wall seconds this process has spent with at least one of :func:`compile_program`'s
    compiles (lower + compile) in flight: the studies subtract it to report throughput with
    compile excluded, so compiles that overlap on threads count once, not once per thread."""
    with _lock:
        return _compile_s + (time.perf_counter() - _since if _active else 0.0)


@contextlib.contextmanager
def _compiling() -> Iterator[None]:
    global _compile_s, _active, _since
    with _lock:
        if _active == 0:
            _since = time.perf_counter()
        _active += 1
    try:
        yield
    finally:
        with _lock:
            _active -= 1
            if _active == 0:
                _compile_s += time.perf_counter() - _since


def compile_program(fn: Callable, *args, what: str, key: Hashable | None = None,
                    compiler_options: dict | None = None, quiet: bool = False) -> Callable:
    """``fn`` (a ``jax.jit`` function, or an already lowered ``jax.stages.Lowered``, then
    without ``args``) compiled for ``args``, announced as ``compiling <what>``
    with its duration. With ``key`` the executable is kept and reused for the same key and
    argument shapes (announced once). A plain Python function (no ``.lower``) is returned as
    is, so callers may pass wrapped or monkeypatched functions."""
    lowered = fn if hasattr(fn, "compile") and not hasattr(fn, "lower") else None
    if lowered is None and not hasattr(fn, "lower"):
        return fn
    def build():
        if not quiet:
            log(f"compiling {what} …")
        t0 = time.perf_counter()
        with _compiling():
            low = lowered if lowered is not None else fn.lower(*args)
            compiled = low.compile(compiler_options) if compiler_options else low.compile()
        if not quiet:
            log(f"compiled {what} in {time.perf_counter() - t0:.1f} s")
        return compiled

    if key is None:
        return build()
    from vacjax.sim import programs  # the package's one program cache

    return programs.cached(("compiled", key, signature(args)), build)


@contextlib.contextmanager
def timed(what: str, quiet: bool = False) -> Iterator[None]:
    """Announce a wait that cannot be split (``<what> …`` then ``<what>: N s``)."""
    if not quiet:
        log(f"{what} …")
    t0 = time.perf_counter()
    yield
    if not quiet:
        log(f"{what}: {time.perf_counter() - t0:.1f} s")


def bar(total: int | None = None, desc: str = "", unit: str = "it", disable: bool = False,
        initial: int = 0, **kwargs):
    """A tqdm bar on stderr, sized to the terminal, updating smoothly for long steps."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=disable, initial=initial,
                file=sys.stderr, dynamic_ncols=True, smoothing=0.1, **kwargs)


def describe_batch(n: int, setup: Any = None) -> str:
    """``batch 4096 (gen3_planar3, 8000 steps)``-style text for messages."""
    text = "1 instance" if n == 1 else f"batch {n}"
    if setup is not None:
        model = getattr(setup, "model", None)
        steps = getattr(setup, "n_steps", None)
        parts = [str(p) for p in (model, f"{steps} steps" if steps else None) if p]
        if parts:
            text += f" ({', '.join(parts)})"
    return text
