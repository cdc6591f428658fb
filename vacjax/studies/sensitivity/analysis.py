"""From the runs of the sample points to what the study reports per claim: its test statistic,
its verdict at every point, the ranked factors and the region where the verdict holds.

A claim's test statistic is its *normalised margin*: for each of its tests the signed distance
of the mean from the test's threshold, positive on the claimed side (``'>'``: mean − threshold,
``'<'``: threshold − mean, ``'==0'``: −mean), over that margin's spread across the screening
design (so tests in N/s and in m/s weigh alike); the claim's statistic is the smallest of its
tests' — the test nearest to failing. A test whose instances failed (diverged: a failure is a
result, never a missing value) reads at most −:data:`FAILED` × the failed fraction.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from vacjax.studies.paper import claims as claims_lib
from vacjax.studies.paper.result import Result

FAILED = 3.0  # normalised margin of a test whose instances all failed
HOLDS = "holds"


def judge(spec, cfgs, per_point) -> list[dict[str, dict[str, Any]]]:
    """Per point {claim: {"verdict", "tests": [(margin, failed fraction)]}}."""
    out = []
    for results in per_point:
        r = {name: Result(cfgs[name], m, {}, {}) for name, m in results.items()}
        built = {c.id: c for c in claims_lib.build_claims(r, partial=True)}
        point = {}
        for cid in spec.claims:
            verdict, rows = built[cid].verdict()
            point[cid] = {"verdict": verdict, "tests": [_margin(t) for t in rows],
                          "labels": [t["label"] for t in rows]}
        out.append(point)
    return out


def _margin(row: dict) -> tuple[float, float]:
    mean, thr = row["mean"], row["threshold"]
    m = {">": mean - thr, "<": thr - mean, "==0": -abs(mean)}[row["side"]]
    total = row["n"] + row["failed"]
    return float(m), (row["failed"] / total if total else 1.0)


def scales(judged: list[dict], claim: str) -> np.ndarray:
    """Each test's spread of margins over ``judged`` (the screening design): the unit of the
    normalised margin."""
    m = np.array([[t[0] for t in p[claim]["tests"]] for p in judged], float)
    s = np.nanstd(m, axis=0) if len(m) > 1 else np.zeros(m.shape[1])
    ref = np.nanmax(np.abs(m), axis=0) if np.isfinite(m).any() else np.ones(m.shape[1])
    s = np.where(np.isfinite(s) & (s > 0), s, np.where(np.isfinite(ref) & (ref > 0), ref, 1.0))
    return s


def statistic(judged: list[dict], claim: str, scale: np.ndarray) -> np.ndarray:
    """(points,) normalised margin of ``claim`` (module docstring)."""
    out = []
    for p in judged:
        z = []
        for (m, failed), s in zip(p[claim]["tests"], scale):
            v = m / s if math.isfinite(m) else -FAILED
            if failed > 0:
                v = min(v, -FAILED * failed)
            z.append(v)
        out.append(min(z))
    return np.asarray(out, float)


def held(judged: list[dict], claim: str) -> np.ndarray:
    return np.array([p[claim]["verdict"] == HOLDS for p in judged])


def threshold_split(x: np.ndarray, ok: np.ndarray) -> dict[str, Any] | None:
    """The one threshold on factor values ``x`` that best separates the points where the
    verdict holds (``ok``) from the rest: {"at", "holds": "below"|"above", "agree"} with
    ``agree`` the fraction of points on the side the split predicts; None when every point
    agrees already (the verdict does not change)."""
    if ok.all() or not ok.any():
        return None
    xs = np.unique(x)
    best = None
    for a, b in zip(xs[:-1], xs[1:]):
        t = 0.5 * (a + b)
        for side in ("below", "above"):
            pred = x <= t if side == "below" else x > t
            agree = float(np.mean(pred == ok))
            if best is None or agree > best["agree"]:
                best = {"at": float(t), "last_held": float(a if side == "below" else b),
                        "holds": side, "agree": agree}
    return best


def binned(x: np.ndarray, y: np.ndarray, ok: np.ndarray, bins: int = 4) -> np.ndarray:
    """(bins, bins) fraction of points where the verdict holds per cell of the unit square of
    two factors' coordinates (NaN where no point falls)."""
    ix = np.minimum((x * bins).astype(int), bins - 1)
    iy = np.minimum((y * bins).astype(int), bins - 1)
    frac = np.full((bins, bins), np.nan)
    for i in range(bins):
        for j in range(bins):
            sel = (ix == i) & (iy == j)
            if sel.any():
                frac[j, i] = ok[sel].mean()
    return frac
