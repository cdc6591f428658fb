"""The control laws beside SMC-VAC: admittance + computed torque (the ros2 admittance_controller
pattern), super-twisting sliding mode, and the paired comparison statistics."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vacjax.control import baseline, super_twisting
from vacjax.setup import assemble, config
from vacjax.setup.config import ConfigError
from vacjax.sim import rollout
from vacjax.studies import compare

SHORT = {"sim.duration": 1.0}
# An exact model and a stiff inner loop (poles at 100 rad/s) leave only the discretisation and
# the 1-step delay of the measured force: well below the 1e-4 m/s the baseline must reach.
TRACK_TOL = 1e-4
# Super-twisting's explicit-Euler accuracy |σ| = O(Δt²): halving Δt divides the sliding
# accuracy by 4; the band allows the sign's phase at the sampled instants to move it by ~40 %.
ORDER_BAND = (2.8, 5.7)


# --- configuration ----------------------------------------------------------------------------


@pytest.mark.parametrize("overrides, key", [
    ({"controller.law": "admittance-ct", "controller.kv": 0.0}, "controller.kv"),
    ({"controller.law": "admittance-ct", "controller.kp": -1.0}, "controller.kp"),
    ({"controller.law": "super-twisting", "controller.st_L": 0.0}, "controller.st_L"),
    ({"controller.law": "super-twisting", "controller.st_k2": 1.0}, "controller.st_k2"),
    ({"controller.law": "super-twisting", "controller.st_k1": 0.0}, "controller.st_k1"),
    ({"controller.ft_filter_coefficient": 0.0}, "controller.ft_filter_coefficient"),
    ({"controller.law": "admittance-ct", "controller.afc": True}, "controller.afc"),
    ({"controller.inner": "ideal"}, "controller.inner"),
    ({"controller.st_adaptive": True}, "controller.st_adaptive"),
    ({"controller.law": "super-twisting", "controller.st_adaptive": True,
      "controller.gain": "constant"}, "controller.gain"),
    ({"admittance.law": "fixed", "admittance.K_fixed": 10.0, "controller.law": "admittance-ct"},
     "admittance.K_fixed"),
    ({"admittance.law": "fixed"}, "admittance.law"),
    ({"controller.law": "pid"}, "controller.law"),
])
def test_bad_law_options_fail_before_tracing(overrides, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        config.load("paper-fig5-proposed", overrides=overrides)


def test_default_law_is_smc():
    cfg = config.load("paper-fig5-proposed")
    setup = assemble.setup_from_config(cfg)
    assert (setup.law, setup.ft_filter, setup.st_adaptive) == ("smc", False, False)


# --- pieces against closed forms --------------------------------------------------------------


def test_ft_smoothing_is_ros2_exponential_smoothing():
    """f_k = α f_meas,k + (1 − α) f_{k−1}, started at the first sample: a step input settles as
    1 − (1 − α)^k (closed form)."""
    alpha = 0.05
    f = jnp.zeros(2)
    out = []
    for k in range(50):
        meas = jnp.array([0.0, 0.0]) if k == 0 else jnp.array([1.0, -2.0])
        f = baseline.ft_smooth(f, meas, alpha, jnp.asarray(k == 0))
        out.append(np.asarray(f))
    k = np.arange(1, 50)
    np.testing.assert_allclose(np.array(out)[1:, 0], 1 - (1 - alpha) ** k, rtol=1e-5)
    np.testing.assert_allclose(np.array(out)[1:, 1], -2 * (1 - (1 - alpha) ** k), rtol=1e-5)


def _double_integrator(dt: float, T: float = 8.0):
    """ẍ = w + d(t) with σ = ẋ − ẋ_ref: σ̇ = w + ρ, ρ = d − ẍ_ref, |ρ̇| ≤ 1.0·2 + 0.5·3 + 0.4·4
    = 5.1 (bounded and Lipschitz); L = 6 > 5.1. σ(0) = 1 m/s. Returns (t, σ) float64."""
    L = 6.0
    k1, k2 = super_twisting.gains(L, 1.5, 1.1)
    n = int(round(T / dt))

    def rho(t):
        return jnp.sin(2 * t) + 0.5 * jnp.cos(3 * t) + 0.1 * jnp.sin(4 * t)

    def body(c, k):
        sigma, v = c
        t = k * dt
        w, v = super_twisting.twist(sigma, v, k1, k2, dt)
        # the plant integrates σ̇ = w + ρ exactly over the step for w held (ρ by its average,
        # from the antiderivative), so the only discretisation is the controller's
        P = lambda s: -jnp.cos(2 * s) / 2 + 0.5 * jnp.sin(3 * s) / 3 - 0.1 * jnp.cos(4 * s) / 4
        return (sigma + dt * w + P(t + dt) - P(t), v), sigma

    with jax.enable_x64(True):
        _, s = jax.lax.scan(body, (jnp.float64(1.0), jnp.float64(0.0)), jnp.arange(n, dtype=jnp.float64))
        return np.arange(n) * dt, np.asarray(s)


def test_super_twisting_reaches_in_finite_time_with_o_dt2_accuracy():
    acc = {}
    for dt in (2e-3, 1e-3, 5e-4):
        t, s = _double_integrator(dt)
        tail = np.abs(s[t > 4.0]).max()
        # finite-time reaching: after some t_r < 4 s, |σ| stays within the O(Δt²) band
        outside = np.nonzero(np.abs(s) > 2 * tail)[0]
        assert outside.size and t[outside[-1]] < 4.0, dt
        assert np.abs(s[0]) == 1.0
        acc[dt] = tail
    r1, r2 = acc[2e-3] / acc[1e-3], acc[1e-3] / acc[5e-4]
    assert ORDER_BAND[0] < r1 < ORDER_BAND[1], (acc, r1)
    assert ORDER_BAND[0] < r2 < ORDER_BAND[1], (acc, r2)
    # and the band is of the size k₁²Δt² predicts (not a tiny constant that happens to scale)
    k1, _ = super_twisting.gains(6.0, 1.5, 1.1)
    assert acc[1e-3] < 10 * float(k1) ** 2 * 1e-6


def test_twist_gradient_is_finite_at_sigma_zero():
    g = jax.grad(lambda s: super_twisting.twist(s, 0.0, 3.0, 6.0, 1e-3)[0])(0.0)
    assert np.isfinite(g)


# --- the closed loop --------------------------------------------------------------------------


@functools.cache
def _batched(law: str, **extra):
    """jit(vmap(run)) over (params, instance) for one law on the paper push (one compile)."""
    cfg = config.load("paper-fig5-proposed", overrides={**SHORT, "controller.law": law, **extra})
    setup, params, inst = assemble.from_config(cfg, record_every=0)
    fn = jax.jit(jax.vmap(lambda p, i: rollout.run(setup, p, i)[0]))
    return fn, params, inst


def _stack(trees):
    return jax.tree.map(lambda *a: jnp.stack(a), *trees)


def test_admittance_ct_exact_model_tracks_the_admittance():
    fn, params, inst = _batched("admittance-ct")
    inst = inst.replace(model_scale=inst.true_scale)
    p = params.replace(kv=jnp.full_like(params.kv, 200.0), kp=jnp.full_like(params.kp, 1e4))
    m = fn(_stack([p]), _stack([inst]))
    assert not bool(m["diverged"][0])
    assert float(m["vel_rmse"][0]) < TRACK_TOL, float(m["vel_rmse"][0])


def test_admittance_ct_error_grows_with_the_mass_error():
    """Believed masses m̂ = m·r^s for 4 random per-link ratio vectors r (log-uniform in
    [1/4, 4]) and s ∈ {0, 1/3, 2/3, 1}: the mean tracking error over the draws rises with s."""
    fn, params, inst = _batched("admittance-ct")
    rng = np.random.default_rng(0)
    scales = (0.0, 1 / 3, 2 / 3, 1.0)
    draws = [np.exp(rng.uniform(-np.log(4), np.log(4), inst.true_scale.shape)) for _ in range(4)]
    insts = [inst.replace(model_scale=inst.true_scale * jnp.asarray(r ** s, inst.true_scale.dtype))
             for s in scales for r in draws]
    m = fn(_stack([params] * len(insts)), _stack(insts))
    assert not np.asarray(m["diverged"]).any()
    e = np.asarray(m["vel_rmse"]).reshape(len(scales), len(draws)).mean(1)
    assert np.all(np.diff(e) > 0), e


def test_super_twisting_chatters_less_than_the_sign_law_at_equal_tracking():
    """Same arm (believed masses off by up to 10^0.3 ≈ 2×), same push: super-twisting at L = 20
    tracks at least as well as the sign law at K = 1 N and its control's total variation is
    lower (the sign law at larger K tracks worse and chatters more)."""
    st, p_st, i_st = _batched("super-twisting", **{"plant.mass_error_scale": 0.3})
    sg, p_sg, i_sg = _batched("smc", **{"plant.mass_error_scale": 0.3,
                                         "controller.switching": "sign",
                                         "controller.gain": "constant", "controller.K": 1.0})
    m_st = st(_stack([p_st]), _stack([i_st]))
    m_sg = sg(_stack([p_sg]), _stack([i_sg]))
    assert not bool(m_st["diverged"][0]) and not bool(m_sg["diverged"][0])
    assert float(m_st["vel_rmse"][0]) <= float(m_sg["vel_rmse"][0])
    assert float(m_st["chatter_tv"][0]) < float(m_sg["chatter_tv"][0])


# --- the comparison statistics ----------------------------------------------------------------


def test_paired_statistics_match_numpy():
    """Mean paired difference over the pairs where neither law diverged, and a BCa CI that agrees
    with a NumPy percentile bootstrap of the same differences to within Monte-Carlo error."""
    rng = np.random.default_rng(1)
    S = 200
    b = rng.lognormal(0, 0.3, S)
    a = b + rng.normal(0.05, 0.1, S)
    div_a = (rng.random(S) < 0.1).astype(float)
    div_b = (rng.random(S) < 0.05).astype(float)
    a[div_a > 0] = np.nan  # a diverged instance scores NaN, as the simulator writes it
    a[:3] = np.nan  # unfinished: no flag either
    div_a[:3] = np.nan
    s = compare.paired(a, b, div_a, div_b, n_resamples=4000, seed=0)
    done = np.isfinite(div_a)
    good = done & (div_a == 0) & (div_b == 0)
    d = (a - b)[good]
    assert s["n"] == good.sum() and s["n_done"] == done.sum()
    np.testing.assert_allclose(s["mean"], d.mean(), rtol=1e-12)
    boot = d[rng.integers(0, d.size, (4000, d.size))].mean(1)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    se = d.std(ddof=1) / np.sqrt(d.size)
    assert abs(s["lo"] - lo) < 0.25 * se and abs(s["hi"] - hi) < 0.25 * se
    # the diverged fractions count the diverged instances (NaN metrics) as finished
    np.testing.assert_allclose(s["div_a"], (div_a[done] > 0).mean())
    np.testing.assert_allclose(s["div_b"], (div_b[done] > 0).mean())
    assert s["div_a"] > 0.05
    assert s["div_lo"] <= s["div_a"] - s["div_b"] <= s["div_hi"]


@pytest.mark.slow
def test_compare_report_matches_numpy_on_the_stores(tmp_path):
    """A tiny comparison end to end (2 laws × 2 cells × 6 instances, 0.2 s): the report's
    paired means are those NumPy computes from the per-instance metrics in the Zarr stores."""
    import argparse

    import zarr

    spec = tmp_path / "cmp.toml"
    spec.write_text('''
[sweep]
scenario = "paper-fig5-proposed"
instances = 6
seed = 5
metrics = ["vel_rmse", "chatter_tv", "diverged"]
[config]
sim.duration = 0.2
metrics.transient = 0.02
[random]
model_error = 10.0
force = "perturb"
[axes]
"plant.mass_error_scale" = [0.0, 1.0]
[compare]
baseline = "smc"
bootstrap = 500
[[compare.law]]
label = "smc"
"controller.law" = "smc"
[[compare.law]]
label = "admittance-ct"
"controller.law" = "admittance-ct"
''')
    out = tmp_path / "out"
    report = tmp_path / "not" / "yet" / "REPORT.md"  # a missing directory is created
    args = argparse.Namespace(spec=str(spec), out=str(out), instances=None, set=[], chunk=None,
                              report=str(report), figures=None, tuned_run=[], no_progress=True)
    assert compare.main(args) == 0
    text = report.read_text()
    assert sorted(p.name for p in out.iterdir()) == ["admittance-ct.zarr", "smc.zarr"]
    for metric in ("vel_rmse", "chatter_tv"):
        a = np.asarray(zarr.open_group(str(out / "admittance-ct.zarr"), mode="r")[metric])
        b = np.asarray(zarr.open_group(str(out / "smc.zarr"), mode="r")[metric])
        da = np.asarray(zarr.open_group(str(out / "admittance-ct.zarr"), mode="r")["diverged"])
        db = np.asarray(zarr.open_group(str(out / "smc.zarr"), mode="r")["diverged"])
        a, b = a.reshape(2, -1), b.reshape(2, -1)
        da, db = da.reshape(2, -1) > 0.5, db.reshape(2, -1) > 0.5
        for c in range(2):
            good = np.isfinite(a[c]) & np.isfinite(b[c]) & ~da[c] & ~db[c]
            d = (a[c] - b[c])[good]
            assert f"{d.mean():.3g} [" in text, (metric, c, d.mean())
            assert f"| {np.mean(b[c][good]):.3g} | {np.mean(a[c][good]):.3g} |" in text


def test_fixed_admittance_with_ft_smoothing_and_ideal_inner_loop():
    """ros2-style configuration: fixed M, D, F/T smoothing α = 0.2 and the oracle inner loop.
    From the recorded raw F/T reading, NumPy rebuilds the smoothed force and checks the
    admittance's discrete law M (ẋ_c,k+1 − ẋ_c,k)/Δt + D ẋ_c,k = f̄_k, and that the handle
    meets the command one step later (ẋ_k+1 = ẋ_c,k+1 up to the kinematics' change over a step)."""
    cfg = config.load("paper-fig5-proposed", overrides={
        **SHORT, "controller.law": "admittance-ct", "controller.inner": "ideal",
        "admittance.law": "fixed", "admittance.D_fixed": 60.0, "controller.gain": "constant",
        "controller.ft_filter_coefficient": 0.2, "plant.ft_noise_std": 0.5,
    })
    setup, params, inst = assemble.from_config(cfg, record_every=1)
    m, traj = rollout.rollout(setup, params, inst)
    assert not bool(m["diverged"])
    f = np.asarray(traj["f_meas"], float)
    fbar = np.empty_like(f)
    fbar[0] = f[0]
    for k in range(1, len(f)):
        fbar[k] = 0.2 * f[k] + 0.8 * fbar[k - 1]
    assert np.std(f[:, 0] - fbar[:, 0]) > 0.1  # the noise is there and the filter removes some
    M = np.asarray(params.M, float)
    D = np.asarray(params.D_fixed, float)
    xdc = np.asarray(traj["xdot_c"], float)
    dt = setup.dt
    lhs = M * (xdc[1:] - xdc[:-1]) / dt + D * xdc[:-1]
    # float32 state: the velocity difference loses ~1e-7·|ẋ_c|/Δt·M of absolute precision
    np.testing.assert_allclose(lhs[:, :2], fbar[:-1, :2], atol=2e-2)
    xd = np.asarray(traj["xdot"], float)
    assert np.abs(xd[1:, :2] - xdc[1:, :2]).max() < 1e-4


@pytest.mark.parametrize("law, params, ok", [
    ("admittance-ct", {"controller.kv": {}, "controller.kp": {}}, True),
    ("super-twisting", {"controller.st_L": {}, "controller.st_k1": {}, "controller.Q": {}}, True),
    ("smc", {"controller.kv": {}}, False),  # the smc law has no inner loop
    ("admittance-ct", {"controller.lam": {}}, False),  # nor admittance-ct a boundary layer
    ("super-twisting", {"controller.delta_H": {}}, False),  # K⁰ is unused unless adaptive
])
def test_tune_accepts_each_laws_gains_only(law, params, ok):
    import pathlib
    import tomllib

    from vacjax.studies import tune

    raw = tomllib.loads((pathlib.Path(__file__).parents[1] / "sweeps" / "tune_tiny.toml").read_text())
    raw["config"]["controller.law"] = law
    raw["config"]["controller.afc"] = law != "admittance-ct"  # AFC needs a sliding surface
    raw["params"] = params
    if ok:
        tune.load_spec(raw)
    else:
        with pytest.raises(ConfigError, match="no effect"):
            tune.load_spec(raw)
