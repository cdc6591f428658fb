"""Task space (vacjax.plant.dynamics in NumPy): the handle's task coordinates, and the
task-space inertia and bias with damped-least-squares damping."""

from __future__ import annotations

import numpy as np

from .law import ROW_INDEX, Law
from .linalg import _T, _clip, _eye, _mv, _safe_sqrt


def _rotation_vector(R):
    cos = _clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1]], -1)
    sin2 = np.sqrt(np.maximum(np.sum(w * w, -1), 1e-30))
    theta = np.arctan2(sin2 / 2.0, cos)
    small = theta < 1e-4
    factor = np.where(small, 0.5 + theta**2 / 12.0,
                      np.where(small, 1.0, theta) / np.where(small, 1.0, sin2))
    return factor[..., None] * w


def task_position(law: Law, pos, R, R_ref=None):
    """Task coordinates (vacjax.plant.dynamics.task_position): positions; planar yaw, or for the spatial
    arm the orientation error log(R R_refᵀ) from the handle's orientation at t = 0."""
    if R_ref is not None and law.n >= 6:
        R = R @ np.swapaxes(R_ref, -1, -2)
    parts = []
    rot = _rotation_vector(R) if law.n >= 6 else None
    for a in law.axes:
        if a in ("x", "y", "z"):
            parts.append(pos[..., ROW_INDEX[a]])
        elif law.n < 6 and a == "rz":
            parts.append(np.arctan2(R[..., 1, 0], R[..., 0, 0]))
        else:
            parts.append(rot[..., ROW_INDEX[a] - 3])
    return np.stack(parts, -1)


def task_dynamics(law: Law, H, bias, J, Jdq):
    """(H_w, SG_w, k²) of SPEC §2 (vacjax.plant.dynamics.task_dynamics with DLS damping)."""
    p = law.p
    n = law.n
    JJt = J @ _T(J)
    w = _safe_sqrt(np.linalg.det(JJt))
    thr = p["dls_threshold"]
    ratio = np.where(thr > 0, w / np.maximum(thr, 1e-30), 1.0)
    k2 = np.where(ratio < 1.0, (p["dls_damping"] * (1.0 - ratio)) ** 2, 0.0)
    I = _eye(n)
    if law.dynamics == "inverse":
        Jp = _T(np.linalg.solve(JJt + k2[..., None, None] * I, J))  # (..., nv, n)
        H_w = _T(Jp) @ H @ Jp
        SG_w = _mv(_T(Jp), bias) - _mv(H_w, Jdq)
    else:
        Hinv_Jt = np.linalg.solve(H, _T(J))
        Hinv_b = np.linalg.solve(H, bias[..., None])[..., 0]
        H_w = np.linalg.inv(J @ Hinv_Jt + k2[..., None, None] * I)
        H_w = 0.5 * (H_w + _T(H_w))
        SG_w = _mv(H_w, _mv(J, Hinv_b) - Jdq)
    return H_w, SG_w
