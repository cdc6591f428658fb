"""Sensor, actuator and friction models, the exact accelerometer's loop, the rows reachability
bound and the metrics that read them, against closed forms, NumPy and the stability boundary."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vacjax.control import admittance, afc_loop, sliding
from vacjax.plant import dynamics as plant_lib
from vacjax.plant import friction
from vacjax.setup import assemble, config, randomize
from vacjax.setup.scenarios import paper as paper_scenarios
from vacjax.sim import metrics as met
from vacjax.sim import rollout
from vacjax.sim import step as step_lib

P95_RTOL = 0.01  # the stated accuracy of vel_p95_abs (bins 0.9 % wide, interpolated)
RHO_RTOL = 0.01  # Gelfand's formula at k = 1024 on well-conditioned 3×3 and 6×6 matrices
LOOP_ATOL = 1e-4  # float32 n×n solve, relative to O(1) entries
QCRIT_BAND = 0.10  # the delayed loop's boundary, within 10 % of the predicted Q_crit


# ---------------------------------------------------------------- configuration -------------


@pytest.mark.parametrize("over, needle", [
    ({"sensor.ft_rate_hz": -1.0}, "sensor.ft_rate_hz = -1.0: expected a value >= 0"),
    ({"sensor.accel_bandwidth_hz": -5.0}, "sensor.accel_bandwidth_hz = -5.0"),
    ({"actuator.delay": 0.0015}, "actuator.delay = 0.0015: expected a whole number of steps"),
    ({"sensor.ft_delay": -0.001}, "sensor.ft_delay = -0.001"),
    ({"sensor.accel": "late"}, "sensor.accel = 'late': expected one of"),
    ({"sensor.accel_delay": 0}, "sensor.accel_delay = 0: expected a value >= 1"),
    ({"plant.friction_coulomb": [0.1, -0.2, 0.0]}, "plant.friction_coulomb[1] = -0.2"),
    ({"plant.friction_viscous": [0.1, 0.2]}, "plant.friction_viscous = [0.1, 0.2]: expected 3"),
    ({"sensor.ft_rate_hz": 300.0}, "sensor.ft_rate_hz = 300.0: expected a rate whose period"),
    ({"controller.bound_coupling": "full"}, "controller.bound_coupling = 'full'"),
    ({"controller.delta_H_rows": [1.0, 2.0]}, "controller.delta_H_rows = [1.0, 2.0]: expected 9"),
    ({"sensor.accel": "exact", "controller.afc": True, "controller.filter": "psmf"},
     "sensor.accel = 'exact' with controller.filter = 'psmf'"),
])
def test_bad_fidelity_values_fail_before_tracing(over, needle):
    with pytest.raises(config.ConfigError) as e:
        config.load("paper-fig7", overrides=over)
    assert needle in str(e.value)
    assert "\n" not in str(e.value)


def test_bad_random_fidelity_ranges():
    cfg = config.load("paper-fig7")
    for dist, needle in [({"actuator_delay": [0.0, 0.0025]}, "random.actuator_delay"),
                         ({"friction_scale": [-1.0, 1.0]}, "random.friction_scale"),
                         ({"accel_delay": [0, 2]}, "random.accel_delay")]:
        with pytest.raises(config.ConfigError, match=needle):
            randomize.validate(dist, cfg)


def test_defaults_select_the_idealised_program():
    """Every new key at its default gives today's Setup (same compiled program)."""
    s = assemble.setup_from_config(config.load("paper-fig7"))
    assert s.fidelity == type(s.fidelity)() and s.bound_coupling == "axis"
    explicit = config.load("paper-fig7", overrides={
        "sensor.accel": "delayed", "sensor.accel_delay": 1, "sensor.ft_rate_hz": 0.0,
        "actuator.delay": 0.0, "plant.friction_viscous": [0.0, 0.0, 0.0]})
    assert assemble.setup_from_config(explicit) == s


# ---------------------------------------------------------------- F/T and metrics -----------


@pytest.fixture(scope="module")
def held_run():
    """paper-fig7 with a 100 Hz F/T 3 steps late, noisy, recorded every step."""
    cfg = config.load("paper-fig7", overrides={
        "sim.duration": 0.6, "metrics.transient": 0.1, "sensor.ft_rate_hz": 100.0,
        "sensor.ft_delay": 0.003, "plant.ft_noise_std": 0.2})
    setup, params, inst = assemble.from_config(cfg, record_every=1)
    m, traj = rollout.rollout(setup, params, inst)
    return cfg, {k: np.asarray(v) for k, v in m.items()}, {k: np.asarray(v) for k, v in traj.items()}


def test_ft_sample_and_hold_changes_only_at_the_sensor_rate(held_run):
    _, _, traj = held_run
    f = traj["f_meas"]
    k = np.arange(f.shape[0])
    changed = np.any(f[1:] != f[:-1], axis=1)
    period, delay = 10, 3
    at_sample = ((k[1:] - delay) % period == 0) & (k[1:] >= delay)
    assert not np.any(changed & ~at_sample), "F/T reading changed between samples"
    assert np.mean(changed[at_sample]) > 0.9  # noise makes every new sample differ
    # the held value is the true wrench at the sample's time plus noise of the configured std
    j = np.maximum((k - delay) // period * period, 0)
    resid = f - traj["f_h"][j]
    np.testing.assert_allclose(np.std(resid[delay::period, 0]), 0.2, rtol=0.35)


def test_vel_p95_abs_matches_numpy_percentile(held_run):
    cfg, m, traj = held_run
    trans = np.array(cfg.spec.translational)
    e = np.linalg.norm((traj["xdot"] - traj["xdot_c"])[:, trans], axis=1)
    e = e[int(round(0.1 / cfg["sim.dt"])):]
    np.testing.assert_allclose(m["vel_p95_abs"], np.percentile(e, 95), rtol=P95_RTOL)


def test_row_metrics_are_per_row_and_consistent(held_run):
    cfg, m, _ = held_run
    n = cfg.spec.n
    for name in met.ROW_METRIC_NAMES:
        assert m[name].shape == (n,)
    assert m["gain_conservatism"] <= m["gain_conservatism_rows"].min() + 1e-6
    assert m["in_layer_frac"] <= m["in_layer_rows"].min() + 1e-6
    assert np.isnan(m["afc_q_margin"])  # paper-fig7 feeds no acceleration back


# ---------------------------------------------------------------- friction ------------------


def test_friction_only_dissipates():
    rng = np.random.default_rng(0)
    for _ in range(50):
        nv = 3
        qvel = jnp.asarray(rng.normal(0, 0.5, nv), jnp.float32)
        b, c = (jnp.asarray(rng.uniform(0, 1, nv), jnp.float32) for _ in range(2))
        tau_f = friction.friction_torque(qvel, b, c, 0.01)
        assert np.all(np.asarray(tau_f * qvel) <= 0.0)
        assert np.all(np.asarray(friction.friction_damping(qvel, b, c, 0.01)) >= 0.0)
        # the implicit step never raises the kinetic energy at fixed H (no other torque)
        A = rng.normal(size=(nv, nv))
        H = jnp.asarray(A @ A.T + 0.05 * np.eye(nv), jnp.float32)
        fd = type("FD", (), dict(friction_viscous=b, friction_coulomb=c,
                                 friction_velocity=jnp.float32(0.01)))
        dyn = plant_lib.JointDynamics(H=H, bias=jnp.zeros(nv, jnp.float32))
        qv = qvel
        E = [float(0.5 * qv @ H @ qv)]
        for _ in range(20):
            qacc = friction.forward_dynamics(dyn, jnp.zeros(nv, jnp.float32), qv, fd, 1e-3)
            qv = qv + 1e-3 * qacc
            E.append(float(0.5 * qv @ H @ qv))
        assert np.all(np.diff(E) <= 1e-6 * E[0] + 1e-9), E


# ---------------------------------------------------------------- AFC loop ------------------


def test_loop_correction_solves_the_algebraic_loop():
    rng = np.random.default_rng(1)
    for n in (3, 6):
        A = rng.normal(size=(n, n)); Hh = A @ A.T + np.eye(n)
        C = rng.normal(size=(n, n)); B = np.linalg.inv(C @ C.T + np.eye(n))
        Q = rng.uniform(0, 3, n); xdd1 = rng.normal(size=n)
        for c_alpha, g in ((0.7, 1.0), (0.7, 0.47), (0.7, 0.0)):
            d = np.asarray(afc_loop.loop_correction(*(jnp.asarray(v, jnp.float32) for v in
                                                      (Hh, Q, B, c_alpha, g, xdd1))))
            # δ = −cα Ĥ Q (ẍ₁ + g B δ): the reading moves by cα per unit of the ẍ that the
            # correction produces through the actuators' g (g = 0: a latency, no loop)
            np.testing.assert_allclose(d, -c_alpha * Hh @ (Q * (xdd1 + g * B @ d)),
                                       atol=LOOP_ATOL * 10, rtol=LOOP_ATOL * 10)


def test_spectral_radius_matches_numpy():
    rng = np.random.default_rng(2)
    for n in (3, 6):
        for _ in range(10):
            A = rng.normal(size=(n, n)); H = A @ A.T + np.eye(n)
            Bm = rng.normal(size=(n, n)); Hh = Bm @ Bm.T + np.eye(n)
            M = np.linalg.solve(H, Hh * rng.uniform(0.5, 3, n)[None, :])
            want = np.max(np.abs(np.linalg.eigvals(M)))
            got = float(afc_loop.spectral_radius(jnp.asarray(M, jnp.float32)))
            np.testing.assert_allclose(got, want, rtol=RHO_RTOL)


# ---------------------------------------------------------------- rows bound ----------------


def test_rows_bound_meets_reaching_on_every_row():
    """At random states and masses with |ΔH_w,ij| ≤ δ_H,ij and |ΔSG_w,i| ≤ δ_S,i + δ_G,i + δ_i,
    K⁰ ≥ |ΔH_w ẍ_s + ΔSG_w| + η on every row with the rows bound; the per-axis bound misses
    some (the cross terms it drops)."""
    cfg = config.load("paper-fig7", overrides={"controller.bound": "corrected"})
    plant = plant_lib.load_plant("gen3_planar3")
    params = assemble.params_from_config(cfg)
    true = assemble.instance_from_config(cfg).true_scale
    rng = np.random.default_rng(3)

    def sample(n_s):
        q = jnp.asarray(np.asarray(cfg.spec.q0) + rng.uniform(-0.4, 0.4, (n_s, 3)), jnp.float32)
        qd = jnp.asarray(rng.uniform(-0.3, 0.3, (n_s, 3)), jnp.float32)
        hat = jnp.asarray(np.asarray(true) * np.exp(rng.uniform(-0.7, 0.7, (n_s, 3))), jnp.float32)

        def one(q, qd, hat):
            kin, (dt_, dh) = plant_lib.state_terms(plant, q, qd, jnp.stack([true, hat]))
            k2 = plant_lib.dls_damping(kin.J, params.dls_threshold, params.dls_damping)
            tt = plant_lib.task_dynamics(plant.spec.dynamics, dt_, kin.J, kin.Jdot_qdot, k2)
            th = plant_lib.task_dynamics(plant.spec.dynamics, dh, kin.J, kin.Jdot_qdot, k2)
            return th.H_w - tt.H_w, th.SG_w - tt.SG_w, kin.xdot

        return jax.vmap(one)(q, qd, hat)

    dH, dSG, xdot = (np.asarray(a) for a in sample(400))
    bound_H = np.abs(dH).max(axis=0)  # the stated error bound: the worst of a first sample
    bound_SG = np.abs(dSG).max(axis=0)
    p = params.replace(delta_H_rows=jnp.asarray(bound_H), delta_H=jnp.asarray(np.diag(bound_H)),
                       delta_S=jnp.asarray(bound_SG), delta_G=jnp.zeros(3), delta=jnp.zeros(3),
                       delta_scale=jnp.float32(1.0))
    dH2, dSG2, xdot2 = (np.asarray(a) for a in sample(400))
    inside = np.all(np.abs(dH2) <= bound_H, axis=(1, 2)) & np.all(np.abs(dSG2) <= bound_SG, axis=1)
    assert inside.sum() > 100
    f_h = rng.uniform(-10, 10, (400, 3)); f_h[:, 2] *= 0.1
    x_err = rng.uniform(-0.05, 0.05, (400, 3))
    ref = admittance.Reference(jnp.zeros(3), jnp.zeros(3), jnp.zeros(3))
    D = np.asarray(jnp.maximum(p.f_n / p.xdot_min, p.bound_f_max / p.xdot_max))
    misses_axis = 0
    for i in np.flatnonzero(inside):
        xdd_s = sliding.equivalent_acceleration(jnp.asarray(x_err[i]), jnp.asarray(xdot2[i]),
                                                jnp.asarray(f_h[i]), p.M, D, jnp.zeros(3), ref)
        need = np.abs(dH2[i] @ np.asarray(xdd_s) + dSG2[i]) + np.asarray(p.eta)
        kw = dict(xdd_s=xdd_s, xdot=jnp.asarray(xdot2[i]), x=jnp.asarray(x_err[i]),
                  f_h=jnp.asarray(f_h[i]), ref=ref)
        K_rows = np.asarray(sliding.sliding_gain("reachability", "corrected", "leading", p,
                                                 coupling="rows", **kw))
        K_axis = np.asarray(sliding.sliding_gain("reachability", "corrected", "leading", p,
                                                 coupling="axis", **kw))
        assert np.all(K_rows >= need * (1 - 1e-5)), (i, K_rows, need)
        misses_axis += np.any(K_axis < need)
    assert misses_axis > 0  # the test can tell the two bounds apart


# ---------------------------------------------------------------- Fig. 13 --------------------


def _batch(cfg, n, seed=0, dist=None):
    setup, params, _ = assemble.from_config(cfg, record_every=0)
    dist = paper_scenarios.distribution("paper-fig13") if dist is None else dist
    setup = dataclasses.replace(setup, noisy=True, fidelity=randomize.fidelity_setup(cfg, dist))
    keys = randomize.cell_keys(seed, 0, np.arange(n))
    inst = randomize.draw_batch(cfg, dist, keys)
    return setup, params, inst


@pytest.mark.slow
def test_exact_fig13_is_stable_and_below_fig12_overspeed():
    """Idealised reading, 64 randomised instances: unfiltered AFC at Q = 3 with the exact
    accelerometer does not diverge, with or without sensor noise, and with the sensors silenced
    its overspeed beyond ẋ_max is below Fig. 12's. (With the noisy accelerometer fed back
    unfiltered at Q = 3 the peak error is above Fig. 12's instead — measured 64-instance means
    1.57 vs 1.01 mm/s — the noise, not the loop: what the filter of Fig. 14 is for.)"""
    out = {}
    for name in ("paper-fig12", "paper-fig13"):
        sc = dict(paper_scenarios.PAPER[name][1])
        cfg = config.resolve({**paper_scenarios.idealised(sc), "sim.duration": 8.0})
        setup, params, inst = _batch(cfg, 64)
        quiet = inst.replace(ft_noise_std=0.0 * inst.ft_noise_std,
                             acc_noise_std=0.0 * inst.acc_noise_std)
        for tag, i in (("noisy", inst), ("quiet", quiet)):
            m, _ = rollout.rollout(setup, params, i, None, rollout.all_batched(i))
            out[name, tag] = {k: np.asarray(v) for k, v in m.items()}
    assert out["paper-fig13", "noisy"]["diverged"].sum() == 0
    assert out["paper-fig13", "quiet"]["diverged"].sum() == 0
    assert (out["paper-fig13", "quiet"]["overspeed_max"].mean()
            < out["paper-fig12", "quiet"]["overspeed_max"].mean())


@pytest.mark.slow
def test_delayed_afc_diverges_above_predicted_q_crit_only():
    """Unfiltered delayed AFC on the Fig. 13 path: Q_crit = Q·afc_q_margin from a run at Q = 1;
    (1 − 10 %) Q_crit stays bounded, (1 + 10 %) Q_crit diverges. The torque limits are lifted:
    with them the unstable loop ends in a bounded limit cycle at the limits instead of a runaway
    (measured: saturation 12 % of the time at 1.03 Q_crit, chatter ×40)."""
    sc = dict(paper_scenarios.PAPER["paper-fig13"][1])
    cfg = config.resolve({**paper_scenarios.idealised(sc), "sensor.accel": "delayed",
                          "sim.duration": 4.0, "plant.torque_limit_scale": 0.0})
    setup, params, inst = assemble.from_config(cfg, record_every=0)
    setup = dataclasses.replace(setup, noisy=True)
    trans = np.array(cfg.spec.translational, float)

    def run(qs):
        P = jax.tree.map(lambda a: jnp.broadcast_to(a, (len(qs),) + jnp.shape(a)), params)
        P = P.replace(Q=jnp.asarray(np.outer(qs, trans), jnp.float32))
        m, _ = rollout.rollout(setup, P, inst, rollout.all_batched(P), None)
        return {k: np.asarray(v) for k, v in m.items()}

    q_crit = float(run(np.array([1.0]))["afc_q_margin"][0])
    assert np.isfinite(q_crit) and 1.0 < q_crit < 3.0
    m = run(np.array([1 - QCRIT_BAND, 1 + QCRIT_BAND]) * q_crit)
    assert m["diverged"].tolist() == [0.0, 1.0], (q_crit, m["diverged"])


# ---------------------------------------------------------------- exact loop with actuators --

# u and its terms are float32 sums of O(10 N) products: ~10 ulp of the largest term.
EXACT_LOOP_RTOL = 2e-5
TORQUE_LAG_HZ = 100.0
ACCEL_LAG_HZ = 200.0


@pytest.fixture(scope="module")
def exact_lagged_run():
    """Fig. 13's unfiltered AFC (Q = 3) with the exact accelerometer behind a 200 Hz low-pass and
    a 100 Hz torque lag, 0.3 s, noise-free; two instances: no torque latency and 1 ms. Returns
    (records, step terms, lag poles) per step, float64."""
    sc = dict(paper_scenarios.PAPER["paper-fig13"][1])
    cfg = config.resolve({**paper_scenarios.idealised(sc), "sim.duration": 0.3,
                          "plant.ft_noise_std": 0.0, "plant.acc_noise_std": 0.0,
                          "sensor.accel_bandwidth_hz": ACCEL_LAG_HZ, "actuator.delay": 0.001,
                          "actuator.bandwidth_hz": TORQUE_LAG_HZ})
    assert cfg["sensor.accel"] == "exact" and cfg["controller.filter"] == "none"
    setup, params, inst = assemble.from_config(cfg, record_every=0)
    plant = rollout.plant_for(setup)
    insts = jax.tree.map(lambda a: jnp.stack([a, a]), inst)
    insts = insts.replace(fidelity=insts.fidelity.replace(
        actuator_delay=jnp.asarray([0, 1], jnp.int32)))

    def run(inst):
        def body(state, _):
            state, rec, terms = step_lib.step(setup, plant, params, inst, state)
            return state, (rec, terms.td_hat)
        _, out = jax.lax.scan(body, rollout.init_state(setup, plant, params, inst), None,
                              length=int(round(0.3 / setup.dt)))
        return out

    rec, td_hat = jax.jit(jax.vmap(run))(insts)
    as64 = lambda t: jax.tree.map(lambda a: np.asarray(a, np.float64), t)
    poles = [float(np.exp(-2 * np.pi * f * setup.dt)) for f in (ACCEL_LAG_HZ, TORQUE_LAG_HZ)]
    return as64(rec), as64(td_hat), as64(params), poles


@pytest.mark.parametrize("lane, what", [(0, "torque lag"), (1, "torque lag and 1 ms latency")])
def test_exact_loop_with_actuator_dynamics_matches_closed_form(exact_lagged_run, lane, what):
    """Every step, with the actuators between u and ẍ: the reading is the accelerometer's lag of
    this step's own ẍ, y_k = a y_{k−1} + (1 − a) ẍ_k, and u is eq. 30 / 52 evaluated on that
    reading, u = Ĥ_w ẍ_s + Ŝ_w + Ĝ_w − f_h − K sat(σ/φ) − Ĥ_w Q (y_k − ẍ_s) (no filter)."""
    rec, td_hat, p, (a_acc, _) = exact_lagged_run
    r = {k: v[lane] for k, v in rec._asdict().items() if v is not None}
    H, SG = td_hat.H_w[lane], td_hat.SG_w[lane]
    assert not r["diverged"].any()
    assert np.abs(r["tau"]).max() < np.abs(p.torque_limit).min()  # saturation ignored by δ
    y, xdd = r["xdd_meas"], r["xdd"]
    scale = np.abs(xdd).max()
    np.testing.assert_allclose(y[0], (1 - a_acc) * xdd[0], atol=EXACT_LOOP_RTOL * scale)
    np.testing.assert_allclose(y[1:], a_acc * y[:-1] + (1 - a_acc) * xdd[1:],
                               atol=EXACT_LOOP_RTOL * scale, err_msg=what)
    s = np.clip(r["sigma"] / r["phi"], -1.0, 1.0)
    afc = -np.einsum("kij,kj->ki", H, p.Q * (y - r["xdd_s"]))
    u = np.einsum("kij,kj->ki", H, r["xdd_s"]) + SG - r["f_meas"] - r["K"] * s + afc
    np.testing.assert_allclose(r["u"], u, atol=EXACT_LOOP_RTOL * np.abs(u).max(), err_msg=what)
    assert np.abs(afc).max() > 100 * EXACT_LOOP_RTOL * np.abs(u).max()  # the loop is active


# ---------------------------------------------------------------- afc_q_margin on failure ---


def test_finalize_keeps_afc_q_margin_of_a_diverged_instance():
    acc = met.init(3, 2, jnp.float32, n_joints=3)._replace(q_margin=jnp.float32(0.4))
    out = met.finalize(acc, jnp.asarray(True), 1e-3)
    assert float(out["afc_q_margin"]) == pytest.approx(0.4) and np.isnan(float(out["vel_rmse"]))
    # not applicable (no delayed AFC: the margin was never sampled): NaN, diverged or not
    assert np.isnan(float(met.finalize(met.init(3, 2, jnp.float32, n_joints=3), jnp.asarray(True),
                                       1e-3)["afc_q_margin"]))


@pytest.mark.slow
def test_afc_q_margin_is_kept_on_the_run_that_diverged():
    """Unfiltered delayed AFC at Q = 10 (far above Q_crit ≈ 2) without torque limits runs away
    within 0.3 s: the run is flagged, its other metrics are NaN, and afc_q_margin keeps the
    margin of the path up to the divergence — below 1, the number that explains it."""
    sc = dict(paper_scenarios.PAPER["paper-fig13"][1])
    cfg = config.resolve({**paper_scenarios.idealised(sc), "sensor.accel": "delayed",
                          "sim.duration": 0.3, "metrics.transient": 0.0, "controller.Q": 10.0,
                          "plant.torque_limit_scale": 0.0})
    setup, params, inst = assemble.from_config(cfg, record_every=0)
    m, _ = rollout.rollout(setup, params, inst)
    m = {k: float(np.asarray(v)) for k, v in m.items() if k in met.METRIC_NAMES}
    assert m["diverged"] == 1.0 and np.isnan(m["vel_rmse"])
    assert np.isfinite(m["afc_q_margin"]) and 0.0 < m["afc_q_margin"] < 1.0, m["afc_q_margin"]


# ---------------------------------------------------------------- friction in the gain ------

TOLD_FRICTION = [0.75, 0.75, 0.4]  # N·m ≥ Coulomb + viscous·|q̇| of EXPERIMENT_LIKE up to 1 rad/s


def test_told_friction_bound_lets_the_experiment_like_yaw_row_into_its_layer():
    """Fig. 12, experiment-like (0.25 N·m Coulomb friction on the wrist, above the yaw gain):
    told nothing, the yaw row stays out of its layer and friction_covered says the gain's ratio
    does not cover friction; told a covering bound, K⁰ carries it and the yaw row enters."""
    cfg = config.load("paper-fig12", overrides={"sim.duration": 0.3, "metrics.transient": 0.1})
    assert cfg["plant.friction_coulomb"][2] > 0 and not cfg["controller.friction_bound"]
    setup, params, inst = assemble.from_config(cfg, record_every=0)
    assert params.friction_bound is None  # not told: the program without the bound
    told = assemble.params_from_config(config.load("paper-fig12", overrides={
        "controller.friction_bound": TOLD_FRICTION})).friction_bound
    np.testing.assert_array_equal(told, np.float32(TOLD_FRICTION))
    P = jax.tree.map(lambda a: jnp.broadcast_to(a, (2,) + jnp.shape(a)), params)
    P = P.replace(friction_bound=jnp.stack([0.0 * told, told]))  # 0: unknown, as not told
    m, _ = rollout.rollout(setup, P, inst, rollout.all_batched(P), None)
    m = {k: np.asarray(v) for k, v in m.items()}
    yaw = 2
    assert m["diverged"].tolist() == [0.0, 0.0]
    assert m["in_layer_rows"][1, yaw] > 0.5 > 0.1 > m["in_layer_rows"][0, yaw], m["in_layer_rows"]
    assert m["friction_covered_rows"][:, yaw].tolist() == [0.0, 1.0]
    assert m["friction_covered"].tolist() == [0.0, 1.0]
    # told, the required gain includes the true friction, and the gain covers it
    assert m["gain_conservatism_rows"][1, yaw] > 1.0


def test_friction_bound_bad_input_exits_2_through_the_cli(tmp_path, capsys):
    from vacjax import cli

    out = tmp_path / "run"
    assert cli.main(["simulate", "--scenario", "paper-fig12", "--set",
                     "controller.friction_bound=[0.5, 0.5]", "--out", str(out)]) == 2
    assert "controller.friction_bound = [0.5, 0.5]: expected 3 values" in capsys.readouterr().err
    assert not out.exists()


def test_friction_bound_key_is_per_joint():
    with pytest.raises(config.ConfigError, match="controller.friction_bound.*expected 3 values"):
        config.load("paper-fig12", overrides={"controller.friction_bound": [0.5, 0.5]})
    with pytest.raises(config.ConfigError, match="controller.friction_bound"):
        config.load("paper-fig12", overrides={"controller.friction_bound": [0.5, -0.5, 0.1]})
