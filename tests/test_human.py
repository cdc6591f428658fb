"""The arm-impedance human and the surface in the loop, against the coupled linear model, energy,
force balance and the oscillation index; batching, gradients and bad input.

One compiled program (constant gain K = 0, i.e. no switching; the exact model; one axis pushed)
serves the linear-model tests: every case differs only in traced numbers."""

from __future__ import annotations

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import PINNED_COMPILER
from vacjax.setup import assemble, randomize
from vacjax.setup import config as config_lib
from vacjax.errors import ConfigError
from vacjax.sim import human, interaction, metrics, rollout

POLE_RTOL = 0.05  # 5 %: the sampled loop (1 kHz vs ≤ 7 Hz) shifts poles by ~ωΔt
ENERGY_RTOL = 0.01  # of the initial energy: O(Δt) integration and the one-sample F/T inertia
PENETRATION_TOL = 2e-5  # m: the damper's D_env ṗ at the end (ṗ ≲ 1e-4 m/s) and float32
FORCE_RTOL = 0.01  # steady contact force vs the pressing force (residual motion, rounding)
# vmapped vs single float32 programs fuse differently (seen: 4e-5 on ∫ f·ẋ; 1.2e-4 under jaxlib 0.12)
VMAP_RTOL = 1e-4 if PINNED_COMPILER else 1e-3

# The linear single-axis case: exact model, K = 0 (no switching), D = f_n / ẋ_min constant while
# |ẋ| < ẋ_min and |f ẋ| < f_n ẋ_max, i.e. a perfectly tracked admittance M_d, D.
LINEAR = {
    "sim.model": "gen3_planar3",
    "sim.duration": 4.0,
    "sim.record_every": 1,
    "plant.true_masses": [3.70, 1.61, 1.75],
    "plant.model_masses": [3.70, 1.61, 1.75],
    "controller.surface": "proposed",
    "controller.gain": "constant",
    "controller.K": 0.0,
    "controller.switching": "saturation",
    "admittance.f_n": 5.0,
    "admittance.xdot_max": 1.0,
    "admittance.xdot_min": 0.5,  # D = 10 N·s/m
    "admittance.M": 10.0,
    "force.profile": "human",
    "human.target": [0.02, 0.0, 0.0],  # a step of the intention: x_int constant after 1 ms
    "human.start": 0.0,
    "human.duration": 1e-3,
    "human.K": 300.0,
    "human.K_final": 300.0,
    "human.D": 5.0,
    "human.M": 2.0,
}


def _run(over: dict, record=True):
    cfg = config_lib.resolve({**LINEAR, **over})
    setup, params, inst = assemble.from_config(cfg, record_every=1 if record else 0)
    metrics, traj = rollout.rollout(setup, params, inst)
    metrics = {k: float(v) if np.ndim(v) == 0 else np.asarray(v) for k, v in metrics.items()}
    traj = None if traj is None else {k: np.asarray(v) for k, v in traj.items()}
    return cfg, metrics, traj


def _D(cfg):
    return cfg["admittance.f_n"][0] / cfg["admittance.xdot_min"][0]


def _fit_poles(t, e):
    """(ω_d, decay rate) of a decaying oscillation e(t): zero crossings for the period, the
    ratio of successive extrema of |e| (half a period apart) for the decay."""
    s = np.sign(e)
    idx = np.flatnonzero(s[1:] != s[:-1])
    tz = t[idx] - e[idx] * (t[idx + 1] - t[idx]) / (e[idx + 1] - e[idx])
    half = np.diff(tz)
    peaks = np.array([np.max(np.abs(e[a:b])) for a, b in zip(idx[:-1], idx[1:])])
    decay = -np.mean(np.diff(np.log(peaks[:4]))) / np.mean(half[:4])
    return np.pi / np.mean(half[:4]), decay


@pytest.fixture(scope="module")
def step_response():
    return _run({})


def test_coupled_poles_match_linear_model(step_response):
    cfg, m, traj = step_response
    assert m["diverged"] == 0
    poles = human.linear_poles(cfg["admittance.M"][0], _D(cfg), 2.0, 5.0, 300.0)
    p = poles[np.argmax(poles.imag)]
    assert abs(p.real) < 0.5 * p.imag, "case chosen to be underdamped"
    x = traj["x"][:, 0]
    e = x - traj["x_int"][-1, 0]
    assert np.max(np.abs(traj["xdot"][:, 0])) < cfg["admittance.xdot_min"][0], "D stayed constant"
    w_d, decay = _fit_poles(traj["t"][5:], e[5:])
    np.testing.assert_allclose(w_d, p.imag, rtol=POLE_RTOL)
    np.testing.assert_allclose(decay, -p.real, rtol=POLE_RTOL)


def test_energy_does_not_grow_with_passive_human(step_response):
    """Zero intention after the step, passive arm: E = ½(M_d + M_h)ẋ² + ½K_h(x − x_int)² of the
    coupled system is non-increasing (the admittance and the arm both dissipate)."""
    cfg, m, traj = step_response
    xdot = traj["xdot"][:, :2]
    e = traj["x"][:, :2] - traj["x_int"][:, :2]
    E = 0.5 * (10.0 + 2.0) * np.sum(xdot**2, 1) + 0.5 * 300.0 * np.sum(e**2, 1)
    E = E[2:]  # after the intention's 1-ms step
    running_min = np.minimum.accumulate(E)
    assert np.max(E - running_min) <= ENERGY_RTOL * E[0]
    assert E[-1] < 0.05 * E[0]


@pytest.fixture(scope="module")
def reach_pair():
    """A relaxed arm on the default admittance and a stiff arm on a light one, chosen from the
    linear model: relaxed — damped frequency well below the index's cut-off; stiff — ζ < 0.1
    above it. Both get the same sudden 2-cm correction of the intention (broadband, so it
    excites whatever mode the coupled system has); the index is read after 1 s, once the
    correction's own high-frequency edge has left its 0.25-s window."""
    common = {"sim.duration": 2.5, "metrics.transient": 1.0, "human.M": 1.5}
    relaxed = {**common, "human.K": 300.0, "human.K_final": 300.0, "admittance.M": 10.0}
    stiff = {**common, "human.K": 5000.0, "human.K_final": 5000.0, "admittance.M": 1.0}
    return [(o, *_run(o, record=False)[:2]) for o in (relaxed, stiff)]


def test_oscillation_index_relaxed_vs_stiff(reach_pair):
    (o_r, cfg_r, m_r), (o_s, cfg_s, m_s) = reach_pair
    f_c = cfg_r["metrics.osc_cutoff"]
    pr = human.linear_poles(o_r["admittance.M"], _D(cfg_r), 1.5, 5.0, o_r["human.K"])
    ps = human.linear_poles(o_s["admittance.M"], _D(cfg_s), 1.5, 5.0, o_s["human.K"])
    pr, ps = pr[np.argmax(pr.imag)], ps[np.argmax(ps.imag)]
    assert pr.imag / (2 * np.pi) < f_c / 2
    assert ps.imag / (2 * np.pi) > f_c and -ps.real / abs(ps) < 0.1
    assert m_r["diverged"] == 0 and m_s["diverged"] == 0
    assert m_r["coupled_oscillation"] < 0.05
    assert m_s["coupled_oscillation"] > interaction.OSC_THRESHOLD


def test_oscillation_index_of_a_sinusoid_is_its_power_fraction():
    """A constant plus a sinusoid above the cut-off: I → (A²/2)·|H|² / (c² + A²/2 + f_0²)."""
    dt, fc, f = 1e-3, 3.0, 12.0
    t = np.arange(0, 4.0, dt)
    c, A = 3.0, 2.0
    sig = np.stack([c + A * np.sin(2 * np.pi * f * t), np.zeros_like(t)], 1).astype(np.float32)
    hp = metrics.highpass_coefficients(fc, dt)
    idx = interaction.index_series(sig, dt, 0.25, hp)
    H2 = (f / fc) ** 4 / (1 + (f / fc) ** 4)  # Butterworth |H|²
    expected = 0.5 * A**2 * H2 / (c**2 + 0.5 * A**2 + interaction.FORCE_FLOOR**2)
    np.testing.assert_allclose(np.mean(idx[-1000:]), expected, rtol=0.03)
    const = interaction.index_series(np.full((2000, 2), 5.0, np.float32), dt, 0.25, hp)
    assert np.max(np.abs(const)) < 1e-6  # a constant reading never rings


@pytest.fixture(scope="module")
def wall_run():
    from vacjax import simulate

    cfg = config_lib.load("human-wall", (), {"sim.duration": 4.0})
    metrics, traj, _ = simulate.simulate(cfg, 1)
    return cfg, metrics, traj


def test_wall_penetration_and_steady_contact_force(wall_run):
    cfg, m, traj = wall_run
    assert m["diverged"] == 0 and m["contact_force_peak"] > 0
    n = np.zeros(3)
    n[:2] = np.asarray(cfg["env.normal"]) / np.linalg.norm(cfg["env.normal"])
    p = float(n @ (traj["x"][-1] - traj["x"][0])) - cfg["env.offset"]
    # the handle presses with the human's wrench and the robot's task force (horizontal arm at
    # rest: no gravity or velocity terms; no torque saturation here)
    assert np.all(np.abs(traj["tau"][-1] - traj["tau_cmd"][-1]) < 1e-6)
    f_press = float(n @ (traj["f_h"][-1] + traj["u"][-1]))
    f_env = float(np.linalg.norm(traj["f_env"][-1]))
    assert f_press > 1.0
    np.testing.assert_allclose(f_env, f_press, rtol=FORCE_RTOL)
    assert 0 < p <= f_press / cfg["env.K"] + PENETRATION_TOL
    # and the F/T reading carries the hand only, not the surface
    np.testing.assert_allclose(traj["f_meas"][-1], traj["f_h"][-1], atol=0.05 * abs(f_press))


def test_new_keys_batch_under_vmap():
    cfg = config_lib.resolve({**LINEAR, "sim.duration": 0.5, "env.wall": True,
                              "env.normal": [1.0, 0.0], "env.offset": 0.01})
    dist = {"human_K": [200.0, 3000.0], "human_D": [5.0, 30.0], "human_M": [0.5, 3.0],
            "human_duration": [0.2, 0.4], "human_target_jitter": 0.3, "env_K": [1e3, 1e5],
            "env_D": [10.0, 100.0]}
    keys = randomize.cell_keys(3, 0, np.arange(3))
    inst = randomize.draw_batch(cfg, dist, keys)
    assert len(set(np.asarray(inst.human.K[:, 0]).tolist())) == 3
    setup = assemble.setup_from_config(cfg, record_every=0)
    params = assemble.params_from_config(cfg)
    batched, _ = rollout.rollout(setup, params, inst, None, rollout.all_batched(inst))
    for i in range(3):
        one = jax.tree.map(lambda a: a[i], inst)
        single, _ = rollout.rollout(setup, params, one)
        for k in interaction.METRIC_NAMES:
            np.testing.assert_allclose(batched[k][i], single[k], rtol=VMAP_RTOL, atol=1e-6,
                                       err_msg=k)
    assert np.all(np.asarray(batched["contact_force_peak"]) > 0)


@pytest.mark.slow
def test_target_error_gradient_wrt_admittance_mass():
    cfg = config_lib.resolve({**LINEAR, "sim.duration": 0.6, "human.target": [0.05, 0, 0],
                              "human.duration": 0.3})
    setup, params, inst = assemble.from_config(cfg, record_every=0)
    setup = dataclasses.replace(setup, record_every=0)

    def loss(M):
        m, _, _ = rollout.run(setup, params.replace(M=M), inst)
        return m["target_error"]

    M = params.M
    g = jax.jit(jax.grad(loss))(M)
    assert np.all(np.isfinite(np.asarray(g)))
    h = 0.5
    fd = (float(loss(M.at[0].add(h))) - float(loss(M.at[0].add(-h)))) / (2 * h)
    np.testing.assert_allclose(float(g[0]), fd, rtol=0.1, atol=1e-5)


@pytest.mark.parametrize("over, needle", [
    ({"human.K": -1.0}, "human.K"),
    ({"human.D": [1.0, -2.0, 0.0]}, "human.D[1]"),
    ({"human.M": -0.1}, "human.M"),
    ({"human.duration": 0.0}, "human.duration"),
    ({"human.target": [0.1, 0.0]}, "human.target"),
    ({"env.wall": True, "env.normal": [0.0, 0.0]}, "env.normal"),
    ({"env.wall": True, "env.normal": [1.0, 0.0, 0.0]}, "env.normal"),
    ({"env.K": -5.0}, "env.K"),
    ({"sim.mode": "following"}, "sim.mode"),
    ({"force.scale": 2.0}, "force.scale"),
    ({"sensor.accel": "exact"}, "sensor.accel"),
])
def test_bad_input_names_the_key(over, needle):
    with pytest.raises(ConfigError) as e:
        config_lib.resolve({**LINEAR, **over})
    assert needle in str(e.value)


def test_bad_random_keys():
    cfg = config_lib.resolve(LINEAR)
    with pytest.raises(ConfigError, match="random.human_K"):
        randomize.validate({"human_K": [0.0, 10.0]}, cfg)
    with pytest.raises(ConfigError, match="random.force"):
        randomize.validate({"force": "perturb"}, cfg)
    plain = config_lib.resolve({k: v for k, v in LINEAR.items() if not k.startswith("human")
                                and k != "force.profile"})
    with pytest.raises(ConfigError, match="random.human_M"):
        randomize.validate({"human_M": [1.0, 2.0]}, plain)


def test_minimum_jerk_and_ramp():
    arm = human.HumanArm(target=jnp.array([0.3, 0.0, 0.0]), start=jnp.array(0.5),
                         duration=jnp.array(2.0), K=jnp.array([300.0, 300, 0]),
                         K_final=jnp.array([3000.0, 3000, 0]), stiffen_start=jnp.array(1.0),
                         stiffen_time=jnp.array(1.0), D=jnp.array([20.0, 20, 0]),
                         M=jnp.array([1.5, 1.5, 0]))
    x0 = jnp.zeros(3)
    for t, s in ((0.0, 0.0), (1.5, 0.5), (2.5, 1.0), (9.0, 1.0)):
        np.testing.assert_allclose(human.intention(arm, t, x0)[0][0], 0.3 * s, atol=1e-6)
    # ẋ_int is the derivative of x_int (central difference)
    h = 1e-3
    fd = (human.intention(arm, 1.2 + h, x0)[0] - human.intention(arm, 1.2 - h, x0)[0]) / (2 * h)
    np.testing.assert_allclose(human.intention(arm, 1.2, x0)[1], fd, rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(float(np.max(1.875 * 0.3 / 2.0)), float(
        human.intention(arm, 1.5, x0)[1][0]), rtol=1e-6)  # peak speed 15/8 Δ/T
    K, D = human.impedance(arm, 2.5)
    np.testing.assert_allclose(K[:2], 3000.0)
    np.testing.assert_allclose(D[:2], 20.0 * np.sqrt(10.0), rtol=1e-6)
    np.testing.assert_allclose(human.impedance(arm, 0.5)[0][:2], 300.0)


HELD_ATOL = 2e-3  # of the wrench's peak: the sample's inertial term uses last step's q̈ with
#                   this step's Jacobian (an O(Δt) difference from the recorded ẍ; largest where
#                   the Coulomb friction turns); a sample one step off would be ~5e-3 away


@pytest.fixture(scope="module")
def sensed_run():
    """The human with the FT 300's sampling (100 Hz, held, 8 ms late), a 3-ms torque latency
    and joint friction unknown to the controller: the sensor, actuator and friction stages
    inside the coupled hand/plant step."""
    return _run({"sensor.ft_rate_hz": 100.0, "sensor.ft_delay": 0.008, "actuator.delay": 0.003,
                 "plant.friction_viscous": [0.5, 0.5, 0.5],
                 "plant.friction_coulomb": [0.2, 0.2, 0.2]})


def test_ft_samples_of_the_human_are_held_and_late(sensed_run):
    cfg, m, traj = sensed_run
    assert m["diverged"] == 0
    f_meas, f_h, xdd = traj["f_meas"][:, 0], traj["f_h"][:, 0], traj["xdd"][:, 0]
    k = np.arange(20, len(f_meas))
    j = ((k - 8) // 10) * 10  # the sample each step reads
    changes = np.flatnonzero(np.diff(f_meas[20:]) != 0) + 21
    assert np.all((changes - 8) % 10 == 0), "the reading changes only when a new sample arrives"
    # the sample of step j: spring and damper of step j, inertia of the step before it
    sampled = f_h[j] + 2.0 * (xdd[j] - xdd[j - 1])
    np.testing.assert_allclose(f_meas[k], sampled, atol=HELD_ATOL * np.max(np.abs(f_h)))


def test_torque_latency_with_the_human(sensed_run):
    _, _, traj = sensed_run
    np.testing.assert_array_equal(traj["tau"][3:], traj["tau_cmd"][:-3])


def test_coupled_solve_takes_the_friction_step():
    """With the friction folded in (plant.friction.implicit_dynamics) the coupled hand/contact
    solve is the friction step of the arm alone when there is no hand, and with a hand it solves
    (H + Δt D) q̈ + b − τ_f(q̇) = τ + Jᵀ(f_passive − M_h ẍ + f_env) (float64 NumPy residual)."""
    from vacjax.plant import dynamics as plant_lib
    from vacjax.plant import friction

    rng = np.random.default_rng(3)
    nv, n, dt = 3, 3, 1e-3
    A = rng.normal(size=(nv, nv))
    dyn = plant_lib.JointDynamics(H=jnp.asarray(A @ A.T + nv * np.eye(nv)),
                                  bias=jnp.asarray(rng.normal(size=nv)))
    J, Jdq = jnp.asarray(rng.normal(size=(n, nv))), jnp.asarray(rng.normal(size=n))
    tau, f_env, qvel = (jnp.asarray(rng.normal(size=s)) for s in (nv, n, nv))
    fd = types.SimpleNamespace(friction_viscous=jnp.full(nv, 0.5),
                               friction_coulomb=jnp.full(nv, 0.2), friction_velocity=0.01)
    dyn_f = friction.implicit_dynamics(dyn, qvel, fd, dt)
    qacc, _, _ = human.coupled_acceleration(dyn_f, J, Jdq, tau, None, f_env)
    np.testing.assert_allclose(qacc, friction.forward_dynamics(dyn, tau + J.T @ f_env, qvel, fd,
                                                               dt), rtol=1e-5)
    hand = human.Hand(x_int=None, xdot_int=None, f_passive=jnp.asarray(rng.normal(size=n)),
                      M=jnp.asarray([2.0, 1.5, 0.0]))
    qacc, xdd, f_h = human.coupled_acceleration(dyn_f, J, Jdq, tau, hand, f_env)
    H, b, Jn = np.asarray(dyn.H, float), np.asarray(dyn.bias, float), np.asarray(J, float)
    v = np.asarray(qvel, float)
    D = 0.5 + 0.2 / 0.01 * (1 - np.tanh(v / 0.01) ** 2)
    tau_f = -(0.5 * v + 0.2 * np.tanh(v / 0.01))
    q = np.asarray(qacc, float)
    x2 = Jn @ q + np.asarray(Jdq, float)
    rhs = (np.asarray(tau, float) + Jn.T @ (np.asarray(hand.f_passive, float)
                                            - np.asarray(hand.M, float) * x2
                                            + np.asarray(f_env, float)))
    np.testing.assert_allclose((H + dt * np.diag(D)) @ q + b - tau_f, rhs, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(f_h, np.asarray(hand.f_passive) - np.asarray(hand.M) * x2,
                               rtol=1e-4, atol=1e-5)
