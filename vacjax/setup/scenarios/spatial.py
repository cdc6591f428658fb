"""Scenarios of the full 7-DoF Gen3 with a 6-D task space (beyond the paper).

Task space (``vacjax.plant.models.MODEL_SPECS["gen3"]``): x = (p_x, p_y, p_z, e_x, e_y, e_z) with p the
handle position (m) and e = log(R R₀ᵀ) the world-frame orientation error from the handle's
orientation at t = 0 (rad). The velocity rows are the handle's linear velocity (m/s) and its
world angular velocity ω (rad/s) — the rows of MuJoCo's (jacp; jacr) — so the human wrench, the
task inertia Λ = (J H⁻¹ Jᵀ)⁻¹ and μ + p = Λ(J H⁻¹ (C q̇ + G) − J̇ q̇) are the standard
operational-space quantities (Khatib 1987). The rotational "position" e integrates ω only to
first order, ė = ω + ½ e × ω + O(|e|²|ω|) (``plant.log_rate_matrix``): x − x_c on the rotational
rows is the orientation error to a relative error ≤ |e|/2, i.e. ≤ 5 % while |e| ≤ 0.1 rad, which
the scenarios here stay well inside (no human torque; tests/test_spatial.py bounds |e|).

Rotational parameters (their own units, SPEC §2). The discrete loop inside the boundary layer is
σ_{k+1} ≈ (I − Δt Λ⁻¹ G) σ_k with G = diag(λ) (variable layer, K = λφ) or diag(K⁰/φ)
(saturation); it is stable for max |eig(Δt Λ⁻¹ G)| < 2. Λ's smallest eigenvalue is ≈ 9·10⁻⁴ kg·m²
(roll about the handle axis, joint 7) along the scenarios' paths, so λ_rot = 0.2 N·m·s/rad gives
max |eig| ≈ 0.43 (λ = 250 N·s/m on the translational rows alone gives ≈ 0.10); the default
λ_rot = 1 would give ≈ 1.1 — stable but barely damped. With φ_rot = 0.2 rad/s and
K⁰_rot ≈ 0.04 N·m the saturation law's K⁰/φ ≈ 0.2 N·m·s/rad is the same size. The rotational
admittance M_rot = 0.05 kg·m², D_rot ≤ 20 N·m·s/rad keeps Δt D/M ≤ 0.4.

Gravity: unlike the horizontal planar arm, G_w ≠ 0 on z (≈ 30 N at q0). The law compensates it
through the believed model's p̂ (the task part) and ``rollout.step`` adds Nᵀ b̂ to the
null-space torque so the self-motion is gravity-compensated too; δ_G (N) sizes the reachability
gain for the gravity error of a wrong link mass.
"""

from __future__ import annotations

import math

from typing import Any

# Start posture of the human-leading push (rad): handle at (0.62, 0.08, 0.32) m with the default
# posture's orientation, so the push towards −x −y −z (≈ 0.39 / 0.08 / 0.05 m over 8 s) ends at
# (0.23, 0.00, 0.27) m; manipulability √det(J Jᵀ) stays ≥ 0.026 along the way (> dls_threshold).
LEADING_Q0 = [-0.1802, 0.7932, 0.0253, 0.7952, -0.0113, 1.5123, 1.4084]

# The planar posture (models/generate.py): joints 2, 3 at +90°, joints 5, 7 at 0 and the planar
# model's joint_4 measured from the straight arm (gen3 joint_4 = planar joint_4 + 0.027918).
PLANAR_JOINT4_OFFSET = 0.027918


def planar_posture(q_planar: tuple[float, float, float]) -> list[float]:
    """gen3_planar3 joint angles (joint_1, joint_4, joint_6) → the 7-DoF arm's joint angles, rad."""
    q1, q4, q6 = q_planar
    return [q1, math.pi / 2, math.pi / 2, q4 + PLANAR_JOINT4_OFFSET, 0.0, q6, 0.0]


# Shared by both scenarios: proposed surface, reachability gain with the corrected bound, variable
# boundary layer, rotational gains sized for Λ's rotational rows (module docstring).
SPATIAL_COMMON = {
    "sim.model": "gen3",
    "controller.surface": "proposed",
    "controller.gain": "reachability",
    "controller.bound": "corrected",
    "controller.switching": "variable",
    "controller.lam": 250.0,
    "controller.lam_rot": 0.2,
    "controller.phi": 0.1,
    "controller.phi_rot": 0.2,
    "admittance.M": 10.0,
    "admittance.M_rot": 0.05,
    "admittance.f_n": 5.0,
    "admittance.f_n_rot": 0.5,
    "admittance.xdot_max": 0.1,
    "admittance.xdot_max_rot": 0.5,
    "admittance.xdot_min": 0.02,
    "admittance.xdot_min_rot": 0.05,
    # δ sized for link-mass errors of up to ±50 % on every link: |ΔΛ| ≲ 2 kg, gravity error on z
    # ≲ 10 N (G_w,z ≈ 30 N at q0), rotational rows two to three orders smaller.
    "controller.delta_H": 2.0,
    "controller.delta_H_rot": 0.01,
    "controller.delta_S": 1.0,
    "controller.delta_S_rot": 0.01,
    "controller.delta_G": 2.0,
    "controller.delta_G_rot": 0.05,
    "controller.delta": 1.0,
    "controller.delta_rot": 0.02,
    "controller.eta": 1.0,
    "controller.eta_rot": 0.01,
    "controller.posture_kp": 5.0,
    "controller.posture_kd": 1.0,
}

SCENARIOS: dict[str, tuple[str, dict[str, Any]]] = {}

SCENARIOS["gen3-spatial-leading"] = (
    "7-DoF Gen3, 6-D task: the paper's push on x (-5/-7 N) with 0.6x and 0.4x pushes on y and z "
    "(below f_n, so slow), paper speeds per axis, variable boundary layer",
    {
        **SPATIAL_COMMON,
        "sim.mode": "leading",
        "sim.duration": 8.0,
        "sim.q0": LEADING_Q0,
        "force.profile": "paper-push-3d",
        "force.axis": 0,
    },
)

SCENARIOS["gen3-spatial-following"] = (
    "7-DoF Gen3, 6-D task: human-following a 3-D reference sinusoid (5/3/2 cm at "
    "0.25/0.2/0.15 Hz) with variable stiffness, orientation held by the rotational stiffness",
    {
        **SPATIAL_COMMON,
        "sim.mode": "following",
        "sim.duration": 10.0,
        "force.profile": "following-grip",
        "force.axis": 0,
        "reference.amplitude": [0.05, 0.03, 0.02, 0.0, 0.0, 0.0],
        "reference.freq": [0.25, 0.2, 0.15, 0.0, 0.0, 0.0],
        "reference.phase": [0.0, 0.5, 1.0, 0.0, 0.0, 0.0],
        "admittance.K_c": 50.0,
        "admittance.K_c_rot": 5.0,
        "admittance.gamma": 20.0,
        "admittance.gamma_rot": 0.0,
    },
)
