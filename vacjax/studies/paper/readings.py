"""The paper's claims under two readings of the experiment-like figures, and the ablation that
names the modelling factor deciding a verdict (``vacjax paper``).

* **idealised** — exact, instantaneous sensors (the accelerometer reads this step's ẍ, eq. 52's
  loop solved in the step, wherever the filter chain is affine), no actuator lag, no friction:
  :func:`vacjax.setup.scenarios.paper.idealised`.
* **experiment-like** — the catalogue's scenarios as shipped, with
  :data:`vacjax.setup.scenarios.paper.EXPERIMENT_LIKE` (FT 300 at 100 Hz, 8 ms late; accelerometer
  one step late through 200 Hz; 1 ms torque latency and 100 Hz lag; joint friction).

Figs. 1–7 have no sensor model, so both readings share their runs; Fig. 8 (AFC) reads the
exact accelerometer in the idealised reading. A claim that does not hold, or
holds only in part, under either reading gets an ablation: each factor of the experiment-like set
reverted to ideal on its own, the claim re-judged — the factors whose reversal moves the verdict
are the ones that decide it. (The accelerometer's timing — exact vs one step late — and the 1 ms
torque latency need programs of their own; the idealised reading shows them together.)
"""

from __future__ import annotations

import math
import pathlib
from typing import Any, Callable

import numpy as np

from vacjax.setup import config as config_lib
from vacjax.setup.scenarios import paper as ps

READINGS = ("idealised", "experiment-like")

# One factor of the experiment-like set reverted to ideal, the others kept. Each is reverted by
# values that make its stage the identity in float32 — a lag pole e^{−2π·10⁹·Δt} = 0, an F/T
# sample every step with no latency, friction of 10⁻³⁰ N·m (below the resolution of any torque)
# — so the stage stays compiled in and every ablation reuses the experiment-like programs
# instead of compiling its own (the 1 ms torque latency, a delay line, is kept for that reason).
IDENTITY_HZ = 1e9
ABLATIONS: dict[str, dict[str, Any]] = {
    "F/T sampling (100 Hz held, 8 ms)": {"sensor.ft_rate_hz": None, "sensor.ft_delay": 0.0},
    "accelerometer bandwidth (200 Hz)": {"sensor.accel_bandwidth_hz": IDENTITY_HZ},
    "torque lag (100 Hz)": {"actuator.bandwidth_hz": IDENTITY_HZ},
    "joint friction": {"plant.friction_viscous": 1e-30, "plant.friction_coulomb": 1e-30},
}


def _revert(cfg: config_lib.Config, over: dict[str, Any]) -> config_lib.Config:
    flat = dict(cfg.raw)
    for key, value in over.items():
        if key == "sensor.ft_rate_hz":
            value = 1.0 / cfg["sim.dt"]  # a sample every step
        elif key.startswith("plant.friction_"):
            value = [value] * len(cfg[key])
        flat[key] = value
    return config_lib.resolve(flat, scenario=cfg.scenario)


def idealised_configs(cfgs: dict[str, config_lib.Config]) -> dict[str, config_lib.Config]:
    """The scenarios whose idealised reading differs from the shipped one, idealised."""
    out = {}
    for name, cfg in cfgs.items():
        flat = ps.idealised(cfg.raw)
        if not cfg["controller.afc"]:  # the accelerometer is read by AFC only
            flat["sensor.accel"] = cfg["sensor.accel"]
        ideal = config_lib.resolve(flat, scenario=cfg.scenario)
        if ideal.values != cfg.values:
            out[name] = ideal
    return out


def run_readings(run_all: Callable, cfgs, n, n_record, seed, quick, log,
                 on_shipped: Callable | None = None) -> dict[str, dict]:
    """{reading: {scenario: Result}} (Figs. 1–8 shared); ``on_shipped(results)`` is called
    with the shipped scenarios' results before the idealised reading runs."""
    ideal_cfgs = idealised_configs(cfgs)
    # the idealised reading's programs compile alongside the shipped ones
    shipped = run_all(cfgs, n, n_record, seed, quick, log=log, prepare_also=[ideal_cfgs])
    if on_shipped is not None:
        on_shipped(shipped)
    log(f"  idealised reading: {len(ideal_cfgs)} scenarios re-run ({', '.join(ideal_cfgs)})")
    ideal = run_all(ideal_cfgs, n, n_record, seed, quick, log=log)
    return {"idealised": {**shipped, **ideal}, "experiment-like": shipped}


def _needs_ablation(verdicts: dict[str, dict[str, str]], cid: str) -> bool:
    return any(verdicts[r][cid] != "holds" for r in READINGS)


def ablate(run_all: Callable, build_claims: Callable, cfgs, results, verdicts, n, n_record,
           seed, quick, log, together: bool = False) -> dict[str, dict[str, Any]]:
    """{claim: {"factors": {factor: verdict with that factor reverted}, "deciding": [...]}} for
    the claims of the experiment-like figures that do not fully hold under some reading.
    Only the scenarios of those claims' figures are re-run, with the experiment-like runs'
    instance counts, so their compiled programs are reused."""
    exp_names = list(idealised_configs(cfgs))
    claims_exp = {c.id: c for c in build_claims(results["experiment-like"])}
    todo = [cid for cid, c in claims_exp.items() if _needs_ablation(verdicts, cid)
            and any(name.replace("paper-", "") in _figure_names(c.figures) for name in exp_names)]
    if not todo:
        return {}
    figures = set().union(*(_figure_names(claims_exp[cid].figures) for cid in todo))
    exp_names = [name for name in exp_names if name.replace("paper-", "") in figures]
    out = {cid: {"factors": {}, "deciding": []} for cid in todo}
    abl = {factor: {name: _revert(cfgs[name], over) for name in exp_names}
           for factor, over in ABLATIONS.items()}
    runs = {}
    if together:  # every factor's scenarios in one batch per program (a launch-bound device)
        log(f"  ablation: {', '.join(abl)} each reverted to ideal")
        every = run_all({f"{name}|{i}": cfg for i, a in enumerate(abl.values())
                         for name, cfg in a.items()}, n, n_record, seed, quick, log=log)
        runs = {factor: {name: every[f"{name}|{i}"] for name in a}
                for i, (factor, a) in enumerate(abl.items())}
    for i, (factor, abl_cfgs) in enumerate(abl.items()):
        if factor not in runs:
            log(f"  ablation: {factor} reverted to ideal")
            later = list(abl.values())[1:] if i == 0 else []  # every factor's programs at once
            runs[factor] = run_all(abl_cfgs, n, n_record, seed, quick, log=log,
                                   prepare_also=later)
        r = {**results["experiment-like"], **runs[factor]}
        for c in build_claims(r):
            if c.id in out:
                v, _ = c.verdict()
                out[c.id]["factors"][factor] = v
                if v != verdicts["experiment-like"][c.id]:
                    out[c.id]["deciding"].append(factor)
    return out


def _figure_names(figures: str) -> set[str]:
    return {"fig" + f.strip().split(" ")[0] for f in figures.replace("(", ",").replace(")", ",")
            .split(",") if f.strip()}


# --------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------


def md_cell(text: str) -> str:
    """Text safe inside a markdown table cell (a bare | ends the cell)."""
    return str(text).replace("\\", "\\\\").replace("|", "\\|").replace("\n", " ")


def _fmt(x) -> str:
    if x is not None and math.isinf(x):
        return "inf" if x > 0 else "-inf"
    if x is None or not math.isfinite(x):
        return "nan"
    return f"{x:.3g}" if abs(x) >= 1e-3 or x == 0 else f"{x:.2e}"


def _tests(rows) -> str:
    return "<br>".join(md_cell(f"{r['label']}: {_fmt(r['mean'])} [{_fmt(r['lo'])}, "
                               f"{_fmt(r['hi'])}] {r['unit']} — {r['status']}"
                               + _margin(r)) for r in rows)


def _margin(r) -> str:
    """' (equivalence margin ±m, TOST p = …)' for a test with an equivalence margin."""
    if r.get("margin") is None or r.get("p_equivalence") is None:
        return ""
    return (f" (equivalence margin ±{_fmt(r['margin'])} {r['unit']}, TOST p = "
            f"{_fmt(r['p_equivalence'])})")


SUMMARY_METRICS = ("vel_rmse", "vel_p95_abs", "pos_rmse", "ref_pos_rmse", "chatter_tv",
                   "chatter_hf", "overspeed_max", "passivity_violations", "diverged")


def _median(x) -> float:
    """Median over instances with a diverged instance (NaN) as the worst value (+inf), so a
    scenario whose instances mostly fail never shows a good median."""
    from vacjax.studies.heatmap import quantile

    x = np.asarray(x, float)
    return float(quantile(np.where(np.isnan(x), np.inf, x), 0.5))


def _failed(x) -> str:
    """' (k/n diverged: CI over the finished)' where some instances scored NaN."""
    x = np.asarray(x, float)
    k = int(np.sum(~np.isfinite(x)))
    return f" ({k}/{x.size} diverged: CI over the finished)" if k else ""


def write_report(out: pathlib.Path, results, claims, ablation, meta, summary_metrics, units,
                 bootstrap_ci, fig17, thresholds, sensitivity=None) -> dict[str, Any]:
    """REPORT.md: verdicts under both readings with CIs, the deciding factors, every scenario's
    medians under both readings. Returns {claim: {reading: verdict and tests}}."""
    verdicts: dict[str, Any] = {}
    by_reading = {rd: {c.id: (c, *c.verdict()) for c in claims[rd]} for rd in READINGS}
    ids = [c.id for c in claims["experiment-like"]]
    lines = [
        "# Reproducing Chen & Ro (2023) with vacjax",
        "",
        f"Generated by `vacjax paper` with the current code: {meta['instances']} randomised "
        f"instances per scenario{' — QUICK run: short horizons, verdicts not meaningful, figures at 100 dpi' if meta['quick'] else ''}, "
        f"seed {meta['seed']}, {meta['wall_s']:.0f} s on {meta['device']}.",
        "",
        f"Commit {meta.get('commit') or '?'}; sources digest "
        f"{meta.get('sources', {}).get('digest', '?')} over "
        f"{meta.get('sources', {}).get('files', '?')} files "
        "(`vacjax.studies.paper.command.SOURCES`); "
        + ", ".join(f"{k} {v}" for k, v in meta.get("versions", {}).items()) + ".",
        "",
        "Two readings of the experiment-like figures (9–18) and of Fig. 8's acceleration "
        "feedback; Figs. 1–7 have no sensor model and are the same run under both:",
        "",
        "* **idealised** — exact, instantaneous sensors (accelerometer reads this step's ẍ: eq. "
        "52's loop solved in the step; one step late where the PSMF is in the chain, which has no "
        "closed form), no actuator lag, no friction.",
        "* **experiment-like** — FT 300 sampled at 100 Hz and held, 8 ms late, 0.1 N per sample; "
        "accelerometer one step late through a 200 Hz low-pass; 1 ms torque latency and a 100 Hz "
        "torque lag; joint friction unknown to the controller (sources in "
        "`vacjax/setup/scenarios/paper.py`).",
        "",
        "Randomisation per instance (paired across scenarios): true link masses × U(0.9, 1.1), "
        "force time-warped ≤ 0.1 s and scaled U(0.9, 1.1); Figs. 9–18 also F/T noise U(0.05, "
        "0.15) N per 100-Hz sample (a density of 0.0141 N/√Hz at 0.1 N, which the idealised "
        "reading's 1-kHz samples keep: ×√10 per sample, the same in-band noise in both "
        "readings), accelerometer noise U(0.05, 0.2) m/s², and in the experiment-like "
        "reading friction × U(0.5, 1.5). Statistic: mean with a 95 % percentile-bootstrap CI. A test "
        "*holds* when its whole CI is on the claimed side; a claim holds when all its tests do. "
        "A test with an equivalence margin (C7's chatter differences: 1 % of Fig. 7's chatter_tv, "
        "below what float32 rounding and the noise draws resolve) reads *no measurable "
        "difference* when two one-sided t-tests (TOST, 5 %) put its mean within the margin; a "
        "claim whose other tests hold then reads so too.",
        "",
        "## Verdicts",
        "",
        "| claim | figures | idealised | experiment-like | "
        + ("deciding assumptions (sensitivity study) |" if sensitivity else
           "deciding factor (ablation) |"),
        "|---|---|---|---|---|",
    ]
    for cid in ids:
        c = by_reading["experiment-like"][cid][0]
        v = {rd: by_reading[rd][cid][1] for rd in READINGS}
        verdicts[cid] = {rd: dict(verdict=by_reading[rd][cid][1], tests=by_reading[rd][cid][2])
                         for rd in READINGS}
        verdicts[cid]["text"] = c.text
        a = ablation.get(cid)
        if a is not None:
            dec = ", ".join(a["deciding"]) or "none of the sensor/actuator/friction factors alone"
            verdicts[cid]["ablation"] = a
        elif any(x != "holds" for x in v.values()):
            dec = "not a sensor/actuator/friction effect (Figs. 1–8: no sensor model)"
        else:
            dec = ""
        if sensitivity and cid in sensitivity["claims"]:
            dec = sensitivity["claims"][cid]["statement"]
            verdicts[cid]["sensitivity"] = {k: sensitivity["claims"][cid][k] for k in (
                "statement", "deciding_factor", "ranking", "held_fraction")}
        lines.append(f"| **{cid}** {md_cell(c.text)} | {md_cell(c.figures)} | "
                     f"**{v['idealised']}** | **{v['experiment-like']}** | {md_cell(dec)} |")
    for rd in READINGS:
        lines += ["", f"## Tests, {rd} reading", "", "| claim | tests (mean [95 % CI], status) |",
                  "|---|---|"]
        for cid in ids:
            _, verdict, rows = by_reading[rd][cid]
            lines.append(f"| **{cid}** ({md_cell(verdict)}) | {_tests(rows)} |")
    if sensitivity:
        sm = sensitivity["meta"]
        lines += ["", "## Deciding assumptions", "",
                  f"From `vacjax sensitivity {sm['spec_path']}`"
                  f"{' --quick' if sm['quick'] else ''} (Morris screening of "
                  f"{len(sm['spec']['factors'])} factors, Sobol' indices of "
                  f"{', '.join(sm['sobol_factors']) or 'none'}; {sm['spec']['instances']} "
                  f"instances per point; commit {sm['commit'] or '?'}, sources "
                  f"{sm['source_digest']}; docs/sensitivity.md):", ""]
        lines += [f"* {md_cell(c['statement'])}" for c in sensitivity["claims"].values()]
    if ablation:
        lines += ["", "## Ablations", "",
                  "Each factor of the experiment-like set reverted to ideal alone; the verdict of "
                  "the claim with it reverted:", "",
                  "| claim | " + " | ".join(md_cell(f) for f in ABLATIONS) + " |",
                  "|---|" + "---|" * len(ABLATIONS)]
        for cid, a in ablation.items():
            lines.append(f"| {cid} | " + " | ".join(md_cell(a["factors"].get(f, "")) for f in
                                                     ABLATIONS) + " |")
    lines += ["", "## Fig. 17", "", "![Fig. 17](fig17.png)", ""]
    for rd in READINGS:
        for lab, s in fig17:
            v = results[rd][s].metrics["vel_rmse"]
            mean, lo, hi = bootstrap_ci(v)
            p = results[rd][s].metrics["vel_p95_abs"]
            lines.append(f"* {rd}, {lab.replace(chr(10), ' ')}: vel_rmse {_fmt(mean)} m/s "
                         f"[{_fmt(lo)}, {_fmt(hi)}]{_failed(v)}, median vel_p95_abs "
                         f"{_fmt(_median(p))} m/s")
    for rd in READINGS:
        lines += ["", f"## Every scenario, {rd} (median over instances, a diverged instance "
                  "counted as the worst value: `inf` where most diverged; `diverged` as a "
                  "fraction)", "", "| scenario | " + " | ".join(summary_metrics) + " |",
                  "|---|" + "---|" * len(summary_metrics)]
        for name, res in results[rd].items():
            vals = []
            for k in summary_metrics:
                x = res.metrics[k]
                vals.append(_fmt(float(np.nanmean(x))) if k == "diverged" else _fmt(_median(x)))
            lines.append(f"| {name} | " + " | ".join(vals) + " |")
    lines += ["", "Units: " + ", ".join(f"{k} {units[k]}" for k in summary_metrics), "",
              "## Gallery", "", "Experiment-like reading in this folder, idealised Figs. 9–18 "
              "in `idealised/`.", ""]
    for fig in list(ps.FIGURES) + ["fig17"]:
        lines.append(f"* [{fig}]({fig}.png)")
    lines += ["", "## Choices the paper leaves out", "",
              "From `vacjax/setup/scenarios/paper.py` and `vacjax/setup/scenarios/base.py`:", "",
              "```", (ps.__doc__ or "").strip(), "```", "", thresholds, ""]
    (out / "REPORT.md").write_text("\n".join(lines))
    return verdicts
