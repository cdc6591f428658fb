"""The certificate's outputs: ``certificate.json`` (gains, distribution, n, failures per mode,
bound, confidence, provenance), the gain set's ``config.toml`` and ``distribution.toml`` the
replay commands read, and the one-page ``report.md`` with the failure examples' seeds."""

from __future__ import annotations

import json
import math
import pathlib
import shlex

import numpy as np

from vacjax import provenance
from vacjax.setup import config as config_lib

from . import bounds
from .run import failures_of
from .spec import MODES, CertifySpec

GAIN_SECTIONS = ("controller.", "admittance.")


def certificate(spec: CertifySpec, ck: dict, out: pathlib.Path) -> dict:
    values = ck["values"]
    fails = failures_of(spec, values)
    n = int(values["diverged"].size)
    any_fail = np.any(np.stack(list(fails.values())), axis=0) if n else np.zeros(0, bool)
    k = int(any_fail.sum())
    eps, beta = spec.certify["epsilon"], spec.certify["beta"]
    upper = bounds.upper_bound(k, n, beta)
    certified = bool(n >= spec.n_plan and upper <= eps)
    seed = int(spec.certify["seed"])
    idx = np.flatnonzero(any_fail)[: spec.certify["examples"]]
    examples = []
    for i in idx:
        modes = [m for m in fails if fails[m][i]]
        examples.append({
            "index": int(i), "seed": seed, "modes": modes,
            "metrics": {name: _num(values[name][i]) for name in spec.metric_names},
            "replay": replay_command(out, seed, int(i)),
        })
    gains = {k_: v for k_, v in spec.cfg.to_dict().items() if k_.startswith(GAIN_SECTIONS)}
    per_mode = {m: {"metric": MODES[m][0], "threshold": thr, "failures": int(fails[m].sum()),
                    "upper_bound": bounds.upper_bound(int(fails[m].sum()), n, beta)}
                for m, thr in spec.modes.items()}
    status = ("certified" if certified else "refused" if (ck["stopped"] or n >= spec.n_plan)
              else "incomplete")
    return {
        "status": status,
        "certified": certified,
        "statement": (f"P(failure) ≤ {upper:.4g} with confidence {1 - beta:g} "
                      f"({k} failure(s) in {n} instances)"),
        "epsilon": eps, "beta": beta, "confidence": 1 - beta,
        "n": n, "failures": k, "failure_fraction": k / n if n else None,
        "upper_bound": upper, "lower_bound": bounds.lower_bound(k, n, beta),
        "bound": {"method": "Clopper-Pearson exact binomial, one-sided upper at confidence "
                            "1 - beta: the (1 - beta) quantile of Beta(k + 1, n - k)",
                  "scipy": "scipy.stats.binomtest(k, n, alternative='less')"
                           ".proportion_ci(1 - beta).high"},
        "plan": {"zero_failure_n": spec.n_zero, "planned_n": spec.n_plan,
                 "batch": spec.certify["batch"],
                 "max_failures_at_planned_n": bounds.max_failures(spec.n_plan, eps, beta),
                 "rule": "n >= ln(beta) / ln(1 - epsilon) failure-free instances"},
        "stopped": ck["stopped"],
        "per_mode": per_mode,
        "failure_examples": examples,
        "seed": seed, "instance_keys": "randomize.cell_keys(seed, 0, i), i = 0 … n - 1",
        "scenario": spec.cfg.scenario,
        "model": spec.cfg["sim.model"],
        "duration_s": spec.cfg["sim.duration"],
        "gains_file": spec.gains_file,
        "gains": gains,
        "distribution": spec.dist,
        "run_seconds": ck["seconds"],
        "spec_digest": spec.digest,
        **provenance.provenance(),
    }


def _num(v) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def replay_command(out: pathlib.Path, seed: int, index: int) -> str:
    return " ".join(["vacjax", "simulate",
        "--config", shlex.quote(str(out / "config.toml")),
        "--draw", shlex.quote(str(out / "distribution.toml")),
        "--draw-seed", str(seed), "--draw-index", str(index),
        "--out", shlex.quote(str(out / "replay" / f"instance_{index}")),
    ])


def write(spec: CertifySpec, ck: dict, out: pathlib.Path) -> dict:
    """certificate.json, config.toml, distribution.toml and report.md in ``out``."""
    (out / "config.toml").write_text(spec.cfg.to_toml())
    (out / "distribution.toml").write_text(
        "# the distribution of the certificate's instances (vacjax simulate --draw)\n"
        + config_lib.dumps_toml({"random": spec.dist}))
    cert = certificate(spec, ck, out)
    (out / "certificate.json").write_text(json.dumps(cert, indent=1, default=str))
    (out / "report.md").write_text(report_md(spec, cert))
    return cert


def plan_lines(spec: CertifySpec) -> list[str]:
    eps, beta = spec.certify["epsilon"], spec.certify["beta"]
    return [
        f"plan: P(failure) ≤ {eps:g} with confidence {1 - beta:g} needs n ≥ ln β / ln(1 − ε) = "
        f"{math.log(beta) / math.log1p(-eps):.1f} → {spec.n_zero} failure-free instances; "
        f"running {spec.n_plan} in batches of {spec.certify['batch']} (certifies with at most "
        f"{bounds.max_failures(spec.n_plan, eps, beta)} failure(s); stops once failures rule "
        f"it out)",
        "failure modes: " + ", ".join(
            m + ("" if thr is None else f" ({MODES[m][0]} > {thr:g})")
            for m, thr in spec.modes.items()),
    ]


def summary_lines(cert: dict) -> list[str]:
    head = {"certified": "CERTIFIED", "refused": "REFUSED", "incomplete": "INCOMPLETE"}
    lines = [f"{head[cert['status']]}: {cert['statement']}; target ε = {cert['epsilon']:g}"]
    for m, r in cert["per_mode"].items():
        lines.append(f"  {m:24s} {r['failures']:6d} failure(s)  upper bound {r['upper_bound']:.3g}")
    if cert["stopped"]:
        lines.append(cert["stopped"])
    return lines


def report_md(spec: CertifySpec, cert: dict) -> str:
    eps, beta = cert["epsilon"], cert["beta"]
    verdict = {"certified": "**Certified**", "refused": "**Refused**",
               "incomplete": "**Incomplete** (resume with the same command)"}[cert["status"]]
    lines = [
        f"# Robustness certificate: {spec.cfg.scenario or 'custom'} on {cert['model']}",
        "",
        f"{verdict}: {cert['statement']}. Target: P(failure) ≤ {eps:g} at confidence "
        f"{1 - beta:g}.",
        "",
        f"- Bound: one-sided Clopper–Pearson upper bound at confidence 1 − β = {1 - beta:g} "
        f"(exact binomial); lower bound {cert['lower_bound']:.3g}.",
        f"- Plan: n ≥ ln β / ln(1 − ε) = {cert['plan']['zero_failure_n']} failure-free "
        f"instances; planned {cert['plan']['planned_n']} (certifiable with ≤ "
        f"{cert['plan']['max_failures_at_planned_n']} failures), batches of "
        f"{cert['plan']['batch']}." + (f" {cert['stopped']}." if cert["stopped"] else ""),
        f"- Instances: {cert['duration_s']} s each, keys `randomize.cell_keys({cert['seed']}, 0, "
        f"i)`; distribution `{json.dumps(spec.dist)}`.",
        f"- Gains: {'`' + cert['gains_file'] + '` over the ' if cert['gains_file'] else 'the '}"
        f"config (config.toml here).",
        f"- Run: {cert['run_seconds']:.1f} s of simulation on {cert.get('device', '?')}; "
        f"git {((cert.get('git') or {}).get('commit') or '?')[:12]}.",
        "",
        "| failure mode | metric | threshold | failures | upper bound |",
        "|---|---|---|---|---|",
    ]
    for m, r in cert["per_mode"].items():
        thr = "flag" if r["threshold"] is None else f"{r['threshold']:g}"
        lines.append(f"| {m} | `{r['metric']}` | {thr} | {r['failures']} / {cert['n']} | "
                     f"{r['upper_bound']:.3g} |")
    lines += ["", "## Failure examples", ""]
    if not cert["failure_examples"]:
        lines.append("None.")
    for ex in cert["failure_examples"]:
        shown = ", ".join(f"{k} = {'NaN' if v is None else f'{v:.4g}'}"
                          for k, v in ex["metrics"].items())
        lines += [f"- instance {ex['index']} (seed {ex['seed']}): {', '.join(ex['modes'])}; "
                  f"{shown}", f"  `{ex['replay']}`"]
    return "\n".join(lines) + "\n"
