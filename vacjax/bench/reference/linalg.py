"""Small batched linear algebra: leading dims ``...``, like vacjax's per-instance math under
vmap."""

from __future__ import annotations

import numpy as np


def _T(a):
    return np.swapaxes(a, -1, -2)


def _mv(A, v):
    return (A @ v[..., None])[..., 0]


def _safe_sqrt(x, eps=1e-30):
    return np.where(x > eps, np.sqrt(np.where(x > eps, x, 1.0)), 0.0)


def _eye(n):
    return np.eye(n)


def _clip(x, lo, hi):
    # np.clip's dispatch costs ~10 µs on a 3-vector; the one-instance loop calls it often
    return np.minimum(np.maximum(x, lo), hi)
