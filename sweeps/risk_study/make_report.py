"""The risk study's report: loss curves of both tuning runs, per-distribution CVaR bars of the
three gain sets, and the certificate table — from the outputs of run.sh.

    python sweeps/risk_study/make_report.py out/risk_study sweeps/risk_study
"""

from __future__ import annotations

import json
import pathlib
import sys

import numpy as np


def main(out: pathlib.Path, dest: pathlib.Path) -> None:
    from vacjax.studies import figures, labels

    plt = figures.pyplot()
    ev = json.loads((out / "cvar" / "evaluation.json").read_text())
    shift = ev["shift"]
    names = {"paper": "paper", "mean": "mean-tuned", "cvar_constrained": "CVaR + overspeed "
             "constraint", "tuned": "CVaR-tuned"}
    order = [g for g in names if g in shift["gain_sets"]]
    lines = ["# Risk study: paper vs mean-tuned vs CVaR-tuned gains (gen3_planar3, experiment-"
             "like reading)", "",
             "Produced by `sweeps/risk_study/run.sh` (specs in this folder; docs/tune.md, "
             "docs/certify.md). Training: scenario paper-fig14 with the experiment-like sensors, "
             "random pushes up to 30 N into the speed limit.", ""]
    # loss curves
    with figures.style():
        fig, ax = plt.subplots(1, 1, figsize=(3.5, 2.4), constrained_layout=True)
        for run, lab in (("mean", "mean"), ("cvar_constrained", "CVaR$_{0.25}$ + overspeed ≤ 5 mm/s"),
                         ("cvar", "CVaR$_{0.25}$")):
            ck = json.loads(str(np.load(out / run / "checkpoint.npz")["__meta__"]))
            h = ck["history"]
            y = [r.get("objective", r["loss"]) for r in h]
            ax.plot([r["step"] for r in h], np.asarray(y) / y[0], label=lab)
        ax.set_xlabel("optimiser step")
        ax.set_ylabel("training objective / initial")
        ax.legend(fontsize=7)
        figures.save(fig, dest / "loss", "png")
    lines += ["![loss curves](loss.png)", ""]
    for run in ("mean", "cvar_constrained", "cvar"):
        tr = json.loads((out / run / "evaluation.json").read_text())["training"]
        rej = tr["rejected_steps"]
        lines.append(f"- {run} run: {tr['objective']} objective, gains of step {tr['best_step']} of "
                     f"{tr['steps']}" + (f"; steps {rej[0]}–{rej[-1]} rejected (non-finite "
                                         f"gradient)" if rej else "") + ".")
        for c in tr.get("constraints", []):
            lines.append(f"- {run} run, constraint `{c['constraint']}`: {c['initial']:.4g} → "
                         f"{c['final']:.4g}{'' if c['units'] == '1' else ' ' + c['units']} "
                         f"(worst training instance, step "
                         f"{c['step']}), {'holds' if c['holds'] else 'violated'} at the "
                         f"returned gains.")
    lines.append("")
    # per-distribution CVaR bars
    dists = list(shift["distributions"])
    metrics = shift["metrics"]
    with figures.style():
        fig, axes = plt.subplots(1, len(metrics), figsize=(2.2 * len(metrics), 2.6),
                                 constrained_layout=True)
        for ax, k in zip(np.atleast_1d(axes), metrics):
            lab = labels.metric(k)
            x = np.arange(len(dists) + 1)
            for j, g in enumerate(order):
                vals = [shift["training"][g][k]["cvar"]] + [
                    shift["distributions"][d]["gain_sets"][g]["metrics"][k]["cvar"]
                    for d in dists]
                vals = [np.nan if v is None else lab.scale * v for v in vals]
                w = 0.8 / len(order)
                ax.bar(x + (j - (len(order) - 1) / 2) * w, vals, w, label=names[g])
            ax.set_xticks(x, ["training"] + [d.replace("_", "\n") for d in dists], fontsize=6)
            ax.set_title(f"{lab.text} CVaR$_{{{shift['alpha']:g}}}$", fontsize=7)
            unit = lab.shown_units if lab.shown_units not in ("", "1") else ""
            ax.set_ylabel(unit)
        np.atleast_1d(axes)[0].legend(fontsize=6)
        figures.save(fig, dest / "cvar_bars", "png")
    lines += ["## Held-out distributions", "",
              f"CVaR over the worst {shift['alpha']:g} of {shift['batch']} instances per "
              f"distribution (mean in brackets); Δ = paired difference against the paper's "
              f"gains with its 95 % bootstrap CI; gap = held-out minus training distribution.",
              "", "![CVaR bars](cvar_bars.png)", ""]
    for k in metrics:
        lab = labels.metric(k)
        unit = lab.shown_units
        lines += [f"**{lab.text}** ({unit})", "",
                  "| distribution | " + " | ".join(names[g] for g in order) + " |",
                  "|---|" + "---|" * len(order)]
        for d in dists:
            cells = []
            for g in order:
                r = shift["distributions"][d]["gain_sets"][g]
                s = r["metrics"][k]
                f = (lambda v: "—" if v is None else lab.format(v))
                cell = f"{f(s['cvar'])} ({f(s['mean'])}), gap {f(s['gap']['cvar'])}"
                p = s.get("vs_paper")
                if p and p.get("cvar_diff") is not None:
                    lo, hi = p["cvar_diff_ci95"]
                    cell += f"; Δ {lab.format(p['cvar_diff'])} [{lab.format(lo)}, {lab.format(hi)}]"
                if r["failed"]:
                    cell += f"; {r['failed']} failed"
                cells.append(cell)
            lines.append(f"| {d} | " + " | ".join(cells) + " |")
        lines.append("")
    # certificates
    lines += ["## Certificates (ε = 10⁻³, β = 0.05, 4 s instances)", "",
              "| shift | gains | status | failures / n | upper bound | per mode | run s |",
              "|---|---|---|---|---|---|---|"]
    for d in ("heavier_payload", "larger_model_error"):
        for g, lab in (("paper", "paper"), ("mean", "mean-tuned"),
                       ("cvar_constrained", "CVaR + overspeed constraint"), ("cvar", "CVaR-tuned")):
            p = out / f"cert_{d}_{g}" / "certificate.json"
            if not p.exists():
                lines.append(f"| {d} | {lab} | not run | | | | |")
                continue
            c = json.loads(p.read_text())
            modes = ", ".join(f"{m} {r['failures']}" for m, r in c["per_mode"].items())
            lines.append(f"| {d} | {lab} | {c['status']} | {c['failures']} / {c['n']} | "
                         f"{c['upper_bound']:.3g} | {modes} | {c['run_seconds']:.0f} |")
    lines.append("")
    (dest / "report.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main(pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]))
