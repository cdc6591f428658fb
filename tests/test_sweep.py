"""Sweeps: Zarr store layout, resume after an injected failure, one cell alone, spec checks.

All runs use ``sweeps/small.toml`` (2 × 2 grid × 32 instances, 0.3 s, chunk 16), whose axes live
in Instance and Params, so the whole module compiles one program (shared by every test).
"""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

from conftest import PINNED_COMPILER
from vacjax.sim import metrics as met
from vacjax.studies import sweep

# float32 rounding of two programs XLA fuses differently, grown over a sliding-mode loop (seen
# under another jaxlib than the pinned one: 3.5e-3 on a pos_rmse of 1e-5 m with jaxlib 0.11)
ROUNDING_RTOL = 1e-3 if PINNED_COMPILER else 1e-2

ROOT = pathlib.Path(__file__).resolve().parents[1]
SMALL = ROOT / "sweeps" / "small.toml"


# chatter_hf's last bits follow XLA:CPU's fusion of the finalize's divisions by n, which the
# friction-coverage metrics' outputs changed: across call layouts it differs by a few ulps
# (measured 1.1e-6 relative); every other metric keeps its bits across layouts.
LAYOUT_ROUNDING = {"chatter_hf": 4e-6}


@pytest.fixture(scope="module")
def spec():
    from vacjax import provenance

    # the CLI's persistent compilation cache: a warm machine skips the ~30 s compile
    provenance.enable_compilation_cache()
    return sweep.load_spec(SMALL)


@pytest.fixture(scope="module")
def full_store(spec, tmp_path_factory):
    store = tmp_path_factory.mktemp("sweep") / "full.zarr"
    info = sweep.run_sweep(spec, store, progress=False)
    assert info["chunks_written"] == spec.n_cells * 2
    return store


def _load(store):
    return sweep.open_store(store).load()


def _assert_same(a, b, names, rounding=None):
    """Bit for bit, except the metrics ``rounding`` names, held to that relative tolerance."""
    for m in names:
        if rounding and m in rounding:
            np.testing.assert_allclose(a[m].values, b[m].values, rtol=rounding[m], err_msg=m)
        else:
            np.testing.assert_array_equal(a[m].values, b[m].values, err_msg=m)


def test_store_opens_with_plain_xarray(spec, full_store):
    import xarray as xr

    ds = xr.open_zarr(str(full_store))
    assert ds["vel_rmse"].dims == ("plant.mass_error_scale", "margin", "instance")
    assert dict(ds.sizes) == {"plant.mass_error_scale": 2, "margin": 2, "instance": 32, "row": 3}
    np.testing.assert_array_equal(ds["plant.mass_error_scale"].values, [0.5, 1.0])
    assert list(ds["margin"].values) == ["tight", "nominal"]  # categorical: string coordinate
    np.testing.assert_array_equal(ds["instance"].values, np.arange(32))
    stored = met.applicable(False) + met.ROW_METRIC_NAMES  # no human or surface in this spec
    assert set(ds.data_vars) == set(stored)
    for m in stored:
        assert ds[m].attrs["units"] == met.UNITS[m]
    for m in met.ROW_METRIC_NAMES:  # one value per task row (x, y, rz)
        assert ds[m].dims == ("plant.mass_error_scale", "margin", "instance", "row")
        assert np.all(np.isfinite(ds[m].values))
    for k in ("spec_hash", "spec_json", "spec_toml", "seed", "device", "provenance",
              "jax_version", "mujoco_version", "vacjax_version"):
        assert k in ds.attrs, k
    assert ds.attrs["spec_hash"] == spec.spec_hash()
    assert ds.attrs["seed"] == 7
    assert np.all(np.isfinite(ds["vel_rmse"].values)), "every instance computed"
    # per-instance randomness: instances of one cell differ
    assert np.unique(ds["vel_rmse"].values[0, 0]).size > 16


def test_resume_after_injected_failure_equals_uninterrupted(spec, full_store, tmp_path):
    store = tmp_path / "resumed.zarr"
    with pytest.raises(RuntimeError, match="injected failure after 3 chunks"):
        sweep.run_sweep(spec, store, progress=False, fail_after_chunks=3)
    assert len(sweep.done_chunks(store)) == 3
    partial = _load(store)
    assert np.isnan(partial["vel_rmse"].values).sum() == (8 - 3) * 16
    info = sweep.run_sweep(spec, store, progress=False)
    assert info["chunks_skipped"] == 3 and info["chunks_written"] == 5
    _assert_same(_load(store), _load(full_store), spec.metrics)
    again = sweep.run_sweep(spec, store, progress=False)  # complete: nothing to do
    assert again["chunks_written"] == 0


def test_a_failure_launching_the_next_call_keeps_the_current_one(spec, full_store, tmp_path,
                                                                monkeypatch):
    """The next call is launched before the current one is written: when that launch fails
    (out of memory, an interrupt), the current call's chunks are still written, then the error
    propagates, and a resume completes the store bit for bit."""
    from vacjax.studies.sweep import run as run_mod

    launches = []
    real = run_mod.dispatch_units

    def failing(plan, units):
        launches.append(units)
        if len(launches) == 2:
            raise KeyboardInterrupt
        return real(plan, units)

    monkeypatch.setattr(run_mod, "dispatch_units", failing)
    store = tmp_path / "interrupted.zarr"
    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(spec, store, progress=False, batch=16)  # one chunk a call
    assert len(launches) == 2
    assert len(sweep.done_chunks(store)) == len(launches[0]) == 1
    monkeypatch.setattr(run_mod, "dispatch_units", real)
    sweep.run_sweep(spec, store, progress=False, batch=16)
    _assert_same(_load(store), _load(full_store), spec.metrics, LAYOUT_ROUNDING)  # another layout


def test_one_cell_alone_reproduces_its_bits(spec, full_store, tmp_path):
    cell = 2  # mass_error_scale = 1.0, margin = tight
    store = tmp_path / "cell.zarr"
    sweep.run_sweep(spec, store, progress=False, cells=[cell])
    alone, full = _load(store), _load(full_store)
    idx = sweep.cell_index_tuple(spec, cell)
    for m in spec.metrics:
        np.testing.assert_array_equal(alone[m].values[idx], full[m].values[idx], err_msg=m)
    assert np.all(np.isnan(alone["vel_rmse"].values[0]))  # the other cells were not run
    values = sweep.evaluate_cell(sweep.make_plan(spec), cell)
    np.testing.assert_array_equal(values["vel_rmse"], full["vel_rmse"].values[idx])


def _write(tmp_path, text):
    p = tmp_path / "spec.toml"
    p.write_text(text)
    return p


BASE = """
[sweep]
scenario = "paper-fig7"
instances = 4
[config]
sim.duration = 0.3
metrics.transient = 0.1
"""


@pytest.mark.parametrize(
    "extra, message",
    [
        ('[axes]\n"controller.nope" = [1.0, 2.0]\n', "'controller.nope' is not a configuration key"),
        ('[axes]\n"controller.phi" = []\n', "empty axis"),
        ('[random]\nmodel_error = 0.5\n[axes]\n"controller.phi" = [0.1]\n',
         "random.model_error = 0.5: expected a value >= 1.0"),
        ('[random]\nmass_wobble = 2\n', "random.mass_wobble = 2: unknown distribution key"),
        ('[axes]\n"controller.phi" = [0.1, -1.0]\n',
         "controller.phi = -1.0: expected a value > 0.0"),
        ('[axes]\n"controller.bound" = ["paper", "guess"]\n', "controller.bound = 'guess'"),
        ('[grid]\nx = 1\n', "[grid]: unknown section"),
        # a variant axis that sets a key another axis sweeps: the cells labelled 0.5 and 1 of
        # the first axis would both have run at 3
        ('[axes]\n"plant.mass_error_scale" = [0.5, 1.0]\nmodel = [\n'
         '  { label = "heavy", "plant.mass_error_scale" = 3.0 },\n'
         '  { label = "light", "controller.phi" = 0.05 },\n]\n',
         "axes.model: sets 'plant.mass_error_scale', which axis 'plant.mass_error_scale' also"),
        ('[axes]\na = [{ label = "x", "controller.phi" = 0.1 }]\n'
         'b = [{ label = "y", "controller.phi" = 0.2 }]\n', "axes.b: sets 'controller.phi'"),
        ('[axes]\ninstance = [{ label = "x", "controller.phi" = 0.1 }]\n',
         "axes.instance: 'instance' is a name the store uses"),
        ('[axes]\ndiverged = [{ label = "x", "controller.phi" = 0.1 }]\n',
         "axes.diverged: 'diverged' is a name the store uses"),
        ('[axes]\nvel_rmse = [{ label = "x", "controller.phi" = 0.1 }]\n',
         "axes.vel_rmse: 'vel_rmse' is a name the store uses"),
        ('[axes]\n_done = [{ label = "x", "controller.phi" = 0.1 }]\n', "axes._done: '_done'"),
        ('[axes]\n".zattrs" = [{ label = "x", "controller.phi" = 0.1 }]\n',
         "axes..zattrs: '.zattrs' cannot name a store dimension"),
        ('[axes]\n".." = [{ label = "x", "controller.phi" = 0.1 }]\n',
         "axes...: '..' cannot name a store dimension"),
        ('[axes]\n"a/b" = [{ label = "x", "controller.phi" = 0.1 }]\n',
         "axes.a/b: 'a/b' cannot name a store dimension"),
    ],
)
def test_bad_spec_fails_before_any_work(tmp_path, extra, message):
    from vacjax import cli

    path = _write(tmp_path, BASE + extra)
    with pytest.raises(sweep.SweepError) as err:
        sweep.load_spec(path)
    assert message in str(err.value)
    store = tmp_path / "never.zarr"
    assert cli.main(["--no-cache", "sweep", str(path), "--out", str(store)]) == 2
    assert not store.exists()


def test_mismatched_store_is_refused_and_untouched(spec, full_store, tmp_path):
    other = sweep.load_spec(SMALL, overrides=["controller.lam=125"])
    assert other.spec_hash() != spec.spec_hash()
    before = _load(full_store)
    with pytest.raises(sweep.SweepError, match="holds a sweep of another spec"):
        sweep.run_sweep(other, full_store, progress=False)
    _assert_same(_load(full_store), before, spec.metrics)
    assert sweep.open_store(full_store).attrs["spec_hash"] == spec.spec_hash()
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "keep.txt").write_text("mine")
    with pytest.raises(sweep.SweepError, match="not a vacjax sweep store"):
        sweep.run_sweep(spec, junk, progress=False)
    assert (junk / "keep.txt").read_text() == "mine"


def test_categorical_axis_selects_program_numeric_axes_share_one(tmp_path):
    text = BASE + ('[axes]\n"controller.bound" = ["paper", "corrected", "measured"]\n'
                   '"controller.phi" = [0.05, 0.1]\n"plant.acc_noise_std" = [0.0, 0.5]\n')
    plan = sweep.make_plan(sweep.load_spec(_write(tmp_path, text)))
    assert len(plan.setups) == 3  # one per bound; φ (Params) and noise (Instance) share
    assert all(s.noisy for s in plan.setups)  # std-0 noise cells run the noisy program
    text2 = BASE + '[axes]\n"sim.duration" = [0.2, 0.3]\n'
    assert len(sweep.make_plan(sweep.load_spec(_write(tmp_path, text2))).setups) == 2
    # the law options traced: the bound axis shares one program too
    traced = sweep.make_plan(sweep.load_spec(_write(tmp_path, text.replace(
        "[sweep]\n", '[sweep]\ntrace_options = "on"\n'))))
    assert len(traced.setups) == 1 and traced.setups[0].bound == "traced"
    assert traced.setups[0].noisy


def test_bad_trace_options_is_refused_naming_the_key(tmp_path):
    text = BASE.replace("[sweep]\n", '[sweep]\ntrace_options = "yes"\n')
    with pytest.raises(sweep.SweepError, match=r"sweep.trace_options = 'yes'.*auto"):
        sweep.load_spec(_write(tmp_path, text))


# A program with the law options traced computes every branch and selects per row; XLA fuses it
# differently from one program per option, so rows agree to float32 rounding over the horizon
# (seen ≤ 1.1e-5 relative on chatter_tv, 1e-7 on vel_rmse in 300 steps).
TRACED_RTOL = 1e-4


def test_traced_options_sweep_equals_one_program_per_option(tmp_path):
    text = BASE + ('[axes]\nlayer = [\n'
                   '  { label = "sat", "controller.switching" = "saturation" },\n'
                   '  { label = "var", "controller.switching" = "variable" },\n]\n')
    results = {}
    for mode in ("off", "on"):
        spec = sweep.load_spec(_write(tmp_path, text.replace(
            "[sweep]\n", f'[sweep]\ntrace_options = "{mode}"\nmetrics = ["vel_rmse", '
            f'"chatter_tv", "in_layer_frac"]\n')))
        assert len(sweep.make_plan(spec).setups) == (1 if mode == "on" else 2)
        store = tmp_path / f"{mode}.zarr"
        sweep.run_sweep(spec, store, progress=False)
        results[mode] = _load(store)
    for m in ("vel_rmse", "chatter_tv", "in_layer_frac"):
        np.testing.assert_allclose(results["on"][m].values, results["off"][m].values,
                                   rtol=TRACED_RTOL, atol=1e-9, err_msg=m)
    assert not np.array_equal(results["on"]["vel_rmse"].values[0],
                              results["on"]["vel_rmse"].values[1]), "the layers differ"


def test_dry_run_prints_plan_and_creates_nothing(tmp_path, capsys):
    from vacjax import cli

    store = tmp_path / "dry.zarr"
    assert cli.main(["--no-cache", "sweep", str(SMALL), "--dry-run", "--out", str(store)]) == 0
    out = capsys.readouterr().out
    assert "4 cells × 32 instances = 128 instances" in out
    assert "margin" in out and "tight, nominal" in out
    assert "memory" in out and "time" in out
    assert not store.exists()


def test_calls_spanning_cells_equal_one_chunk_per_call_bit_for_bit(spec, full_store, tmp_path):
    """The default plan packs all four cells into one call (chunk 16 × 8 per device); one chunk
    per call gives the same bits: every row carries its own cell's Params, and with chunks of
    a multiple of the vector width an instance's lane does not change its arithmetic."""
    plan = sweep.make_plan(spec)
    assert plan.units > 1 and len(plan.calls(plan.jobs())) == 1
    narrow = tmp_path / "narrow.zarr"
    info = sweep.run_sweep(spec, narrow, batch=spec.chunk, progress=False)
    one = sweep.make_plan(spec, batch=spec.chunk)  # one chunk's slot per call
    assert one.units == 1
    assert info["calls"] == spec.n_cells * 2 and info["batch"] == one.program_batch
    _assert_same(_load(full_store), _load(narrow), spec.metrics, LAYOUT_ROUNDING)


@pytest.mark.slow
def test_calls_spanning_cells_equal_per_cell_runs_to_rounding(spec, full_store):
    """Against the per-cell program with the cell's Params shared by the batch (the layout
    before calls spanned cells): the same numbers to float32 rounding — XLA fuses broadcast
    and per-row Params differently, and the sweep's program computes only the store's metrics
    (seen: ≤ 1.5e-3 relative on chatter_hf, 2.3e-4 on pos_rmse, ~1e-6 elsewhere)."""
    from vacjax.setup import assemble, randomize
    from vacjax.sim import rollout

    plan = sweep.make_plan(spec)
    ds = _load(full_store)
    for cell in range(spec.n_cells):
        cfg = plan.configs[cell]
        keys = randomize.cell_keys(spec.seed, cell, np.arange(spec.instances))
        inst = randomize.draw_batch(cfg, spec.random, keys)
        params = assemble.params_from_config(cfg)
        setup = plan.setups[plan.group_of_cell[cell]]
        fn = rollout.batched_run(setup, rollout.batch_axes(params, set()),
                                  rollout.all_batched(inst), metrics_only=True)
        shared = fn(params, inst)
        where = dict(zip([a.name for a in spec.axes], sweep.cell_index_tuple(spec, cell)))
        for m in ("vel_rmse", "pos_rmse", "torque_peak", "in_layer_frac"):
            got = ds[m].isel(where).values
            np.testing.assert_allclose(got, np.asarray(shared[m]), rtol=ROUNDING_RTOL, atol=1e-9,
                                       err_msg=f"cell {cell} {m}")


def test_a_subset_of_metrics_matches_the_full_program():
    """A sweep's program returns only its store's metrics (the other accumulators become dead
    code): the metrics it keeps are the full program's to float32 rounding (XLA fuses the
    smaller loop differently; seen: 8e-5 relative on a noisy 200-step vel_rmse)."""
    import dataclasses

    from vacjax.setup import assemble, randomize
    from vacjax.sim import rollout

    cfg = sweep.config_lib.load("paper-fig8-leading")
    setup = dataclasses.replace(assemble.setup_from_config(cfg, record_every=0), n_steps=200,
                                transient_steps=20)
    params = assemble.params_from_config(cfg)
    inst = randomize.draw_batch(cfg, {"model_error": 2.0, "ft_noise_std": [0.0, 0.3]},
                                randomize.cell_keys(1, 0, np.arange(4)))
    ax = rollout.all_batched(inst)
    names = ("vel_rmse", "chatter_tv", "diverged")
    few = rollout.batched_run(setup, None, ax, metrics_only=True, metric_names=names)(params, inst)
    full = rollout.batched_run(setup, None, ax, metrics_only=True)(params, inst)
    assert set(few) == set(names)
    for k in names:
        np.testing.assert_allclose(np.asarray(few[k]), np.asarray(full[k]), rtol=ROUNDING_RTOL)


def test_an_axis_that_a_set_also_sets_is_refused(tmp_path):
    """``--set controller.phi=...`` on a spec sweeping controller.phi would have been overridden
    by the axis in every cell: refused, nothing written."""
    from vacjax import cli

    path = _write(tmp_path, BASE + '[axes]\n"controller.phi" = [0.02, 0.05]\n')
    with pytest.raises(sweep.SweepError, match=r"--set controller.phi=\.\.\.: axis "
                                               r"'controller.phi' sweeps"):
        sweep.load_spec(path, overrides=["controller.phi=0.1"])
    store = tmp_path / "never.zarr"
    assert cli.main(["--no-cache", "sweep", str(path), "--out", str(store),
                     "--set", "controller.phi=0.1"]) == 2
    assert not store.exists()
    sweep.load_spec(path, overrides=["controller.lam=125"])  # a key no axis sets is fine
