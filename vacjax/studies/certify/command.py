"""The ``vacjax certify`` command: the plan first, then the sequential batches (resumable), then
certificate.json and report.md."""

from __future__ import annotations

import pathlib
import sys

from vacjax import provenance


def register(sub) -> None:
    p = sub.add_parser("certify", help="bound P(failure) of a gain set on a distribution "
                       "(exact binomial, resumable)")
    p.add_argument("spec", help="certificate spec (TOML, see docs/certify.md)")
    p.add_argument("--out", required=True, help="output directory (resumes a run of the "
                   "same spec)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key of the spec's gain set")
    p.add_argument("--gains", default=None, metavar="FILE",
                   help="gains TOML layered over the spec's config (instead of its 'gains')")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=main)


def main(args) -> int:
    from vacjax import outputs
    from vacjax.studies import sweep

    from .spec import load_spec

    spec = load_spec(args.spec, tuple(args.set), gains=args.gains)
    out = outputs.check_dir(args.out)
    sweep.check_batch_memory("certify.batch", spec.certify["batch"], spec.cfg)
    from .report import plan_lines

    for line in plan_lines(spec):
        print(f"vacjax certify: {line}", file=sys.stderr)
    with outputs.exclusive(out, "certificate output"):
        return _main_locked(args, spec, pathlib.Path(out))


def _main_locked(args, spec, out: pathlib.Path) -> int:
    from .report import summary_lines, write
    from .run import run

    print(f"vacjax certify: {spec.cfg['sim.model']}, {spec.cfg['sim.duration']} s per instance "
          f"on {provenance.device()}", file=sys.stderr)
    ck = run(spec, out, progress=not args.no_progress)
    cert = write(spec, ck, out)
    for line in summary_lines(cert):
        print(line, file=sys.stderr)
    print(f"wrote {out}/certificate.json, report.md", file=sys.stderr)
    return 0
