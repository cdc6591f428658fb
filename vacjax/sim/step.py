"""One 1-kHz control step of the SMC-VAC closed loop (SPEC §3–5, eq. 30–52), as a sequence of
stages over one carried value, the way MJX's ``forward(m, d)`` is ``d = stage(m, d)`` calls:
plant terms → sense → admit → slide → feed back → control → act → integrate → guard.

:class:`Model` is what a step reads and never changes (set-up, plant, parameters, instance);
:class:`Data` is the step's values, each stage filling in its own. Every stage lives in the module
of its concept, and the sensor and actuator models inside the sensing and actuator stages; this
module only wires them. Metrics are not accumulated here: the step returns its signals
(:class:`vacjax.types.Record` and :class:`vacjax.sim.metrics.StepTerms`) and the caller folds
them into whatever accumulator it keeps (:func:`vacjax.sim.metrics.update`, or tuning's loss).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from vacjax.control import admittance, afc_loop, baseline, filters, law, options, sliding
from vacjax.plant import dynamics as plant_lib
from vacjax.plant import friction
from vacjax.plant.linalg import matmul as mm
from vacjax.sim import actuator, environment, forces, guard, human, sensing
from vacjax.sim.metrics import StepTerms
from vacjax.types import Instance, Params, Record, Setup, SimState


class Model(NamedTuple):
    """What a step reads and never changes."""

    setup: Setup
    plant: plant_lib.Plant
    params: Params
    inst: Instance


class Data(NamedTuple):
    """The values of one step, filled in stage by stage (None until a stage sets them)."""

    state: SimState  # at the start of the step
    t: jax.Array  # s
    first: jax.Array  # bool: the step at t = 0
    sensors: Any  # sensing.FidelityState of the sensor and actuator models (None when ideal)
    # plant terms: kinematics, both models' joint and task dynamics, manipulability
    kin: Any = None
    dyn_true: Any = None
    dyn_hat: Any = None
    td_true: Any = None
    td_hat: Any = None
    manipulability: Any = None
    dls_k2: Any = None  # k² of the damped least-squares inverse
    friction_bound: Any = None  # (n,) δ_F: the told joint friction bound on each task row
    # sense: the true wrench, the human's hand, the contact, the readings, the controller's F/T
    f_true: Any = None
    hand: Any = None
    touch: Any = None
    meas: Any = None
    f_meas: Any = None
    f_filt: Any = None
    # admit, slide, feed back, control
    adm: Any = None
    sl: Any = None
    fb: Any = None
    u: Any = None
    st_v: Any = None
    tau_cmd: Any = None
    tau: Any = None  # applied joint torque after the actuators (N·m)
    qacc: Any = None
    # integrate and guard
    next: Any = None  # SimState after the step
    xdd: Any = None  # true handle acceleration this step produced
    bad: Any = None


def step(setup: Setup, plant: plant_lib.Plant, params: Params, inst: Instance,
         state: SimState) -> tuple[SimState, Record, StepTerms]:
    """Advance one instance by ``setup.dt``. Returns (state, this step's record, the terms the
    metrics need beside it). A diverged instance keeps its last good state."""
    m = Model(setup, plant, params, inst)
    d = Data(state=state, t=state.k.astype(plant.dtype) * setup.dt, first=state.k == 0,
             sensors=state.fidelity)
    d = plant_terms(m, d)
    d = sense(m, d)
    d = admit(m, d)
    d = slide(m, d)
    d = feed_back(m, d)
    d = control(m, d)
    d = act(m, d)
    d = integrate(m, d)
    d = guard_step(m, d)
    return d.next, record(m, d), step_terms(m, d)


def plant_terms(m: Model, d: Data) -> Data:
    """The plant and the controller's model at the measured state (kinematics shared)."""
    params, inst, plant = m.params, m.inst, m.plant
    scales = jnp.stack([inst.true_scale, inst.model_scale]).astype(plant.dtype)
    kin, (dyn_true, dyn_hat) = plant_lib.state_terms(plant, d.state.qpos, d.state.qvel, scales,
                                                     d.state.R0)
    w = plant_lib.manipulability(kin.J)
    k2 = plant_lib.dls_damping(kin.J, params.dls_threshold, params.dls_damping, w)
    form = plant.spec.dynamics
    td_true = plant_lib.task_dynamics(form, dyn_true, kin.J, kin.Jdot_qdot, k2)
    td_hat = plant_lib.task_dynamics(form, dyn_hat, kin.J, kin.Jdot_qdot, k2)
    return d._replace(kin=kin, dyn_true=dyn_true, dyn_hat=dyn_hat, td_true=td_true,
                      td_hat=td_hat, manipulability=w, dls_k2=k2)


def sense(m: Model, d: Data) -> Data:
    """The wrist F/T (f_h + bias + noise, sampled and held by its model), the accelerometer
    (an earlier step's ẍ + noise, through its model), the human's hand and the surface."""
    setup, inst, state, dtype = m.setup, m.inst, d.state, m.plant.dtype
    f_true = None if setup.human else forces.human_wrench(inst, d.t, dtype)
    xdd_prev, sensors = sensing.accelerometer(setup.fidelity, inst.fidelity, d.sensors, state.k,
                                              _last_acceleration(d), setup.dt)
    hand = None
    if setup.human:  # the arm-impedance human: the F/T samples f_h before this step's torque
        hand = human.hand(inst.human, d.t, state.x0, d.kin.x, d.kin.xdot, dtype)
        f_true = human.sampled_wrench(hand, _last_acceleration(d))
    touch = (environment.contact(inst.wall, state.x0, d.kin.x, d.kin.xdot, dtype) if setup.wall
             else environment.no_contact(m.plant.n, dtype))
    meas = sensing.sense(setup.noisy, inst, state.k, f_true, xdd_prev, dtype)
    meas, sensors = sensing.hold_ft(setup, inst, sensors, state.k, f_true, meas, dtype)
    f_meas, f_filt = meas.f_meas, state.f_filt
    if setup.ft_filter:  # the controller sees the smoothed reading (ros2 filter_coefficient)
        f_filt = f_meas = baseline.ft_smooth(state.f_filt, meas.f_meas, m.params.ft_alpha, d.first)
    return d._replace(sensors=sensors, f_true=f_true, hand=hand, touch=touch, meas=meas,
                      f_meas=f_meas, f_filt=f_filt)


def admit(m: Model, d: Data) -> Data:
    """The admittance's command and reference (SPEC §3)."""
    setup, params, state = m.setup, m.params, d.state
    adm = options.choose(setup, params, "mode", lambda mode: admittance.admit(
        mode, params, m.inst, t=d.t, x0=state.x0, x=d.kin.x, xdot=d.kin.xdot, f_meas=d.f_meas,
        x_c=state.x_c, xdot_c=state.xdot_c, K_d_prev=state.K_d, dt=setup.dt,
        law=setup.admittance,
    ))
    return d._replace(adm=adm)


def slide(m: Model, d: Data) -> Data:
    """The surface, the gain and the boundary layer (SPEC §4–5); a joint friction bound the
    controller is told enters the gain through the model's torque-to-task map."""
    state = d.state
    bound = None
    if m.params.friction_bound is not None:
        T_hat = plant_lib.torque_to_task(m.plant.spec.dynamics, d.dyn_hat, d.kin.J, d.dls_k2,
                                         d.td_hat.H_w)
        bound = sliding.friction_bound_rows(T_hat, m.params.friction_bound)
    sl = sliding.slide(
        m.setup, m.params, d.adm, x=d.kin.x, xdot=d.kin.xdot, f_meas=d.f_meas, x_c=state.x_c,
        xdot_c=state.xdot_c, xdot_s=state.xdot_s, phi_state=state.phi, first=d.first,
        dt=m.setup.dt, friction=bound,
    )
    return d._replace(sl=sl, friction_bound=bound)


def feed_back(m: Model, d: Data) -> Data:
    """Acceleration feedback through the filters (eq. 52)."""
    fb = law.acceleration_feedback(
        m.setup, m.params, filt_meas=d.state.filt_meas, filt_s=d.state.filt_s, first=d.first,
        xdd_meas=d.meas.xdd_meas, xdd_s=d.sl.xdd_s, H_w_hat=d.td_hat.H_w, dt=m.setup.dt,
    )
    return d._replace(fb=fb)


def control(m: Model, d: Data) -> Data:
    """The task-space force of the law (eq. 30 / 52) and the joint torque it commands."""
    state = d.state
    u, st_v = law.task_force(
        m.setup, m.params, td_hat=d.td_hat, td_true=d.td_true, adm=d.adm, sl=d.sl, fb=d.fb,
        f_meas=d.f_meas, f_true=d.f_true, x=d.kin.x, xdot=d.kin.xdot, x_c=state.x_c,
        xdot_c=state.xdot_c, st_v=state.st_v, dt=m.setup.dt,
    )
    return _command(m, d._replace(u=u, st_v=st_v))


def act(m: Model, d: Data) -> Data:
    """The actuators (latency, lag) between the command and the plant, and the true plant's q̈
    (with the human or a surface :func:`integrate`'s coupled solve gives q̈ instead). With the
    exact accelerometer the reading is this step's own ẍ, and eq. 52's loop is closed here."""
    setup = m.setup
    before = d.sensors  # the exact loop re-runs the actuators from here with its correction
    tau, sensors = actuator.apply(setup.fidelity, m.inst.fidelity, before, d.tau, d.first,
                                  d.state.k, setup.dt)
    qacc = None if (setup.human or setup.wall) else _accelerate(m, d, tau)
    d = d._replace(tau=tau, qacc=qacc, sensors=sensors)
    if setup.fidelity.accel == "exact":
        d = _close_accel_loop(m, d, before)
    return d


def integrate(m: Model, d: Data) -> Data:
    """Hand mass and contact solved with the plant (human.py), then semi-implicit Euler of the
    plant and of the admittance and surface integrators."""
    setup, state, dt = m.setup, d.state, m.setup.dt
    kin, qacc, f_true = d.kin, d.qacc, d.f_true
    if setup.human or setup.wall:
        f_other = d.touch.f_env if setup.human else d.touch.f_env + f_true
        # the linearly implicit friction step joins the coupled solve
        dyn_c = (friction.implicit_dynamics(d.dyn_true, state.qvel, m.inst.fidelity, dt)
                 if setup.fidelity.friction else d.dyn_true)
        qacc, _, f_hand = human.coupled_acceleration(
            dyn_c, kin.J, kin.Jdot_qdot, d.tau, d.hand if setup.human else None, f_other)
        f_true = f_hand if setup.human else f_true  # the wrench the hand applied in the step
    qpos_n, qvel_n = plant_lib.euler(state.qpos, state.qvel, qacc, dt)
    xdot_c_n = state.xdot_c + dt * d.adm.xdd_c
    x_c_n = state.x_c + dt * xdot_c_n
    xdot_s_n = sliding.surface_integral(
        setup.antiwindup, xdot_s=state.xdot_s, xdd_s=d.sl.xdd_s, sigma=d.sl.surface.sigma,
        phi=d.sl.phi, dt=dt, T_t=m.params.antiwindup_time)
    new = state._replace(
        qpos=qpos_n, qvel=qvel_n, qacc=qacc, x_c=x_c_n, xdot_c=xdot_c_n, K_d=d.adm.K_d,
        xdot_s=xdot_s_n, phi=d.sl.phi_next, filt_meas=d.fb.filt_meas, filt_s=d.fb.filt_s,
        st_v=d.st_v, f_filt=d.f_filt,
    )
    return d._replace(qacc=qacc, f_true=f_true, next=new, xdd=mm(kin.J, qacc) + kin.Jdot_qdot)


def guard_step(m: Model, d: Data) -> Data:
    """NaN or runaway freezes the instance and flags it."""
    setup, state, new = m.setup, d.state, d.next
    moving = _moving(new)
    bad = guard.is_bad(moving, d.u, new.qvel, d.kin.xdot, setup.qdot_runaway, setup.vel_runaway)
    diverged = state.diverged | bad
    kept = law.select(diverged, _moving(state), moving)
    new = new._replace(**kept._asdict(), diverged=diverged, k=state.k + 1)
    sensors = d.sensors
    if sensors is not None:
        if setup.fidelity.accel_buffer:
            sensors = sensing.push_acceleration(sensors, state.k, d.xdd)
        new = new._replace(fidelity=law.select(diverged, state.fidelity, sensors))
    return d._replace(next=new, bad=bad, sensors=sensors)


def record(m: Model, d: Data) -> Record:
    """The step's signals (:class:`vacjax.types.Record`)."""
    setup, state, kin, adm, sl, fb = m.setup, d.state, d.kin, d.adm, d.sl, d.fb
    return Record(
        t=d.t, q=state.qpos, x=kin.x, xdot=kin.xdot, x_c=state.x_c, xdot_c=state.xdot_c,
        xdot_s=state.xdot_s, x_r=adm.ref.x, xdot_r=adm.ref.xdot, sigma=sl.surface.sigma, u=d.u,
        tau=d.tau, tau_cmd=d.tau_cmd, f_h=d.f_true, f_meas=d.meas.f_meas, K=sl.K_eff, K0=sl.K0,
        phi=sl.phi, D=adm.D, K_d=adm.K_d, xdd=d.xdd, xdd_meas=d.meas.xdd_meas,
        xdd_meas_f=fb.xdd_meas_f, xdd_s=sl.xdd_s, xdd_s_f=fb.xdd_s_f,
        manipulability=d.manipulability, diverged=d.next.diverged,
        x_int=d.hand.x_int if setup.human else None,
        f_env=d.touch.f_env if setup.wall else None,
    )


def step_terms(m: Model, d: Data) -> StepTerms:
    """What the metrics read beside the record (:class:`vacjax.sim.metrics.StepTerms`)."""
    setup, state = m.setup, d.state
    f_friction = None
    # the true friction's task-space force (explicit, at q̇), where the controller is told a
    # bound for it to be compared with (metrics.friction_covered)
    if setup.fidelity.friction and d.friction_bound is not None:
        draw = m.inst.fidelity
        tau_f = friction.friction_torque(state.qvel, draw.friction_viscous,
                                         draw.friction_coulomb, draw.friction_velocity)
        T = plant_lib.torque_to_task(m.plant.spec.dynamics, d.dyn_true, d.kin.J, d.dls_k2,
                                     d.td_true.H_w)
        f_friction = mm(T, tau_f)
    return StepTerms(
        k=state.k, xdd_r=d.adm.ref.xddot, td_true=d.td_true, td_hat=d.td_hat,
        margin=d.adm.margin, K_d_prev=state.K_d, bad=d.bad, diverged_prev=state.diverged,
        x_target=state.x0 + m.inst.human.target if setup.human else None, contact=d.touch,
        friction=f_friction, friction_bound=d.friction_bound,
    )


def _last_acceleration(d: Data) -> jax.Array:
    """ẍ = J q̈ + J̇q̇ of the previous step (n,), at this step's kinematics."""
    return mm(d.kin.J, d.state.qacc) + d.kin.Jdot_qdot


def _command(m: Model, d: Data) -> Data:
    """τ_cmd and the saturated τ of the task force ``d.u`` (:func:`law.joint_torque`)."""
    tau_cmd, tau = law.joint_torque(
        m.plant, m.params, u=d.u, J=d.kin.J, dyn_hat=d.dyn_hat, H_w_hat=d.td_hat.H_w,
        qpos=d.state.qpos, qvel=d.state.qvel, q0=m.inst.q0,
    )
    return d._replace(tau_cmd=tau_cmd, tau=tau)


def _accelerate(m: Model, d: Data, tau: jax.Array) -> jax.Array:
    """q̈ (nv,) of the true plant under the applied torque ``tau`` and the wrench f_h, with the
    joint friction the controller does not know."""
    total = tau + mm(d.kin.J.T, d.f_true)
    if m.setup.fidelity.friction:
        return friction.forward_dynamics(d.dyn_true, total, d.state.qvel, m.inst.fidelity,
                                         m.setup.dt)
    return plant_lib.forward_dynamics(d.dyn_true, total)


def _close_accel_loop(m: Model, d: Data, before: Any) -> Data:
    """``sensor.accel = exact``: the reading is α ẍ + β (β = meas.xdd_meas, the lag's memory
    plus noise); with AFC the correction δ of :func:`vacjax.control.afc_loop.loop_correction`
    makes u_afc = −Ĥ_w Q (F(α ẍ + β) − F(ẍ_s)) hold with this step's own ẍ (eq. 52): the reading
    moves by c α per unit ẍ, the plant by the actuators' feedthrough g per unit δ (g = 0 with a
    torque latency: ẍ is then an earlier command's, and δ the plain feedback of its reading).
    ``before``: the sensor and actuator state before :func:`act` ran the actuators."""
    setup, params, dt = m.setup, m.params, m.setup.dt
    models, draw = setup.fidelity, m.inst.fidelity
    afc, kind = options.static(setup, "afc"), options.static(setup, "filter")
    kin, u = d.kin, d.u
    a_acc = (sensing.lag_pole(draw.accel_bandwidth, dt) if models.accel_lag
             else jnp.zeros((), u.dtype))
    alpha = 1.0 - a_acc
    beta = d.meas.xdd_meas
    delta = None
    if afc:
        g = actuator.feedthrough(models, draw, dt, u.dtype)
        H_eff = (friction.effective_mass_matrix(d.dyn_true.H, d.state.qvel, draw, dt)
                 if models.friction else d.dyn_true.H)
        xdd_1 = mm(kin.J, d.qacc) + kin.Jdot_qdot
        c = afc_loop.filter_feedthrough(kind, params.filter_fc, dt)
        delta = afc_loop.loop_correction(d.td_hat.H_w, params.Q,
                                         afc_loop.task_compliance(H_eff, kin.J), c * alpha, g,
                                         xdd_1)
        d = _command(m, d._replace(u=u + delta))
        tau, sensors = actuator.apply(models, draw, before, d.tau, d.first, d.state.k, dt)
        d = d._replace(tau=tau, qacc=_accelerate(m, d, tau), sensors=sensors)
    xdd = mm(kin.J, d.qacc) + kin.Jdot_qdot
    reading = alpha * xdd + beta
    sensors = d.sensors
    if models.accel_lag:
        sensors = sensors._replace(acc_lp=a_acc * sensors.acc_lp + alpha * xdd)
    meas = d.meas._replace(xdd_meas=reading)
    fb = d.fb
    if afc:  # the measured channel's filter run on the reading this step really gave
        fm0 = law.select(d.first, filters.accel_filter_init(beta), d.state.filt_meas)
        filt_meas, xdd_meas_f = filters.accel_filter_step(
            fm0, reading, params.filter_fc, params.psmf_R, dt, kind)
        fb = fb._replace(filt_meas=filt_meas, xdd_meas_f=xdd_meas_f, u_afc=fb.u_afc + delta)
    return d._replace(sensors=sensors, meas=meas, fb=fb)


class _Moving(NamedTuple):
    """The fields a step changes and a divergence freezes (the guard checks them in this
    order: the order fixes the floating-point sum of its finiteness test)."""

    qpos: jax.Array
    qvel: jax.Array
    qacc: jax.Array
    x_c: jax.Array
    xdot_c: jax.Array
    K_d: jax.Array
    xdot_s: jax.Array
    phi: jax.Array
    filt_meas: Any
    filt_s: Any
    st_v: Any  # None (no leaves) unless the law carries it
    f_filt: Any


def _moving(s: SimState) -> _Moving:
    return _Moving(s.qpos, s.qvel, s.qacc, s.x_c, s.xdot_c, s.K_d, s.xdot_s, s.phi,
                   s.filt_meas, s.filt_s, s.st_v, s.f_filt)
