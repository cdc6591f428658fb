"""Risk-aware tuning: the CVaR against its closed form and finite differences, α = 1 giving the
mean objective's bits, constraint parsing and the augmented Lagrangian's multiplier update, and
(slow: a gradient compile of the closed loop) a constraint the paper's gains break that a short
run through ``vacjax tune`` meets and reports.

The closed-loop tests use a speed-limit variant of sweeps/tune_tiny.toml: the push scaled ×6
drives the admittance velocity into the power envelope (ẋ_max = 0.1 m/s), where the arm
overshoots the limit by ~0.9 mm/s at the paper's gains, so overspeed terms are non-zero.
"""

from __future__ import annotations

import json
import math
import pathlib
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vacjax import cli, provenance
from vacjax.setup import assemble
from vacjax.setup.config import ConfigError
from vacjax.studies import tune
from vacjax.studies.tune import risk

ROOT = pathlib.Path(__file__).resolve().parents[1]
TINY = ROOT / "sweeps" / "tune_tiny.toml"


def _raw(**tune_table):
    raw = tomllib.loads(TINY.read_text())
    raw["config"]["force.scale"] = 6.0  # into the speed limit (module docstring)
    raw["train"].update(duration=0.5, batch=4, steps=8, lr=0.3, warmup=0)
    raw["heldout"]["batch"] = 4
    if tune_table:
        raw["tune"] = tune_table
    return raw


def _cvar_reference(x: np.ndarray, alpha: float) -> float:
    """Rockafellar & Uryasev's CVaR_α = min_t t + E[(x − t)⁺]/α of the empirical distribution,
    minimised over t at the sample values (the minimum is attained at one of them)."""
    return min(t + np.mean(np.maximum(x - t, 0.0)) / alpha for t in x)


# --------------------------------------------------------------------------------------------
# CVaR of a sample
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("alpha", [1.0, 0.5, 0.25, 0.3, 0.1, 1 / 7])
def test_cvar_equals_its_closed_form(alpha):
    x = np.random.default_rng(0).normal(size=20) ** 3
    got = float(risk.cvar(jnp.asarray(x), alpha))
    # closed form: the mean of the worst α·B, the next one weighted by the fraction left
    s = np.sort(x)[::-1]
    m = alpha * x.size
    k = int(math.floor(m))
    closed = (s[:k].sum() + (m - k) * (s[k] if k < x.size else 0.0)) / m
    np.testing.assert_allclose(got, closed, rtol=1e-6)
    np.testing.assert_allclose(got, _cvar_reference(x, alpha), rtol=1e-6)


def test_cvar_of_a_known_sample():
    x = jnp.arange(1.0, 11.0)  # 1 … 10
    assert float(risk.cvar(x, 0.2)) == 9.5  # mean of {10, 9}
    assert float(risk.cvar(x, 0.25)) == pytest.approx((10 + 9 + 0.5 * 8) / 2.5)
    assert float(risk.cvar(x, 1.0)) == pytest.approx(5.5)
    assert float(risk.risk(x, "worst", 0.2)) == 10.0


@pytest.mark.parametrize("alpha", [0.25, 0.3])
def test_cvar_gradient_matches_finite_differences(alpha):
    with jax.enable_x64(True):
        x = jnp.asarray(np.random.default_rng(1).normal(size=12))  # distinct: no ties
        grad = np.asarray(jax.grad(lambda v: risk.cvar(v, alpha))(x))
        h = 1e-6
        fd = np.array([(float(risk.cvar(x.at[i].add(h), alpha))
                        - float(risk.cvar(x.at[i].add(-h), alpha))) / (2 * h)
                       for i in range(x.size)])
        np.testing.assert_allclose(grad, fd, atol=1e-7)
        # through the sort: weight 1/(αB) on the worst ⌊αB⌋, the fraction on the next, 0 else
        assert np.count_nonzero(grad) == math.ceil(alpha * x.size)
        # and through a function of a parameter, as in tuning (d/dθ of CVaR of (θ·a)²)
        a = x + 2.0
        f = lambda th: risk.cvar((th * a) ** 2, alpha)
        fd = (float(f(1.3 + h)) - float(f(1.3 - h))) / (2 * h)
        np.testing.assert_allclose(float(jax.grad(f)(1.3)), fd, rtol=1e-7)


# --------------------------------------------------------------------------------------------
# Spec validation (nothing traced, nothing written)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("table, words", [
    ({"alpha": 0.0}, ["tune.alpha", "0.0", "(0, 1]"]),
    ({"alpha": 1.5}, ["tune.alpha", "1.5", "(0, 1]"]),
    ({"alpha": -0.1}, ["tune.alpha", "(0, 1]"]),
    ({"objective": "median"}, ["tune.objective", "median", "cvar"]),
    ({"constraints": ["overspeed <= 1"]}, ["tune.constraints[0]", "unknown metric", "overspeed"]),
    ({"constraints": ["chatter_tv < 3"]}, ["tune.constraints[0]", "METRIC <= BOUND"]),
    ({"constraints": ["chatter_tv = 3"]}, ["tune.constraints[0]", "equality"]),
    ({"constraints": ["vel_rmse <= abc"]}, ["tune.constraints[0]", "abc"]),
    ({"constraints": "diverged = 0"}, ["tune.constraints", "list"]),
    ({"penalty": 0.0}, ["tune.penalty"]),
    ({"risk": "cvar"}, ["tune.risk", "unknown"]),
])
def test_bad_tune_table_fails_clearly(table, words):
    with pytest.raises(ConfigError) as e:
        tune.load_spec(_raw(**table))
    for w in words:
        assert w in str(e.value), str(e.value)


def test_cli_rejects_bad_alpha_and_unknown_metric_before_any_work(tmp_path, capsys):
    import tomli_w

    for i, table in enumerate(({"objective": "cvar", "alpha": 1.2},
                               {"constraints": ["overspeed_mean <= 0.001"]})):
        spec = tmp_path / f"bad{i}.toml"
        spec.write_text(tomli_w.dumps(_raw(**table)))
        out = tmp_path / f"out{i}"
        assert cli.main(["--no-cache", "tune", str(spec), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert ("tune.alpha" in err) if i == 0 else ("overspeed_mean" in err), err
        assert not out.exists()


def test_constraints_parse():
    cs = risk.parse_constraints(["overspeed_max <= 0.005", "passivity_violations = 0",
                                 "diverged = 0", "chatter_tv ≤ 400"])
    assert [c.metric for c in cs] == ["overspeed_max", "passivity_violations", "diverged",
                                      "chatter_tv"]
    assert all(c.op == "<=" for c in cs)
    assert cs[0].scale == 0.005 and cs[1].scale == 1.0
    assert cs[0].holds(0.004) and not cs[0].holds(0.006) and not cs[0].holds(math.nan)
    assert not cs[2].has_gradient and cs[0].has_gradient
    with pytest.raises(ConfigError, match="twice"):
        risk.parse_constraints(["diverged = 0", "diverged <= 0"])


def test_multiplier_update_and_penalty():
    lam = np.array([0.0, 2.0, 1.0])
    g = np.array([0.5, -1.0, np.nan])
    # λ ← max(0, λ + ρg); a non-finite g leaves λ as it was
    np.testing.assert_array_equal(risk.update_multipliers(lam, g, 10.0), [5.0, 0.0, 1.0])
    # PHR: for a satisfied constraint with λ = 0 the term is 0; for a violated one ρg²/2 + λg
    p = float(risk.penalty(jnp.array([-0.3, 0.2]), jnp.array([0.0, 1.0]), 4.0))
    assert p == pytest.approx((4.0 * 0.2**2) / 2 + 1.0 * 0.2)


# --------------------------------------------------------------------------------------------
# The closed loop (slow: compiles)
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_alpha_one_is_the_mean_objective_bit_for_bit():
    provenance.enable_compilation_cache()
    raw = _raw()
    raw["train"].update(duration=0.25, batch=4)
    spec_mean = tune.load_spec(raw)
    spec_cvar1 = tune.load_spec({**raw, "tune": {"objective": "cvar", "alpha": 1.0}})
    spec_cvar = tune.load_spec({**raw, "tune": {"objective": "cvar", "alpha": 0.5}})
    base = assemble.params_from_config(spec_mean.cfg)
    inst = tune.training_batch(spec_mean, 0)
    z = {k: jnp.asarray(v, base.M.dtype)
         for k, v in tune.initial_z(spec_mean.params, spec_mean.cfg).items()}
    weights = tune._weights(spec_mean.objective)
    norms = {"vel_mse": jnp.asarray(1e-7, base.M.dtype), "chatter_tv": jnp.asarray(300.0)}
    values = {}
    for name, s in (("mean", spec_mean), ("cvar1", spec_cvar1), ("cvar", spec_cvar)):
        st = tune.static_of(s)
        values[name] = jax.jit(tune.objective_fn(st))(z, base, inst, weights, norms)
    assert np.asarray(values["cvar1"][0]).tobytes() == np.asarray(values["mean"][0]).tobytes()
    # α < 1: the CVaR of the per-instance weighted losses, and above the mean
    st = tune.static_of(spec_mean)
    per = jax.jit(jax.vmap(lambda i: tune.instance_terms(st.setup, base, i, st.chatter_eps,
                                                         st.segment)))(inst)
    losses = np.asarray(tune.combine(per, weights, norms), float)
    np.testing.assert_allclose(float(values["cvar"][0]), _cvar_reference(losses, 0.5),
                               rtol=1e-5)
    assert float(values["cvar"][0]) > float(values["mean"][0])


@pytest.mark.slow
def test_violated_constraint_is_met_by_tuning_and_reported(tmp_path, capsys):
    import tomli_w

    provenance.enable_compilation_cache()
    raw = _raw(constraints=["overspeed_max <= 0.0004"], penalty=10.0)
    spec = tmp_path / "con.toml"
    spec.write_text(tomli_w.dumps(raw))
    out = tmp_path / "out"
    assert cli.main(["tune", str(spec), "--out", str(out), "--no-progress", "--no-eval"]) == 0
    err = capsys.readouterr().err
    line = next(x for x in err.splitlines() if x.startswith("constraint overspeed_max"))
    assert line.endswith("holds"), line
    ck = json.loads(str(np.load(out / "checkpoint.npz")["__meta__"]))
    hist = ck["history"]
    assert hist[0]["constraint_overspeed_max"] > 0.0004  # the paper's gains break it
    assert not hist[0]["feasible"]
    assert ck["best_feasible"]
    end = next(h for h in hist if h["step"] == ck["best_step"])
    assert end["constraint_overspeed_max"] <= 0.0004 and end["feasible"]
    # the multiplier rose while the constraint was violated
    assert max(h["multipliers"][0] for h in hist) > 0
    import xarray as xr

    with xr.open_dataset(out / "history.nc", engine="h5netcdf") as ds:
        assert "constraint_overspeed_max" in ds and "multiplier_overspeed_max" in ds
        assert int(ds["feasible"][0]) == 0


def test_constraint_no_instance_can_satisfy_is_said_not_raised():
    from vacjax.studies.tune import heldout

    cs = risk.parse_constraints(["vel_rmse <= 1e-9", "overspeed_max <= 0.005", "diverged = 0"])
    m = {"vel_rmse": np.array([4e-4, 5e-4, np.nan]), "overspeed_max": np.array([0.001, 0.002,
                                                                                   np.nan]),
         "diverged": np.array([0.0, 0.0, 1.0])}
    rows = heldout.constraint_check(cs, m)
    assert rows[0]["none_satisfy"] and not rows[0]["holds"] and rows[0]["satisfied"] == 0
    # the diverged instance (NaN) meets no threshold: 2 of 3
    assert rows[1]["satisfied"] == 2 and not rows[1]["holds"] and not rows[1]["none_satisfy"]
    assert rows[2]["satisfied"] == 2 and rows[2]["worst"] == 1.0
    lines = heldout.constraint_check_lines({"constraints": {"tuned": rows}})
    assert "NO instance satisfies it" in lines[0] and "vel_rmse <= 1e-9" in lines[0]
    assert lines[1].endswith("violated")
