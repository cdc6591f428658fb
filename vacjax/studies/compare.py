"""``vacjax compare``: several control laws on the *same* randomised instances, with paired
statistics.

A comparison spec is a sweep spec (:mod:`vacjax.studies.sweep`) plus a ``[compare]`` table::

    [compare]
    baseline = "smc"                  # the law every other law is compared against
    metrics = ["vel_rmse", "chatter_tv"]
    bootstrap = 9999                  # bootstrap resamples of each paired CI
    [[compare.law]]
    label = "smc"
    "controller.law" = "smc"          # flat config overrides of this law (gains included)
    [[compare.law]]
    label = "admittance-ct"
    "controller.law" = "admittance-ct"

Each law runs the sweep into ``OUT/<label>.zarr``. An instance's inputs depend only on
(seed, cell, index) (:func:`vacjax.setup.randomize.cell_keys`), and the law is not a grid axis,
so instance i of cell c is the same arm, belief, human force and noise draw under every law: the
comparison is paired. Per cell and metric, the paired difference d_i = m_i(law) − m_i(baseline)
is taken over the instances that finished and diverged under *neither* law (a diverged
instance's metrics are not a tracking result), its mean with a 95 % bootstrap CI
(``scipy.stats.bootstrap``, BCa, resampling instances), and the diverged fractions of both
laws with the CI of their paired difference, so a law that diverges more is never hidden by
the instances it kept.
"""

from __future__ import annotations

import pathlib
import sys
from typing import Sequence

import numpy as np

from vacjax.studies import sweep as sweep_lib
from vacjax.studies.sweep import SweepError

CONFIDENCE = 0.95


def _compare_fields():
    from vacjax.setup.schema import Field
    from vacjax.sim import metrics as met

    return {
        "baseline": Field("str", None, "the law every other law is compared against (default: "
                                       "the first)", optional=True),
        "metrics": Field("strs", ("vel_rmse", "chatter_tv"), "metrics compared, cell by cell",
                         choices=met.METRIC_NAMES, min_len=1),
        "bootstrap": Field("int", 9999, "bootstrap resamples of each paired CI", min=100),
        "law": Field("table", None, "the laws: tables with a label and config overrides",
                     optional=True),
    }


def load(path: str, instances: int | None = None, overrides: Sequence[str] = ()):
    """(baseline label, {label: sweep Spec}, compare table) of a comparison spec, validated
    before any work: the ``[compare]`` keys, each law's label (it names a store and figures, so
    it must be a plain file name) and config, and the compared metrics against the stores'."""
    from vacjax import outputs
    from vacjax.setup import schema
    from vacjax.setup.config import ConfigError

    path = pathlib.Path(path)
    try:
        text, tree = schema.read_toml(path, "comparison spec")
        raw = tree.pop("compare", None)
        if raw is None:
            raise SweepError(f"comparison spec {str(path)!r}: no [compare] table; expected "
                             f"[compare] with [[compare.law]] entries")
        laws = raw.get("law", []) if isinstance(raw, dict) else None
        cmp = schema.check_table("compare", {k: v for k, v in dict(raw).items() if k != "law"},
                                 _compare_fields()) if isinstance(raw, dict) else None
    except SweepError:
        raise
    except ConfigError as e:
        raise SweepError(str(e)) from None
    if cmp is None:
        raise SweepError(f"compare = {raw!r}: expected a table")
    if (not isinstance(laws, list) or not laws
            or not all(isinstance(l, dict) and isinstance(l.get("label"), str) for l in laws)):
        raise SweepError(f"compare.law = {laws!r}: expected a list of tables with a label")
    labels = [l["label"] for l in laws]
    for i, label in enumerate(labels):
        outputs.safe_name(label, f"compare.law[{i}].label")
    if len(set(labels)) != len(labels):
        raise SweepError(f"compare.law labels = {labels!r}: expected distinct labels")
    base = cmp["baseline"] if cmp["baseline"] is not None else labels[0]
    if base not in labels:
        raise SweepError(f"compare.baseline = {base!r}: expected one of {labels}")
    if instances is not None:
        tree.setdefault("sweep", {})["instances"] = instances
    specs = {}
    for law in laws:
        t = {k: dict(v) if isinstance(v, dict) else v for k, v in tree.items()}
        flat = {k: v for k, v in law.items() if k != "label"}
        t["config"] = {**sweep_lib.config_lib.flatten(dict(t.get("config", {}))), **flat}
        specs[law["label"]] = sweep_lib.parse_spec(
            t, source=text + f"\n# law {law['label']}\n", name=f"{path.stem}-{law['label']}",
            overrides=overrides,
        )
    shapes = {l: s.shape for l, s in specs.items()}
    if len(set(shapes.values())) != 1:
        raise SweepError(f"compare: the laws' grids differ ({shapes}); a law may not add axes")
    for m in cmp["metrics"]:
        for label, spec in specs.items():
            if m not in spec.metrics:
                raise SweepError(f"compare.metrics = {list(cmp['metrics'])!r}: {m!r} is not "
                                 f"stored by law {label!r}; expected some of "
                                 f"{[x for x in spec.metrics if x != 'diverged']}")
    cmp["law"] = laws
    return base, specs, cmp


def paired(a: np.ndarray, b: np.ndarray, div_a: np.ndarray, div_b: np.ndarray,
           n_resamples: int = 9999, seed: int = 0) -> dict[str, float]:
    """Paired comparison of one cell: a, b (S,) a metric under two laws on the same instances;
    div_a, div_b (S,) diverged flags, 0/1 (or bool) for a finished instance and NaN for one not
    yet computed (a diverged instance's metrics are NaN: its flag, not its metric, says it
    finished).

    Returns the number of pairs used (both finished and neither diverged), the mean of
    d = a − b over them and its 95 % bootstrap CI (BCa), and both diverged fractions over the
    finished pairs with the bootstrap CI of their paired difference."""

    fa, fb = np.asarray(div_a, float), np.asarray(div_b, float)
    done = np.isfinite(fa) & np.isfinite(fb)
    da, db = done & (fa > 0.5), done & (fb > 0.5)
    good = done & ~da & ~db & np.isfinite(a) & np.isfinite(b)
    d = (a - b)[good]
    out: dict[str, float] = {"n": int(good.sum()), "n_done": int(done.sum())}
    out["mean"] = float(d.mean()) if d.size else float("nan")
    out["lo"], out["hi"] = _ci(d, n_resamples, seed)
    dd = (da.astype(float) - db.astype(float))[done]
    out["div_a"] = float(da[done].mean()) if done.any() else float("nan")
    out["div_b"] = float(db[done].mean()) if done.any() else float("nan")
    out["div_lo"], out["div_hi"] = _ci(dd, n_resamples, seed)
    out["good"] = good
    return out


def _ci(d: np.ndarray, n_resamples: int, seed: int) -> tuple[float, float]:
    from scipy import stats

    if d.size < 2:
        return float("nan"), float("nan")
    if np.all(d == d[0]):  # degenerate (e.g. no divergence under either law): the CI is a point
        return float(d[0]), float(d[0])
    res = stats.bootstrap((d,), np.mean, confidence_level=CONFIDENCE, n_resamples=n_resamples,
                          method="BCa", random_state=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def cell_arrays(store: pathlib.Path, metric: str):
    """(values (cells, S), diverged flags (cells, S; NaN: not computed), coordinate rows) of
    a store, grid in C order."""
    ds = sweep_lib.open_store(store)
    dims = [d for d in ds["diverged"].dims if d != "instance"]
    v = ds[metric].transpose(*dims, "instance").values.astype(float)
    dv = ds["diverged"].transpose(*dims, "instance").values
    coords = [np.asarray(ds[d].values) for d in dims]
    rows = [tuple(str(c[i]) for c, i in zip(coords, idx))
            for idx in np.ndindex(*[len(c) for c in coords])]
    dv = dv.astype(float)  # 0/1, NaN where not yet computed
    return v.reshape(-1, v.shape[-1]), dv.reshape(-1, dv.shape[-1]), rows, dims


def report(out: pathlib.Path, base: str, labels: Sequence[str], metrics: Sequence[str],
           n_resamples: int = 9999, title: str = "", tuned: str = "", run: str = "") -> str:
    """The Markdown report: per metric, per cell, each law against the baseline."""
    lines = [f"# {title or 'Law comparison'}", ""] + ([run, ""] if run else []) + [
             f"Paired differences law − {base} on the same instances; mean over the instances that "
             f"diverged under neither law, 95 % BCa bootstrap CI ({n_resamples} resamples, "
             f"scipy.stats.bootstrap). `div` is the diverged fraction of each law (finished "
             f"instances), with the CI of the paired difference. A CI that excludes 0 is "
             f"marked **bold**.", ""]
    for metric in metrics:
        b, bdv, rows, dims = cell_arrays(out / f"{base}.zarr", metric)
        lines += [f"## {metric}", "",
                  "| " + " | ".join(dims) + f" | law | n | mean {base} | mean law | Δ mean [95 % CI] "
                  f"| div {base} | div law | Δ div [95 % CI] |",
                  "|" + "---|" * (len(dims) + 8)]
        for law in labels:
            if law == base:
                continue
            a, adv, _, _ = cell_arrays(out / f"{law}.zarr", metric)
            for c, row in enumerate(rows):
                s = paired(a[c], b[c], adv[c], bdv[c], n_resamples, seed=c)
                good = s["good"]
                sig = s["lo"] > 0 or s["hi"] < 0
                delta = f"{s['mean']:.3g} [{s['lo']:.3g}, {s['hi']:.3g}]"
                ddiv = f"{s['div_a'] - s['div_b']:+.3f} [{s['div_lo']:+.3f}, {s['div_hi']:+.3f}]"
                lines.append(
                    "| " + " | ".join(row) + f" | {law} | {s['n']} | {np.mean(b[c][good]):.3g} | "
                    f"{np.mean(a[c][good]):.3g} | {'**' + delta + '**' if sig else delta} | "
                    f"{s['div_b']:.3f} | {s['div_a']:.3f} | {ddiv} |"
                )
        lines.append("")
    if tuned:
        lines += ["## Tuned gains", "",
                  "Held-out metrics of each law's `vacjax tune` run (the held-out draw of its "
                  "tuning spec, not this grid), mean [95 % CI]. A tuned row equal to the "
                  "configured one means the run's lowest training loss was at its initial gains.",
                  "", tuned, ""]
    return "\n".join(lines)


def tuned_table(runs: dict[str, str], metrics: Sequence[str] = ("vel_rmse", "chatter_tv")) -> str:
    """One Markdown row per law from ``vacjax tune`` output directories (their
    ``evaluation.json``): the tuned gains and the held-out metrics (mean [95 % CI]) at the
    configured and at the tuned gains, on the tuning spec's held-out instances. A run whose
    evaluation is missing or lacks these fields is refused naming it."""
    import json

    head = "| law | tuned gains | " + " | ".join(
        f"{m} configured → tuned" for m in metrics) + " | diverged configured → tuned | n |"
    lines = [head, "|" + "---|" * (len(metrics) + 4)]
    for label, d in runs.items():
        where = f"--tuned-run {label}={d}"
        path = pathlib.Path(d) / "evaluation.json"
        if not path.is_file():
            raise SweepError(f"{where}: no evaluation.json there; expected a `vacjax tune` "
                             f"output directory")
        try:
            ev = json.loads(path.read_text())
            gains = "; ".join(f"{k.split('.')[-1]} = " + ", ".join(f"{x:.3g}" for x in
                                                                  np.atleast_1d(v))
                              for k, v in ev["gains"]["tuned"].items())
            cells = []
            for m in list(metrics) + ["diverged"]:
                a, b = ev["metrics"]["paper"][m], ev["metrics"]["tuned"][m]
                cells.append(f"{a['mean']:.3g} [{a['ci95'][0]:.3g}, {a['ci95'][1]:.3g}] → "
                             f"{b['mean']:.3g} [{b['ci95'][0]:.3g}, {b['ci95'][1]:.3g}]")
            n = ev["metrics"]["tuned"][metrics[0]]["n"]
        except (OSError, ValueError, KeyError, TypeError, IndexError) as e:
            raise SweepError(f"{where}: {str(path)!r} is not a tuning evaluation with the "
                             f"gains and the metrics {list(metrics)} ({type(e).__name__}: "
                             f"{e}); expected the evaluation.json `vacjax tune` writes") from None
        lines.append(f"| {label} | {gains} | " + " | ".join(cells) + f" | {n} |")
    return "\n".join(lines)


def register(sub) -> None:
    p = sub.add_parser("compare", help="several control laws on the same instances → paired report")
    p.add_argument("spec", help="comparison spec TOML (a sweep spec with [compare], e.g. "
                                "sweeps/law_comparison.toml)")
    p.add_argument("--out", required=True, help="directory for one Zarr store per law")
    p.add_argument("--instances", type=int, default=None, help="override sweep.instances")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a base config key of every law")
    p.add_argument("--chunk", type=int, default=None)
    p.add_argument("--report", default=None, help="Markdown report path (default OUT/REPORT.md)")
    p.add_argument("--figures", default=None,
                   help="directory for heatmaps <label>_<metric>.png (default OUT)")
    p.add_argument("--tuned-run", action="append", default=[], metavar="LABEL=DIR",
                   help="a `vacjax tune` output directory of one law: its tuned gains and "
                        "held-out metrics become that law's row of the tuned-gains section")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=main)


def main(args) -> int:
    """Every input and output is checked before the first law runs (the spec, the metrics,
    --tuned-run, --chunk, and the paths of the stores, figures and report, which stay inside
    their directories); the output directory is locked for the run and the report written
    atomically, so a refused comparison leaves nothing and a finished one no partial file."""
    from vacjax import outputs
    from vacjax.studies import heatmap

    base, specs, cmp = load(args.spec, args.instances, args.set)
    if args.chunk is not None and args.chunk < 1:
        raise SweepError(f"--chunk {args.chunk}: expected a positive number of instances")
    out = outputs.check_dir(args.out)
    report_path = outputs.check_file(args.report or out / "REPORT.md", (".md",), "--report")
    figs = outputs.check_dir(args.figures or out, "--figures")
    stores = {label: outputs.child(out, label, "compare.law.label", ".zarr") for label in specs}
    metrics = list(cmp["metrics"])
    first = next(iter(specs.values()))
    names = [a.name for a in first.axes]
    x, y = names[0] if names else None, names[1] if len(names) > 1 else None
    facet = names[2] if len(names) > 2 else None
    # a 1-D grid has no heatmap; the report has it all
    figures = {(label, metric): outputs.child(figs, f"{label}_{metric}", "compare.law.label",
                                              ".png")
               for label in (specs if len(names) > 1 else ()) for metric in metrics + ["diverged"]}
    runs = {}
    for r in args.tuned_run:
        label, sep, d = r.partition("=")
        if not sep or label not in specs:
            raise SweepError(f"--tuned-run {r!r}: expected LABEL=DIR with LABEL one of "
                             f"{list(specs)}")
        runs[label] = d
    tuned = tuned_table(runs) if runs else ""
    import shlex

    duration = sweep_lib.cell_configs(first)[0]["sim.duration"]
    run = (f"Run: {first.instances} instances per cell, {duration:g} s horizon, "
           f"`vacjax {' '.join(shlex.quote(a) for a in sys.argv[1:])}`.")
    with outputs.exclusive(out, "comparison output"):
        out.mkdir(parents=True, exist_ok=True)
        for label, spec in specs.items():
            print(f"[{label}]", file=sys.stderr)
            sweep_lib.run_sweep(spec, stores[label], chunk=args.chunk,
                                progress=not args.no_progress)
        for (label, metric), fig in figures.items():
            stat = "mean"
            heatmap.heatmap(str(stores[label]), x=x, y=y, metric=metric, out=str(fig),
                            stat=stat, facet=facet, annotate=True,
                            title=f"{label}: {stat} {metric}")
        text = report(out, base, list(specs), metrics, int(cmp["bootstrap"]),
                      title=first.description or "Law comparison", tuned=tuned, run=run)
        report_path.parent.mkdir(parents=True, exist_ok=True)
        outputs.atomic_write_bytes(report_path, text.encode())
    print(f"wrote {report_path}", file=sys.stderr)
    return 0
