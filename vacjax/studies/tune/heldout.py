"""The held-out evaluation: SPEC §7 metrics of the paper's and the tuned gains on instances the
training never saw, with bootstrap confidence intervals, and its summary lines."""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from vacjax import compile_progress
from vacjax.setup import assemble
from vacjax.setup import config as config_lib
from vacjax.sim import metrics as met
from vacjax.setup import randomize
from vacjax.sim import rollout
from vacjax.studies import sharding, stats

from .spec import TuneSpec


def bootstrap_mean(x: np.ndarray, n_boot: int = 2000, seed: int = 0,
                   metric: str | None = None) -> dict:
    """Mean and 95 % percentile-bootstrap CI of x, with the fraction of failed samples.

    A non-finite sample of a metric (a diverged instance: see :mod:`vacjax.sim.metrics`)
    counts as its worst value, so with any failure the mean is not a number a reader could
    take for a good result: ``mean`` and ``ci95`` are then None (JSON null) and ``failed_frac``
    says why; ``mean_finished`` is the mean over the instances that finished."""
    x = np.asarray(x, float)
    finite = x[np.isfinite(x)]
    n_failed = int(x.size - finite.size)
    if metric in met.FAILURE_FIELDS or metric in met.OPTIONAL_FIELDS:  # NaN: not a failure
        n_failed = 0
    if finite.size == 0 or n_failed:
        return {"mean": None, "ci95": [None, None], "n": int(x.size), "failed": n_failed,
                "failed_frac": n_failed / max(x.size, 1),
                "mean_finished": float(finite.mean()) if finite.size else None}
    est = stats.bootstrap_ci(finite, np.mean, n_resamples=n_boot, seed=seed)
    return {"mean": est.value, "ci95": [est.lo, est.hi], "n": est.n,
            "failed": 0, "failed_frac": 0.0, "mean_finished": est.value}


def evaluate(spec: TuneSpec, cfg_tuned: config_lib.Config, progress: bool = True) -> dict:
    """SPEC §7 metrics of the paper's (initial) and the tuned gains on the held-out batch."""
    duration = spec.heldout["duration"] or spec.cfg["sim.duration"]
    cfg0 = spec.cfg.replace(**{"sim.duration": duration})
    cfg1 = cfg_tuned.replace(**{"sim.duration": duration})
    setup = assemble.setup_from_config(cfg0, record_every=0)
    setup = dataclasses.replace(setup, noisy=randomize.is_noisy(cfg0, spec.heldout_dist),
                                fidelity=randomize.fidelity_setup(cfg0, spec.heldout_dist))
    keys = randomize.cell_keys(int(spec.heldout["seed"]), 0, np.arange(spec.heldout["batch"]))
    n = len(keys)
    result = {"heldout": {"seed": spec.heldout["seed"], "batch": spec.heldout["batch"],
                          "duration_s": duration, "distribution": spec.heldout_dist},
              "units": met.UNITS, "gains": {}, "metrics": {}, "diverged_frac": {}}
    gain_sets = (("paper", cfg0), ("tuned", cfg1))
    # Both gain sets on the same instances in one call: each row carries its gain set's Params.
    inst = randomize.draw_batch(cfg0, spec.heldout_dist, keys)
    inst = jax.tree.map(lambda a: jnp.concatenate([a] * len(gain_sets)), inst)
    params = jax.tree.map(
        lambda *ps: jnp.concatenate([jnp.broadcast_to(p, (n,) + jnp.shape(p)) for p in ps]),
        *[assemble.params_from_config(c) for _, c in gain_sets])
    params, inst = sharding.shard_batch(params), sharding.shard_batch(inst)
    fn = jax.jit(jax.vmap(lambda p, i: rollout.run(setup, p, i)[0]))
    what = (f"closed loop for held-out {compile_progress.describe_batch(len(gain_sets) * n, setup)}"
            f" ({len(gain_sets)} gain sets)")
    fn = compile_progress.compile_program(fn, params, inst, key=("tune-heldout", setup, n),
                                          what=what)
    bar = compile_progress.bar(total=len(gain_sets), desc="held-out evaluation",
                               unit="gain set", disable=not progress)
    metrics = {k: np.asarray(v) for k, v in jax.block_until_ready(fn(params, inst)).items()}
    for j, (name, c) in enumerate(gain_sets):
        m = {k: v[j * n:(j + 1) * n] for k, v in metrics.items()}
        bar.update(1)
        result["metrics"][name] = {k: bootstrap_mean(m[k], metric=k)
                                   for k in met.applicable(setup.human or setup.wall)}
        result["diverged_frac"][name] = float(np.mean(m["diverged"] > 0))
        result["gains"][name] = {p.key: list(c[p.key]) if p.index else c[p.key]
                                 for p in spec.params}
    bar.close()
    return result


MIN_CI_SAMPLES = 30  # below this a percentile-bootstrap 95 % CI is too narrow to trust


def heldout_summary(evaluation: Mapping[str, Any],
                    metrics: tuple[str, ...] = ("vel_rmse", "chatter_tv")) -> list[str]:
    """Lines comparing the paper's and the tuned gains on the held-out batch, in reading units
    with three significant digits, and a warning when a CI rests on fewer than
    :data:`MIN_CI_SAMPLES` instances."""
    from vacjax.studies import labels

    m = evaluation["metrics"]
    lines = []
    small = []
    for name in metrics:
        lab = labels.metric(name)
        unit = f" {lab.shown_units}" if lab.shown_units not in ("", "1") else ""

        def text(r):
            lo, hi = r["ci95"]
            if r["mean"] is None:
                return f"— ({r.get('failed', 0)}/{r['n']} diverged)"
            return f"{lab.format(r['mean'])} [{lab.format(lo)}, {lab.format(hi)}]{unit}"

        a, b = m["paper"][name], m["tuned"][name]
        lines.append(f"held-out {lab.text}: paper {text(a)} → tuned {text(b)}  (mean [95 % CI], "
                     f"n = {b['n']})")
        small += [r["n"] for r in (a, b) if r["n"] < MIN_CI_SAMPLES]
    if small:
        lines.append(f"warning: the 95 % CIs rest on {min(small)} finite samples (< "
                     f"{MIN_CI_SAMPLES}); a bootstrap CI that small is too narrow to trust — "
                     f"raise heldout.batch")
    return lines
