"""The paper's claims C1–C14 as statistical tests: each test a per-instance sample judged by the
95 % bootstrap confidence interval of its mean, each claim held when all its tests hold."""

from __future__ import annotations

import collections
import dataclasses
from typing import Any, Callable, Mapping

import numpy as np
import scipy.stats

from vacjax.studies import stats
from vacjax.sim import metrics as met
from vacjax.sim.metrics import UNITS

from .result import Result


BOOTSTRAP = 2000
TRACKS = 0.01  # m/s: "tracks" = vel_rmse below 10 % of ẋ_max (0.1 m/s)
OVERSHOOT = 0.005  # m/s: "overshoots" = |ẋ| beyond ẋ_max by more than 5 % of ẋ_max
POS_TRACKS = 0.005  # m: position tracking within 5 mm RMS
IN_LAYER = 0.5  # "σ stays in its layer": more than half of the scored time
# A chatter_tv difference within 1 % of the scenario's chatter_tv (≈ 2.5 N/s in Figs. 7–8) is no
# measurable difference: float32 rounding of the loop and the noise draws move such a difference
# by tens of per cent
CHATTER_EQUIVALENCE = 0.01
ALPHA = 0.05  # level of the two one-sided tests (TOST) of equivalence


def bootstrap_ci(values: np.ndarray, seed: int = 0, n_boot: int = BOOTSTRAP,
                 stat: Callable = np.mean) -> tuple[float, float, float]:
    """(statistic, 2.5 %, 97.5 %) of a per-instance sample by the percentile bootstrap."""
    est = stats.bootstrap_ci(values, stat, n_resamples=n_boot, seed=seed)
    return est.value, est.lo, est.hi


NO_DIFFERENCE = "no measurable difference"


def tost(values, margin: float) -> float:
    """p-value of the two one-sided t-tests (TOST) that the mean of ``values`` lies within
    ±``margin`` (Schuirmann 1987): the larger of the two one-sided p-values."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size < 2 or not margin > 0:
        return 1.0
    if np.all(v == v[0]):  # a constant sample: no spread to test, the value decides
        return 0.0 if abs(v[0]) < margin else 1.0
    lower = scipy.stats.ttest_1samp(v, -margin, alternative="greater").pvalue
    upper = scipy.stats.ttest_1samp(v, margin, alternative="less").pvalue
    return float(max(lower, upper))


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
    # equivalence margin (the test's units): where two one-sided t-tests (TOST, level ALPHA)
    # put the mean within ±margin the effect is below what the runs resolve, and the test reads
    # "no measurable difference" rather than held or failed; None: no equivalence test
    margin: float | None = None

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
        p_equiv = None
        if self.margin is not None and not failed:
            p_equiv = tost(self.values, self.margin)
            if p_equiv < ALPHA:
                status = NO_DIFFERENCE
        note = self.n_note + (f"; {failed} of {finite.size} instances failed (diverged or no "
                              f"value) and count against the claim" if failed else "")
        return dict(label=self.label, metric=self.metric, mean=mean, lo=lo, hi=hi, side=self.side,
                    threshold=self.threshold, unit=self.unit, status=status,
                    n=int(finite.sum()), n_note=note.lstrip("; "), failed=failed,
                    margin=self.margin, p_equivalence=p_equiv)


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
        if all(h or r["status"] == NO_DIFFERENCE for h, r in zip(held, rows)):
            return NO_DIFFERENCE, rows
        if any(held):
            return "holds only under stated conditions", rows
        return "does not hold", rows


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


def build_claims(r: Mapping[str, Result], partial: bool = False) -> list[Claim]:
    """The claims C1–C14 judged on the scenarios' results ``r`` (name → :class:`Result`).

    ``partial``: ``r`` may hold only some scenarios and no trajectories (a metrics-only run,
    as the sensitivity study makes): the claims whose scenarios are all present are built,
    each without its tests that read recorded trajectories."""
    claims = []
    for make in _makers(r):
        try:
            claims.append(make())
        except KeyError:
            if not partial:
                raise
    return claims


def claim_scenarios() -> dict[str, list[str]]:
    """{claim: the scenarios its tests compare}, read off the claims' own definitions."""
    out = {}
    for i in range(len(_makers({}))):
        rec = _Recorder()
        claim = _makers(rec)[i]()
        out[claim.id] = list(rec.read)
    return out


class _Recorder(dict):
    """A stand-in for the results that records which scenarios a claim reads."""

    def __init__(self):
        super().__init__()
        self.read: list[str] = []

    def __getitem__(self, name):
        if name not in self.read:
            self.read.append(name)
        metrics = collections.defaultdict(lambda: np.zeros(2))
        return Result(cfg=None, metrics=metrics, traj={}, sub_metrics={})


def _makers(r: Mapping[str, Result]) -> list[Callable[[], Claim]]:
    """One thunk per claim, each reading only its own scenarios of ``r``."""
    M = lambda s, k: r[s].metrics[k]  # noqa: E731
    d = lambda a, b, k: M(a, k) - M(b, k)  # noqa: E731  paired difference per instance
    u = UNITS

    def recorded(name: str) -> bool:
        return bool(r[name].traj)

    def sub(name: str) -> str:
        return f"{r[name].traj['f_meas'].shape[0] - 1} recorded instances"

    # C7's chatter differences: the equivalence margin (TOST) within which a difference of
    # chatter_tv is no measurable difference — CHATTER_EQUIVALENCE of Fig. 7's own chatter_tv
    chatter_margin = lambda: CHATTER_EQUIVALENCE * abs(float(np.nanmean(  # noqa: E731
        M("paper-fig7", "chatter_tv"))))
    makers = [
        lambda: Claim("C1", "Conventional surface (eq. 9) tracks worse in human-leading than in "
              "human-following (Fig. 1e vs 1f)", "1e, 1f",
              [Test("vel_rmse(1e) − vel_rmse(1f) > 0", "vel_rmse",
                    d("paper-fig1e", "paper-fig1f", "vel_rmse"), ">", unit=u["vel_rmse"])]),
        lambda: Claim("C2", "The velocity surface (eq. 11) tracks worse still (Fig. 2 vs 1e)", "2, 1e",
              [Test("vel_rmse(2) − vel_rmse(1e) > 0", "vel_rmse",
                    d("paper-fig2", "paper-fig1e", "vel_rmse"), ">", unit=u["vel_rmse"])]),
        lambda: Claim("C3", "The proposed surface beats the conventional one in leading and works in "
              "both modes (Fig. 3 vs 1)", "3b, 3c, 1e, 1f",
              [Test("vel_rmse(3b) − vel_rmse(1e) < 0", "vel_rmse",
                    d("paper-fig3b", "paper-fig1e", "vel_rmse"), "<", unit=u["vel_rmse"]),
               Test("vel_rmse(3c) − vel_rmse(1f) < 0", "vel_rmse",
                    d("paper-fig3c", "paper-fig1f", "vel_rmse"), "<", unit=u["vel_rmse"]),
               Test(f"vel_rmse(3c) < {TRACKS * 1e3:g} mm/s (tracks in following)", "vel_rmse",
                    M("paper-fig3c", "vel_rmse"), "<", TRACKS, u["vel_rmse"])]),
        lambda: Claim("C4", "Under the large mass error a constant gain ignoring the time-varying "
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
        lambda: Claim("C5", "A thin constant layer φ = 0.03 chatters where φ = 0.1 does not (Fig. 6 vs "
              "5c)", "6, 5c",
              [Test("chatter_tv(6) − chatter_tv(5c) > 0", "chatter_tv",
                    d("paper-fig6", "paper-fig5-proposed", "chatter_tv"), ">",
                    unit=u["chatter_tv"]),
               Test("chatter_hf(6) − chatter_hf(5c) > 0", "chatter_hf",
                    d("paper-fig6", "paper-fig5-proposed", "chatter_hf"), ">")]),
        lambda: Claim("C6", "The variable layer tracks well without trial-and-error and its gain is a "
              "low-pass of K⁰ (Fig. 7)", "7",
              [Test(f"vel_rmse(7) < {TRACKS * 1e3:g} mm/s", "vel_rmse",
                    M("paper-fig7", "vel_rmse"), "<",
                    TRACKS, u["vel_rmse"]),
               Test("chatter_tv(7) − chatter_tv(6) < 0 (smoother than the thin layer)",
                    "chatter_tv", d("paper-fig7", "paper-fig6", "chatter_tv"), "<",
                    unit=u["chatter_tv"]),
               # K = LP_λ(K⁰) holds by construction (eq. 50 is the filter), so the test asks
               # what it is for: that σ stays inside the layer φ = K/λ it sizes (eq. 51)
               Test(f"in_layer_frac(7) > {IN_LAYER:g} (σ inside the variable layer)",
                    "in_layer_frac", M("paper-fig7", "in_layer_frac"), ">", IN_LAYER,
                    u["in_layer_frac"])]),
        lambda: Claim("C7", "Acceleration feedback gives smoother and more accurate tracking in leading "
              "and following, with the passivity constraint preserved (Fig. 8 vs 7)", "8b, 8c, 7",
              [Test("vel_rmse(8b) − vel_rmse(7) < 0", "vel_rmse",
                    d("paper-fig8-leading", "paper-fig7", "vel_rmse"), "<", unit=u["vel_rmse"]),
               Test("chatter_tv(8b) − chatter_tv(7) < 0", "chatter_tv",
                    d("paper-fig8-leading", "paper-fig7", "chatter_tv"), "<",
                    unit=u["chatter_tv"], margin=chatter_margin()),
               Test("vel_rmse(8c) − vel_rmse(8c without AFC) < 0", "vel_rmse",
                    d("paper-fig8-following", "paper-fig8-following-noafc", "vel_rmse"), "<",
                    unit=u["vel_rmse"]),
               Test("chatter_tv(8c) − chatter_tv(8c without AFC) < 0", "chatter_tv",
                    d("paper-fig8-following", "paper-fig8-following-noafc", "chatter_tv"), "<",
                    unit=u["chatter_tv"], margin=chatter_margin()),
               Test("passivity_violations(8c) = 0", "passivity_violations",
                    M("paper-fig8-following", "passivity_violations"), "==0", unit="steps")]),
        lambda: Claim("C8", "K = 70 oscillates while K = 20 tracks less accurately (Figs. 9–10)",
              "9, 10",
              [Test("chatter_tv(10) − chatter_tv(9) > 0", "chatter_tv",
                    d("paper-fig10", "paper-fig9", "chatter_tv"), ">", unit=u["chatter_tv"]),
               Test("chatter_hf(10) − chatter_hf(9) > 0", "chatter_hf",
                    d("paper-fig10", "paper-fig9", "chatter_hf"), ">"),
               Test("vel_rmse(9) − vel_rmse(10) > 0", "vel_rmse",
                    d("paper-fig9", "paper-fig10", "vel_rmse"), ">", unit=u["vel_rmse"])]),
        lambda: Claim("C9", "Lighter believed masses degrade the constant gain (Fig. 11 vs 9)", "11, 9",
              [Test("vel_rmse(11) − vel_rmse(9) > 0", "vel_rmse",
                    d("paper-fig11", "paper-fig9", "vel_rmse"), ">", unit=u["vel_rmse"])]),
        lambda: Claim("C10", "The variable gain improves on it but overshoots at the speed limit "
              "(Fig. 12 vs 11)", "12, 11",
              [Test("vel_rmse(12) − vel_rmse(11) < 0", "vel_rmse",
                    d("paper-fig12", "paper-fig11", "vel_rmse"), "<", unit=u["vel_rmse"]),
               Test(f"overspeed_max(12) > {OVERSHOOT * 1e3:g} mm/s", "overspeed_max",
                    M("paper-fig12", "overspeed_max"), ">", OVERSHOOT, u["overspeed_max"])]),
        # A diverged Fig. 13 instance neither "removes the overshoot" nor "oscillates": its
        # differences are left out (NaN) and a test of its own requires that none diverged.
        lambda: Claim("C11", "AFC removes the overshoot but unfiltered noisy acceleration oscillates "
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
        lambda: Claim("C12", "A heavier believed link 3 (2.75 kg) still tracks (Fig. 16)", "16",
              [Test(f"vel_rmse(16) < {TRACKS * 1e3:g} mm/s", "vel_rmse",
                    M("paper-fig16", "vel_rmse"), "<",
                    TRACKS, u["vel_rmse"]),
               Test("diverged(16) = 0", "diverged", M("paper-fig16", "diverged"), "==0"),
               Test("vel_rmse(16) − vel_rmse(11) < 0 (better than constant K)", "vel_rmse",
                    d("paper-fig16", "paper-fig11", "vel_rmse"), "<", unit=u["vel_rmse"])]),
        lambda: Claim("C13", "Fig. 17 ordering of |ẋ − ẋ_c|: constant K (Fig. 9) > variable K without "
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
        lambda: Claim("C14", "Human-following position tracking with the stiffness regulated by the "
              "power envelope (Fig. 18)", "18",
              [Test(f"pos_rmse(18) < {POS_TRACKS * 1e3:g} mm (x tracks x_c)", "pos_rmse",
                    M("paper-fig18", "pos_rmse"), "<", POS_TRACKS, u["pos_rmse"]),
               Test("passivity_violations(18) = 0", "passivity_violations",
                    M("paper-fig18", "passivity_violations"), "==0", unit="steps"),
               *([Test("time fraction the envelope holds K_d below K_c + γ|f_h| > 0",
                       "envelope-active fraction", _envelope_active(r["paper-fig18"]), ">",
                       0.0, n_note=sub("paper-fig18"))] if recorded("paper-fig18") else [])]),
    ]
    return makers
