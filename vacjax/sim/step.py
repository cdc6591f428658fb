"""One 1-kHz control step of the SMC-VAC closed loop (SPEC §3–5, eq. 30–52), as a sequence of
stages: plant terms → sense → admit → slide → feed back → act → integrate → guard.

Each stage lives in the module of its concept; this module only wires them, the way MJX's
``forward`` wires its stages. Metrics are not accumulated here: the step returns its signals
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


def step(setup: Setup, plant: plant_lib.Plant, params: Params, inst: Instance,
         state: SimState) -> tuple[SimState, Record, StepTerms]:
    """Advance one instance by ``setup.dt``. Returns (state, this step's record, the terms the
    metrics need beside it). A diverged instance keeps its last good state."""
    dt = setup.dt
    dtype = plant.dtype
    t = state.k.astype(dtype) * dt
    qpos, qvel = state.qpos, state.qvel
    first = state.k == 0

    # plant and controller model at the measured state (kinematics shared)
    scales = jnp.stack([inst.true_scale, inst.model_scale]).astype(dtype)
    kin, (dyn_true, dyn_hat) = plant_lib.state_terms(plant, qpos, qvel, scales, state.R0)
    J = kin.J
    w = plant_lib.manipulability(J)
    k2 = plant_lib.dls_damping(J, params.dls_threshold, params.dls_damping, w)
    td_true = plant_lib.task_dynamics(plant.spec.dynamics, dyn_true, J, kin.Jdot_qdot, k2)
    td_hat = plant_lib.task_dynamics(plant.spec.dynamics, dyn_hat, J, kin.Jdot_qdot, k2)
    x, xdot = kin.x, kin.xdot

    # sense: F/T (f_h + bias + noise), accelerometer (last step's ẍ + noise)
    fid, fd, fs = setup.fidelity, inst.fidelity, state.fidelity
    if not setup.human:
        f_true = forces.human_wrench(inst, t, dtype)
    if fid.accel == "exact":  # the u-independent part of the reading; the loop adds α ẍ below
        xdd_prev = jnp.zeros_like(kin.xdot) if fs is None or fs.acc_lp is None else (
            sensing.lag_pole(fd.accel_bandwidth, dt) * fs.acc_lp)
    elif fid.accel_buffer:
        xdd_prev = sensing.delayed_acceleration(fs, fd, state.k)
    else:
        xdd_prev = mm(J, state.qacc) + kin.Jdot_qdot
    if fid.accel_lag and fid.accel == "delayed":
        a_acc = sensing.lag_pole(fd.accel_bandwidth, dt)
        xdd_prev = a_acc * fs.acc_lp + (1.0 - a_acc) * xdd_prev
        fs = fs._replace(acc_lp=xdd_prev)
    if setup.human:  # the arm-impedance human: the F/T samples f_h before this step's torque
        hand = human.hand(inst.human, t, state.x0, x, xdot, dtype)
        f_true = human.sampled_wrench(hand, mm(J, state.qacc) + kin.Jdot_qdot)
    touch = (environment.contact(inst.wall, state.x0, x, xdot, dtype) if setup.wall
             else environment.no_contact(plant.n, dtype))
    meas = sensing.sense(setup.noisy, inst, state.k, f_true, xdd_prev, dtype)
    if fid.ft:  # sample-and-hold at the sensor's rate, ft_delay steps late
        k_ft = sensing.ft_sample_step(fd, state.k)
        if fid.ft_buffer:  # the human: the wrench it sampled then, from the delay line
            f_held = sensing.held_wrench(fs, k_ft, state.k, f_true)
            fs = sensing.push_wrench(fs, state.k, f_true)
        else:
            f_held = forces.human_wrench(inst, k_ft.astype(dtype) * dt, dtype)
        meas = meas._replace(f_meas=sensing.sense_ft_noise(setup.noisy, inst, k_ft, f_held, dtype))
    f_meas = meas.f_meas
    f_filt = state.f_filt
    if setup.ft_filter:  # the controller sees the smoothed reading (ros2 filter_coefficient)
        f_filt = f_meas = baseline.ft_smooth(state.f_filt, meas.f_meas, params.ft_alpha, first)

    # admit (SPEC §3), slide (SPEC §4–5), feed back (eq. 52), act (eq. 30 / 52)
    adm = options.choose(setup, params, "mode", lambda mode: admittance.admit(
        mode, params, inst, t=t, x0=state.x0, x=x, xdot=xdot, f_meas=f_meas,
        x_c=state.x_c, xdot_c=state.xdot_c, K_d_prev=state.K_d, dt=dt, law=setup.admittance,
    ))
    sl = sliding.slide(
        setup, params, adm, x=x, xdot=xdot, f_meas=f_meas, x_c=state.x_c, xdot_c=state.xdot_c,
        xdot_s=state.xdot_s, phi_state=state.phi, first=first, dt=dt,
    )
    fb = law.acceleration_feedback(
        setup, params, filt_meas=state.filt_meas, filt_s=state.filt_s, first=first,
        xdd_meas=meas.xdd_meas, xdd_s=sl.xdd_s, H_w_hat=td_hat.H_w, dt=dt,
    )
    u, st_v = law.task_force(
        setup, params, td_hat=td_hat, td_true=td_true, adm=adm, sl=sl, fb=fb, f_meas=f_meas,
        f_true=f_true, x=x, xdot=xdot, x_c=state.x_c, xdot_c=state.xdot_c, st_v=state.st_v, dt=dt,
    )
    tau_cmd, tau = law.joint_torque(
        plant, params, u=u, J=J, dyn_hat=dyn_hat, H_w_hat=td_hat.H_w, qpos=qpos, qvel=qvel,
        q0=inst.q0,
    )

    # act: actuator latency and lag; exact accelerometer: eq. 52's loop closed in the step
    # (with the human or a surface the coupled solve below gives q̈ instead)
    tau_app, qacc, fs_act = _actuate_and_accelerate(fid, fd, fs, dyn_true, tau, J, f_true, qvel,
                                                    first, state.k, dt,
                                                    accelerate=not (setup.human or setup.wall))
    if fid.accel == "exact":
        fb, u, tau_cmd, tau, tau_app, qacc, fs_act, meas = _close_accel_loop(
            setup, plant, params, inst, fs, fs_act, fb, meas, u, tau_cmd, tau, J, kin, dyn_true,
            dyn_hat, td_hat, f_true, qpos, qvel, first, state, tau_app, qacc, dt)
    fs = fs_act
    tau = tau_app if fid.actuator_buffer or fid.actuator_lag else tau

    # integrate: human wrench at the handle (qfrc = Jᵀ f_h), semi-implicit Euler
    if setup.human or setup.wall:  # hand mass and contact solved with the plant (human.py)
        f_other = touch.f_env if setup.human else touch.f_env + f_true
        # the linearly implicit friction step joins the coupled solve
        dyn_c = friction.implicit_dynamics(dyn_true, qvel, fd, dt) if fid.friction else dyn_true
        qacc, _, f_hand = human.coupled_acceleration(
            dyn_c, J, kin.Jdot_qdot, tau, hand if setup.human else None, f_other)
        f_true = f_hand if setup.human else f_true  # the wrench the hand applied in the step
    qpos_n, qvel_n = plant_lib.euler(qpos, qvel, qacc, dt)
    xdot_c_n = state.xdot_c + dt * adm.xdd_c
    x_c_n = state.x_c + dt * xdot_c_n
    xdot_s_n = state.xdot_s + dt * sl.xdd_s
    xdd_true = mm(J, qacc) + kin.Jdot_qdot

    # guard: NaN or runaway freezes the instance and flags it
    new = state._replace(
        qpos=qpos_n, qvel=qvel_n, qacc=qacc, x_c=x_c_n, xdot_c=xdot_c_n, K_d=adm.K_d,
        xdot_s=xdot_s_n, phi=sl.phi_next, filt_meas=fb.filt_meas, filt_s=fb.filt_s,
        st_v=st_v, f_filt=f_filt,
    )
    moving = _moving(new)
    bad = guard.is_bad(moving, u, qvel_n, xdot, setup.qdot_runaway, setup.vel_runaway)
    diverged = state.diverged | bad
    kept = law.select(diverged, _moving(state), moving)
    new_state = new._replace(**kept._asdict(), diverged=diverged, k=state.k + 1)
    if fs is not None:
        if fid.accel_buffer:
            fs = sensing.push_acceleration(fs, state.k, xdd_true)
        new_state = new_state._replace(fidelity=law.select(diverged, state.fidelity, fs))

    record = Record(
        t=t, q=qpos, x=x, xdot=xdot, x_c=state.x_c, xdot_c=state.xdot_c, xdot_s=state.xdot_s,
        x_r=adm.ref.x, xdot_r=adm.ref.xdot, sigma=sl.surface.sigma, u=u, tau=tau,
        tau_cmd=tau_cmd, f_h=f_true, f_meas=meas.f_meas, K=sl.K_eff, K0=sl.K0, phi=sl.phi, D=adm.D,
        K_d=adm.K_d, xdd=xdd_true, xdd_meas=meas.xdd_meas, xdd_meas_f=fb.xdd_meas_f,
        xdd_s=sl.xdd_s, xdd_s_f=fb.xdd_s_f, manipulability=w,
        diverged=diverged, x_int=hand.x_int if setup.human else None,
        f_env=touch.f_env if setup.wall else None,
    )
    terms = StepTerms(
        k=state.k, xdd_r=adm.ref.xddot, td_true=td_true, td_hat=td_hat, margin=adm.margin,
        K_d_prev=state.K_d, bad=bad, diverged_prev=state.diverged,
        x_target=state.x0 + inst.human.target if setup.human else None, contact=touch,
    )
    return new_state, record, terms


def _actuate_and_accelerate(fid, fd, fs, dyn_true, tau, J, f_true, qvel, first, k, dt,
                            accelerate: bool = True):
    """(applied torque, q̈ of the true plant, sensor/actuator state): the actuator model, then
    forward dynamics with the joint friction the controller does not know (q̈ None unless
    ``accelerate``)."""
    tau_app = tau
    if fid.actuator_buffer or fid.actuator_lag:
        tau_app, fs, _ = actuator.actuate(fid, fd, fs, tau, first, k, dt)
    if not accelerate:
        return tau_app, None, fs
    total = tau_app + mm(J.T, f_true)
    if fid.friction:
        qacc = friction.forward_dynamics(dyn_true, total, qvel, fd, dt)
    else:
        qacc = plant_lib.forward_dynamics(dyn_true, total)
    return tau_app, qacc, fs


def _close_accel_loop(setup, plant, params, inst, fs, fs_act, fb, meas, u, tau_cmd, tau, J, kin,
                      dyn_true, dyn_hat, td_hat, f_true, qpos, qvel, first, state, tau_app, qacc,
                      dt):
    """``sensor.accel = exact``: the reading is α ẍ + β (β = meas.xdd_meas, the lag's memory
    plus noise); with AFC the correction δ of :func:`vacjax.control.afc_loop.loop_correction`
    makes u_afc = −Ĥ_w Q (F(α ẍ + β) − F(ẍ_s)) hold with this step's own ẍ (eq. 52)."""
    fid, fd = setup.fidelity, inst.fidelity
    afc, kind = options.static(setup, "afc"), options.static(setup, "filter")
    a_acc = sensing.lag_pole(fd.accel_bandwidth, dt) if fid.accel_lag else jnp.zeros((), u.dtype)
    alpha = 1.0 - a_acc
    beta = meas.xdd_meas
    delta = None
    if afc:
        g = actuator.feedthrough(fid, fd, dt, u.dtype)
        H_eff = (friction.effective_mass_matrix(dyn_true.H, qvel, fd, dt) if fid.friction
                 else dyn_true.H)
        xdd_1 = mm(J, qacc) + kin.Jdot_qdot
        c = afc_loop.filter_feedthrough(kind, params.filter_fc, dt)
        delta = afc_loop.loop_correction(td_hat.H_w, params.Q, afc_loop.task_compliance(H_eff, J),
                                         c * alpha * g, xdd_1)
        u = u + delta
        tau_cmd, tau = law.joint_torque(
            plant, params, u=u, J=J, dyn_hat=dyn_hat, H_w_hat=td_hat.H_w, qpos=qpos, qvel=qvel,
            q0=inst.q0,
        )
        tau_app, qacc, fs_act = _actuate_and_accelerate(fid, fd, fs, dyn_true, tau, J, f_true,
                                                        qvel, first, state.k, dt)
    fs = fs_act
    xdd = mm(J, qacc) + kin.Jdot_qdot
    reading = alpha * xdd + beta
    if fid.accel_lag:
        fs = fs._replace(acc_lp=a_acc * fs.acc_lp + alpha * xdd)
    meas = meas._replace(xdd_meas=reading)
    if afc:  # the measured channel's filter run on the reading this step really gave
        fm0 = law.select(first, filters.accel_filter_init(beta), state.filt_meas)
        filt_meas, xdd_meas_f = filters.accel_filter_step(
            fm0, reading, params.filter_fc, params.psmf_R, dt, kind)
        fb = fb._replace(filt_meas=filt_meas, xdd_meas_f=xdd_meas_f, u_afc=fb.u_afc + delta)
    return fb, u, tau_cmd, tau, tau_app, qacc, fs, meas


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
