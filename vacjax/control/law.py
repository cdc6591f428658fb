"""The SMC-VAC control law (SPEC §5; paper eq. 30 and 52): acceleration feedback through the
filters, the task-space force u, and the joint torque with the redundant arm's posture torque
and the actuators' saturation."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from vacjax.control import baseline, filters, options, super_twisting
from vacjax.plant import dynamics as plant_lib
from vacjax.plant.linalg import matmul as mm


def select(mask: jax.Array, a, b):
    """``a`` where ``mask`` else ``b``, leaf by leaf (pytrees of equal structure)."""
    return jax.tree.map(lambda x, y: jnp.where(mask, x, y), a, b)


class Feedback(NamedTuple):
    """Acceleration feedback of one step: filter states after the step, the two filtered
    accelerations (n,) m/s², rad/s², and the feedback force u_afc (n,) N, N·m (eq. 52)."""

    filt_meas: filters.AccelFilterState
    filt_s: filters.AccelFilterState
    xdd_meas_f: jax.Array
    xdd_s_f: jax.Array
    u_afc: jax.Array


def acceleration_feedback(
    setup, params, *, filt_meas: filters.AccelFilterState, filt_s: filters.AccelFilterState,
    first: jax.Array, xdd_meas: jax.Array, xdd_s: jax.Array, H_w_hat: jax.Array, dt: float,
) -> Feedback:
    """u_afc = −Ĥ_w Q (F(ẍ_meas) − F(ẍ_s)) (eq. 52) with the same filter F on both signals,
    each started at its first sample; the identity and zero force without AFC."""
    def feedback(afc, kind):
        if not afc:
            return Feedback(filt_meas, filt_s, xdd_meas, xdd_s, jnp.zeros_like(xdd_s))
        fm0 = select(first, filters.accel_filter_init(xdd_meas), filt_meas)
        fs0 = select(first, filters.accel_filter_init(xdd_s), filt_s)
        fm, xdd_meas_f = filters.accel_filter_step(
            fm0, xdd_meas, params.filter_fc, params.psmf_R, dt, kind
        )
        fs, xdd_s_f = filters.accel_filter_step(
            fs0, xdd_s, params.filter_fc, params.psmf_R, dt, kind
        )
        u_afc = -mm(H_w_hat, params.Q * (xdd_meas_f - xdd_s_f))
        return Feedback(fm, fs, xdd_meas_f, xdd_s_f, u_afc)

    if setup.afc is False:  # the filter is not run: no branch per filter kind
        return feedback(False, None)
    return options.choose(setup, params, ("afc", "filter"), feedback)


def control_force(
    td_hat: plant_lib.TaskDynamics, a_ref: jax.Array, f_meas: jax.Array, K_eff: jax.Array,
    s_sigma: jax.Array, u_afc: jax.Array,
) -> jax.Array:
    """u = Ĥ_w a_ref + Ŝ_w + Ĝ_w − f_h − K s(σ) + u_afc (eq. 30 / 52), (n,) N, N·m."""
    return mm(td_hat.H_w, a_ref) + td_hat.SG_w - f_meas - K_eff * s_sigma + u_afc


def task_force(
    setup, params, *, td_hat: plant_lib.TaskDynamics, td_true: plant_lib.TaskDynamics, adm,
    sl, fb: Feedback, f_meas: jax.Array, f_true: jax.Array, x: jax.Array, xdot: jax.Array,
    x_c: jax.Array, xdot_c: jax.Array, st_v, dt: float,
) -> tuple[jax.Array, object]:
    """The task-space force of ``setup.law`` and the super-twisting state after the step:

    * ``smc``: eq. 30 / 52 (:func:`control_force`);
    * ``admittance-ct``: the admittance's ẍ_c, ẋ_c, x_c tracked by the inner loop
      (:mod:`vacjax.control.baseline`);
    * ``super-twisting``: −K s(σ) of eq. 30 replaced by Ĥ_w w (:mod:`vacjax.control.super_twisting`).
    """
    if setup.law == "smc":
        return control_force(td_hat, sl.surface.a_ref, f_meas, sl.K_eff, sl.s_sigma, fb.u_afc), st_v
    if setup.law == "admittance-ct":
        if setup.inner == "ideal":
            u = baseline.ideal_inner_force(
                td_true, xdd_c=adm.xdd_c, xdot_c=xdot_c, xdot=xdot, f_true=f_true, dt=dt
            )
        else:
            u = baseline.computed_torque_force(
                td_hat, xdd_c=adm.xdd_c, xdot_c=xdot_c, x_c=x_c, xdot=xdot, x=x,
                kv=params.kv, kp=params.kp, f_meas=f_meas,
            )
        return u, st_v
    if setup.law == "super-twisting":
        tw = super_twisting.control_force(
            setup, params, td_hat, sigma=sl.surface.sigma, a_ref=sl.surface.a_ref,
            f_meas=f_meas, K0=sl.K0, v=st_v, dt=dt,
        )
        return tw.u + fb.u_afc, tw.v_next
    raise ValueError(f"controller.law = {setup.law!r}: expected smc|admittance-ct|super-twisting")


def joint_torque(
    plant: plant_lib.Plant, params, *, u: jax.Array, J: jax.Array,
    dyn_hat: plant_lib.JointDynamics, H_w_hat: jax.Array, qpos: jax.Array, qvel: jax.Array,
    q0: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """(τ_cmd, τ) (nv,) N·m: Jᵀu, plus the redundant arm's null-space posture torque, and τ
    saturated at the actuators' limits (a limit of 0 disables saturation)."""
    tau_cmd = mm(J.T, u)
    if plant.nv > plant.n:  # redundant arm: dynamically consistent null-space posture torque
        # Jᵀ(μ̂ + p̂) compensates only the task-consistent part Jᵀ J̄ᵀ b̂ of C q̇ + G; adding Nᵀ b̂
        # makes the total bias compensation b̂ (gravity included), so the self-motion sees only
        # the posture torque. Nᵀ τ₀ never accelerates the task (J H⁻¹ Nᵀ = 0, Khatib 1987).
        tau_0 = dyn_hat.bias - params.posture_kp * (qpos - q0) - params.posture_kd * qvel
        tau_cmd = tau_cmd + plant_lib.null_space_torque(dyn_hat, J, H_w_hat, tau_0)
    limit = params.torque_limit
    tau = jnp.where(limit > 0, jnp.clip(tau_cmd, -limit, limit), tau_cmd)
    return tau_cmd, tau
