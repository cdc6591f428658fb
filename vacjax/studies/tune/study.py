"""A whole tuning study: train (or resume), then write the tuned gains, the history and the
held-out evaluation."""

from __future__ import annotations

import json
import math
import os
import pathlib

from vacjax import provenance

from .heldout import evaluate, evaluate_shift
from .outputs import plot_history, tuned_config, write_gains, write_history
from .spec import TuneSpec
from .training import train


def run_study(spec: TuneSpec, out: str | os.PathLike, *, stop_after=None, progress=True,
              evaluate_heldout: bool = True, fmt: str = "png") -> dict:
    """train → gains.toml, config.toml, history.nc, loss.png, evaluation.json in ``out``."""
    out = pathlib.Path(out)
    ck = train(spec, out, stop_after=stop_after, progress=progress)
    finished = ck["step"] >= spec.train["steps"] or ck["stopped"] is not None
    if not finished:
        return ck
    best = ck["best_z"] if math.isfinite(ck["best"]) else ck["z"]
    cfg_tuned, over = tuned_config(spec, best)
    what = (f"lowest training {spec.tune['objective']} loss" if not spec.constraints else
            "lowest training objective among the steps meeting every constraint"
            if ck.get("best_feasible") else "smallest constraint violation (none was met)")
    note = (f"vacjax tune: gains of the {what} ({ck['best']:.6g}, step "
            f"{ck['best_step']}); translational axes tuned, rotational rows as configured.\n"
            f"Use: vacjax simulate --config {out / 'config.toml'}  (full config), or layer this "
            f"file over the study's base config with --config.")
    write_gains(out / "gains.toml", spec, over, note)
    (out / "config.toml").write_text(cfg_tuned.to_toml())
    write_history(out / "history.nc", spec, ck["history"])
    plot_history(out / "loss", ck["history"], fmt)
    ck["constraints"] = constraint_report(spec, ck)
    if evaluate_heldout:
        ev = evaluate(spec, cfg_tuned, progress=progress)
        ev["training"] = {"steps": ck["step"], "best_step": ck["best_step"],
                          "best_loss": ck["best"], "stopped": ck["stopped"],
                          "rejected_steps": [h["step"] for h in ck["history"]
                                             if not h["accepted"]],
                          "normalisers": {k: float(v) for k, v in ck["norms"].items()},
                          "objective": spec.tune["objective"], "alpha": spec.tune["alpha"],
                          "constraints": ck["constraints"]}
        if spec.evaluation is not None:
            sets = {"paper": {}, "tuned": over,
                    **{n: g["overrides"] for n, g in spec.evaluation["gains"].items()}}
            ev["shift"] = evaluate_shift(spec, sets, progress=progress)
            ev["shift"]["tuned_objective"] = spec.tune["objective"]
            ev["shift"]["gain_files"] = {n: g["path"]
                                         for n, g in spec.evaluation["gains"].items()}
        ev.update(provenance.provenance())
        (out / "evaluation.json").write_text(json.dumps(ev, indent=1, default=str))
        ck["evaluation"] = ev
    return ck


def constraint_report(spec: TuneSpec, ck: dict) -> list[dict]:
    """Each constraint on the training batch at the initial and at the returned gains (the
    history row of the best step: the values the training saw there) and whether it holds."""
    hist = ck["history"]
    if not spec.constraints or not hist:
        return []
    by_step = {h["step"]: h for h in hist}
    end = by_step.get(ck["best_step"], hist[-1])
    out = []
    for j, c in enumerate(spec.constraints):
        v0, v1 = hist[0][f"constraint_{c.metric}"], end[f"constraint_{c.metric}"]
        out.append({"constraint": c.text, "metric": c.metric, "units": c.units,
                    "bound": c.bound, "initial": v0, "initial_holds": c.holds(v0),
                    "final": v1, "holds": c.holds(v1), "step": end["step"],
                    "multiplier": ck.get("multipliers", [0.0] * (j + 1))[j],
                    "has_gradient": c.has_gradient})
    return out


def constraint_lines(report: list[dict]) -> list[str]:
    """One line per constraint: initial → final value (worst training instance), holds or not."""
    lines = []
    for r in report:
        state = "holds" if r["holds"] else "VIOLATED"
        unit = "" if r["units"] == "1" else f" {r['units']}"
        lines.append(f"constraint {r['constraint']}: {r['initial']:.4g} → {r['final']:.4g}"
                     f"{unit} at step {r['step']} (worst training instance): {state}"
                     + ("" if r["has_gradient"] else " (no gradient: a count, only its "
                        "multiplier acts)"))
    return lines
