"""Stores that cannot lie: every damage class is detected by ``verify`` and repaired by resume
bit for bit; locks keep a second writer out and are taken over from a killed one; creation and
``simulate`` outputs survive SIGKILL; chunk 1 is refused; a resume under another fingerprint
is refused."""

from __future__ import annotations

import json
import os
import pathlib
import re
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest

from conftest import kill_when
from vacjax import outputs
from vacjax.studies import sweep

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _values(store) -> dict[str, np.ndarray]:
    import zarr

    g = zarr.open_group(str(store), mode="r", zarr_format=2)
    return {m: np.asarray(g[m][...]) for m in json.loads(sweep._open_attrs(store)["spec_json"])["metrics"]}


def _assert_bits_equal(a, b):
    va, vb = _values(a), _values(b)
    assert sorted(va) == sorted(vb)
    for m in va:  # same bytes, NaN payloads included
        assert va[m].tobytes() == vb[m].tobytes(), m


def _first_chunk_file(store, metric="vel_rmse"):
    return store / metric / "0.0.0"


def _truncate(store):
    p = _first_chunk_file(store)
    p.write_bytes(p.read_bytes()[:20])


def _truncate_to_zero(store):
    _first_chunk_file(store).write_bytes(b"")


def _flip_byte(store):
    p = _first_chunk_file(store, "chatter_tv")
    b = bytearray(p.read_bytes())
    b[len(b) // 2] ^= 0x40
    p.write_bytes(bytes(b))


def _delete_chunk(store):
    (store / "pos_rmse" / "1.0.1").unlink()


def _delete_array(store):
    shutil.rmtree(store / "torque_peak")


def _delete_markers(store):
    shutil.rmtree(store / sweep.DONE_DIR)


def _delete_zattrs(store):
    (store / ".zattrs").unlink()


DAMAGE = {"truncate": _truncate, "truncate_to_zero": _truncate_to_zero, "flip_byte": _flip_byte,
          "delete_chunk": _delete_chunk, "delete_array": _delete_array,
          "delete_markers": _delete_markers, "delete_zattrs": _delete_zattrs}


def _edit_json(store, rel, edit):
    p = store / rel
    d = json.loads(p.read_text())
    edit(d)
    p.write_text(json.dumps(d, indent=4))


def _rewrite_coordinate(store):
    """plant.mass_error_scale's first value → 7.0: a heatmap would label its cells 7.0."""
    import zarr

    g = zarr.open_group(str(store), mode="r+", zarr_format=2)
    axis = json.loads(sweep._open_attrs(store)["axes"])[0]
    v = np.asarray(g[axis][...])
    v[0] = 7.0
    g[axis][...] = v


def _set_attr(key, value):
    def damage(store):
        _edit_json(store, ".zattrs", lambda d: d.update({key: value}))
        _edit_json(store, ".zmetadata", lambda d: d["metadata"][".zattrs"].update({key: value}))
    return damage


def _stray_marker(store):
    """A marker for a chunk never computed: its data erased back to the fill and a marker
    whose checksums match that fill written in its place."""
    import zarr

    from vacjax.studies.sweep.markers import _write_marker, chunk_digest

    g = zarr.open_group(str(store), mode="r+", zarr_format=2)
    metrics = json.loads(sweep._open_attrs(store)["spec_json"])["metrics"]
    for m in metrics:
        (store / m / "1.1.1").unlink(missing_ok=True)  # cell 3, chunk 1: back to the fill
    digests = {m: chunk_digest(np.asarray(g[m][1, 1, 16:32])) for m in metrics}
    _write_marker(store, 3, 1, digests, 0, "x")
    (store / sweep.DONE_DIR / "000099-00000").write_text("{}")  # and one beyond the grid


def _delete_zarray_and_zmetadata(store):
    (store / "vel_rmse" / ".zarray").unlink()
    (store / ".zmetadata").unlink()


def _byte_order(store):
    _edit_json(store, "vel_rmse/.zarray", lambda d: d.update(dtype=">f4"))


# damage the markers' checksums alone do not see: the manifest does
METADATA_DAMAGE = {
    "rewritten_coordinate": _rewrite_coordinate,
    "deleted_instance_coordinate": lambda s: shutil.rmtree(s / "instance"),
    "changed_seed": _set_attr("seed", 1234),
    "changed_spec_hash": _set_attr("spec_hash", "0" * 16),
    "changed_spec_json": _set_attr("spec_json", "{not json"),
    "changed_fill_value": lambda s: _edit_json(s, "chatter_tv/.zarray",
                                               lambda d: d.update(fill_value=0.0)),
    "stray_marker": _stray_marker,
    "deleted_zarray_and_zmetadata": _delete_zarray_and_zmetadata,
    "changed_chunk_attribute": _set_attr("chunk", 8),
    "byte_order": _byte_order,
}


def _all_bytes(store) -> dict[str, bytes]:
    return {p.relative_to(store).as_posix(): p.read_bytes() for p in sorted(store.rglob("*"))
            if p.is_file() and sweep.DONE_DIR not in p.parts}


def _damaged_copy(small_store, tmp_path, damage):
    store = tmp_path / "damaged.zarr"
    shutil.copytree(small_store, store)
    METADATA_DAMAGE[damage](store)
    return store


@pytest.mark.parametrize("damage", sorted(METADATA_DAMAGE))
def test_metadata_damage_is_detected_and_refused(damage, small_store, tmp_path, capsys):
    from vacjax import cli
    from vacjax.studies import heatmap as hm

    store = _damaged_copy(small_store, tmp_path, damage)
    ver = sweep.verify_store(store)
    assert not ver.ok, f"{damage} not detected"
    assert cli.main(["verify", str(store)]) == 1
    with pytest.raises(hm.HeatmapError, match="fails verification"):
        hm.report(str(store), file=open(os.devnull, "w"))
    axes = json.loads(sweep._open_attrs(small_store)["axes"])
    with pytest.raises(hm.HeatmapError, match="fails verification"):
        hm.heatmap(str(store), x=axes[0], y=axes[1], metric="vel_rmse",
                   out=str(tmp_path / "h.png"), pool=True)
    assert not (tmp_path / "h.png").exists()


@pytest.mark.parametrize("damage", sorted(set(METADATA_DAMAGE) - {"stray_marker"}))
def test_metadata_damage_is_restored_bit_for_bit_from_the_manifest(damage, small_store,
                                                                 tmp_path):
    from vacjax.studies.sweep import manifest

    store = _damaged_copy(small_store, tmp_path, damage)
    assert manifest.restore(store, (4, 2))
    assert sweep.verify_store(store).ok
    assert _all_bytes(store) == _all_bytes(small_store)


def _repair_through_the_cli(damage, small_store, tmp_path, capsys):
    from vacjax import cli

    store = _damaged_copy(small_store, tmp_path, damage)
    capsys.readouterr()
    assert cli.main(["verify", str(store), "--repair", "--no-progress"]) == 0, \
        capsys.readouterr()
    assert sweep.verify_store(store).ok
    # every byte back: metadata and coordinates from the manifest, data recomputed
    assert _all_bytes(store) == _all_bytes(small_store)


def test_a_stray_marker_is_removed_and_its_chunk_computed(small_store, tmp_path, capsys):
    _repair_through_the_cli("stray_marker", small_store, tmp_path, capsys)


@pytest.mark.parametrize("damage", sorted(set(METADATA_DAMAGE) - {"stray_marker"}))
def test_verify_repair_restores_metadata_damage(damage, small_store, tmp_path, capsys):
    _repair_through_the_cli(damage, small_store, tmp_path, capsys)


def test_undamaged_store_verifies(small_store):
    ver = sweep.verify_store(small_store)
    assert ver.ok and not ver.missing and len(ver.good) == 8


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_damage_is_detected_and_repaired_bit_for_bit(damage, small_spec, small_store, tmp_path):
    store = tmp_path / "damaged.zarr"
    shutil.copytree(small_store, store)
    DAMAGE[damage](store)
    ver = sweep.verify_store(store)
    assert not ver.ok or ver.missing, f"{damage} not detected"
    from vacjax.studies import heatmap as hm

    with pytest.raises(hm.HeatmapError, match="fails verification|not a"):
        hm.report(str(store), file=open(os.devnull, "w"))
    info = sweep.run_sweep(small_spec, store, progress=False)
    # lost metadata is put back from the consolidated copy; lost data is recomputed
    assert (info["chunks_written"] == 0) == (damage == "delete_zattrs")
    assert sweep.verify_store(store).ok
    _assert_bits_equal(store, small_store)


def test_verify_cli_repairs_from_the_store_alone(small_store, tmp_path):
    from vacjax import cli

    store = tmp_path / "s.zarr"
    shutil.copytree(small_store, store)
    _flip_byte(store)
    assert cli.main(["verify", str(store)]) == 1
    assert cli.main(["verify", str(store), "--repair", "--no-progress"]) == 0
    _assert_bits_equal(store, small_store)


def test_renamed_spec_file_resumes(small_spec, small_store, tmp_path):
    p = tmp_path / "renamed.toml"
    p.write_text((ROOT / "sweeps" / "small.toml").read_text())
    spec = sweep.load_spec(p)
    assert spec.name != small_spec.name and spec.spec_hash() == small_spec.spec_hash()
    store = tmp_path / "s.zarr"
    shutil.copytree(small_store, store)
    assert sweep.run_sweep(spec, store, progress=False)["chunks_written"] == 0


@pytest.mark.parametrize("key, value", [("jax", "0.0.1"), ("cpu", "x86_64 Other CPU (features 0)"),
                                        ("devices", 2)])
def test_resume_under_another_fingerprint_is_refused(small_spec, small_store, tmp_path, key,
                                                      value):
    """Another JAX, another processor (XLA:CPU compiles for the host's instruction set), or
    another device count (``JAX_NUM_CPU_DEVICES`` sets it outside ``XLA_FLAGS``)."""
    store = tmp_path / "s.zarr"
    shutil.copytree(small_store, store)
    attrs = json.loads((store / ".zattrs").read_text())
    fp = json.loads(attrs["fingerprint"])
    assert fp[key] and fp[key] != value
    fp[key] = value
    attrs["fingerprint"] = json.dumps(fp)
    (store / ".zattrs").write_text(json.dumps(attrs))
    # a store written elsewhere: its manifest records the attributes it was made with (without
    # this the change would be damage, restored from the manifest)
    from vacjax.studies.sweep import manifest

    manifest.write(store, small_spec.metrics)
    with pytest.raises(sweep.SweepError, match=rf"another setup \({key} {re.escape(repr(value))}"):
        sweep.run_sweep(small_spec, store, progress=False)
    assert sweep.run_sweep(small_spec, store, progress=False, force_resume=True)["chunks_written"] == 0


@pytest.mark.parametrize("chunk", [1, 5])
def test_chunk_size_does_not_change_results(small_spec, small_store, chunk):
    """Every instance runs in lane (index mod width) of the same fixed-width program, whatever
    the chunk (the store was written with chunk 16)."""
    cell = 3
    got = sweep.evaluate_cell(sweep.make_plan(small_spec, chunk=chunk), cell)
    stored = _values(small_store)
    idx = sweep.cell_index_tuple(small_spec, cell)
    for m in small_spec.metrics:
        want = stored[m][idx]  # float32, or int8 for the 0/1 flags
        assert got[m].astype(want.dtype).tobytes() == want.tobytes(), m


def test_program_width_by_backend_arm_and_instances():
    """The CPU's fixed width follows the arm (where each one's cost per instance-step stops
    falling), at most the largest power of two within a cell's instances (no padded lanes); a
    GPU runs a chunk as one sub-batch."""
    assert sweep.program_width("cpu", 2, 256) == sweep.program_width("cpu", 3, 256) == 256
    assert sweep.program_width("cpu", 3, 1000) == 512
    assert sweep.program_width("cpu", 3, 5000) == sweep.AUTO_BATCH["cpu"] == 1024
    assert sweep.program_width("cpu", 7, 256) == 256
    assert sweep.program_width("cpu", 7, 64) == sweep.program_width("cpu", 7, 100) == 64
    assert sweep.program_width("cpu", 3, 1) == sweep.MIN_PROGRAM_BATCH
    assert sweep.program_width("gpu", 3, 256) is None
    small = sweep.load_spec(ROOT / "sweeps" / "small.toml")  # 32 instances per cell
    assert sweep.make_plan(small).width == 32


def test_every_device_runs_the_one_device_call_on_lanes(small_spec, monkeypatch):
    """On lanes a call gives each device as many chunks as one device would take, whatever the
    device count (the per-device loop, and so its bits, is the one-device loop); a backend
    without lanes spreads the group's chunks over the devices."""
    import dataclasses

    one = sweep.make_plan(small_spec)
    assert one.fixed_width and one.units == 8  # the whole 8-chunk group in one call
    for n in (2, 3, 8):
        assert sweep.make_plan(small_spec, n_devices=n).units == one.units
    from vacjax.studies.sweep import plan as plan_mod

    monkeypatch.setattr(plan_mod, "program_width", lambda *a: None)  # a GPU's plan: no lanes
    assert sweep.make_plan(small_spec, n_devices=2).units == 4
    assert dataclasses.replace(one, n_devices=2).call_batch == one.call_batch


@pytest.mark.parametrize("chunk", [1, 5, 8, 12, 16, 32])
def test_every_chunk_fits_the_fewest_sub_batches(small_spec, chunk):
    """A slot is as many whole sub-batches as the widest chunk of a cell spans with each
    instance in lane (index mod width): every chunk fits, in its own lanes, and one needs them
    all (width 8 against 32 instances: chunks that cross a sub-batch and chunks that do not)."""
    import dataclasses

    plan = dataclasses.replace(sweep.make_plan(small_spec, chunk=chunk), fixed_width=8)
    spans = []
    for j in range(plan.chunks_per_cell):
        rows, pos = sweep._slot(plan, j)
        assert len(rows) == plan.program_batch and pos.max() < plan.program_batch
        assert np.array_equal(rows[pos], plan.block(j))
        assert np.array_equal(pos % plan.width, plan.block(j) % plan.width)
        spans.append(pos.max() // plan.width + 1)
    assert max(spans) == plan.sub_batches == {1: 1, 5: 2, 8: 1, 12: 2, 16: 2, 32: 4}[chunk]


def test_lanes_that_wrap_keep_the_bits(small_spec, monkeypatch):
    """Below the cell's instance count the width wraps: instance i runs in lane i mod width of
    its sub-batch, so chunks of 5 (crossing sub-batches) and of 32 (four whole ones) agree bit
    for bit."""
    monkeypatch.setitem(sweep.PROGRAM_WIDTH, "cpu", ((None, 8),))
    plans = [sweep.make_plan(small_spec, chunk=c) for c in (5, 32)]
    assert [p.width for p in plans] == [8, 8]
    a, b = (sweep.evaluate_cell(p, 2) for p in plans)
    for m in small_spec.metrics:
        assert a[m].tobytes() == b[m].tobytes(), m


def test_same_seed_same_chunk_same_bits(small_spec, small_store, tmp_path):
    store = tmp_path / "again.zarr"
    sweep.run_sweep(small_spec, store, progress=False)
    _assert_bits_equal(store, small_store)


# --- locks ------------------------------------------------------------------------------------

_HOLD = ("import sys, time; sys.path.insert(0, {root!r}); from vacjax import outputs\n"
         "with outputs.exclusive({path!r}):\n    print('locked', flush=True); time.sleep(120)\n")


def _hold_lock(path):
    proc = subprocess.Popen([sys.executable, "-c", _HOLD.format(root=str(ROOT), path=str(path))],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    return proc


def test_second_writer_gets_the_lock_message_and_a_killed_holder_is_taken_over(
        small_spec, tmp_path, capsys):
    store = tmp_path / "locked.zarr"
    holder = _hold_lock(store)
    try:
        with pytest.raises(outputs.LockError, match=f"in use by PID {holder.pid}"):
            sweep.run_sweep(small_spec, store, progress=False)
        assert not store.exists()
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    with outputs.exclusive(store):  # the kernel dropped the dead holder's lock
        pass
    assert f"stale lock of {str(store.absolute())!r} left by PID {holder.pid}" in capsys.readouterr().err
    assert not outputs.lock_path(store.absolute()).exists()


def test_two_tunes_on_one_output(tmp_path):
    from vacjax import cli

    out = tmp_path / "tune"
    holder = _hold_lock(out)
    try:
        rc = cli.main(["tune", str(ROOT / "sweeps" / "tune_tiny.toml"), "--out", str(out),
                       "--no-progress"])
        assert rc == 2
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()


# --- SIGKILL ------------------------------------------------------------------------------------


def _env():
    return {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


# Each kill starts a fresh interpreter that imports JAX and loads the program (~20-60 s on a
# loaded 2-core CPU): in the slow stage.
@pytest.mark.slow
@pytest.mark.parametrize("moment", ["creating", "first_chunk", "three_chunks"])
def test_sigkill_of_a_sweep_leaves_nothing_or_a_valid_store(moment, small_spec, small_store,
                                                            tmp_path):
    store = tmp_path / "killed.zarr"
    done = store / sweep.DONE_DIR

    def ready():
        if moment == "creating":
            return any(tmp_path.glob(".killed.zarr.tmp-*"))
        n = len(list(done.iterdir())) if done.is_dir() else 0
        return n >= (1 if moment == "first_chunk" else 3)

    cmd = [sys.executable, "-m", "vacjax.cli", "sweep", str(ROOT / "sweeps" / "small.toml"),
           "--out", str(store), "--no-progress"]
    kill_when(cmd, ready, env=_env())
    if store.exists():
        assert sweep.describe_husk(store) is None
        ver = sweep.verify_store(store)
        assert ver.ok
    sweep.run_sweep(small_spec, store, progress=False)
    assert not list(tmp_path.glob(".killed.zarr.tmp-*"))
    _assert_bits_equal(store, small_store)


@pytest.mark.slow
def test_sigkill_of_simulate_keeps_one_complete_output(tmp_path):
    out = tmp_path / "sim"
    cmd = [sys.executable, "-m", "vacjax.cli", "simulate", "--scenario", "paper-fig7",
           "--set", "sim.duration=0.2", "--set", "metrics.transient=0.05", "--out", str(out)]
    assert subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True).returncode == 0
    first = (out / "summary.json").read_bytes()
    cmd[cmd.index("sim.duration=0.2")] = "sim.duration=0.3"
    kill_when(cmd, lambda: any(p.name == "summary.json"
                                for p in tmp_path.glob(".sim.tmp-*/*")), env=_env())
    files = sorted(p.name for p in out.iterdir())
    assert files == ["figure.png", "summary.json", "trajectory.nc"]
    assert (out / "summary.json").read_bytes() == first  # the previous run, whole


# --- bad input at the edges -----------------------------------------------------------------

SMALL = str(ROOT / "sweeps" / "small.toml")
TINY_TUNE = str(ROOT / "sweeps" / "tune_tiny.toml")

BAD = {
    # name: (argv with {tmp} for the scratch directory, text the one-line error contains)
    "transient>=duration": (["simulate", "--set", "metrics.transient=9", "--out", "{tmp}/o"],
                            "metrics.transient = 9.0: expected a value below sim.duration"),
    "seed negative": (["simulate", "--set", "seed=-1", "--out", "{tmp}/o"], "seed = -1"),
    "seed 1e20": (["simulate", "--set", "seed=1e20", "--out", "{tmp}/o"], "seed = 1e+20"),
    "seed 2**63": (["simulate", "--set", f"seed={2**63}", "--out", "{tmp}/o"], "seed = "),
    "force.params": (["simulate", "--set", "force.params={bogus=1.0}", "--out", "{tmp}/o"],
                     "force.params.bogus = 1.0: unknown parameter"),
    "record-every 0": (["simulate", "--record-every", "0", "--out", "{tmp}/o"], "--record-every 0"),
    "record-every -5": (["simulate", "--record-every", "-5", "--out", "{tmp}/o"], "--record-every -5"),
    "simulate out is a file": (["simulate", "--out", "{tmp}/afile"], "exists and is a file"),
    "simulate out unwritable": (["simulate", "--out", "{tmp}/ro/o"], "not writable"),
    "simulate out foreign": (["simulate", "--out", "{tmp}/foreign"], "holds other files"),
    "sweep out is a file": (["sweep", SMALL, "--out", "{tmp}/afile"], "exists and is a file"),
    "sweep out unwritable": (["sweep", SMALL, "--out", "{tmp}/ro/s.zarr"], "not writable"),
    "sweep chunk -4": (["sweep", SMALL, "--out", "{tmp}/s.zarr", "--chunk", "-4"], "--chunk -4"),
    "sweep chunk huge": (["sweep", SMALL, "--out", "{tmp}/s.zarr", "--chunk", "100000000"],
                         "MB available"),
    "sweep memory -5": (["sweep", SMALL, "--out", "{tmp}/s.zarr", "--memory-budget", "-5"],
                        "--memory-budget -5.0"),
    "sweep instances 0": (["sweep", SMALL, "--out", "{tmp}/s.zarr", "--instances", "0"],
                          "sweep.instances = 0"),
    "sweep seed in config": (["sweep", SMALL, "--out", "{tmp}/s.zarr", "--set", "seed=3"],
                             "config.seed"),
    "sweep husk": (["sweep", SMALL, "--out", "{tmp}/husk"], "not a vacjax sweep store"),
    "tune out is a file": (["tune", TINY_TUNE, "--out", "{tmp}/afile"], "exists and is a file"),
    "paper out is a file": (["paper", "--quick", "--out", "{tmp}/afile"], "exists and is a file"),
    "paper seed": (["paper", "--quick", "--seed", "-1", "--out", "{tmp}/p"], "--seed -1"),
    "heatmap no suffix": (["heatmap", "{tmp}/husk", "--x", "a", "--y", "b", "--metric", "vel_rmse",
                           "--out", "{tmp}/fig"], "expected a file name ending in .png"),
    "heatmap out is a dir": (["heatmap", "{tmp}/husk", "--x", "a", "--y", "b", "--metric",
                              "vel_rmse", "--out", "{tmp}/ro"], "is a directory"),
    "heatmap cmap": (["heatmap", "{tmp}/husk", "--x", "a", "--y", "b", "--metric", "vel_rmse",
                      "--out", "{tmp}/f.png", "--cmap", "nosuchmap"], "--cmap 'nosuchmap'"),
    "report on a file": (["report", "{tmp}/afile"], "is a file, not a Zarr store"),
    "report on a husk": (["report", "{tmp}/husk"], "no readable Zarr metadata"),
    "report on nothing": (["report", "{tmp}/nothing"], "not found"),
    "verify on a husk": (["verify", "{tmp}/husk"], "no readable Zarr metadata"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_input_is_one_line_exit_2_and_leaves_nothing(name, tmp_path, capsys):
    from vacjax import cli

    (tmp_path / "afile").write_text("x")
    (tmp_path / "ro").mkdir()
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    (tmp_path / "husk").mkdir()
    (tmp_path / "husk" / "junk").write_text("a store whose creation was killed")
    os.chmod(tmp_path / "ro", 0o555)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    argv, text = BAD[name]
    if os.geteuid() == 0 and "unwritable" in name:
        pytest.skip("root writes anywhere")
    try:
        rc = cli.main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    finally:
        os.chmod(tmp_path / "ro", 0o755)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and "configuration error" in err[0] and text in err[0], err
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_seeds_use_every_bit():
    from vacjax.setup import randomize

    k3 = randomize.cell_keys(3, 0, np.arange(2))
    k_wrapped = randomize.cell_keys(2**32 + 3, 0, np.arange(2))
    import jax

    assert not np.array_equal(jax.random.key_data(k3), jax.random.key_data(k_wrapped))
    # below 2**32 the key is jax.random.key's: stored results keep their bits
    assert np.array_equal(jax.random.key_data(randomize.seed_key(3)),
                          jax.random.key_data(jax.random.key(3)))
    assert not np.array_equal(jax.random.key_data(randomize.seed_key(2**32)),
                              jax.random.key_data(randomize.seed_key(0)))
    with pytest.raises(ValueError, match="2\\*\\*63"):
        randomize.seed_key(-1)


def test_seed_3_and_2_32_plus_3_draw_differently():
    from vacjax.setup import config, randomize

    cfg = config.load("paper-fig7", overrides={"sim.duration": 0.3})
    dist = {"true_mass_jitter": 0.1, "model_error": 3.0}
    a = randomize.draw_batch(cfg, dist, randomize.cell_keys(3, 0, np.arange(4)))
    b = randomize.draw_batch(cfg, dist, randomize.cell_keys(2**32 + 3, 0, np.arange(4)))
    assert not np.array_equal(np.asarray(a.true_scale), np.asarray(b.true_scale))


def test_output_file_may_be_overwritten_and_a_file_parent_is_refused(tmp_path):
    from vacjax import outputs

    png = tmp_path / "fig.png"
    png.write_bytes(b"old")
    assert outputs.check_file(png, (".png",)) == png  # re-running a figure overwrites it
    (tmp_path / "afile").write_text("x")
    with pytest.raises(outputs.OutputError, match="is a file, not a directory"):
        outputs.check_file(tmp_path / "afile" / "fig.png", (".png",))
    assert outputs.check_dir(tmp_path) == tmp_path
