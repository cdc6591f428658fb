"""``pytest -n auto``'s worker count (tests/conftest.py): one per core, capped by memory and
WORKERS_MAX, and none (the tests in one process) where only one would run."""

from __future__ import annotations

import conftest
from conftest import WORKER_MEMORY, WORKERS_MAX, auto_workers

GIB = 1 << 30


def test_one_worker_per_core_within_memory():
    assert auto_workers(2, 24 * GIB) == 2  # this project's CPU
    assert auto_workers(16, 16 * GIB) == 16 * GIB // WORKER_MEMORY  # a laptop: memory binds
    assert auto_workers(64, 512 * GIB) == WORKERS_MAX
    assert auto_workers(8, None) == min(8, WORKERS_MAX)


def test_no_workers_where_one_would_run():
    assert auto_workers(1, 64 * GIB) == 0
    assert auto_workers(8, WORKER_MEMORY + GIB) == 0


def test_the_users_count_wins(monkeypatch):
    monkeypatch.setenv("PYTEST_XDIST_AUTO_NUM_WORKERS", "3")
    assert conftest.pytest_xdist_auto_num_workers(None) is None  # xdist reads the variable
    monkeypatch.delenv("PYTEST_XDIST_AUTO_NUM_WORKERS")
    assert conftest.pytest_xdist_auto_num_workers(None) in range(0, WORKERS_MAX + 1)


def test_the_hook_is_xdists():
    """A misspelt hook would be ignored and ``-n auto`` take one worker per core."""
    import xdist.newhooks

    assert hasattr(xdist.newhooks, conftest.pytest_xdist_auto_num_workers.__name__)
