"""compile_progress: the compile time the studies subtract from their wall time, the running timer
of a slow compile, and the collector settings of the processes that trace and draw."""

import gc
import io
import pathlib
import sys
import threading
import time

import pytest

from vacjax import compile_progress


class _Clock:
    """A perf_counter the test moves by hand, so the accounting is checked without timing."""

    def __init__(self):
        self.now = 100.0

    def perf_counter(self):
        return self.now


class _Lowered:
    """Stands for a ``jax.stages.Lowered``: compile() blocks until the test releases it."""

    def __init__(self):
        self.entered = threading.Event()
        self.release = threading.Event()

    def compile(self):
        self.entered.set()
        assert self.release.wait(10)
        return "executable"


def test_overlapping_compiles_on_threads_count_their_wall_time_once(monkeypatch):
    clock = _Clock()
    monkeypatch.setattr(compile_progress.time, "perf_counter", clock.perf_counter)
    before = compile_progress.compile_seconds()
    a, b = _Lowered(), _Lowered()
    out = {}
    ta = threading.Thread(target=lambda: out.setdefault("a", compile_progress.compile_program(
        a, what="a", quiet=True)))
    tb = threading.Thread(target=lambda: out.setdefault("b", compile_progress.compile_program(
        b, what="b", quiet=True)))
    ta.start()
    assert a.entered.wait(10)
    clock.now += 1.0                      # a alone: 1 s
    tb.start()
    assert b.entered.wait(10)
    clock.now += 2.0                      # both: 2 s of wall time, 4 thread-seconds
    assert abs(compile_progress.compile_seconds() - before - 3.0) < 1e-9  # in flight counts
    a.release.set()
    ta.join(10)
    clock.now += 1.0                      # b alone: 1 s
    b.release.set()
    tb.join(10)
    clock.now += 5.0                      # idle: not compile time
    assert out == {"a": "executable", "b": "executable"}
    assert abs(compile_progress.compile_seconds() - before - 4.0) < 1e-9


@pytest.fixture
def gc_state():
    """The collector's thresholds and switch, restored after the test."""
    threshold, enabled = gc.get_threshold(), gc.isenabled()
    yield
    gc.set_threshold(*threshold)
    (gc.enable if enabled else gc.disable)()


def test_collect_less_raises_only(gc_state):
    gc.set_threshold(700, 10, 10)  # CPython's defaults
    compile_progress.collect_less()
    assert gc.get_threshold() == compile_progress.GC_THRESHOLD
    gc.set_threshold(10**6, 5, 100)  # a user's own: each higher value stays, each lower rises
    compile_progress.collect_less()
    assert gc.get_threshold() == (10**6, 20, 100)
    gc.set_threshold(0, 10, 10)  # threshold 0: collection switched off, and it stays off
    compile_progress.collect_less()
    assert gc.get_threshold()[0] == 0
    gc.set_threshold(700, 10, 10)
    gc.disable()
    compile_progress.collect_less()
    assert not gc.isenabled()


def test_cli_and_gallery_workers_collect_less(gc_state):
    """The CLI's process and the gallery's worker processes run at the raised thresholds."""
    from vacjax import cli
    from vacjax.studies import figures

    gc.set_threshold(700, 10, 10)
    assert cli.main(["--no-cache", "metrics"]) == 0
    assert gc.get_threshold() == compile_progress.GC_THRESHOLD
    drawing = figures.Drawing([(gc.get_threshold, ())] * 2, workers=2)
    if drawing._pool is None:
        pytest.skip("no worker processes here")
    assert drawing.wait() == [compile_progress.GC_THRESHOLD] * 2


# --------------------------------------------------------------------------------------------
# The running timer of a slow compile (a fake compile the test holds; a hand-moved clock)
# --------------------------------------------------------------------------------------------


class _Held:
    """A lowered program whose compile() blocks until released, then returns or raises."""

    def __init__(self, error=None):
        self.entered = threading.Event()
        self.release = threading.Event()
        self.error = error

    def compile(self):
        self.entered.set()
        assert self.release.wait(10)
        if self.error is not None:
            raise self.error
        return "executable"


class _Tty(io.StringIO):
    def isatty(self):
        return True


@pytest.fixture
def slow(monkeypatch):
    """A fake clock and a timer thread that polls every 10 ms; yields (clock, start, finish):
    ``start(lowered)`` runs compile_program on a thread, ``finish()`` joins it."""
    clock = _Clock()
    monkeypatch.setattr(compile_progress.time, "perf_counter", clock.perf_counter)
    monkeypatch.setattr(compile_progress, "PROGRESS_TTY_EVERY", 0.01)
    out = {}

    def start(lowered, what="tune gradient, gen3, batch 2, 0.25 s horizon"):
        def target():
            try:
                out["result"] = compile_progress.compile_program(lowered, what=what)
            except RuntimeError as e:
                out["error"] = e

        t = threading.Thread(target=target)
        t.start()
        assert lowered.entered.wait(10)
        return t

    yield clock, start, out
    assert compile_progress._ticker is None and not compile_progress._running


def _wait_for(read, text, seen=""):
    """stderr text so far once ``text`` is in it (the timer thread prints on its own)."""
    deadline = time.monotonic() + 10
    while text not in seen:
        assert time.monotonic() < deadline, f"{text!r} never printed; got {seen!r}"
        time.sleep(0.005)
        seen += read()
    return seen


def test_a_slow_compile_in_a_log_prints_its_name_and_time_every_15_s(slow, capsys):
    clock, start, out = slow
    held = _Held()
    t = start(held)
    read = lambda: capsys.readouterr().err
    clock.now += 19.0                     # under 20 s: nothing but the announcement
    seen = _wait_for(read, "compiling tune gradient, gen3, batch 2, 0.25 s horizon …")
    time.sleep(0.05)
    seen += read()
    assert "so far" not in seen
    clock.now += 2.0
    seen = _wait_for(read, "compiling tune gradient, gen3, batch 2, 0.25 s horizon: 21 s so far",
                     seen)
    clock.now += 16.0
    seen = _wait_for(read, ": 37 s so far", seen)
    clock.now += 90.0
    seen = _wait_for(read, ": 2 min 07 s so far", seen)
    held.release.set()
    t.join(10)
    seen += read()
    assert out["result"] == "executable"
    lines = seen.strip().splitlines()
    assert lines[-2] == "compiled tune gradient, gen3, batch 2, 0.25 s horizon in 127.0 s"
    assert lines[-1] == compile_progress.BANNER_NOTE  # XLA's 2-min banner came before it
    assert sum("so far" in line for line in lines) == 3   # one line per 15 s, none after the end
    time.sleep(0.05)
    assert read() == ""


def _split(text, first, last):
    head, rest = text.split(first, 1)
    middle, tail = rest.split(last, 1)
    return head, middle, tail


def test_a_slow_compile_on_a_terminal_redraws_one_line_and_erases_it(slow, monkeypatch):
    clock, start, out = slow
    tty = _Tty()
    monkeypatch.setattr(sys, "stderr", tty)
    held = _Held()
    t = start(held, what="closed loop for 1 instance")
    clock.now += 25.0
    _wait_for(tty.getvalue, "compiling closed loop for 1 instance: 25 s")
    clock.now += 5.0
    _wait_for(tty.getvalue, "compiling closed loop for 1 instance: 30 s")
    held.release.set()
    t.join(10)
    text = tty.getvalue()
    before, timer, after = _split(text, "compiling closed loop for 1 instance …\n",
                                  "compiled closed loop for 1 instance in 30.0 s\n")
    assert "\r" in timer and "\n" not in timer  # one line redrawn in place, then erased
    assert timer.endswith("\r") and timer.split("\r")[-2].strip() == ""  # blanked
    assert before == after == ""
    assert compile_progress.BANNER_NOTE not in text  # under XLA's 2 min: no banner to explain


def test_a_failing_slow_compile_stops_its_timer_and_says_so(slow, capsys):
    clock, start, out = slow
    held = _Held(RuntimeError("RESOURCE_EXHAUSTED: out of memory"))
    t = start(held, what="gradient step")
    clock.now += 22.0
    seen = _wait_for(lambda: capsys.readouterr().err, "compiling gradient step: 22 s so far")
    held.release.set()
    t.join(10)
    assert "RESOURCE_EXHAUSTED" in str(out["error"])  # the compile's own error, unchanged
    seen += capsys.readouterr().err
    assert seen.strip().splitlines()[-1] == "compiling gradient step failed after 22.0 s"


def test_quiet_and_fast_compiles_show_no_timer(slow, capsys):
    clock, start, out = slow
    held = _Held()
    t = threading.Thread(target=lambda: out.setdefault("r", compile_progress.compile_program(
        held, what="quiet one", quiet=True)))
    t.start()
    assert held.entered.wait(10)
    clock.now += 60.0
    time.sleep(0.05)
    held.release.set()
    t.join(10)
    assert capsys.readouterr().err == ""
    assert compile_progress._ticker is None


# --------------------------------------------------------------------------------------------
# The tuning gradient's size: its default checkpoint segments leave no remainder scan
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n, segment", [(250, 10), (100, 10), (8000, 80), (1500, 30), (97, 10)])
def test_default_segment_divides_the_horizon_where_a_divisor_is_near_its_root(n, segment):
    from vacjax.studies.tune import objective

    assert objective._segment({"segment": 0}, n) == segment
    assert objective._segment({"segment": 16}, n) == 16  # a segment of the user's own stays


def test_the_default_checkpointed_objective_traces_the_step_once_per_segment_kind():
    """250 steps: 25 checkpointed segments of 10, no scan of 250 mod 16 = 10 leftover steps (a
    second copy of the step in the forward and the backward program)."""
    import jax
    import tomllib

    from vacjax.studies import tune
    from vacjax.studies.tune import objective

    raw = tomllib.loads((pathlib.Path(__file__).parents[1] / "sweeps" / "tune_tiny.toml")
                        .read_text())
    raw["train"]["segment"] = 0
    spec = tune.load_spec(raw)
    static = tune.static_of(spec)
    assert static.setup.n_steps == 250 and static.segment == 10
    inst = jax.tree.map(lambda x: x[0], tune.training_batch(spec, 0))
    base = objective.assemble.params_from_config(spec.cfg)
    jaxpr = jax.make_jaxpr(lambda p, i: objective.instance_terms(
        static.setup, p, i, static.chatter_eps, static.segment))(base, inst)
    scans = [e for e in jaxpr.jaxpr.eqns if e.primitive.name == "scan"]
    assert [e.params["length"] for e in scans] == [25]
