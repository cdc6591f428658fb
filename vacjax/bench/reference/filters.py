"""The acceleration-feedback filters (vacjax.control.filters in NumPy): the Butterworth
low-pass, the PSMF and their chains, one sample at a time."""

from __future__ import annotations

import math

import numpy as np

from .law import Law
from .linalg import _clip


ZETA = 1.0 / math.sqrt(2.0)  # Butterworth damping of the LPF2 (vacjax.control.filters.ZETA)


def _lowpass_step(w1, w2, u, f_c, dt):
    W = np.tan(np.pi * f_c * dt)
    W2 = W * W
    zw = 2.0 * ZETA * W
    inv_a0 = 1.0 / (1.0 + zw + W2)
    b0 = W2 * inv_a0
    a2 = (1.0 - zw + W2) * inv_a0
    w = w1 + 4.0 * b0 * (u - w1) + a2 * (w1 - w2)
    return w, w1, 0.25 * (w + 2.0 * w1 + w2)


def _psmf_step(x, v, u, R, dt):
    s = x - u
    v_star = -2.0 * s / (dt + np.sqrt(dt * dt + 2.0 * np.abs(s) / R))
    v = _clip(v_star, v - dt * R, v + dt * R)
    x = x + dt * v
    return x, v, x


def _filter_step(law: Law, fs, u):
    """One sample of the chain ``law.filter``; fs = [w1, w2, x, v] (list, updated in place)."""
    y = u
    if law.filter in ("lowpass", "lowpass_psmf"):
        fs[0], fs[1], y = _lowpass_step(fs[0], fs[1], y, law.p["filter_fc"], law.dt)
    if law.filter in ("psmf", "lowpass_psmf"):
        fs[2], fs[3], y = _psmf_step(fs[2], fs[3], y, law.p["psmf_R"], law.dt)
    return y
