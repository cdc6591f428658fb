"""One control step of the law (vacjax.sim.rollout.step's law): the controller state and the
step from the measured state to the joint torque."""

from __future__ import annotations

import numpy as np

from .filters import _filter_step
from .forces import force
from .law import Law
from .linalg import _T, _clip, _eye, _mv
from .task import task_dynamics


class LawState:
    """Controller state of one instance or a batch (arrays with leading dims)."""

    __slots__ = ("k", "x0", "x_c", "xdot_c", "K_d", "xdot_s", "phi", "f_meas", "f_s")

    def __init__(self, law: Law, x, xdot):
        shape = x.shape
        p = law.p
        self.k = 0
        self.x0 = x.copy()
        self.x_c = x.copy()
        self.xdot_c = xdot.copy()
        self.K_d = np.broadcast_to(p["K_c"], shape).copy() if law.mode == "following" else np.zeros(shape)
        self.xdot_s = xdot.copy()
        self.phi = np.broadcast_to(p["phi"], shape).copy()
        self.f_meas = None  # filter states, initialised at the first step
        self.f_s = None


def law_step(law: Law, st: LawState, inst, q, qvel, qacc_prev, x, J, Jdq, H_hat, bias_hat):
    """One control step (vacjax.sim.rollout.step's law). Returns (tau, f_true) and advances ``st``.

    Shapes: q, qvel, qacc_prev (..., nv); x, Jdq (..., n); J (..., n, nv); H_hat (..., nv, nv);
    bias_hat (..., nv). ``qacc_prev`` is the plant's joint acceleration of the previous step.
    """
    p = law.p
    dt = law.dt
    t = st.k * dt
    first = st.k == 0
    xdot = _mv(J, qvel)
    H_w, SG_w = task_dynamics(law, H_hat, bias_hat, J, Jdq)

    # sensors: F/T with bias, accelerometer = last step's true ẍ at the current J
    f_true = force(inst, t)
    f_meas = f_true + inst["ft_bias"]
    xdd_meas = _mv(J, qacc_prev) + Jdq

    # admittance (SPEC §3)
    if law.mode == "following":
        w = 2.0 * np.pi * inst["ref_freq"]
        arg = w * t + inst["ref_phase"]
        A = inst["ref_amplitude"]
        r_x = st.x0 + A * (np.sin(arg) - np.sin(inst["ref_phase"]))
        r_xd = A * w * np.cos(arg)
        r_xdd = -A * w**2 * np.sin(arg)
    else:
        r_x = r_xd = r_xdd = np.zeros_like(x)
    v_rel = xdot - r_xd
    speed = np.maximum(np.abs(v_rel), p["xdot_min"])
    D = np.where(np.abs(f_meas * v_rel) > p["f_n"] * p["xdot_max"],
                 np.abs(f_meas) / p["xdot_max"], p["f_n"] / speed)
    if law.mode == "following":
        xt, xtd = st.x_c - r_x, st.xdot_c - r_xd
        target = p["K_c"] + p["gamma"] * np.abs(f_meas)
        limit = st.K_d + 2.0 * p["mu"] * D * xtd**2 * dt / np.maximum(xt**2, p["eps"])
        K_d = np.minimum(target, limit)
    else:
        K_d = np.zeros_like(x)
    xdd_c = r_xdd + (f_meas - D * (st.xdot_c - r_xd) - K_d * (st.x_c - r_x)) / p["M"]

    # surface (SPEC §4)
    xdd_s = r_xdd + (f_meas - D * (xdot - r_xd) - K_d * (x - r_x)) / p["M"]
    if law.surface == "proposed":
        sigma, a_ref = xdot - st.xdot_s, xdd_s
    elif law.surface == "velocity":
        sigma, a_ref = xdot - st.xdot_c, xdd_c
    else:
        sigma = (xdot - st.xdot_c) + p["Lambda"] * (x - st.x_c)
        a_ref = xdd_c - p["Lambda"] * (xdot - st.xdot_c)

    # gain (eq. 31–32) and switching (eq. 47–50)
    if law.gain == "constant":
        K0 = np.broadcast_to(p["K"], x.shape)
    else:
        D_max = np.maximum(p["f_n"] / p["xdot_min"], p["bound_f_max"] / p["xdot_max"])
        K_max = p["K_c"] + p["gamma"] * p["bound_f_max"] if law.mode == "following" else 0.0
        if law.bound == "measured":
            b = np.abs(xdd_s)
        else:
            b = D_max / p["M"] * np.abs(xdot - r_xd) + K_max / p["M"] * np.abs(x - r_x)
            if law.bound == "corrected":
                b = np.abs(r_xdd) + b + np.abs(f_meas) / p["M"]
        s = p["delta_scale"]
        K0 = s * p["delta_H"] * b + s * p["delta_S"] + s * p["delta_G"] + s * p["delta"] + p["eta"]
    if law.switching == "variable":
        phi = K0 / p["lam"] if first else st.phi
        K_eff = p["lam"] * phi
        a = np.exp(-p["lam"] * dt)
        st.phi = a * phi + (1.0 - a) * K0 / p["lam"]
    else:
        phi = np.broadcast_to(p["phi"], x.shape)
        K_eff = K0
    s_sigma = np.sign(sigma) if law.switching == "sign" else _clip(sigma / phi, -1.0, 1.0)

    # acceleration feedback (eq. 52)
    if law.afc:
        if first:
            st.f_meas = [xdd_meas.copy(), xdd_meas.copy(), xdd_meas.copy(), np.zeros_like(x)]
            st.f_s = [xdd_s.copy(), xdd_s.copy(), xdd_s.copy(), np.zeros_like(x)]
        xm_f = _filter_step(law, st.f_meas, xdd_meas)
        xs_f = _filter_step(law, st.f_s, xdd_s)
        u_afc = -_mv(H_w, p["Q"] * (xm_f - xs_f))
    else:
        u_afc = 0.0

    # control (eq. 30 / 52), joint torque, null-space posture, saturation
    u = _mv(H_w, a_ref) + SG_w - f_meas - K_eff * s_sigma + u_afc
    JT = _T(J)
    tau = _mv(JT, u)
    nv = J.shape[-1]
    if nv > law.n:
        Jbar = np.linalg.solve(H_hat, JT) @ H_w
        N_T = _eye(nv) - JT @ _T(Jbar)
        # gravity-compensated self-motion, as rollout.step: Nᵀ(b̂ − kp(q − q0) − kd q̇)
        tau_0 = bias_hat - p["posture_kp"] * (q - inst["q0"]) - p["posture_kd"] * qvel
        tau = tau + _mv(N_T, tau_0)
    lim = p["torque_limit"]
    tau = np.where(lim > 0, _clip(tau, -lim, lim), tau)

    # admittance and surface integrators
    st.xdot_c = st.xdot_c + dt * xdd_c
    st.x_c = st.x_c + dt * st.xdot_c
    st.xdot_s = st.xdot_s + dt * xdd_s
    st.K_d = K_d
    st.k += 1
    return tau, f_true
