"""The types of the closed loop, kept apart as STYLE §1 asks.

* :class:`Setup` — static choices that select code at trace time (model, mode, surface, gain
  law, bound, switching law, filter, dt, horizon). Hashable; one compiled program per Setup.
* :class:`Params` — the numbers a study sweeps or tunes (admittance, gains, δ bounds, filter
  cut-offs). Differentiable; may vary per instance.
* :class:`Instance` — what a Monte-Carlo draw varies that is not a gain (true and believed link
  masses, force profile, sensor noise, initial posture, reference, PRNG key).
* :class:`SimState` — what changes every step (plant state, admittance and surface integrators,
  filter states, running metrics).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax

from vacjax.control import filters
from vacjax.sim import environment, forces, human


def pytree_dataclass(cls):
    """Frozen dataclass registered as a pytree (all fields are data)."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = [f.name for f in dataclasses.fields(cls)]
    jax.tree_util.register_dataclass(cls, data_fields=fields, meta_fields=[])
    cls.replace = lambda self, **kw: dataclasses.replace(self, **kw)
    return cls


@dataclasses.dataclass(frozen=True)
class Fidelity:
    """Static choices of the sensor, actuator and friction models (``sensor.*``,
    ``actuator.*``, ``plant.friction_*``). The defaults select today's idealised path and skip
    every new stage at trace time; the numbers (delays, rates, bandwidths, friction) are traced
    per instance in :class:`FidelityDraw`, so one program serves every value below the static
    maxima that size the delay lines."""

    accel: str = "delayed"  # delayed | exact (eq. 52's loop solved within the step)
    accel_buffer: int = 0  # length of the accelerometer delay line (0: one step late, no line)
    accel_lag: bool = False  # the accelerometer's own first-order low-pass
    ft: bool = False  # F/T sample-and-hold and delay
    ft_buffer: int = 0  # length of the F/T delay line of a state-dependent wrench (the human)
    actuator_buffer: int = 0  # length of the torque delay line (0: no delay line)
    actuator_lag: bool = False  # first-order torque lag
    friction: bool = False  # joint friction unknown to the controller


@dataclasses.dataclass(frozen=True)
class Setup:
    """Static configuration: every field selects code or fixes a shape."""

    model: str = "gen3_planar3"
    mode: str = "leading"  # leading | following
    surface: str = "proposed"
    gain: str = "reachability"
    bound: str = "corrected"
    switching: str = "variable"
    afc: bool = False
    filter: str = "lowpass_psmf"
    dt: float = 1e-3
    n_steps: int = 8000
    record_every: int = 0  # 0: no trajectory
    transient_steps: int = 100
    hf_cutoff: float = 50.0
    vel_runaway: float = 5.0
    qdot_runaway: float = 50.0
    noisy: bool = False  # draw sensor noise (skipped entirely when False)
    kinematics: str = "auto"  # auto | mjx | chain (plant.kinematics)
    law: str = "smc"  # smc | admittance-ct | super-twisting (controller.law)
    inner: str = "computed-torque"  # admittance-ct inner loop: computed-torque | ideal
    admittance: str = "variable"  # variable | fixed (admittance.law)
    ft_filter: bool = False  # exponential smoothing of the F/T reading (α < 1)
    st_adaptive: bool = False  # super-twisting L(t) from the reachability gain
    model_spec: Any = None  # a user's arm: its plant.models.ModelSpec (None: shipped, by name)

    human: bool = False  # force.profile = "human": the arm-impedance human (sim/human.py)
    wall: bool = False  # env.wall: contact with a surface (sim/environment.py)
    osc_cutoff: float = 3.0  # Hz, cut-off of the coupled-oscillation index (metrics.osc_cutoff)
    osc_window: float = 0.25  # s, its averaging window (metrics.osc_window)
    target_tol: float = 0.01  # m, tolerance of time_to_target (metrics.target_tol)

    bound_coupling: str = "axis"  # axis | rows (controller.bound_coupling)
    antiwindup: str = "none"  # none | conditional | back-calculation (controller.antiwindup)
    fidelity: Fidelity = Fidelity()


# A pytree with no leaves (the Setup itself is the static aux data; it is frozen and hashable), so
# jax.jit / vmap / grad take it as an ordinary argument of run, init and step.
jax.tree_util.register_static(Setup)


@pytree_dataclass
class Params:
    """Tunable numbers. Per-axis fields are (n,) in each axis' own units (SPEC §2)."""

    M: jax.Array  # desired inertia, kg | kg·m²
    f_n: jax.Array  # nominal force, N | N·m
    xdot_max: jax.Array  # power-envelope speed, m/s | rad/s
    xdot_min: jax.Array  # low-speed threshold
    K_c: jax.Array  # base stiffness (following)
    gamma: jax.Array  # stiffness growth with |f_h|
    mu: jax.Array  # passivity margin (scalar)
    eps: jax.Array  # ε of the passivity limit (scalar)
    K: jax.Array  # constant sliding gain
    phi: jax.Array  # constant boundary layer
    lam: jax.Array  # variable-layer slope λ = K/φ, N·s/m (its number is also the bandwidth, 1/s)
    Lambda: jax.Array  # conventional-surface slope
    Q: jax.Array  # acceleration-error gain
    filter_fc: jax.Array  # low-pass cut-off, Hz (scalar)
    psmf_R: jax.Array  # PSMF acceleration bound (scalar)
    delta_H: jax.Array
    delta_S: jax.Array
    delta_G: jax.Array
    delta: jax.Array
    eta: jax.Array
    delta_scale: jax.Array  # scalar
    bound_f_max: jax.Array  # scalar, N
    posture_kp: jax.Array  # scalar
    posture_kd: jax.Array  # scalar
    dls_threshold: jax.Array  # scalar
    dls_damping: jax.Array  # scalar
    torque_limit: jax.Array  # (nv,) N·m (0 disables saturation)
    kv: jax.Array  # admittance-ct velocity gain, 1/s
    kp: jax.Array  # admittance-ct position gain, 1/s²
    D_fixed: jax.Array  # fixed admittance damping, N·s/m | N·m·s/rad
    K_fixed: jax.Array  # fixed admittance stiffness, N/m | N·m/rad
    ft_alpha: jax.Array  # F/T smoothing coefficient α ∈ (0, 1] (scalar)
    st_L: jax.Array  # super-twisting bound on |dρ/dt|, m/s³ | rad/s³
    st_k1: jax.Array  # k₁ = st_k1 √L (scalar)
    st_k2: jax.Array  # k₂ = st_k2 L (scalar)
    delta_H_rows: Any = None  # (n, n) bound on |ΔH_w,ij| of the rows bound (None: axis bound)
    friction_bound: Any = None  # (nv,) N·m joint friction the controller is told (None: unknown)
    antiwindup_time: Any = None  # s, T_t of back-calculation anti-windup (scalar; None: unused)
    # codes of the law options (vacjax.control.options.NAMES: mode, surface, gain, bound,
    # switching, afc, filter), read only where the Setup traces an option; None: all static
    law_options: Any = None


@pytree_dataclass
class Instance:
    """One Monte-Carlo draw."""

    true_scale: jax.Array  # (n_links,) true link mass / compiled mass
    model_scale: jax.Array  # (n_links,) believed link mass / compiled mass
    profile: forces.ForceProfile
    force_scale: jax.Array  # scalar
    ft_noise_std: jax.Array  # (n,)
    ft_bias: jax.Array  # (n,)
    acc_noise_std: jax.Array  # (n,)
    q0: jax.Array  # (nv,) rad
    ref_amplitude: jax.Array  # (n,)
    ref_freq: jax.Array  # (n,) Hz
    ref_phase: jax.Array  # (n,) rad
    key: jax.Array  # PRNG key data (uint32[2])
    human: human.HumanArm | None = None  # the human's arm and intention (force.profile = "human")
    wall: environment.Wall | None = None  # the contact surface (env.wall)
    fidelity: Any = None  # FidelityDraw: this instance's sensor, actuator and friction numbers


@pytree_dataclass
class FidelityDraw:
    """Per-instance numbers of the sensor, actuator and friction models (traced)."""

    accel_delay: jax.Array  # int32, steps (≥ 1) the accelerometer reading is old
    accel_bandwidth: jax.Array  # Hz, the accelerometer's low-pass (0: ideal)
    ft_period: jax.Array  # int32, steps between F/T samples (1: every step)
    ft_delay: jax.Array  # int32, steps of F/T latency
    actuator_delay: jax.Array  # int32, steps of torque latency
    actuator_bandwidth: jax.Array  # Hz, first-order torque lag (0: none)
    friction_viscous: jax.Array  # (nv,) N·m·s/rad
    friction_coulomb: jax.Array  # (nv,) N·m
    friction_velocity: jax.Array  # rad/s, regularisation velocity of the smooth Coulomb term


class SimState(NamedTuple):
    """What the closed loop carries from step to step (metrics accumulate apart, in
    :class:`vacjax.sim.metrics.Accumulator`)."""

    qpos: jax.Array  # (nv,) rad
    qvel: jax.Array  # (nv,) rad/s
    qacc: jax.Array  # (nv,) last step's joint acceleration (for the accelerometer)
    x0: jax.Array  # (n,) task position at t = 0 (reference offset)
    x_c: jax.Array  # (n,) admittance command
    xdot_c: jax.Array
    K_d: jax.Array  # (n,) current stiffness
    xdot_s: jax.Array  # (n,) ∫ ẍ_s dt (proposed surface)
    phi: jax.Array  # (n,) variable boundary layer φ(t)
    filt_meas: filters.AccelFilterState
    filt_s: filters.AccelFilterState
    diverged: jax.Array  # bool
    k: jax.Array  # step index
    R0: Any = None  # (3, 3) handle orientation at t = 0: reference of the spatial arm's rotational rows
    st_v: Any = None  # (n,) super-twisting integral state v, m/s² (None for the other laws)
    f_filt: Any = None  # (n,) smoothed F/T reading, N, N·m (None without the F/T filter)
    fidelity: Any = None  # FidelityState of the sensor and actuator models (None when all ideal)


class Record(NamedTuple):
    """The signals of one step, named as in :class:`SimState` (a trajectory stacks them over
    time). Task-space entries are (n,) in each axis' units (m, rad; N, N·m); joint ones (nv,)."""

    t: jax.Array  # s
    q: jax.Array  # joint angles
    x: jax.Array  # handle task position
    xdot: jax.Array
    x_c: jax.Array  # admittance command (this step's, before the update)
    xdot_c: jax.Array
    xdot_s: jax.Array  # ∫ ẍ_s dt
    x_r: jax.Array  # reference (human-following; 0 in leading)
    xdot_r: jax.Array
    sigma: jax.Array  # sliding variable
    u: jax.Array  # task-space control force
    tau: jax.Array  # applied joint torque (saturated)
    tau_cmd: jax.Array  # commanded joint torque
    f_h: jax.Array  # true human wrench
    f_meas: jax.Array  # F/T reading
    K: jax.Array  # sliding gain in use
    K0: jax.Array  # gain of eq. 31 before the layer filter
    phi: jax.Array  # boundary layer
    D: jax.Array  # admittance damping
    K_d: jax.Array  # admittance stiffness
    xdd: jax.Array  # true handle acceleration produced by this step
    xdd_meas: jax.Array  # accelerometer reading
    xdd_meas_f: jax.Array  # filtered reading
    xdd_s: jax.Array  # equivalent acceleration (eq. 25)
    xdd_s_f: jax.Array  # filtered ẍ_s
    manipulability: jax.Array  # √det(J Jᵀ)
    diverged: jax.Array  # bool
    x_int: jax.Array | None = None  # human's intended handle position (human profile only)
    f_env: jax.Array | None = None  # contact wrench of the surface on the handle (env.wall only)
