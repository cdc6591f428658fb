"""compile_progress: the compile time the studies subtract from their wall time, and the
collector settings of the processes that trace and draw."""

import gc
import threading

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
