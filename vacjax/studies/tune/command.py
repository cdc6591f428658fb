"""The ``vacjax tune`` command: its options, the memory check of the batches, and the study's
summary on stderr."""

from __future__ import annotations

import sys

from vacjax import provenance

from .heldout import heldout_summary, shift_lines
from .spec import load_spec
from .study import constraint_lines, run_study


def register(sub) -> None:
    p = sub.add_parser("tune", help="tune gains by gradient descent through the batched loop")
    p.add_argument("spec", help="tuning spec (TOML, see docs/tune.md)")
    p.add_argument("--out", required=True, help="output directory (resumes if it holds a "
                   "checkpoint of the same spec)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key of the spec's base config")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-eval", action="store_true", help="skip the held-out evaluation")
    from vacjax.studies import figures

    figures.add_format_argument(p)
    p.set_defaults(func=main)


def main(args) -> int:
    from vacjax import outputs

    from vacjax.studies import sweep

    spec = load_spec(args.spec, tuple(args.set))
    out = outputs.check_dir(args.out)
    if spec.evaluation is not None:  # said before the work, and again with the results
        for name, d in spec.evaluation["distributions"].items():
            if d["same_as_training"]:
                print(f"vacjax tune: warning: evaluation.distributions.{name} is identical to "
                      f"the training distribution (same config and [random]); it measures no "
                      f"shift", file=sys.stderr)
    # the backward pass keeps checkpointed segments as well: at least twice the forward need
    sweep.check_batch_memory("train.batch", spec.train["batch"], spec.cfg, factor=2.0)
    sweep.check_batch_memory("heldout.batch", spec.heldout["batch"], spec.cfg)
    with outputs.exclusive(out, "tuning output"):
        return _main_locked(args, spec)


def _main_locked(args, spec) -> int:
    risk = spec.tune["objective"]
    if risk == "cvar":
        risk = f"CVaR over the worst {spec.tune['alpha']:g} of the batch"
    print(f"vacjax tune: objective {risk}"
          + (f", constraints {', '.join(c.text for c in spec.constraints)} (augmented "
             f"Lagrangian, ρ = {spec.tune['penalty']:g})" if spec.constraints else ""),
          file=sys.stderr)
    print(f"vacjax tune: {len(spec.params)} trainable keys "
          f"({', '.join(p.key for p in spec.params)}), batch {spec.train['batch']}, "
          f"{spec.cfg['sim.duration']} s horizon, {spec.train['steps']} steps on "
          f"{provenance.device()}", file=sys.stderr)
    ck = run_study(spec, args.out, progress=not args.no_progress,
                   evaluate_heldout=not args.no_eval, fmt=args.format)
    for line in constraint_lines(ck.get("constraints", [])):
        print(line, file=sys.stderr)
    if "evaluation" in ck:
        for line in heldout_summary(ck["evaluation"]):
            print(line, file=sys.stderr)
        if "shift" in ck["evaluation"]:
            for line in shift_lines(ck["evaluation"]["shift"]):
                print(line, file=sys.stderr)
    print(f"wrote {args.out}/gains.toml, config.toml, history.nc, loss.{args.format}"
          f"{', evaluation.json' if 'evaluation' in ck else ''}", file=sys.stderr)
    return 0
