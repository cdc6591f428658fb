"""``vacjax bench``: input checks, the JSON it writes, ratios, and the scale/cache modes.

No timing is asserted (timings live in the benchmark output): the tests check that every
implementation is measured, reported under its key, and that the ratios are the ratios.
"""

from __future__ import annotations

import json

import numpy as np

import pytest

import vacjax  # noqa: F401  (quiet mjx import)
from vacjax import cli
from vacjax.bench import command as bench
from vacjax.bench import reference as ref

REQUIRED_KEYS = (
    "batch", "physics_steps_per_s", "closed_loop_steps_per_s", "reference_steps_per_s",
    "batch_peer_steps_per_s", "batch_physics_steps_per_s", "ratio_physics", "ratio_reference",
    "ratio_batch_peer", "compile_s", "peak_rss_mb", "device",
)


def _argv(tmp_path, *extra):
    return ["--no-cache", "bench", "--steps", "8", "--repeat", "1", "--json",
            str(tmp_path / "b.json"), *extra]


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """One CLI run at batch 2 with every implementation (one closed-loop compile, one
    physics compile; the reference on one process)."""
    tmp = tmp_path_factory.mktemp("bench")
    rc = cli.main(_argv(tmp, "--batch", "2", "--ref-instances", "1", "--nthread", "1"))
    return rc, json.loads((tmp / "b.json").read_text())


def test_json_has_every_key(small_run):
    rc, doc = small_run
    assert rc == 0
    assert {"date", "versions", "device", "model", "steps", "results"} <= set(doc)
    (row,) = doc["results"]
    for k in REQUIRED_KEYS:
        assert k in row, k
    assert row["batch"] == 2 and row["reference_instances"] == 1
    assert row["device"] == doc["device"]


def test_every_implementation_measured_and_ratios_consistent(small_run):
    _, doc = small_run
    (row,) = doc["results"]
    b = row["closed_loop_steps_per_s"]
    assert b > 0 and row["physics_steps_per_s"] > 0 and row["reference_steps_per_s"] > 0
    assert row["ratio_physics"] == pytest.approx(b / row["physics_steps_per_s"])
    assert row["ratio_reference"] == pytest.approx(b / row["reference_steps_per_s"])
    if ref.batch_available():
        assert row["ratio_batch_peer"] == pytest.approx(b / row["batch_peer_steps_per_s"])
        assert row["batch_physics_steps_per_s"] > 0
    assert row["compile_s"] >= 0 and row["peak_rss_mb"] > 0


def test_the_closed_loop_runs_a_sweeps_program(small_run, monkeypatch):
    """(b) runs what a sweep of cells of that many instances runs: on the CPU, sub-batches of
    the arm's fixed width (the 7-DoF arm's 256 lanes at 1024 rows, the planar arm's 1024 at
    4096), one vmap where the rows are that width or not a multiple of it."""
    from vacjax.studies import sweep

    (row,) = small_run[1]["results"]
    assert row["closed_loop_lanes"] is None  # 2 rows: one vmap

    def lanes(model, batch):
        _, setup, _, inst = bench.build(model, batch, 8)
        return bench.closed_loop_lanes(setup, inst)

    assert lanes("gen3", 1024) == 256 and lanes("gen3_planar3", 4096) == 1024
    assert lanes("gen3_planar3", 256) == 0
    monkeypatch.setitem(sweep.PROGRAM_WIDTH, "cpu", ((None, 4),))
    assert [lanes("gen3_planar3", b) for b in (8, 4, 6)] == [4, 0, 0]


def test_table_shows_missing_values_as_dashes():
    row = {"batch": 4, "closed_loop_steps_per_s": 2.5e6, "physics_steps_per_s": None}
    text = bench.format_table([row])
    assert "2.5M" in text and "—" in text and text.splitlines()[0].split()[0] == "batch"


def test_rates_print_with_their_prefix():
    assert [bench._fmt(v) for v in (954.0, 2.0e3, 4.56e8, 1.5e9)] == ["954", "2k", "456M", "1.5G"]


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["bench", "--batch", "0,4"], "--batch"),
        (["bench", "--batch", "a"], "--batch"),
        (["bench", "--skip", "z"], "--skip"),
        (["bench", "--model", "ur5"], "--model"),
    ],
)
def test_bad_arguments_are_refused(argv, needle, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--no-cache", *argv])
    assert e.value.code == 2
    assert needle in capsys.readouterr().err


def test_bad_json_directory_fails_before_work(tmp_path, capsys):
    rc = cli.main(["--no-cache", "bench", "--json", str(tmp_path / "missing" / "b.json")])
    assert rc == 2
    assert "does not exist" in capsys.readouterr().err


def test_negative_cpu_devices_are_refused(capsys):
    assert cli.main(["--no-cache", "--cpu-devices", "-2", "bench"]) == 2
    assert "--cpu-devices -2" in capsys.readouterr().err


def test_cpu_devices_shard_the_closed_loop_and_the_physics(tmp_path):
    """``vacjax --cpu-devices 2`` in a fresh process: XLA:CPU has two devices, and (b) runs its
    batch over both (the JSON says so) and is measured, as (a) is."""
    import os
    import pathlib
    import subprocess
    import sys

    root = pathlib.Path(__file__).resolve().parents[1]
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    env["PYTHONPATH"] = os.pathsep.join([str(root), env.get("PYTHONPATH", "")])
    js = tmp_path / "b.json"
    cmd = [sys.executable, "-m", "vacjax", "--cpu-devices", "2", *_argv(tmp_path)[1:],
           "--batch", "4", "--skip", "c,d,e", "--quiet"]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    doc = json.loads(js.read_text())
    (row,) = doc["results"]
    assert doc["device"].endswith("x2") and row["closed_loop_devices"] == 2
    assert row["closed_loop_steps_per_s"] > 0 and row["physics_steps_per_s"] > 0


def test_short_horizon_is_refused(capsys):
    assert cli.main(["--no-cache", "bench", "--steps", "1"]) == 2
    assert "--steps" in capsys.readouterr().err


@pytest.mark.slow
def test_scale_mode_writes_both_curves(tmp_path):
    rc = cli.main(_argv(tmp_path, "--scale", "--max-batch", "4", "--scale-steps", "8",
                        "--scale-batch", "2", "--horizons", "8,16"))
    assert rc == 0
    scale = json.loads((tmp_path / "b.json").read_text())["scale"]
    assert [r["batch"] for r in scale["batch"]] == [1, 4]
    assert [r["steps"] for r in scale["horizon"]] == [8, 16]
    assert all(r["ns_per_step"] > 0 for r in scale["batch"] + scale["horizon"])


@pytest.mark.slow
def test_compile_cache_first_run_and_cached():
    cc = bench.compile_cache_times("gen3_planar3", 2, 8)
    assert cc["cache_entries"] > 0
    assert cc["first_run_compile_s"] >= 0 and cc["cached_compile_s"] >= 0


@pytest.fixture(scope="module")
def roofline_run(tmp_path_factory, small_run):
    """``--roofline`` at the small run's batch and horizon (its closed-loop program reused)."""
    tmp = tmp_path_factory.mktemp("roofline")
    rc = cli.main(_argv(tmp, "--batch", "2", "--roofline"))
    return rc, json.loads((tmp / "b.json").read_text())


def test_roofline_reports_cost_bandwidth_and_the_ceilings_they_imply(roofline_run, capsys):
    rc, doc = roofline_run
    r = doc["roofline"]
    assert rc == 0 and r["model"] == "gen3_planar3" and r["batch"] == 2
    assert r["flops"] > 0 and r["transcendentals"] > 0
    # the step's kernels move at least the state a step must read and write
    assert r["bytes_accessed"] >= r["state_bytes"] > 0
    assert r["carry_bytes"] > r["histogram_bytes"] > 0
    assert r["working_set_bytes"] > 2 * (r["carry_bytes"] - r["histogram_bytes"])
    bw, rate = r["bandwidth_bytes_per_s"], r["closed_loop_steps_per_s"]
    assert bw > 0 and rate > 0
    assert r["ceiling_xla_traffic_steps_per_s"] == pytest.approx(bw / r["bytes_accessed"])
    assert r["ceiling_state_traffic_steps_per_s"] == pytest.approx(bw / r["state_bytes"])
    assert r["achieved_flops_per_s"] == pytest.approx(rate * r["flops"])
    assert r["achieved_xla_bytes_per_s"] == pytest.approx(rate * r["bytes_accessed"])
    assert r["kernels"] >= 1
    assert r["step_s"] == pytest.approx(r["batch"] / rate)
    assert r["step_s_per_kernel"] == pytest.approx(r["step_s"] / r["kernels"])


HLO = """HloModule m, is_scheduled=true

%fused (p: f32[8]) -> f32[8] {
  %p = f32[8]{0} parameter(0)
  ROOT %s = f32[8]{0} sine(%p)
}

%body (t: (s32[], f32[8])) -> (s32[], f32[8]) {
  %t = (s32[], f32[8]{0}) parameter(0)
  %i = s32[] get-tuple-element(%t), index=0
  %x = f32[8]{0} get-tuple-element(%t), index=1
  %f = f32[8]{0} fusion(%x), kind=kLoop, calls=%fused
  %c = f32[8]{0} copy(%f)
  ROOT %r = (s32[], f32[8]{0}) tuple(%i, %c)
}

%cond (t: (s32[], f32[8])) -> pred[] {
  %t = (s32[], f32[8]{0}) parameter(0)
  %i = s32[] get-tuple-element(%t), index=0
  %n = s32[] constant(10)
  ROOT %lt = pred[] compare(%i, %n), direction=LT
}

%loop (t: (s32[], f32[8])) -> (s32[], f32[8]) {
  %t = (s32[], f32[8]{0}) parameter(0)
  ROOT %w = (s32[], f32[8]{0}) while(%t), condition=%cond, body=%body
}

%yes (x: f32[8]) -> f32[8] {
  %x = f32[8]{0} parameter(0)
  ROOT %e = f32[8]{0} exponential(%x)
}

%no (x: f32[8]) -> f32[8] {
  %x = f32[8]{0} parameter(0)
  %b = f32[8]{0} bitcast(%x)
  ROOT %n = f32[8]{0} negate(%b)
}

ENTRY %main (x: f32[8], k: s32[]) -> f32[8] {
  %x = f32[8]{0} parameter(0)
  %k = s32[] parameter(1)
  %z = s32[] constant(0)
  %t = (s32[], f32[8]{0}) tuple(%z, %x)
  %w = (s32[], f32[8]{0}) call(%t), to_apply=%loop
  %y = f32[8]{0} get-tuple-element(%w), index=1
  ROOT %out = f32[8]{0} conditional(%k, %y, %y), branch_computations={%yes, %no}
}
"""


def test_kernel_count_reads_loops_and_branches_once():
    """The entry's work, what a call holds — a loop's body (fusion and copy) and condition
    (compare), once — and each branch once; views, constants and tuples launch nothing, and a
    fusion's inside is not counted."""
    assert bench.kernel_count(HLO) == 2 + 1 + 1 + 1
    assert bench.kernel_count(HLO.replace("conditional(%k, %y, %y), branch_computations="
                                          "{%yes, %no}", "negate(%y)")) == 2 + 1 + 1


def test_step_cost_is_per_instance(roofline_run):
    """Per instance: the same at 4× the batch, but for the work the batch shares (the law's
    coefficients from the unbatched parameters), whose share per instance falls."""
    a, b = bench.step_cost("gen3_planar3", 2), bench.step_cost("gen3_planar3", 8)
    assert a["flops"] >= b["flops"] >= 0.95 * a["flops"]
    assert b["transcendentals"] == pytest.approx(a["transcendentals"], rel=0.2)
    assert b["state_bytes"] == a["state_bytes"]


def test_metrics_difference_is_the_worst_median_relative_gap():
    a = {"x": np.array([1.0, 2.0, 4.0]), "y": np.array([1.0, np.nan, 1.0])}
    assert bench.metrics_difference(a, a) == 0.0
    b = {"x": np.array([1.0, 2.2, 4.8]), "y": a["y"]}
    assert abs(bench.metrics_difference(a, b) - 0.1) < 1e-9  # median of 0, 0.1, 0.2
    c = {"x": a["x"], "y": np.array([1.0, 3.0, 1.0])}  # finite where the other is not
    assert bench.metrics_difference(a, c) == 1.0


def test_performance_tables_are_rendered_from_bench_json(tmp_path, capsys):
    from vacjax.bench import report

    doc = {"model": "gen3_planar3", "steps": 1000, "date": "2026-12-22T01:00:00+00:00",
           "device": "cpu:cpu", "cpu": "x86-64", "cpu_count": 2,
           "versions": {"jax": "0.10.2", "jaxlib": "0.10.2", "mujoco": "4.1.0"},
           "results": [{"batch": 64, "closed_loop_steps_per_s": 7.52e5, "compile_s": 5.5},
                       {"batch": 4096, "closed_loop_steps_per_s": 2.79e6, "compile_s": 5.7}]}
    f = tmp_path / "planar.json"
    f.write_text(json.dumps(doc))
    assert report.main([str(f)]) == 0
    out = capsys.readouterr().out
    assert "jax 0.10.2" in out and "--batch 64,4096 --steps 1000" in out
    assert "| 4096 | 2.79M | 5.7 |" in out and "(a) mjx phys" not in out  # absent columns dropped
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    assert report.main([str(bad)]) == 2
    assert "no 'results'" in capsys.readouterr().err
