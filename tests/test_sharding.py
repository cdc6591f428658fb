"""Several devices and several processes give the single-device result.

* 2 forced CPU devices (``XLA_FLAGS=--xla_force_host_platform_device_count=2``, in a
  subprocess because the flag must be set before JAX starts): the sweep's shard_map splits each
  call's instances over the devices, each running the one-device loop over the same lanes.
* 2 local processes under ``jax.distributed`` (multi-controller JAX, one CPU device each): each
  takes every other chunk and writes its own part of the same store.

Both run ``sweeps/small.toml`` through the CLI and are compared with an in-process single-device
run of the same spec. The subprocesses use the persistent compilation cache, so they are quick
after the first run on a machine (they compile ~30 s each the first time on a 2-core CPU).
"""

from __future__ import annotations

import os
import pathlib
import socket
import subprocess
import sys

import numpy as np
import pytest

from conftest import assert_close_to_rounding
from vacjax.studies import sweep

ROOT = pathlib.Path(__file__).resolve().parents[1]
SMALL = ROOT / "sweeps" / "small.toml"
# The paper's metrics call shards a plain vmap: each device runs a smaller batch than one device
# would, and XLA:CPU compiles each batch its own way, so float32 rounding differs at the ulp
# level each step and the closed loop carries it through the horizon (seen: ≤ 2.1e-7 absolute
# on metrics ~1e-3; 1.5e-4 relative on one instance's pos_rmse of 2.5e-5 m, i.e. 3.6 nm). Allow
# 1e-3 relative, or 1e-4 of a metric's largest value.
SHARD_RTOL = 1e-3
SHARD_ATOL_OF_MAX = 1e-4
TIMEOUT_S = 400


def _assert_one_device_to_rounding(a, b, name):
    """``a`` (several devices) equals ``b`` (one) to the float32 rounding allowed above."""
    assert_close_to_rounding(a, b, name, rtol=SHARD_RTOL, atol_of_max=SHARD_ATOL_OF_MAX)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    from vacjax import provenance

    provenance.enable_compilation_cache()
    spec = sweep.load_spec(SMALL)
    store = tmp_path_factory.mktemp("ref") / "ref.zarr"
    sweep.run_sweep(spec, store, progress=False)
    return spec, sweep.open_store(store).load()


def _cli(args, env_extra=None):
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    env.update(env_extra or {})
    return subprocess.Popen([sys.executable, "-m", "vacjax.cli", "sweep", str(SMALL), *args,
                             "--no-progress"], env=env, cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _finish(proc):
    out, _ = proc.communicate(timeout=TIMEOUT_S)
    assert proc.returncode == 0, out
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_devices_equal_one(reference, tmp_path):
    spec, ref = reference
    store = tmp_path / "sharded.zarr"
    out = _finish(_cli(["--out", str(store)],
                       {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}))
    assert "2 device(s)" in out
    ds = sweep.open_store(store).load()
    assert ds.attrs["device"].endswith("x2")
    # each device runs the one-device loop over the same lanes: for the planar arm the bits
    # are the same (the 7-DoF arm's chattering cells may still differ in the last bit)
    for m in [*spec.metrics, "diverged"]:
        np.testing.assert_array_equal(ds[m].values, ref[m].values, err_msg=m)


MEMORY_PROBE = """
from vacjax.studies import sweep
import jax
print(jax.local_device_count(), sweep.available_memory_mb(1.0),
      sweep.available_memory_mb(1.0, per_device=False))
"""


def test_cpu_devices_share_the_host_memory():
    """XLA:CPU devices share the host's memory: a sweep sizes each device's chunks and calls
    from its share, while a whole-batch check (the paper's, tuning's) sees all of it."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    out = subprocess.run([sys.executable, "-c", MEMORY_PROBE], env=env, cwd=ROOT, text=True,
                         capture_output=True, timeout=TIMEOUT_S)
    assert out.returncode == 0, out.stderr
    n, each, whole = out.stdout.split()
    assert int(n) == 2
    assert float(each) == pytest.approx(float(whole) / 2, rel=0.05)  # MemAvailable moves a bit


def test_two_processes_equal_one(reference, tmp_path):
    spec, ref = reference
    store = tmp_path / "multi.zarr"
    port = _free_port()
    common = ["--out", str(store), "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2"]
    procs = [_cli(common + ["--process-id", str(i)]) for i in range(2)]
    outs = [_finish(p) for p in procs]
    assert all("wrote 4 chunk(s)" in o for o in outs), outs  # 8 chunks, half each
    marks = sweep.done_chunks(store)
    assert len(marks) == 8
    ds = sweep.open_store(store).load()
    for m in spec.metrics:  # one device per process: the very same program, the same bits
        np.testing.assert_array_equal(ds[m].values, ref[m].values, err_msg=m)


# Tuning: the training batch is sharded over the devices (GSPMD), so the loss mean becomes an
# all-reduce whose summation order differs from one device; over a few adam steps that moves the
# parameters by a few float32 ulps of their updates.
TUNE_RTOL = 1e-4


@pytest.mark.slow
def test_tuning_on_two_devices_equals_one(tmp_path):
    import tomllib

    tiny = ROOT / "sweeps" / "tune_tiny.toml"
    outs = {}
    for n in (1, 2):
        env = dict(os.environ)
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={n}"
        out = tmp_path / f"tune{n}"
        proc = subprocess.run(
            [sys.executable, "-m", "vacjax.cli", "tune", str(tiny), "--out", str(out), "--no-progress"],
            env=env, cwd=ROOT, capture_output=True, text=True, timeout=TIMEOUT_S,
        )
        assert proc.returncode == 0, proc.stdout + proc.stderr
        outs[n] = tomllib.loads((out / "gains.toml").read_text())
    flat = lambda d: {f"{s}.{k}": v for s, t in d.items() if isinstance(t, dict) for k, v in t.items()}
    a, b = flat(outs[1]), flat(outs[2])
    assert a.keys() == b.keys() and a
    rel = {k: float(np.max(np.abs(np.asarray(b[k], float) - np.asarray(a[k], float))
                        / np.maximum(np.abs(np.asarray(a[k], float)), 1e-12))) for k in a}
    # λ, Q and f_c carry the loss's real gradient; the δ bounds are inert inside the variable
    # layer (gradient ~1e-8), so adam's normalised step follows rounding noise there.
    for k in ("controller.lam", "controller.Q", "controller.filter_fc"):
        assert rel[k] < TUNE_RTOL, (k, rel)
    # (δ_H and δ move by up to a few % between device counts: not compared.)


PAPER_PROBE = """
import sys
import numpy as np
from vacjax.studies.paper import run as pr
cfgs = pr.load_configs(["paper-fig9", "paper-fig10"], True)  # one Setup: one metrics call
res = pr.run_all(cfgs, 4, 1, 0, False, log=lambda s: None, progress=False)
np.savez(sys.argv[1], **{f"{n}/{k}": v for n, r in res.items() for k, v in r.metrics.items()})
"""


@pytest.mark.slow
def test_paper_metrics_on_two_devices_equal_one(tmp_path):
    """The paper's per-group metrics call shards its rows over the local devices
    (``vacjax --cpu-devices``) and gives one device's metrics to float32 rounding."""
    got = {}
    for n in (1, 2):
        env = dict(os.environ)
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={n}"
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
        path = tmp_path / f"m{n}.npz"
        proc = subprocess.run([sys.executable, "-c", PAPER_PROBE, str(path)], env=env, cwd=ROOT,
                              capture_output=True, text=True, timeout=TIMEOUT_S)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        assert ("on 2 devices" in proc.stderr) == (n == 2), proc.stderr
        got[n] = dict(np.load(path))
    assert got[1].keys() == got[2].keys() and got[1]
    for k, b in got[1].items():
        _assert_one_device_to_rounding(got[2][k], b, k)
