"""The ``vacjax paper`` command: its options, and the run that writes the gallery, REPORT.md,
verdicts.json and metrics.npz under both readings."""

from __future__ import annotations

import json
import pathlib
import sys
import time

import numpy as np

from vacjax import provenance
from vacjax.setup import config as config_lib
from vacjax.setup.scenarios import paper as ps
from vacjax.sim.metrics import UNITS

from . import readings
from .claims import OVERSHOOT, POS_TRACKS, TRACKS, bootstrap_ci, build_claims
from .gallery import FIG17, FIG_TITLES, _plot_columns, plot_fig17
from .readings import SUMMARY_METRICS
from .run import (QUICK_DPI, QUICK_INSTANCES, batch_recordings, check_memory, load_configs,
                  run_all)


# The sources whose code makes REPORT.md and verdicts.json: every module the paper run imports
# (tests/test_paper.py checks the list covers them) and the models it loads. Their digest is
# recorded with the results, and a test compares a committed report's with today's.
SOURCES = (
    "__init__.py", "api.py", "cf.py", "choices.py", "compile_progress.py", "errors.py",
    "outputs.py", "provenance.py", "types.py", "xla_flags.py",
    "control/*.py", "plant/*.py", "plant/**/*.py", "sim/*.py", "setup/*.py",
    "setup/scenarios/*.py", "studies/__init__.py", "studies/paper/*.py", "studies/stats.py",
    "studies/figures.py", "studies/heatmap.py", "studies/labels.py", "studies/sharding.py",
    "studies/sweep/*.py", "data/*.json", "data/models/*.xml",
)
REGENERATE = "python -m vacjax paper --out sweeps/paper"


def sources() -> dict[str, object]:
    """The digest of :data:`SOURCES` as the results record it."""
    return {**provenance.files_digest(SOURCES), "patterns": list(SOURCES),
            "regenerate": REGENERATE}


def register(sub) -> None:
    p = sub.add_parser("paper", help="reproduce the paper: figure gallery + claims C1–C14 over "
                                     "randomised instances (REPORT.md)")
    p.add_argument("--out", default="out/paper", help="output directory")
    p.add_argument("--instances", type=int, default=None,
                   help=f"randomised instances per scenario (default 256; --quick {QUICK_INSTANCES})")
    p.add_argument("--record", type=int, default=16,
                   help="randomised instances per scenario whose trajectories are recorded")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the draws")
    p.add_argument("--quick", action="store_true",
                   help="few instances, short horizons (CI smoke run; verdicts not meaningful)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--sensitivity", default=None, metavar="JSON",
                   help="a `vacjax sensitivity` result (sensitivity.json) whose deciding-"
                        "assumption statements REPORT.md gives per claim")
    from vacjax.studies import figures

    figures.add_format_argument(p)
    p.set_defaults(func=main)


def main(args) -> int:
    n = args.instances if args.instances is not None else (QUICK_INSTANCES if args.quick else 256)
    if n < 2:
        raise config_lib.ConfigError(f"--instances {n!r}: expected at least 2 instances")
    if args.record < 1:
        raise config_lib.ConfigError(f"--record {args.record!r}: expected at least 1")
    if not 0 <= args.seed < 2**63:
        raise config_lib.ConfigError(f"--seed {args.seed!r}: expected an integer in [0, 2**63)")
    from vacjax import outputs

    args.sensitivity_result = _sensitivity(args.sensitivity)
    n_record = min(args.record, n)
    out = outputs.check_dir(args.out)
    with outputs.exclusive(out, "paper output"):
        return _main_locked(args, n, n_record, out)


def _sensitivity(path) -> dict | None:
    """The sensitivity result at ``path`` (None: none given), checked before any work."""
    if path is None:
        return None
    p = pathlib.Path(path)
    try:
        data = json.loads(p.read_text())
        data["meta"]["spec_path"], data["claims"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise config_lib.ConfigError(
            f"--sensitivity {str(p)!r}: expected the sensitivity.json that `vacjax "
            f"sensitivity` writes ({type(e).__name__}: {e})") from None
    return data


def _gallery_jobs(out: pathlib.Path, results, cfgs, fmt, dpi: int, reading: str) -> list:
    """(function, arguments) of the gallery's figures of one reading: the experiment-like one
    in ``out`` (every figure), the idealised one in ``out/idealised`` (the figures whose
    idealised reading differs), each with its Fig. 17. Each job gets only the scenarios it
    draws."""
    res = results[reading]
    fig17 = [s for _, s in FIG17]
    if reading == "experiment-like":
        return [(_plot_columns, ({k: res[k] for k in names}, names, out / fig, FIG_TITLES[fig],
                                 fmt, dpi))
                for fig, names in ps.FIGURES.items()] + [
            (plot_fig17, ({k: res[k] for k in fig17}, out / "fig17", fmt, dpi))]
    ideal_names = set(readings.idealised_configs(cfgs))
    (out / "idealised").mkdir(exist_ok=True)
    return [(_plot_columns, ({k: res[k] for k in names}, names, out / "idealised" / fig,
                             FIG_TITLES[fig] + " (idealised)", fmt, dpi))
            for fig, names in ps.FIGURES.items() if ideal_names & set(names)] + [
        (plot_fig17, ({k: res[k] for k in fig17}, out / "idealised" / "fig17", fmt, dpi))]


def _main_locked(args, n: int, n_record: int, out: pathlib.Path) -> int:
    from vacjax.studies import figures

    t_start = time.perf_counter()
    cfgs = load_configs(ps.ALL, args.quick)  # every config error before any work
    check_memory(cfgs, n)
    out.mkdir(parents=True, exist_ok=True)
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    run = lambda *a, **kw: run_all(*a, **kw, progress=not args.no_progress)  # noqa: E731
    # a quick run is a preview: its PNGs at screen resolution (a third of the time to draw)
    dpi = QUICK_DPI if args.quick else figures.DPI
    drawing = []  # the gallery is drawn in worker processes while the runs go on

    def draw_shipped(shipped):
        jobs = _gallery_jobs(out, {"experiment-like": shipped}, cfgs, args.format, dpi,
                             "experiment-like")
        drawing.append(figures.Drawing(jobs))

    results = readings.run_readings(run, cfgs, n, n_record, args.seed, args.quick, log,
                                    on_shipped=draw_shipped)
    np.savez_compressed(out / "metrics.npz", **{
        f"{rd}/{name}/{k}": v for rd, res_rd in results.items() for name, res in res_rd.items()
        for k, v in res.metrics.items()})
    t0 = time.perf_counter()
    (drawing,) = drawing
    drawing.submit(_gallery_jobs(out, results, cfgs, args.format, dpi, "idealised"))
    claims = {rd: build_claims(results[rd]) for rd in readings.READINGS}
    short = {rd: {c.id: c.verdict()[0] for c in claims[rd]} for rd in readings.READINGS}
    ablation = readings.ablate(run, build_claims, cfgs, results, short, n, n_record,
                               args.seed, args.quick, log, together=batch_recordings())
    drawing.wait()
    log(f"  ablation and figures {time.perf_counter() - t0:.1f} s")
    prov = provenance.provenance()
    meta = dict(instances=n, recorded=n if args.quick else n_record, seed=args.seed,
                format=args.format,
                quick=args.quick, wall_s=time.perf_counter() - t_start,
                device=f"{provenance.device()} ({prov['host']})",
                commit=provenance.commit(), versions=prov["versions"], sources=sources())
    thresholds = ("Thresholds used by absolute tests: \"tracks\" = vel_rmse < "
                  f"{TRACKS} m/s (10 % of ẋ_max); \"overshoots\" = overspeed_max > {OVERSHOOT} "
                  f"m/s; position tracking = RMS < {POS_TRACKS} m.")
    verdicts = readings.write_report(out, results, claims, ablation, meta, SUMMARY_METRICS,
                                     UNITS, bootstrap_ci, FIG17, thresholds,
                                     sensitivity=args.sensitivity_result)
    (out / "verdicts.json").write_text(json.dumps(
        {"meta": meta, "claims": verdicts}, indent=1, default=float) + "\n")
    for cid, v in verdicts.items():
        log(f"  {cid}: idealised {v['idealised']['verdict']}; experiment-like "
            f"{v['experiment-like']['verdict']}")
    log(f"vacjax paper: wrote {out}/REPORT.md, {len(ps.FIGURES) + 1} figures "
        f"({time.perf_counter() - t_start:.0f} s)")
    return 0
