"""The paper's claims C1–C14 as statistical tests: each test a per-instance sample judged by the
95 % bootstrap confidence interval of its mean, each claim held when all its tests hold."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from vacjax.studies import stats
from vacjax.sim import metrics as met
from vacjax.sim.metrics import UNITS

from .result import Result


BOOTSTRAP = 2000
TRACKS = 0.01  # m/s: "tracks" = vel_rmse below 10 % of ẋ_max (0.1 m/s)
OVERSHOOT = 0.005  # m/s: "overshoots" = |ẋ| beyond ẋ_max by more than 5 % of ẋ_max
POS_TRACKS = 0.005  # m: position tracking within 5 mm RMS


def bootstrap_ci(values: np.ndarray, seed: int = 0, n_boot: int = BOOTSTRAP,
                 stat: Callable = np.mean) -> tuple[float, float, float]:
    """(statistic, 2.5 %, 97.5 %) of a per-instance sample by the percentile bootstrap."""
    est = stats.bootstrap_ci(values, stat, n_resamples=n_boot, seed=seed)
    return est.value, est.lo, est.hi


@dataclasses.dataclass
class Test:
    """One statistical test of a claim: ``values`` per instance; the claim's direction holds when
    the whole 95 % CI of the mean is on the ``side`` ('<' or '>') of ``threshold`` (for '==0':
    every instance is exactly zero)."""

    label: str
    metric: str
    values: np.ndarray
    side: str
    threshold: float = 0.0
    unit: str = ""
    n_note: str = ""

    def evaluate(self) -> dict[str, Any]:
        mean, lo, hi = bootstrap_ci(self.values)
        finite = np.isfinite(np.asarray(self.values, float))
        # a diverged instance has NaN metrics (vacjax.sim.metrics): it is a failure of the
        # claim, never left out of it
        failed = (0 if self.metric in met.FAILURE_FIELDS | met.OPTIONAL_FIELDS
                  else int((~finite).sum()))
        if self.side == "==0":
            ok = bool(np.all(np.asarray(self.values)[finite] == 0)) and finite.all()
            bad = not ok
        elif self.side == "<":
            ok, bad = hi < self.threshold, lo > self.threshold
        else:
            ok, bad = lo > self.threshold, hi < self.threshold
        if failed:
            ok = False
        status = "holds" if ok else ("opposite" if bad else "inconclusive")
        note = self.n_note + (f"; {failed} of {finite.size} instances failed (diverged or no "
                              f"value) and count against the claim" if failed else "")
        return dict(label=self.label, metric=self.metric, mean=mean, lo=lo, hi=hi, side=self.side,
                    threshold=self.threshold, unit=self.unit, status=status,
                    n=int(finite.sum()), n_note=note.lstrip("; "), failed=failed)


@dataclasses.dataclass
class Claim:
    id: str
    text: str
    figures: str
    tests: list[Test]
    condition: str = ""  # what a partial verdict is conditioned on

    def verdict(self) -> tuple[str, list[dict]]:
        rows = [t.evaluate() for t in self.tests]
        held = [r["status"] == "holds" for r in rows]
        if all(held):
            return "holds", rows
        if any(held):
            return "holds only under stated conditions", rows
        return "does not hold", rows


def _lowpass_K0_error(traj: dict[str, np.ndarray], axis: int, lam: float, dt: float) -> np.ndarray:
    """Per recorded instance: RMS of K − LP_λ(K⁰) over RMS of K, where LP_λ is the continuous
    first-order low-pass at λ (eq. 51) applied to the recorded K⁰, K the gain the controller used
    (eq. 50) — the relation of Fig. 7."""
    K0 = traj["K0"][:, :, axis]
    K = traj["K"][:, :, axis]
    a = math.exp(-lam * dt)

    def body(y, u):
        y = a * y + (1.0 - a) * u
        return y, y

    y0 = K0[:, 0]
    _, lp = jax.lax.scan(body, jnp.asarray(y0), jnp.asarray(K0[:, :-1].T))
    lp = np.concatenate([y0[None], np.asarray(lp)], axis=0).T
    return np.sqrt(np.mean((K - lp) ** 2, axis=1)) / np.sqrt(np.mean(K**2, axis=1))


def _envelope_active(res: Result) -> np.ndarray:
    """Per recorded instance: fraction of steps where the passivity power envelope (eq. 6) holds
    the stiffness below K_c + γ|f_h| (by more than 1 %) — Fig. 18's "PER suppresses too fast
    increasing stiffness"."""
    cfg = res.cfg
    i = cfg["force.axis"]
    K_c, gamma = cfg["admittance.K_c"][i], cfg["admittance.gamma"][i]
    target = K_c + gamma * np.abs(res.traj["f_meas"][1:, :, i])
    return np.mean(res.traj["K_d"][1:, :, i] < 0.99 * target, axis=1)


def _unless_diverged(r: dict[str, Result], name: str, values: np.ndarray) -> np.ndarray:
    """``values`` with the instances where scenario ``name`` diverged set to NaN."""
    return np.where(r[name].metrics["diverged"] > 0, np.nan, values)


def build_claims(r: dict[str, Result]) -> list[Claim]:
    M = lambda s, k: r[s].metrics[k]  # noqa: E731
    d = lambda a, b, k: M(a, k) - M(b, k)  # noqa: E731  paired difference per instance
    u = UNITS
    lam = r["paper-fig7"].cfg["controller.lam"][0]
    dt = r["paper-fig7"].cfg["sim.dt"]
    n_sub = r["paper-fig7"].traj["K"].shape[0] - 1
    sub = f"{n_sub} recorded instances"
    return [
        Claim("C1", "Conventional surface (eq. 9) tracks worse in human-leading than in "
              "human-following (Fig. 1e vs 1f)", "1e, 1f",
              [Test("vel_rmse(1e) − vel_rmse(1f) > 0", "vel_rmse",
                    d("paper-fig1e", "paper-fig1f", "vel_rmse"), ">", unit=u["vel_rmse"])]),
        Claim("C2", "The velocity surface (eq. 11) tracks worse still (Fig. 2 vs 1e)", "2, 1e",
              [Test("vel_rmse(2) − vel_rmse(1e) > 0", "vel_rmse",
                    d("paper-fig2", "paper-fig1e", "vel_rmse"), ">", unit=u["vel_rmse"])]),
        Claim("C3", "The proposed surface beats the conventional one in leading and works in "
              "both modes (Fig. 3 vs 1)", "3b, 3c, 1e, 1f",
              [Test("vel_rmse(3b) − vel_rmse(1e) < 0", "vel_rmse",
                    d("paper-fig3b", "paper-fig1e", "vel_rmse"), "<", unit=u["vel_rmse"]),
               Test("vel_rmse(3c) − vel_rmse(1f) < 0", "vel_rmse",
                    d("paper-fig3c", "paper-fig1f", "vel_rmse"), "<", unit=u["vel_rmse"]),
               Test(f"vel_rmse(3c) < {TRACKS * 1e3:g} mm/s (tracks in following)", "vel_rmse",
                    M("paper-fig3c", "vel_rmse"), "<", TRACKS, u["vel_rmse"])]),
        Claim("C4", "Under the large mass error a constant gain ignoring the time-varying "
              "admittance oscillates, the reachability gain (eqs. 30–32) does not (Fig. 5b vs "
              "5c)", "5b, 5c",
              [Test("chatter_tv(5b) − chatter_tv(5c) > 0", "chatter_tv",
                    d("paper-fig5-constant", "paper-fig5-proposed", "chatter_tv"), ">",
                    unit=u["chatter_tv"]),
               Test("chatter_hf(5b) − chatter_hf(5c) > 0", "chatter_hf",
                    d("paper-fig5-constant", "paper-fig5-proposed", "chatter_hf"), ">"),
               Test("vel_rmse(5b) − vel_rmse(5c) > 0", "vel_rmse",
                    d("paper-fig5-constant", "paper-fig5-proposed", "vel_rmse"), ">",
                    unit=u["vel_rmse"])]),
        Claim("C5", "A thin constant layer φ = 0.03 chatters where φ = 0.1 does not (Fig. 6 vs "
              "5c)", "6, 5c",
              [Test("chatter_tv(6) − chatter_tv(5c) > 0", "chatter_tv",
                    d("paper-fig6", "paper-fig5-proposed", "chatter_tv"), ">",
                    unit=u["chatter_tv"]),
               Test("chatter_hf(6) − chatter_hf(5c) > 0", "chatter_hf",
                    d("paper-fig6", "paper-fig5-proposed", "chatter_hf"), ">")]),
        Claim("C6", "The variable layer tracks well without trial-and-error and its gain is a "
              "low-pass of K⁰ (Fig. 7)", "7",
              [Test(f"vel_rmse(7) < {TRACKS * 1e3:g} mm/s", "vel_rmse",
                    M("paper-fig7", "vel_rmse"), "<",
                    TRACKS, u["vel_rmse"]),
               Test("chatter_tv(7) − chatter_tv(6) < 0 (smoother than the thin layer)",
                    "chatter_tv", d("paper-fig7", "paper-fig6", "chatter_tv"), "<",
                    unit=u["chatter_tv"]),
               Test("RMS(K − LP_λ K⁰)/RMS(K) < 0.01", "K vs low-pass of K⁰",
                    _lowpass_K0_error(r["paper-fig7"].traj, 0, lam, dt)[1:], "<", 0.01,
                    n_note=sub)]),
        Claim("C7", "Acceleration feedback gives smoother and more accurate tracking in leading "
              "and following, with the passivity constraint preserved (Fig. 8 vs 7)", "8b, 8c, 7",
              [Test("vel_rmse(8b) − vel_rmse(7) < 0", "vel_rmse",
                    d("paper-fig8-leading", "paper-fig7", "vel_rmse"), "<", unit=u["vel_rmse"]),
               Test("chatter_tv(8b) − chatter_tv(7) < 0", "chatter_tv",
                    d("paper-fig8-leading", "paper-fig7", "chatter_tv"), "<",
                    unit=u["chatter_tv"]),
               Test("vel_rmse(8c) − vel_rmse(8c without AFC) < 0", "vel_rmse",
                    d("paper-fig8-following", "paper-fig8-following-noafc", "vel_rmse"), "<",
                    unit=u["vel_rmse"]),
               Test("chatter_tv(8c) − chatter_tv(8c without AFC) < 0", "chatter_tv",
                    d("paper-fig8-following", "paper-fig8-following-noafc", "chatter_tv"), "<",
                    unit=u["chatter_tv"]),
               Test("passivity_violations(8c) = 0", "passivity_violations",
                    M("paper-fig8-following", "passivity_violations"), "==0", unit="steps")]),
        Claim("C8", "K = 70 oscillates while K = 20 tracks less accurately (Figs. 9–10)",
              "9, 10",
              [Test("chatter_tv(10) − chatter_tv(9) > 0", "chatter_tv",
                    d("paper-fig10", "paper-fig9", "chatter_tv"), ">", unit=u["chatter_tv"]),
               Test("chatter_hf(10) − chatter_hf(9) > 0", "chatter_hf",
                    d("paper-fig10", "paper-fig9", "chatter_hf"), ">"),
               Test("vel_rmse(9) − vel_rmse(10) > 0", "vel_rmse",
                    d("paper-fig9", "paper-fig10", "vel_rmse"), ">", unit=u["vel_rmse"])]),
        Claim("C9", "Lighter believed masses degrade the constant gain (Fig. 11 vs 9)", "11, 9",
              [Test("vel_rmse(11) − vel_rmse(9) > 0", "vel_rmse",
                    d("paper-fig11", "paper-fig9", "vel_rmse"), ">", unit=u["vel_rmse"])]),
        Claim("C10", "The variable gain improves on it but overshoots at the speed limit "
              "(Fig. 12 vs 11)", "12, 11",
              [Test("vel_rmse(12) − vel_rmse(11) < 0", "vel_rmse",
                    d("paper-fig12", "paper-fig11", "vel_rmse"), "<", unit=u["vel_rmse"]),
               Test(f"overspeed_max(12) > {OVERSHOOT * 1e3:g} mm/s", "overspeed_max",
                    M("paper-fig12", "overspeed_max"), ">", OVERSHOOT, u["overspeed_max"])]),
        # A diverged Fig. 13 instance neither "removes the overshoot" nor "oscillates": its
        # differences are left out (NaN) and a test of its own requires that none diverged.
        Claim("C11", "AFC removes the overshoot but unfiltered noisy acceleration oscillates "
              "(Fig. 13); the filter fixes it (Fig. 14)", "12, 13, 14",
              [Test("diverged(13) = 0 (oscillates, does not diverge)", "diverged",
                    M("paper-fig13", "diverged"), "==0"),
               Test("overspeed_max(13) − overspeed_max(12) < 0", "overspeed_max",
                    _unless_diverged(r, "paper-fig13", d("paper-fig13", "paper-fig12",
                                                         "overspeed_max")), "<",
                    unit=u["overspeed_max"]),
               Test("chatter_tv(13) − chatter_tv(14) > 0", "chatter_tv",
                    _unless_diverged(r, "paper-fig13", d("paper-fig13", "paper-fig14",
                                                         "chatter_tv")), ">",
                    unit=u["chatter_tv"]),
               Test("overspeed_max(14) − overspeed_max(12) < 0", "overspeed_max",
                    d("paper-fig14", "paper-fig12", "overspeed_max"), "<",
                    unit=u["overspeed_max"]),
               Test("vel_rmse(14) − vel_rmse(12) < 0", "vel_rmse",
                    d("paper-fig14", "paper-fig12", "vel_rmse"), "<", unit=u["vel_rmse"])]),
        Claim("C12", "A heavier believed link 3 (2.75 kg) still tracks (Fig. 16)", "16",
              [Test(f"vel_rmse(16) < {TRACKS * 1e3:g} mm/s", "vel_rmse",
                    M("paper-fig16", "vel_rmse"), "<",
                    TRACKS, u["vel_rmse"]),
               Test("diverged(16) = 0", "diverged", M("paper-fig16", "diverged"), "==0"),
               Test("vel_rmse(16) − vel_rmse(11) < 0 (better than constant K)", "vel_rmse",
                    d("paper-fig16", "paper-fig11", "vel_rmse"), "<", unit=u["vel_rmse"])]),
        Claim("C13", "Fig. 17 ordering of |ẋ − ẋ_c|: constant K (Fig. 9) > variable K without "
              "AFC (Fig. 12) > variable K with filtered AFC (Fig. 14)", "17 (9, 12, 14)",
              [Test("vel_rmse(9) − vel_rmse(12) > 0", "vel_rmse",
                    d("paper-fig9", "paper-fig12", "vel_rmse"), ">", unit=u["vel_rmse"]),
               Test("vel_rmse(12) − vel_rmse(14) > 0", "vel_rmse",
                    d("paper-fig12", "paper-fig14", "vel_rmse"), ">", unit=u["vel_rmse"]),
               Test("vel_p95_abs(9) − vel_p95_abs(12) > 0", "vel_p95_abs",
                    d("paper-fig9", "paper-fig12", "vel_p95_abs"), ">", unit=u["vel_p95_abs"]),
               Test("vel_p95_abs(12) − vel_p95_abs(14) > 0", "vel_p95_abs",
                    d("paper-fig12", "paper-fig14", "vel_p95_abs"), ">",
                    unit=u["vel_p95_abs"])]),
        Claim("C14", "Human-following position tracking with the stiffness regulated by the "
              "power envelope (Fig. 18)", "18",
              [Test(f"pos_rmse(18) < {POS_TRACKS * 1e3:g} mm (x tracks x_c)", "pos_rmse",
                    M("paper-fig18", "pos_rmse"), "<", POS_TRACKS, u["pos_rmse"]),
               Test("passivity_violations(18) = 0", "passivity_violations",
                    M("paper-fig18", "passivity_violations"), "==0", unit="steps"),
               Test("time fraction the envelope holds K_d below K_c + γ|f_h| > 0",
                    "envelope-active fraction", _envelope_active(r["paper-fig18"]), ">", 0.0,
                    n_note=sub)]),
    ]
