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
        if spec.constraints:
            result.setdefault("constraints", {})[name] = constraint_check(spec.constraints, m)
    bar.close()
    return result


def constraint_check(constraints, metrics: Mapping[str, np.ndarray]) -> list[dict]:
    """Each constraint on a batch's study metrics (name → (n,) array): the worst and the best
    instance, how many instances meet it, whether it holds (every instance meets it). A
    diverged instance (NaN) meets none. ``none_satisfy``: not one instance meets it — a
    constraint these gains (and perhaps no gains) can satisfy on this distribution."""
    out = []
    for c in constraints:
        v = np.asarray(metrics[c.metric], float)
        if c.metric != "diverged":
            v = met.as_failures(c.metric, v)
        ok = np.array([c.holds(float(x)) for x in v])
        worst = c.batch_value(v)
        best = np.min(v) if c.op == "<=" else np.max(v)
        out.append({"constraint": c.text, "metric": c.metric, "bound": c.bound,
                    "worst": float(worst), "best": float(best), "n": int(v.size),
                    "satisfied": int(ok.sum()), "holds": bool(ok.all()),
                    "none_satisfy": bool(not ok.any())})
    return out


def constraint_check_lines(evaluation: Mapping[str, Any]) -> list[str]:
    lines = []
    for name, rows in evaluation.get("constraints", {}).items():
        for r in rows:
            state = ("holds" if r["holds"] else
                     f"NO instance satisfies it (best {r['best']:.4g})" if r["none_satisfy"]
                     else "violated")
            lines.append(f"held-out {name}: constraint {r['constraint']}: {r['satisfied']}/"
                         f"{r['n']} instances meet it, worst {r['worst']:.4g}: {state}")
    return lines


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
    lines += constraint_check_lines(evaluation)
    if small:
        lines.append(f"warning: the 95 % CIs rest on {min(small)} finite samples (< "
                     f"{MIN_CI_SAMPLES}); a bootstrap CI that small is too narrow to trust — "
                     f"raise heldout.batch")
    return lines


# --------------------------------------------------------------------------------------------
# Evaluation under distribution shift ([evaluation])
# --------------------------------------------------------------------------------------------

FAILURE_METRICS = ("diverged", "limit_cycle")


def _gain_set_metrics(cfg: config_lib.Config, dist: dict, keys, gain_sets, what: str):
    """Metrics (name → (n,) array) of each gain set (name → overrides) on the same instances."""
    setup = assemble.setup_from_config(cfg, record_every=0)
    setup = dataclasses.replace(setup, noisy=randomize.is_noisy(cfg, dist),
                                fidelity=randomize.fidelity_setup(cfg, dist))
    n = len(keys)
    inst = randomize.draw_batch(cfg, dist, keys)
    inst = jax.tree.map(lambda a: jnp.concatenate([a] * len(gain_sets)), inst)
    params = jax.tree.map(
        lambda *ps: jnp.concatenate([jnp.broadcast_to(p, (n,) + jnp.shape(p)) for p in ps]),
        *[assemble.params_from_config(cfg.replace(**over)) for over in gain_sets.values()])
    params, inst = sharding.shard_batch(params), sharding.shard_batch(inst)
    fn = jax.jit(jax.vmap(lambda p, i: rollout.run(setup, p, i)[0]))
    fn = compile_progress.compile_program(
        fn, params, inst, key=("tune-shift", setup, n * len(gain_sets)),
        what=f"closed loop for {what} "
             f"({compile_progress.describe_batch(len(gain_sets) * n, setup)})")
    m = {k: np.asarray(v) for k, v in jax.block_until_ready(fn(params, inst)).items()}
    return {name: {k: v[j * n:(j + 1) * n] for k, v in m.items()}
            for j, name in enumerate(gain_sets)}


def _cvar_np(x: np.ndarray, alpha: float, axis: int = -1) -> np.ndarray:
    """CVaR_α of samples along ``axis`` (the same definition as :func:`.risk.cvar`)."""
    x = np.moveaxis(np.asarray(x, float), axis, -1)
    x = np.sort(x, axis=-1)[..., ::-1]  # worst first
    b = x.shape[-1]
    m = alpha * b
    w = np.clip(m - np.arange(b), 0.0, 1.0)
    with np.errstate(invalid="ignore"):
        return np.sum(np.where(w > 0, x * w, 0.0), axis=-1) / m


def _summary(x: np.ndarray, metric: str, alpha: float) -> dict:
    """Mean and CVaR_α of one metric over instances, failures counted as the worst value: a
    failed instance makes both None (and the `_finished` values say what the rest did)."""
    v = met.as_failures(metric, x)
    finite = np.isfinite(v)
    failed = int((~finite).sum())
    sign = -1.0 if metric in met.HIGHER_IS_BETTER else 1.0  # CVaR of the bad tail
    out = {"n": int(v.size), "failed": failed,
           "mean": float(np.mean(v)) if not failed else None,
           "cvar": float(sign * _cvar_np(sign * v, alpha)) if not failed else None,
           "mean_finished": float(np.mean(v[finite])) if finite.any() else None,
           "cvar_finished": float(sign * _cvar_np(sign * v[finite], alpha))
           if finite.any() else None}
    if not failed and v.size > 1:
        for name, f in (("mean", np.mean), ("cvar", lambda a, axis=-1: sign * _cvar_np(
                sign * a, alpha, axis))):
            est = stats.bootstrap_ci(v, f if name == "cvar" else np.mean)
            out[f"{name}_ci95"] = [est.lo, est.hi]
    return out


def _paired(x: np.ndarray, y: np.ndarray, metric: str, alpha: float) -> dict:
    """Paired bootstrap CIs of mean(x) − mean(y) and CVaR(x) − CVaR(y) on the instances both
    finished: the instance *indices* are resampled (stats.bootstrap_ci over 0…n−1), so each
    resample keeps the pairs."""
    vx, vy = met.as_failures(metric, x), met.as_failures(metric, y)
    both = np.isfinite(vx) & np.isfinite(vy)
    vx, vy = vx[both], vy[both]
    n = int(both.sum())
    if n < 2:
        return {"n_pairs": n, "mean_diff": None, "cvar_diff": None}
    sign = -1.0 if metric in met.HIGHER_IS_BETTER else 1.0
    idx = np.arange(n, dtype=float)

    def stat(f):
        def g(i, axis=-1):
            i = np.asarray(i, int)
            return f(vx[i]) - f(vy[i])
        return g

    mean_f = lambda a: np.mean(a, axis=-1)  # noqa: E731
    cvar_f = lambda a: sign * _cvar_np(sign * a, alpha)  # noqa: E731
    out = {"n_pairs": n}
    for name, f in (("mean", mean_f), ("cvar", cvar_f)):
        est = stats.bootstrap_ci(idx, stat(f))
        out[f"{name}_diff"] = float(f(vx) - f(vy))
        out[f"{name}_diff_ci95"] = [est.lo, est.hi]
    return out


def evaluate_shift(spec: TuneSpec, gain_sets: Mapping[str, dict],
                   training: Mapping[str, Any] | None = None, progress: bool = True) -> dict:
    """Each metric's mean, CVaR_α and failure fraction per held-out distribution for each gain
    set (name → config overrides; the first is the reference of the paired differences), paired
    bootstrap CIs against the reference, and the robustness gap: the held-out value minus the
    value on the training distribution's held-out batch (``training``: gain set → metrics)."""
    ev = spec.evaluation
    alpha = float(ev["alpha"])
    duration = spec.heldout["duration"] or spec.cfg["sim.duration"]
    ref = next(iter(gain_sets))
    result = {"alpha": alpha, "seed": ev["seed"], "batch": ev["batch"], "duration_s": duration,
              "gain_sets": list(gain_sets), "reference": ref, "metrics": list(ev["metrics"]),
              "distributions": {}, "warnings": []}
    if training is None:  # the training distribution on the held-out seeds, every gain set
        cfg0 = spec.cfg.replace(**{"sim.duration": duration})
        keys0 = randomize.cell_keys(int(spec.heldout["seed"]), 0,
                                    np.arange(spec.heldout["batch"]))
        training = _gain_set_metrics(cfg0, spec.heldout_dist, keys0, gain_sets,
                                     "the training distribution")
    train_summary = {g: {k: _summary(training[g][k], k, alpha) for k in ev["metrics"]}
                     for g in gain_sets}
    result["training"] = train_summary
    for j, (name, d) in enumerate(ev["distributions"].items()):
        if d["same_as_training"]:
            result["warnings"].append(
                f"evaluation.distributions.{name}: identical to the training distribution "
                f"(same config and [random]); it measures no shift")
        cfg = spec.cfg.replace(**{**d["config"], "sim.duration": duration})
        keys = randomize.cell_keys(int(ev["seed"]), j, np.arange(ev["batch"]))
        m = _gain_set_metrics(cfg, d["random"], keys, gain_sets,
                              f"held-out distribution {name!r}")
        entry = {"config": d["config"], "random": d["random"], "gain_sets": {}}
        for g in gain_sets:
            fail = np.zeros(ev["batch"], bool)
            for k in FAILURE_METRICS:
                fail |= np.asarray(m[g][k]) > 0
            per = {k: _summary(m[g][k], k, alpha) for k in ev["metrics"]}
            for k in ev["metrics"]:
                t = train_summary[g][k]
                per[k]["gap"] = {s: (None if per[k][s] is None or t[s] is None
                                     else per[k][s] - t[s]) for s in ("mean", "cvar")}
                if g != ref:
                    per[k]["vs_" + ref] = _paired(m[g][k], m[ref][k], k, alpha)
            entry["gain_sets"][g] = {"failure_frac": float(fail.mean()),
                                     "failed": int(fail.sum()), "metrics": per}
        result["distributions"][name] = entry
    return result


def shift_lines(shift: Mapping[str, Any]) -> list[str]:
    """Summary lines: per distribution and metric, each gain set's CVaR (mean) and failures."""
    from vacjax.studies import labels

    lines = list(f"warning: {w}" for w in shift["warnings"])
    for name, d in shift["distributions"].items():
        for k in shift["metrics"]:
            lab = labels.metric(k)
            parts = []
            for g, r in d["gain_sets"].items():
                s = r["metrics"][k]
                c = "—" if s["cvar"] is None else lab.format(s["cvar"])
                mu = "—" if s["mean"] is None else lab.format(s["mean"])
                parts.append(f"{g} {c} ({mu})")
            unit = "" if lab.shown_units in ("", "1") else f" {lab.shown_units}"
            lines.append(f"{name}: {lab.text} CVaR_{shift['alpha']:g} (mean){unit}: "
                         + ", ".join(parts))
        lines.append(f"{name}: failures " + ", ".join(
            f"{g} {r['failed']}/{shift['batch']}" for g, r in d["gain_sets"].items()))
    return lines
