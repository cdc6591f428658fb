"""A whole tuning study: train (or resume), then write the tuned gains, the history and the
held-out evaluation."""

from __future__ import annotations

import json
import math
import os
import pathlib

from vacjax import provenance

from .heldout import evaluate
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
    note = (f"vacjax tune: gains of the lowest training loss ({ck['best']:.6g}, step "
            f"{ck['best_step']}); translational axes tuned, rotational rows as configured.\n"
            f"Use: vacjax simulate --config {out / 'config.toml'}  (full config), or layer this "
            f"file over the study's base config with --config.")
    write_gains(out / "gains.toml", spec, over, note)
    (out / "config.toml").write_text(cfg_tuned.to_toml())
    write_history(out / "history.nc", spec, ck["history"])
    plot_history(out / "loss", ck["history"], fmt)
    if evaluate_heldout:
        ev = evaluate(spec, cfg_tuned, progress=progress)
        ev["training"] = {"steps": ck["step"], "best_step": ck["best_step"],
                          "best_loss": ck["best"], "stopped": ck["stopped"],
                          "rejected_steps": [h["step"] for h in ck["history"]
                                             if not h["accepted"]],
                          "normalisers": {k: float(v) for k, v in ck["norms"].items()}}
        ev.update(provenance.provenance())
        (out / "evaluation.json").write_text(json.dumps(ev, indent=1, default=str))
        ck["evaluation"] = ev
    return ck
