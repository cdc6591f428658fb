"""The human force f_h(t): the piecewise-linear + sinusoid profile of an instance
(vacjax.sim.forces.evaluate in NumPy)."""

from __future__ import annotations

import numpy as np

from .linalg import _clip


def force(inst: dict[str, np.ndarray], t: float) -> np.ndarray:
    """f_h(t) of the piecewise-linear + sinusoid profile (vacjax.sim.forces.evaluate), (..., n)."""
    knot_t, knot_f = inst["knot_t"], inst["knot_f"]
    k = knot_t.shape[-1]
    if knot_t.ndim == 1:  # one instance: plain scalar indexing
        i = min(max(int(np.searchsorted(knot_t, t, side="right")), 1), k - 1)
        t0, t1 = knot_t[i - 1], knot_t[i]
        w = 0.0 if t1 <= t0 else min(max((t - t0) / (t1 - t0), 0.0), 1.0)
        pl = knot_f[i - 1] + w * (knot_f[i] - knot_f[i - 1])
        sin = inst["sin_amp"] * np.sin(2.0 * np.pi * inst["sin_freq"] * t + inst["sin_phase"])
        return inst["force_scale"] * (pl + sin)
    # searchsorted(side='right') per instance = number of knots at or before t
    i = np.clip(np.sum(knot_t <= t, axis=-1), 1, k - 1)
    t0 = np.take_along_axis(knot_t, (i - 1)[..., None], -1)[..., 0]
    t1 = np.take_along_axis(knot_t, i[..., None], -1)[..., 0]
    f0 = np.take_along_axis(knot_f, (i - 1)[..., None, None], -2)[..., 0, :]
    f1 = np.take_along_axis(knot_f, i[..., None, None], -2)[..., 0, :]
    dt = t1 - t0
    zero = dt <= 0
    w = _clip(np.where(zero, 0.0, (t - t0) / np.where(zero, 1.0, dt)), 0.0, 1.0)
    pl = f0 + w[..., None] * (f1 - f0)
    sin = inst["sin_amp"] * np.sin(2.0 * np.pi * inst["sin_freq"] * t + inst["sin_phase"])
    return inst["force_scale"][..., None] * (pl + sin)
