"""vacjax tune: spec validation, the optax loop (loss decreases, NaN-safe, resume = uninterrupted)
and the outputs (gains.toml usable as --config, history.nc, evaluation.json).

Everything runs the CI spec sweeps/tune_tiny.toml (2 instances, 0.25 s, 6 steps) so the compiled
update is shared by all tests (one compile, cached by vacjax.studies.tune per static setup). The
validation tests compile nothing and run by default; the loop tests compile the gradient of the
closed loop (~1-2 CPU-minutes on a 2-core machine, seconds with a warm compilation cache) and
are marked slow: ``pytest -m slow tests/test_tune.py``.
"""

from __future__ import annotations

import json
import pathlib

import jax.numpy as jnp
import numpy as np
import pytest

from vacjax import cli, provenance
from vacjax.setup import config as config_lib
from vacjax.sim import metrics as met
from vacjax.studies import tune
from vacjax.setup.config import ConfigError

ROOT = pathlib.Path(__file__).resolve().parents[1]
TINY = ROOT / "sweeps" / "tune_tiny.toml"
PROPOSED = ROOT / "sweeps" / "tune_proposed.toml"


def _raw():
    import tomllib

    return tomllib.loads(TINY.read_text())


# --------------------------------------------------------------------------------------------
# Validation: bad specs fail with a clear message before any work
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "params, words",
    [
        ({"controller.Kp": {}}, ["controller.Kp", "not a configuration key"]),
        ({"controller.surface": {}}, ["controller.surface", "categorical"]),
        ({"controller.switching": {}}, ["controller.switching", "categorical"]),
        ({"controller.afc": {}}, ["controller.afc", "categorical"]),
        ({"sim.dt": {}}, ["sim.dt", "not a trainable"]),
        # the tiny study uses the reachability gain and the variable layer: K and φ are unused
        ({"controller.K": {}}, ["controller.K", "no effect", "gain=constant"]),
        ({"controller.phi": {}}, ["controller.phi", "no effect"]),
        ({"controller.lam": {"lo": 300.0, "hi": 900.0}}, ["controller.lam", "initial value"]),
        ({"controller.lam": {"lo": 0.0, "hi": 900.0, "transform": "log"}},
         ["controller.lam", "lo > 0"]),
        ({"controller.lam": {"transform": "tanh"}}, ["controller.lam.transform", "tanh"]),
        ({"controller.lam": {"low": 1.0}}, ["controller.lam", "low"]),
    ],
)
def test_bad_params_fail_clearly(params, words):
    raw = _raw()
    raw["params"] = params
    with pytest.raises(ConfigError) as e:
        tune.load_spec(raw)
    for w in words:
        assert w in str(e.value), str(e.value)


@pytest.mark.parametrize(
    "edit, words",
    [
        (lambda r: r["heldout"].update(seed=r["train"]["seed"]), ["heldout.seed", "different"]),
        (lambda r: r["train"].update(schedule="linear"), ["train.schedule", "linear"]),
        (lambda r: r["train"].update(batchsize=3), ["train.batchsize", "unknown"]),
        (lambda r: r["objective"].update(chatter=1.0), ["objective.chatter", "unknown"]),
        (lambda r: r["random"].update(model_eror=2.0), ["random.model_eror"]),
        (lambda r: r["config"].update({"controller.lam": -1.0}), ["controller.lam", "-1.0"]),
        (lambda r: r.pop("params"), ["[params]"]),
        # only the force generator knows this one: the spec check draws once to find it
        (lambda r: r["random"].update(force="random", force_bandwidth_hz=0.5),
         ["[random]", "too short"]),
    ],
)
def test_bad_spec_fails_clearly(edit, words):
    raw = _raw()
    edit(raw)
    with pytest.raises(ConfigError) as e:
        tune.load_spec(raw)
    for w in words:
        assert w in str(e.value), str(e.value)


def test_cli_rejects_categorical_before_any_work(tmp_path, capsys):
    text = TINY.read_text().replace('"controller.Q" = {lo = 0.0, hi = 8.0}',
                                    '"controller.bound" = {}')
    spec = tmp_path / "bad.toml"
    spec.write_text(text)
    out = tmp_path / "out"
    assert cli.main(["--no-cache", "tune", str(spec), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "controller.bound" in err and "categorical" in err
    assert not out.exists()  # nothing was started


def test_reparametrisation_roundtrip_and_bounds():
    for p in (tune.Param("a", "M", (0,), 0.5, 80.0, "log"),
              tune.Param("b", "Q", (0,), 0.0, 8.0, "sigmoid"),
              tune.Param("c", "K", (0,), 1.0, np.inf, "softplus")):
        hi = 50.0 if np.isinf(p.hi) else p.hi
        theta = np.linspace(p.lo, hi, 7)[1:-1]
        z = p.to_z(theta)
        np.testing.assert_allclose(np.asarray(p.to_theta(jnp.asarray(z))), theta, rtol=1e-5)
        extreme = np.asarray(p.to_theta(jnp.asarray([-50.0, 50.0])))
        assert np.all(extreme >= p.lo) and np.all(extreme <= p.hi)


def test_shipped_study_spec_is_valid():
    spec = tune.load_spec(PROPOSED)
    assert spec.cfg["controller.surface"] == "proposed"
    assert spec.cfg["controller.switching"] == "variable" and spec.cfg["controller.afc"]
    assert spec.cfg["controller.lam"][0] == 250.0 and spec.cfg["controller.Q"][0] == 3.0
    assert list(spec.cfg["plant.true_masses"]) == [3.70, 1.61, 1.75]
    assert tune.static_of(spec).setup.noisy


# --------------------------------------------------------------------------------------------
# The loop (one compile of the update for the tiny spec, shared)
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def spec():
    provenance.enable_compilation_cache()
    return tune.load_spec(TINY)


@pytest.fixture(scope="module")
def uninterrupted(spec, tmp_path_factory):
    out = tmp_path_factory.mktemp("tune_full")
    ck = tune.run_study(spec, out, progress=False)
    return out, ck


@pytest.mark.slow
def test_loss_decreases(uninterrupted):
    _, ck = uninterrupted
    hist = ck["history"]
    assert len(hist) == _raw()["train"]["steps"]
    assert all(h["accepted"] for h in hist)
    assert all(np.isfinite(h["loss"]) and np.isfinite(h["grad_norm"]) for h in hist)
    assert ck["best"] < hist[0]["loss"]
    assert hist[-1]["loss"] < hist[0]["loss"]


@pytest.mark.slow
def test_resume_gives_the_same_parameters(spec, uninterrupted, tmp_path):
    _, full = uninterrupted
    part = tune.train(spec, tmp_path, stop_after=3, progress=False)
    assert part["step"] == 3 and (tmp_path / tune.CHECKPOINT).exists()
    resumed = tune.train(spec, tmp_path, progress=False)  # a new call: resumes at step 3
    assert resumed["step"] == full["step"]
    for k in full["z"]:
        np.testing.assert_array_equal(resumed["z"][k], full["z"][k])
        np.testing.assert_array_equal(resumed["best_z"][k], full["best_z"][k])
    np.testing.assert_array_equal([h["loss"] for h in resumed["history"]],
                                  [h["loss"] for h in full["history"]])
    # a checkpoint of another spec is refused, never overwritten
    raw = _raw()
    raw["train"]["lr"] = 0.2
    with pytest.raises(ConfigError, match="different tuning spec"):
        tune.train(tune.load_spec(raw), tmp_path, progress=False)


@pytest.mark.slow
def test_non_finite_step_is_rejected(spec, monkeypatch, tmp_path):
    real = tune.compiled_update(tune.static_of(spec), spec.train)
    calls = []

    def poisoned(static, train):
        fn, opt = real

        def update(z, opt_state, base, inst, weights, norms, duals):
            calls.append(1)
            if len(calls) == 2:  # the second step sees a NaN normaliser → NaN loss and gradient
                norms = {k: jnp.full_like(v, jnp.nan) for k, v in norms.items()}
            return fn(z, opt_state, base, inst, weights, norms, duals)

        return update, opt

    monkeypatch.setattr(tune.training, "compiled_update", poisoned)  # where train looks it up
    raw = _raw()
    raw["train"]["steps"] = 3
    raw["train"]["resample"] = True  # a fresh batch each step: the loop goes on after a rejection
    ck = tune.train(tune.load_spec(raw), tmp_path, progress=False)
    acc = [h["accepted"] for h in ck["history"]]
    assert acc == [True, False, True]
    assert not np.isfinite(ck["history"][1]["loss"])
    # the rejected step changed nothing: step 2 starts from the parameters step 1 started from
    for key in ck["history"][1]:
        if key.startswith("param_"):
            np.testing.assert_array_equal(ck["history"][1][key], ck["history"][2][key])
    # on the fixed batch the same step would repeat for ever: the loop stops and says why
    calls.clear()
    raw["train"]["resample"] = False
    ck = tune.train(tune.load_spec(raw), tmp_path / "fixed", progress=False)
    assert [h["accepted"] for h in ck["history"]] == [True, False]
    assert "would repeat" in ck["stopped"]


@pytest.mark.slow
def test_outputs(spec, uninterrupted):
    out, ck = uninterrupted
    for name in ("gains.toml", "config.toml", "history.nc", "loss.png", "evaluation.json"):
        assert (out / name).exists(), name
    # gains.toml: only schema keys, per-axis lists, usable as --config over the study's config
    flat = config_lib.load_toml(out / "gains.toml")
    assert set(flat) == {p.key for p in spec.params}
    assert set(flat) <= set(config_lib.SCHEMA)
    theta = tune.theta_of(spec.params, ck["best_z"])
    layered = config_lib.load(spec.cfg.scenario, (out / "gains.toml",),
                              {k: v for k, v in spec.cfg.raw.items() if k not in flat})
    for p in spec.params:
        if p.index:
            assert isinstance(flat[p.key], list) and len(flat[p.key]) == spec.cfg.spec.n
            got = np.array(layered[p.key])[list(p.index)]
            rot = [i for i in range(spec.cfg.spec.n) if i not in p.index]
            np.testing.assert_array_equal(np.array(layered[p.key])[rot],
                                          np.array(spec.cfg[p.key])[rot])
        else:
            got = layered[p.key]
        np.testing.assert_allclose(got, theta[p.key], rtol=1e-6)
    full = config_lib.load(None, (out / "config.toml",))
    assert full[spec.params[0].key] == layered[spec.params[0].key]
    # history.nc: loss, grad norm, each parameter per step
    import xarray as xr

    with xr.open_dataset(out / "history.nc", engine="h5netcdf") as ds:
        assert ds.sizes["step"] == len(ck["history"])
        for v in ("loss", "grad_norm", "accepted", "term_vel_mse", "term_chatter_tv"):
            assert v in ds
        for p in spec.params:
            assert p.key.replace(".", "__") in ds
        np.testing.assert_allclose(ds["loss"].values, [h["loss"] for h in ck["history"]])
    # evaluation.json: every metric the run defines (no human or surface here: the coupled-system
    # ones are not defined) for both gain sets, mean inside its CI
    ev = json.loads((out / "evaluation.json").read_text())
    for gains in ("paper", "tuned"):
        m = ev["metrics"][gains]
        assert set(m) == set(met.applicable(False))
        r = m["vel_rmse"]
        assert r["n"] == spec.heldout["batch"]
        assert r["ci95"][0] <= r["mean"] <= r["ci95"][1]
    assert ev["heldout"]["seed"] != spec.train["seed"]
    assert ev["gains"]["paper"]["controller.lam"] == list(spec.cfg["controller.lam"])


# --------------------------------------------------------------------------------------------
# [evaluation]: held-out distributions
# --------------------------------------------------------------------------------------------


def _with_evaluation(**extra):
    raw = _raw()
    raw["evaluation"] = {
        "batch": 4,
        "distributions": {
            "heavy": {"config": {"plant.true_masses": [4.4, 1.9, 2.1]}},
            "same": {},
        },
        **extra,
    }
    return raw


def test_evaluation_table_is_validated():
    spec = tune.load_spec(_with_evaluation())
    d = spec.evaluation["distributions"]
    assert d["same"]["same_as_training"] and not d["heavy"]["same_as_training"]
    assert spec.evaluation["alpha"] == spec.tune["alpha"]
    # [evaluation] is not part of the training's digest: adding it later resumes the training
    assert spec.digest == tune.load_spec(_raw()).digest
    for extra, words in (({"metrics": ["vel_rsme"]}, ["evaluation.metrics[0]", "vel_rsme"]),
                         ({"gains": {"mean": "nowhere.toml"}}, ["evaluation.gains.mean",
                                                                 "not found"]),
                         ({"gains": {"paper": "x.toml"}}, ["evaluation.gains.paper", "taken"]),
                         ({"alpha": 0.0}, ["evaluation.alpha"])):
        with pytest.raises(ConfigError) as e:
            tune.load_spec(_with_evaluation(**extra))
        for w in words:
            assert w in str(e.value), str(e.value)
    raw = _with_evaluation()
    raw["evaluation"]["distributions"]["arm"] = {"config": {"sim.model": "gen3"}}
    with pytest.raises(ConfigError, match="sim.model"):
        tune.load_spec(raw)


def test_cli_warns_of_a_held_out_distribution_identical_to_training(tmp_path, capsys,
                                                                    monkeypatch):
    import tomli_w

    spec = tmp_path / "spec.toml"
    spec.write_text(tomli_w.dumps(_with_evaluation()))
    monkeypatch.setattr(tune.command, "run_study", lambda *a, **k: {})  # no work: the warning
    assert cli.main(["--no-cache", "tune", str(spec), "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    assert "warning: evaluation.distributions.same is identical to the training" in err
    assert "distributions.heavy" not in err


@pytest.mark.slow
def test_evaluation_under_shift_reports_mean_cvar_failures_paired_cis_and_gap():
    provenance.enable_compilation_cache()
    raw = _with_evaluation(metrics=["vel_rmse", "chatter_tv"], alpha=0.5)
    raw["heldout"]["batch"] = 4
    spec = tune.load_spec(raw)
    lam = list(spec.cfg["controller.lam"])
    lam[0] = lam[1] = 600.0
    sets = {"paper": {}, "tuned": {"controller.lam": lam}}
    shift = tune.evaluate_shift(spec, sets, progress=False)
    assert any("same" in w and "identical" in w for w in shift["warnings"])
    for name in ("heavy", "same"):
        for g in sets:
            r = shift["distributions"][name]["gain_sets"][g]
            assert r["failure_frac"] == 0.0
            s = r["metrics"]["vel_rmse"]
            assert s["n"] == 4 and s["cvar"] >= s["mean"] > 0
            lo, hi = s["cvar_ci95"]
            assert lo <= s["cvar"] <= hi
            assert s["gap"]["mean"] == pytest.approx(
                s["mean"] - shift["training"][g]["vel_rmse"]["mean"])
        p = shift["distributions"][name]["gain_sets"]["tuned"]["metrics"]["vel_rmse"]["vs_paper"]
        assert p["n_pairs"] == 4
        lo, hi = p["mean_diff_ci95"]
        assert lo <= p["mean_diff"] <= hi
    # "same" is the training distribution on other seeds: its gap is sampling noise only, the
    # heavier payload's is a shift; both finite numbers
    assert all(np.isfinite(shift["distributions"][n]["gain_sets"]["paper"]["metrics"]
                           ["chatter_tv"]["gap"]["cvar"]) for n in ("heavy", "same"))
    lines = tune.shift_lines(shift)
    assert any(line.startswith("heavy: ") and "CVaR_0.5" in line for line in lines)
