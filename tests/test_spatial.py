"""The full 7-DoF Gen3 with a 6-D task space.

Units: m, rad, s, kg, N, N·m. Fast tests: operational-space dynamics against MuJoCo C (float64),
the null-space torque at random states through ``rollout.step`` (float64), the orientation chart,
config/profile/randomisation in 6-D, the scenarios' rotational gains. Closed-loop tests (a 7-DoF
compile is ~30 s and a step ~20 ms on the 2-core CI CPU) are ``slow`` and share one vmapped
rollout through a module-scoped fixture.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import vacjax  # noqa: F401  (quiet mjx import)
from vacjax.setup import assemble
from vacjax.setup import config
from vacjax.setup import profiles
from vacjax.sim import forces
from vacjax.setup import randomize
from vacjax.sim import rollout
from vacjax.sim import step as step_lib
from vacjax.control import admittance as adm
from vacjax.plant import dynamics as plant_lib
from vacjax.setup.scenarios import spatial as sps
from vacjax.plant.models import MODEL_SPECS, load_mj_model

N_STATES = 20
# Λ = (J H⁻¹ Jᵀ)⁻¹ amplifies the ~1e-15 relative differences of H, J between MJX and MuJoCo C by
# cond(J H⁻¹ Jᵀ) ≈ 5e3 (its eigenvalues span 9e-4 … 6 kg(·m²)) near q0; 1e-9 relative leaves
# two orders of magnitude of margin.
TOL_LAMBDA = 1e-9  # relative to max |Λ|
TOL_MU_P = 1e-9  # relative to max(1, max |μ|, max |p|) (N, N·m)
# Task acceleration with and without the posture torque, float64: J H⁻¹ Nᵀ = 0 holds to rounding
# of the Cholesky solves (cond(H) ≈ 1e3) times |τ₀| ≈ 1e2 N·m.
TOL_NULL_ACC = 1e-8  # m/s², rad/s²


def _random_states(rng, n, q0, spread=0.5, qd_max=1.0):
    """States around q0 (rad, rad/s), away from singularities (manipulability ≥ 0.02)."""
    m = load_mj_model("gen3")
    d = mujoco.MjData(m)
    site = m.site("handle").id
    out = []
    while len(out) < n:
        q = np.asarray(q0) + rng.uniform(-spread, spread, 7)
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        jp, jr = np.zeros((3, 7)), np.zeros((3, 7))
        mujoco.mj_jacSite(m, d, jp, jr, site)
        J = np.vstack([jp, jr])
        if math.sqrt(np.linalg.det(J @ J.T)) >= 0.02:
            out.append((q, rng.uniform(-qd_max, qd_max, 7)))
    return np.array([a for a, _ in out]), np.array([b for _, b in out])


def _mj_operational(q, qd):
    """Λ, μ, p from MuJoCo C: Λ = (J H⁻¹ Jᵀ)⁻¹, μ = Λ(J H⁻¹ c − J̇ q̇), p = Λ J H⁻¹ g, with
    c + g = qfrc_bias and g = qfrc_bias at q̇ = 0 (NumPy, float64)."""
    m = load_mj_model("gen3")
    d = mujoco.MjData(m)
    site = m.site("handle").id

    def terms(qv):
        d.qpos[:], d.qvel[:] = q, qv
        mujoco.mj_forward(m, d)
        return d.qfrc_bias.copy()

    g = terms(np.zeros(7))
    b = terms(qd)
    H = np.zeros((7, 7))
    mujoco.mj_fullM(m, d, H)
    jp, jr = np.zeros((3, 7)), np.zeros((3, 7))
    mujoco.mj_jacSite(m, d, jp, jr, site)
    jdp, jdr = np.zeros((3, 7)), np.zeros((3, 7))
    mujoco.mj_jacDot(m, d, jdp, jdr, d.site_xpos[site], m.site_bodyid[site])
    J, Jd = np.vstack([jp, jr]), np.vstack([jdp, jdr])
    Hinv_Jt = np.linalg.solve(H, J.T)
    Lam = np.linalg.inv(J @ Hinv_Jt)
    mu = Lam @ (J @ np.linalg.solve(H, b - g) - Jd @ qd)
    p = Lam @ (J @ np.linalg.solve(H, g))
    return Lam, mu, p


@pytest.fixture(scope="module")
def x64_operational():
    """MJX Λ, μ + p at random states (float64) and at q̇ = 0 (= p), plus J, H, bias."""
    rng = np.random.default_rng(7)
    qs, qds = _random_states(rng, N_STATES, MODEL_SPECS["gen3"].q0)
    with jax.enable_x64(True):
        p = plant_lib.load_plant("gen3")

        def one(q, qd):
            kin, (dyn,) = plant_lib.state_terms(p, q, qd, jnp.ones((1, p.n_links)))
            td = plant_lib.task_dynamics("operational", dyn, kin.J, kin.Jdot_qdot, 0.0)
            kin0, (dyn0,) = plant_lib.state_terms(p, q, 0 * qd, jnp.ones((1, p.n_links)))
            td0 = plant_lib.task_dynamics("operational", dyn0, kin0.J, kin0.Jdot_qdot, 0.0)
            N_T = plant_lib.null_space_projector(dyn, kin.J, td.H_w)
            return td.H_w, td.SG_w, td0.SG_w, kin.J, dyn.H, N_T

        out = jax.jit(jax.vmap(one))(jnp.asarray(qs), jnp.asarray(qds))
        out = [np.asarray(a) for a in out]
    assert out[0].dtype == np.float64
    return qs, qds, out


def test_operational_dynamics_match_mujoco_c(x64_operational):
    qs, qds, (Lam, SG, P0, _, _, _) = x64_operational
    for i in range(N_STATES):
        Lam_c, mu_c, p_c = _mj_operational(qs[i], qds[i])
        scale = max(1.0, np.max(np.abs(mu_c)), np.max(np.abs(p_c)))
        np.testing.assert_allclose(Lam[i], Lam_c, rtol=0, atol=TOL_LAMBDA * np.max(np.abs(Lam_c)))
        np.testing.assert_allclose(P0[i], p_c, rtol=0, atol=TOL_MU_P * scale)  # p (gravity)
        np.testing.assert_allclose(SG[i] - P0[i], mu_c, rtol=0, atol=TOL_MU_P * scale)  # μ
        assert np.max(np.abs(p_c[:3])) > 1.0  # gravity is present on the task rows (G_w ≠ 0)


def test_null_space_projector_is_dynamically_consistent(x64_operational):
    _, _, (Lam, _, _, J, H, N_T) = x64_operational
    rng = np.random.default_rng(3)
    for i in range(N_STATES):
        tau0 = rng.normal(0.0, 50.0, 7)
        task_acc = J[i] @ np.linalg.solve(H[i], N_T[i] @ tau0)  # Δẍ of the torque Nᵀ τ₀
        assert np.max(np.abs(task_acc)) < TOL_NULL_ACC
        assert np.linalg.norm(N_T[i] @ tau0) > 1.0  # and it is not the zero torque


def test_null_space_torque_is_the_projector_applied(x64_operational):
    """The control step's Nᵀ τ₀ (one solve, three products) equals the projector's."""
    _, _, (Lam, _, _, J, H, N_T) = x64_operational
    rng = np.random.default_rng(4)
    taus = rng.normal(0.0, 50.0, (N_STATES, 7))
    with jax.enable_x64(True):
        dyn = plant_lib.JointDynamics(H=jnp.asarray(H), bias=jnp.zeros((N_STATES, 7)))
        got = np.asarray(jax.vmap(plant_lib.null_space_torque)(dyn, jnp.asarray(J),
                                                               jnp.asarray(Lam), jnp.asarray(taus)))
    want = np.einsum("nij,nj->ni", N_T, taus)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * np.max(np.abs(want)))


# --------------------------------------------------------------------------- one control step


@pytest.fixture(scope="module")
def x64_steps():
    """``step`` (float64, exact model, no noise) at random states for two posture gains:
    records of (no posture stiffness, stiff posture) at the same states."""
    rng = np.random.default_rng(11)
    qs, qds = _random_states(rng, N_STATES, sps.LEADING_Q0, spread=0.4, qd_max=0.5)
    with jax.enable_x64(True):
        cfg = config.load(
            "gen3-spatial-leading",
            overrides={"sim.duration": 0.01, "plant.torque_limit_scale": 0.0,
                       "force.params": {"times": [0, .001, .002, .003, .004, .005, .006, .007]}},
        )
        setup, params, inst = assemble.from_config(cfg, record_every=0)
        plant = plant_lib.load_plant("gen3")
        insts = jax.vmap(lambda q: inst.replace(q0=q))(jnp.asarray(qs))
        offsets = jnp.asarray(rng.uniform(-0.3, 0.3, qs.shape))

        def one(params, inst, posture_q0, qd):
            s0 = rollout.init_state(setup, plant, params, inst)
            kin, _ = plant_lib.state_terms(plant, s0.qpos, qd, inst.true_scale[None], s0.R0)
            # Mid-push (f_h ≠ 0) at a moving state, on the surface (σ = ẋ − ẋ_s = 0).
            s0 = s0._replace(qvel=qd, xdot_s=kin.xdot, xdot_c=kin.xdot, k=jnp.asarray(3, jnp.int32))
            _, rec, _ = step_lib.step(setup, plant, params, inst.replace(q0=posture_q0), s0)
            return rec._asdict()

        fn = jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0)))
        qd_j = jnp.asarray(qds)
        free = fn(params.replace(posture_kp=jnp.asarray(0.0), posture_kd=jnp.asarray(0.0)),
                  insts, insts.q0, qd_j)
        stiff = fn(params.replace(posture_kp=jnp.asarray(200.0), posture_kd=jnp.asarray(20.0)),
                   insts, insts.q0 + offsets, qd_j)
        rec = [{k: np.asarray(v) for k, v in r.items()} for r in (free, stiff)]
    return rec


def test_null_space_torque_does_not_disturb_task(x64_steps):
    free, stiff = x64_steps
    # The posture torque is large …
    assert np.min(np.linalg.norm(stiff["tau"] - free["tau"], axis=1)) > 1.0
    # … and leaves the task-space acceleration unchanged.
    np.testing.assert_allclose(stiff["xdd"], free["xdd"], rtol=0, atol=TOL_NULL_ACC)


def test_exact_model_imposes_equivalent_acceleration_against_gravity(x64_steps):
    """Exact model, proposed surface, on the surface: ẍ = ẍ_s on all six rows — the believed
    μ̂ + p̂ cancel Coriolis and gravity (G_w ≠ 0) exactly, with or without the posture torque."""
    for rec in x64_steps:
        assert np.max(np.abs(rec["f_h"][:, :3])) > 1.0
        # The states are on the surface (σ = 0), so the sliding term vanishes: ẍ = ẍ_s.
        np.testing.assert_allclose(rec["sigma"], 0.0, atol=1e-12)
        assert np.max(np.abs(rec["xdd_s"])) > 0.1
        np.testing.assert_allclose(rec["xdd"], rec["xdd_s"], rtol=0, atol=TOL_NULL_ACC)


# --------------------------------------------------------------------------- orientation chart


def test_log_rate_matrix_maps_angular_velocity():
    """e(t) = log(R(t) R₀ᵀ) with Ṙ = [ω]× R: ė = J_l(e)⁻¹ ω (finite differences), and the chart
    error |ė − ω| ≤ |e| |ω| / 2 · 1.1 (first-order bound of the module docstring)."""
    rng = np.random.default_rng(5)
    spec = MODEL_SPECS["gen3"]
    with jax.enable_x64(True):
        for _ in range(10):
            R0 = _expm(rng.normal(size=3))
            e0 = rng.normal(size=3)
            e0 *= rng.uniform(0.01, 0.5) / np.linalg.norm(e0)
            R = _expm(e0) @ R0
            w = rng.normal(size=3)
            h = 1e-6
            f = lambda Rm: np.asarray(plant_lib.task_position(spec, jnp.zeros(3), jnp.asarray(Rm),
                                                               jnp.asarray(R0))[3:])
            e_dot = (f(_expm(h * w) @ R) - f(_expm(-h * w) @ R)) / (2 * h)
            e = f(R)
            np.testing.assert_allclose(e, e0, atol=1e-10)
            np.testing.assert_allclose(
                e_dot, np.asarray(plant_lib.log_rate_matrix(jnp.asarray(e))) @ w, atol=1e-7
            )
            assert np.linalg.norm(e_dot - w) <= 0.55 * np.linalg.norm(e) * np.linalg.norm(w)


def _expm(v):
    th = np.linalg.norm(v)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + math.sin(th) / th * K + (1 - math.cos(th)) / th**2 * K @ K


# --------------------------------------------------------------------------- config and forces


def test_per_axis_keys_in_6d():
    cfg = config.load(None, overrides={"sim.model": "gen3", "controller.lam": 100.0,
                                       "controller.lam_rot": 0.3})
    assert cfg["controller.lam"] == (100.0,) * 3 + (0.3,) * 3
    cfg = config.load(None, overrides={"sim.model": "gen3", "admittance.M": [1, 2, 3, .1, .2, .3]})
    assert cfg["admittance.M"] == (1.0, 2.0, 3.0, 0.1, 0.2, 0.3)
    with pytest.raises(config.ConfigError, match=r"admittance.M .*expected 6 values"):
        config.load(None, overrides={"sim.model": "gen3", "admittance.M": [1, 2, 3]})


def test_force_axes_key_and_random_family_in_3d():
    for bad in ([0, 6], [1, 1], [0.5]):
        with pytest.raises(config.ConfigError, match=r"force.axes"):
            config.load(None, overrides={"sim.model": "gen3", "force.axes": bad})
    cfg = config.load(None, overrides={"sim.model": "gen3", "force.axes": [0, 1, 2],
                                       "sim.duration": 3.0})
    assert cfg["force.axes"] == (0, 1, 2)
    insts = randomize.draw_batch(cfg, {"force": "random"}, randomize.cell_keys(0, 0, np.arange(4)))
    f = np.asarray(insts.profile.knot_f)  # (4, knots, 6)
    assert np.all(np.max(np.abs(f[:, :, :3]), axis=1) > 0.5)
    assert np.all(f[:, :, 3:] == 0.0)
    assert not np.allclose(f[:, :, 0], f[:, :, 1])  # independent per axis


def test_paper_push_3d_profile():
    p = profiles.make_profile("paper-push-3d", 6)
    one = profiles.make_profile("paper-push", 6)
    ts = jnp.asarray([0.25, 1.0, 3.5, 5.0, 7.0])
    ev = jax.jit(jax.vmap(forces.evaluate, in_axes=(None, 0)))
    f, f1 = np.asarray(ev(p, ts)), np.asarray(ev(one, ts))
    np.testing.assert_allclose(f[:, :3], np.array([1.0, 0.6, 0.4]) * f1[:, :1], rtol=1e-6)
    assert np.all(f[:, 3:] == 0.0) and np.max(np.abs(f[:, 0])) > 6.0
    with pytest.raises(ValueError, match="weights"):
        profiles.make_profile("paper-push-3d", 6, weights="x")


def test_scenarios_rotational_gains_keep_discrete_loop_stable():
    """max |eig(Δt Λ⁻¹ diag(λ))| — the in-layer loop gain of the variable layer — is well below
    2 at both scenarios' start postures; the translational λ = 250 with the default λ_rot = 1
    would be ≈ 1.1 because Λ's roll eigenvalue is ≈ 1e-3 kg·m²."""
    m = load_mj_model("gen3")
    d = mujoco.MjData(m)
    for name in ("gen3-spatial-leading", "gen3-spatial-following"):
        cfg = config.load(name)
        d.qpos[:] = cfg["sim.q0"] or MODEL_SPECS["gen3"].q0
        mujoco.mj_forward(m, d)
        H = np.zeros((7, 7))
        mujoco.mj_fullM(m, d, H)
        jp, jr = np.zeros((3, 7)), np.zeros((3, 7))
        mujoco.mj_jacSite(m, d, jp, jr, m.site("handle").id)
        J = np.vstack([jp, jr])
        Lam_inv = J @ np.linalg.solve(H, J.T)
        gain = lambda lam: np.max(np.abs(np.linalg.eigvals(cfg["sim.dt"] * Lam_inv @ np.diag(lam))))
        assert gain(cfg["controller.lam"]) < 0.5, name
        assert gain((250.0,) * 3 + (1.0,) * 3) > 1.0  # the default λ_rot would be marginal
        # Rotational admittance: Δt D_max/M ≤ 0.4 on the rotational rows.
        f_max = cfg["controller.bound_f_max"]
        for i in range(3, 6):
            D_max = max(cfg["admittance.f_n"][i] / cfg["admittance.xdot_min"][i],
                        f_max / cfg["admittance.xdot_max"][i])
            assert cfg["sim.dt"] * D_max / cfg["admittance.M"][i] <= 0.4


# --------------------------------------------------------------------------- closed loop (slow)

SHORT_TIMES = [0.0, 0.1, 0.2, 0.3, 0.5, 0.6, 0.8, 0.9]  # paper-push compressed into 1 s
HORIZON = 1.0
RECORD = 5
# Stiff null-space centering for the planar-posture comparison, N·m/rad and N·m·s/rad.
STIFF_KP, STIFF_KD = 100.0, 5.0


def _admittance_response(f, cfg, dt):
    """Per-axis admittance velocity M ẍ_c + D(ẋ_c) ẋ_c = f (eq. 1–5, leading), explicit like
    the loop; f (steps, n) in N | N·m. Returns (steps, n) m/s | rad/s."""
    M = np.asarray(cfg["admittance.M"])
    args = [np.asarray(cfg[k]) for k in ("admittance.f_n", "admittance.xdot_max",
                                           "admittance.xdot_min")]
    v = np.zeros(M.shape)
    out = np.zeros(f.shape)
    for k in range(f.shape[0]):
        out[k] = v
        D = np.asarray(adm.variable_damping(v, f[k], *args))
        v = v + dt * (f[k] - D * v) / M
    return out


@pytest.fixture(scope="module")
def spatial_runs():
    """One vmapped 7-DoF rollout of two instances (exact model, no noise, proposed surface,
    variable layer, 1 s): [0] the 3-D push from the leading posture; [1] the planar posture with
    stiff null-space centering and the push on x only. Plus gen3_planar3 with the same push."""
    over = {"sim.duration": HORIZON, "plant.mass_error_scale": 0.0,
            "force.params": {"times": SHORT_TIMES}}
    cfg3d = config.load("gen3-spatial-leading", overrides=over)
    q_planar = MODEL_SPECS["gen3_planar3"].q0
    cfg_pl7 = config.load("gen3-spatial-leading", overrides={
        **over, "sim.q0": sps.planar_posture(q_planar), "force.profile": "paper-push",
        "controller.posture_kp": STIFF_KP, "controller.posture_kd": STIFF_KD})
    setup, p_a, i_a = assemble.from_config(cfg3d, record_every=RECORD)
    _, p_b, i_b = assemble.from_config(cfg_pl7, record_every=RECORD)
    stack = lambda a, b: jax.tree.map(lambda x, y: jnp.stack([x, y]), a, b)
    params, insts = stack(p_a, p_b), stack(i_a, i_b)
    metrics, traj = rollout.rollout(setup, params, insts, rollout.all_batched(params),
                                    rollout.all_batched(insts))
    metrics = {k: np.asarray(v) for k, v in metrics.items()}
    traj = {k: np.asarray(v) for k, v in traj.items()}
    # The same push and admittance on the planar model (translational x, y and the yaw row).
    pl_over = {**{k: v for k, v in sps.SPATIAL_COMMON.items() if k != "sim.model"},
               **over, "sim.model": "gen3_planar3", "force.profile": "paper-push",
               "sim.q0": list(q_planar)}
    cfg3 = config.load(None, overrides=pl_over)
    s3, p3, i3 = assemble.from_config(cfg3, record_every=RECORD)
    m3, t3 = rollout.rollout(s3, p3, i3)
    planar = ({k: float(v) if np.ndim(v) == 0 else np.asarray(v) for k, v in m3.items()}, {k: np.asarray(v) for k, v in t3.items()})
    return cfg3d, metrics, traj, planar


# Exact model, no noise: ẍ = ẍ_s each step, so ẋ follows ẋ_c up to the one-step lags of the
# sampled loop, O(Δt max|ẍ|) ≈ 1e-3 · 0.7 m/s², and float32 rounding of Λ (cond ≈ 5e3).
TOL_VEL_RMSE = 1e-3  # m/s
TOL_VEL_ADMITTANCE = 2e-3  # m/s, against the independently integrated admittance
# No human torque, and e is driven only by float32 rounding and the in-step change of J̇q̇:
TOL_ORIENTATION = 2e-3  # rad
# 7-DoF vs 3-DoF in the planar posture: both impose the same admittance (Λ ≠ H_w does not enter
# with the exact model), so they differ by the float32 rounding of two very differently
# conditioned inversions (Λ⁻¹ of the 6-D task vs J⁻¹ of the square arm) and by the null-space
# motion the 1-D self-motion leaves in z/rx/ry through the sampled loop: 2 % of ẋ_max.
TOL_PLANAR_VEL = 2e-3  # m/s
TOL_PLANAR_POS = 1e-3  # m


@pytest.mark.slow
def test_6d_velocity_tracks_admittance(spatial_runs):
    cfg, metrics, traj, _ = spatial_runs
    assert not metrics["diverged"].any()
    assert metrics["vel_rmse"][0] < TOL_VEL_RMSE
    xdot, t, f = traj["xdot"][0], traj["t"][0], traj["f_h"][0]
    # Independent admittance response to the applied wrench, at the loop's 1 kHz.
    dt = cfg["sim.dt"]
    prof = profiles.make_profile("paper-push-3d", 6, times=SHORT_TIMES)
    ts = np.arange(int(round(HORIZON / dt))) * dt
    f_dense = np.asarray(jax.vmap(lambda s: forces.evaluate(prof, s))(jnp.asarray(ts)))
    np.testing.assert_allclose(f, f_dense[::RECORD][: len(t)], atol=1e-5)
    v_adm = _admittance_response(f_dense, cfg, dt)[::RECORD][: len(t)]
    assert np.max(np.abs(v_adm[:, 0])) > 0.05  # the push reaches the power envelope on x
    np.testing.assert_allclose(xdot, v_adm, rtol=0, atol=TOL_VEL_ADMITTANCE)


@pytest.mark.slow
def test_orientation_held_while_pushed_in_translation(spatial_runs):
    _, _, traj, _ = spatial_runs
    x = traj["x"][0]
    assert np.max(np.abs(x[:, :3] - x[0, :3])) > 0.02  # the handle did move
    assert np.max(np.abs(x[:, 3:])) < TOL_ORIENTATION


@pytest.mark.slow
def test_planar_posture_matches_planar_model(spatial_runs):
    _, metrics, traj, (m3, t3) = spatial_runs
    assert not metrics["diverged"][1] and not m3["diverged"]
    x7, v7, x3, v3 = traj["x"][1], traj["xdot"][1], t3["x"], t3["xdot"]
    assert np.max(np.abs(v3[:, 0])) > 0.05
    np.testing.assert_allclose(v7[:, :2], v3[:, :2], rtol=0, atol=TOL_PLANAR_VEL)
    np.testing.assert_allclose(x7[:, :2], x3[:, :2], rtol=0, atol=TOL_PLANAR_POS)
    np.testing.assert_allclose(v7[:, 5], v3[:, 2], rtol=0, atol=TOL_PLANAR_VEL)  # yaw rate
    # Out of plane the 7-DoF arm stays put (z, rx, ry) and near the planar posture.
    assert np.max(np.abs(x7[:, 2] - x7[0, 2])) < TOL_PLANAR_POS
    assert np.max(np.abs(x7[:, 3:5])) < TOL_ORIENTATION
    q7 = traj["q"][1]
    assert np.max(np.abs(q7[:, [1, 2, 4, 6]] - q7[0, [1, 2, 4, 6]])) < 0.05
