"""compile_progress: the compile time the studies subtract from their wall time."""

import threading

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
