"""``vacjax sensitivity SPEC.toml --out DIR``: which modelling assumptions decide each of the
paper's claims. Morris screening of every factor of the spec for every claim's test statistic,
then Sobol' first- and total-order indices of the few that matter (docs/sensitivity.md)."""

from __future__ import annotations

import hashlib
import pathlib
import sys
import time

import numpy as np


DEFAULT_SPEC = "sweeps/sensitivity.toml"


def register(sub) -> None:
    p = sub.add_parser("sensitivity", help="global sensitivity of the paper's claims to the "
                                           "modelling assumptions (Morris, then Sobol')")
    p.add_argument("spec", nargs="?", default=DEFAULT_SPEC,
                   help="the factors and sizes (TOML; docs/sensitivity.md)")
    p.add_argument("--out", default="out/sensitivity", help="output directory")
    p.add_argument("--quick", action="store_true",
                   help="few instances, short horizons, a small design: a smoke run whose "
                        "ranking is rough and CIs wide")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=main)


def main(args) -> int:
    from vacjax import outputs

    from . import spec as spec_lib

    spec = spec_lib.load(args.spec, quick=args.quick)  # every check before any tracing
    out = outputs.check_dir(args.out)
    with outputs.exclusive(out, "sensitivity output"):
        return run(spec, out, progress=not args.no_progress)


def _points(factors, U):
    return [[(f, f.value(u)) for f, u in zip(factors, row)] for row in U]


def _corners(factors):
    """Points that reach every factor's ends and levels: sizing the programs with them makes
    every later point (any design) run on the same programs."""
    pts = [[(f, f.value(u)) for f in factors] for u in (0.0, 1.0)]
    for f in factors:
        for level in f.levels:
            pts.append([(g, level if g is f else g.value(1.0)) for g in factors])
    return pts


def run(spec, out: pathlib.Path, progress: bool = True, log=None) -> int:
    from vacjax import provenance

    from . import analysis, outputs as sens_out, sampling
    from .evaluate import Evaluator

    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    t_start = time.perf_counter()
    factors = list(spec.factors)
    names = [f.key for f in factors]
    ev = Evaluator(spec, log=log, progress=progress)
    log(f"vacjax sensitivity: {len(factors)} factors, claims {', '.join(spec.claims)}; "
        f"{len(ev.cfgs)} scenarios, {spec.instances} instances each, on {provenance.device()}")
    ev.widen_for(_corners(factors))

    # --- Morris screening of every factor ----------------------------------------------------
    U_m = sampling.morris_design(names, spec.trajectories, spec.levels, spec.seed)
    log(f"  Morris: {spec.trajectories} trajectories × {len(factors) + 1} = {len(U_m)} points")
    judged_m = analysis.judge(spec, ev.cfgs, ev.run(_points(factors, U_m), "Morris"))
    claims: dict[str, dict] = {}
    for cid in spec.claims:
        scale = analysis.scales(judged_m, cid)
        Y = analysis.statistic(judged_m, cid, scale)
        mor = sampling.morris_indices(names, U_m, Y, spec.levels, spec.seed)
        ranking = sorted(names, key=lambda n: -mor[n]["mu_star"])
        claims[cid] = dict(scale=scale.tolist(), morris=mor, ranking=ranking,
                           Y_morris=Y.tolist(), held_morris=analysis.held(judged_m, cid).tolist(),
                           labels=judged_m[0][cid]["labels"])

    # --- Sobol' indices of the factors that matter --------------------------------------------
    overall = {n: max(claims[c]["morris"][n]["mu_star"] for c in spec.claims) for n in names}
    wanted = []
    for cid in spec.claims:
        for n in claims[cid]["ranking"][:spec.top]:
            if n not in wanted and claims[cid]["morris"][n]["mu_star"] > 0:
                wanted.append(n)
    chosen = sorted(wanted, key=lambda n: -overall[n])[:spec.max_factors]
    sobol_factors = [f for f in factors if f.key in chosen]
    U_s = None
    if sobol_factors:
        sn = [f.key for f in sobol_factors]
        U_s = sampling.sobol_design(sn, spec.samples, spec.seed)
        log(f"  Sobol': {', '.join(sn)}: {spec.samples} × {len(sn) + 2} = {len(U_s)} points "
            "(the other factors as shipped)")
        judged_s = analysis.judge(spec, ev.cfgs, ev.run(_points(sobol_factors, U_s), "Sobol'"))
        for cid in spec.claims:
            Y = analysis.statistic(judged_s, cid, np.asarray(claims[cid]["scale"]))
            claims[cid].update(sobol=sampling.sobol_indices(sn, Y, spec.seed),
                               Y_sobol=Y.tolist(),
                               held_sobol=analysis.held(judged_s, cid).tolist())

    # --- deciding factors, region, outputs ----------------------------------------------------
    for cid in spec.claims:
        claims[cid].update(sens_out.deciding(cid, claims[cid], factors, U_m, sobol_factors, U_s,
                                             dt=min(c["sim.dt"] for c in ev.cfgs.values())))
    tp = ev.throughput
    meta = dict(
        spec=spec.to_dict(), spec_path=spec.path, spec_sha256=spec.digest, seed=spec.seed,
        # the scenarios' configurations as run (before the factors): the study's other input
        scenarios_sha256=hashlib.sha256("".join(
            f"[{n}]\n{c.to_toml()}" for n, c in ev.cfgs.items()).encode()).hexdigest(),
        quick=spec.quick, scenarios=list(ev.cfgs), experiment_like=sorted(ev.exp),
        source_digest=provenance.source_digest(), commit=provenance.commit(),
        provenance=provenance.provenance(), wall_s=time.perf_counter() - t_start,
        throughput=dict(distinct_batches=tp.rows, instance_steps=tp.instance_steps,
                        run_s=tp.run_s, compile_s=tp.compile_s,
                        instance_steps_per_s=tp.steps_per_s),
        sobol_factors=[f.key for f in sobol_factors])
    out.mkdir(parents=True, exist_ok=True)
    sens_out.write(out, meta, claims, factors, U_m, sobol_factors, U_s)
    for cid in spec.claims:
        log(f"  {claims[cid]['statement']}")
    log(f"vacjax sensitivity: wrote {out}/SENSITIVITY.md, sensitivity.json, indices.png, "
        f"verdict_maps.png ({meta['wall_s']:.0f} s; {tp.instance_steps / 1e6:.1f} M instance-"
        f"steps at {tp.steps_per_s / 1e3:.0f} k/s)")
    return 0


