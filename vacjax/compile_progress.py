"""Visible waits shared by the commands: compile a program with a message and its timing, and a
progress bar with the project's settings.

XLA compiles of the closed loop take seconds to minutes and, left silent, look like a hang. Each
command compiles ahead of time through :func:`compile_program` (``jit(f).lower(*args).compile()``
— the same program a first call would build, so the numbers are the same bits) and prints
``compiling closed loop for batch 4096 (…) …`` before and the seconds it took after; a compile
served by the persistent cache shows up as a short time. :func:`collect_less` makes the waits
shorter: the garbage collector's settings for the processes that trace programs and draw figures.

A compile still running after :data:`PROGRESS_AFTER` seconds shows what it compiles and a running
timer (a line redrawn in place on a terminal, a line every :data:`PROGRESS_LOG_EVERY` seconds in a
log), from one thread for all compiles in flight. XLA's C++ logger prints its own "Very slow
compile? If you want to file a bug…" banner for any compile past two minutes (its slow-operation
alarm, a ``LOG(ERROR)``: only ``TF_CPP_MIN_LOG_LEVEL=3`` would hide it, and every other error with
it), so the banner is explained in one line after such a compile instead of being silenced.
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


# A compile past this many seconds shows its name and a running timer; on a terminal the timer is
# redrawn every PROGRESS_TTY_EVERY s, in a log (stderr not a terminal) a line every
# PROGRESS_LOG_EVERY s. XLA's slow-compile alarm fires at XLA_BANNER_AFTER s (release builds).
PROGRESS_AFTER = 20.0
PROGRESS_TTY_EVERY = 2.0
PROGRESS_LOG_EVERY = 15.0
XLA_BANNER_AFTER = 120.0
BANNER_NOTE = ("(XLA prints its \"Very slow compile? If you want to file a bug…\" banner for any "
               "compile over 2 min; vacjax's 6/7-DoF programs take that long on a CPU: not a bug)")

_running: dict[int, tuple[str, float]] = {}  # announced compiles in flight: token → (what, start)
_ticker: threading.Thread | None = None
_tick = threading.Condition()  # guards _running and _ticker; notified when a compile ends
_tokens = iter(range(1, 2**62))


def _is_tty() -> bool:
    isatty = getattr(sys.stderr, "isatty", None)
    try:
        return bool(isatty and isatty())
    except ValueError:  # a closed stream
        return False


def _elapsed(seconds: float) -> str:
    m, s = divmod(int(seconds), 60)
    return f"{m} min {s:02d} s" if m else f"{s} s"


def _ticker_loop() -> None:
    """Show the oldest compile in flight with its time so far, until none is left."""
    global _ticker
    tty = _is_tty()
    status = None  # the in-place line: a tqdm bar, so it and the project's other bars share rows
    last_log = None
    try:
        while True:
            with _tick:
                if not _running:
                    _ticker = None
                    return
                what, since = min(_running.values(), key=lambda ws: ws[1])
                more = len(_running) - 1
                age = time.perf_counter() - since
                if age < PROGRESS_AFTER:
                    _tick.wait(min(PROGRESS_AFTER - age, PROGRESS_TTY_EVERY))
                    continue
            text = f"compiling {what}: {_elapsed(age)}" + (f" (and {more} more)" if more else "")
            if tty:
                if status is None:
                    from tqdm import tqdm

                    status = tqdm(total=None, bar_format="{desc}", desc=text, file=sys.stderr,
                                  leave=False, dynamic_ncols=True)
                else:
                    status.set_description_str(text)
            elif last_log is None or time.perf_counter() - last_log >= PROGRESS_LOG_EVERY:
                log(text + " so far …")
                last_log = time.perf_counter()
            with _tick:
                if _running:
                    _tick.wait(PROGRESS_TTY_EVERY if tty else min(PROGRESS_TTY_EVERY,
                                                                  PROGRESS_LOG_EVERY))
    finally:
        if status is not None:
            status.close()  # leave=False: the line is erased, the "compiled … in" line follows


@contextlib.contextmanager
def _shown(what: str) -> Iterator[None]:
    """While the block runs, ``what`` is among the compiles the timer thread may show."""
    global _ticker
    token = next(_tokens)
    with _tick:
        _running[token] = (what, time.perf_counter())
        if _ticker is None:
            _ticker = threading.Thread(target=_ticker_loop, name="vacjax-compile-timer",
                                       daemon=True)
            _ticker.start()
    try:
        yield
    finally:
        with _tick:
            del _running[token]
            last = not _running
            ticker = _ticker
            _tick.notify_all()
        if last and ticker is not None and ticker is not threading.current_thread():
            ticker.join(5.0)  # the timer's line is gone before the next message is printed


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
        shown = contextlib.nullcontext() if quiet else _shown(what)
        try:
            with _compiling(), shown:
                low = lowered if lowered is not None else fn.lower(*args)
                compiled = low.compile(compiler_options) if compiler_options else low.compile()
        except BaseException:
            if not quiet:
                took = time.perf_counter() - t0
                log(f"compiling {what} failed after {took:.1f} s")
                if took >= XLA_BANNER_AFTER:
                    log(BANNER_NOTE)
            raise
        took = time.perf_counter() - t0
        if not quiet:
            log(f"compiled {what} in {took:.1f} s")
            if took >= XLA_BANNER_AFTER:
                log(BANNER_NOTE)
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
    """``batch 4096 (gen3_planar3, 8 s horizon, 8000 steps)``-style text for messages."""
    text = "1 instance" if n == 1 else f"batch {n}"
    if setup is not None:
        model = getattr(setup, "model", None)
        steps = getattr(setup, "n_steps", None)
        dt = getattr(setup, "dt", None)
        horizon = f"{steps * dt:g} s horizon" if steps and dt else None
        parts = [str(p) for p in (model, horizon, f"{steps} steps" if steps else None) if p]
        if parts:
            text += f" ({', '.join(parts)})"
    return text
