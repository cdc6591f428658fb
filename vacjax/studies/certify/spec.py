"""The certificate spec: the gain set (a config, optionally with a tuned ``gains.toml`` layered
over it), the distribution, the target "P(failure) ≤ ε with confidence 1 − β" and the failure
modes — read and validated into a :class:`CertifySpec` before anything is traced."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
from typing import Any, Mapping

import numpy as np

from vacjax.setup import config as config_lib
from vacjax.setup import randomize
from vacjax.setup import schema
from vacjax.setup.config import ConfigError
from vacjax.setup.schema import Field
from vacjax.sim import interaction

from . import bounds

CERTIFY_FIELDS: dict[str, Field] = {
    "epsilon": Field("float", 1e-3, "failure probability to certify, in (0, 1)"),
    "beta": Field("float", 0.05, "1 − confidence of the bound, in (0, 1)"),
    "seed": Field("int", 0, "seed of the instances (keys randomize.cell_keys(seed, 0, i))",
                  min=0),
    "batch": Field("int", 500, "instances per sequential batch (one compiled program)", min=1),
    "instances": Field("int", 0, "instances to run (0: the zero-failure plan ⌈ln β / ln(1 − ε)⌉"
                       "; more leaves room for failures)", min=0),
    "duration": Field("float", 0.0, "horizon of each instance (0: the config's sim.duration)",
                      units="s", min=0.0),
    "examples": Field("int", 10, "failure examples listed with their replay command", min=0),
}

# failure mode → (metric of vacjax.sim.metrics, what its threshold means). An instance fails a
# mode when the metric exceeds the threshold; a non-finite value (a diverged instance) counts
# as the metric's worst value (metrics.as_failures), so it fails every selected mode.
MODES: dict[str, tuple[str, str]] = {
    "divergence": ("diverged", "NaN or runaway state (flag)"),
    "limit_cycle": ("limit_cycle", "saturated sign-alternating torque (flag)"),
    "reachability_violation": ("reachability_violation_frac",
                               "fraction of outside-layer steps breaking η-reachability above"),
    "overspeed": ("overspeed_max", "max (|ẋ_i| − ẋ_max,i)⁺ above, m/s"),
    "coupled_oscillation": ("coupled_oscillation", "peak instability index above (human or "
                            "surface runs)"),
}
FLAG_MODES = ("divergence", "limit_cycle")
FAILURE_FIELDS: dict[str, Field] = {
    "divergence": Field("bool", True, "count diverged instances as failures"),
    "limit_cycle": Field("bool", True, "count limit cycles (metrics.limit_cycle) as failures"),
    "reachability_violation": Field("float", None, "an instance fails when its "
                                    "reachability_violation_frac exceeds this fraction",
                                    min=0.0, max=1.0, optional=True),
    "overspeed": Field("float", None, "an instance fails when overspeed_max exceeds this bound",
                       units="m/s", min=0.0, optional=True),
    "coupled_oscillation": Field("float", None, "an instance fails when coupled_oscillation "
                                 f"exceeds this index (the studies use "
                                 f"{interaction.OSC_THRESHOLD})", min=0.0, optional=True),
}
TOP_KEYS = ("scenario", "gains", "config", "random", "certify", "failure")


@dataclasses.dataclass(frozen=True)
class CertifySpec:
    cfg: config_lib.Config  # the gain set's full config with the certificate's horizon
    dist: dict
    certify: dict
    modes: dict  # mode → threshold (None for a flag)
    gains_file: str | None
    n_plan: int  # instances to run (a whole number of batches)
    n_zero: int  # the zero-failure plan
    text: str

    @property
    def digest(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()[:16]

    @property
    def metric_names(self) -> tuple[str, ...]:
        names = ["diverged"] + [MODES[m][0] for m in self.modes]
        return tuple(dict.fromkeys(names))


def _unit_interval(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < 1:
        raise ConfigError(f"certify.{name} = {v!r}: expected a number in (0, 1)",
                          key=f"certify.{name}", value=v, expected="a number in (0, 1)")
    return float(v)


def load_spec(source: str | os.PathLike | Mapping[str, Any],
              overrides: tuple[str, ...] = (), gains: str | None = None) -> CertifySpec:
    """Read and validate a certificate spec; every error is a ConfigError raised here.
    ``gains``: a gains TOML used instead of the spec's ``gains`` (the command's --gains; a
    relative path is taken from the working directory)."""
    base_dir = pathlib.Path(".")
    if isinstance(source, Mapping):
        raw = dict(source)
    else:
        raw = schema.read_toml(source, "certify spec")[1]
        base_dir = pathlib.Path(source).parent
    for k in raw:
        if k not in TOP_KEYS:
            raise schema.unknown_key(f"certify spec: {k}", raw[k], TOP_KEYS,
                                     what="top-level key", key=k)
    table = raw.get("certify", {})
    if not isinstance(table, Mapping):
        raise ConfigError(f"[certify] = {table!r}: expected a table")
    for name in ("epsilon", "beta"):
        if name in table:
            _unit_interval(name, table[name])
    certify = schema.check_table("certify", table, CERTIFY_FIELDS)
    if not certify["seed"] < 2**63:
        raise ConfigError(f"certify.seed = {certify['seed']!r}: expected an integer in "
                          f"[0, 2**63)")
    failure = schema.check_table("failure", raw.get("failure", {}), FAILURE_FIELDS)
    modes = {m: (None if m in FLAG_MODES else v) for m, v in failure.items()
             if (v is True if m in FLAG_MODES else v is not None)}
    if not modes:
        raise ConfigError(f"[failure] = {raw.get('failure')!r}: no failure mode selected; "
                          f"expected at least one of {list(MODES)}")
    if gains is not None:
        raw = {**raw, "gains": str(pathlib.Path(gains).absolute())}
    gains = raw.get("gains")
    gains_file = None
    files: tuple = ()
    if gains is not None:
        if not isinstance(gains, str):
            raise ConfigError(f"gains = {gains!r}: expected the path of a gains TOML (e.g. a "
                              f"tuning study's gains.toml)")
        p = pathlib.Path(gains)
        p = p if p.is_absolute() else base_dir / p
        if not p.exists():
            raise ConfigError(f"gains = {gains!r}: file {str(p)!r} not found")
        gains_file = str(p)
        files = (p,)
    scenario = raw.get("scenario")
    if scenario is not None and not isinstance(scenario, str):
        raise ConfigError(f"scenario = {scenario!r}: expected a scenario name")
    over = config_lib.flatten(raw.get("config", {}))
    if certify["duration"] > 0:
        over["sim.duration"] = certify["duration"]
    over.update(dict(config_lib.parse_override(o) for o in overrides))
    # the config's own keys first, then the tuned gains over them (tune's gains.toml is meant
    # to be layered over its study's base config)
    cfg = config_lib.load(scenario, (), over)
    if files:
        tuned = config_lib.load_toml(files[0])
        cfg = cfg.replace(**tuned)
    config_lib.check_scored(cfg)
    if "coupled_oscillation" in modes and not (cfg["force.profile"] == "human"
                                               or cfg["env.wall"]):
        raise ConfigError("failure.coupled_oscillation: defined only with the human "
                          "(force.profile = \"human\") or a surface (env.wall); this config "
                          "has neither")
    dist = dict(raw.get("random", {}))
    randomize.validate(dist, cfg)
    try:
        randomize.draw_batch(cfg, dist, randomize.cell_keys(0, 0, np.arange(1)))
    except ValueError as e:
        if isinstance(e, ConfigError):
            raise
        raise ConfigError(f"[random] = {dist!r}: {e}") from None
    eps, beta = certify["epsilon"], certify["beta"]
    n_zero = bounds.zero_failure_n(eps, beta)
    n_target = certify["instances"] or n_zero
    if n_target < n_zero:
        raise ConfigError(f"certify.instances = {n_target!r}: below the zero-failure plan "
                          f"n₀ = ⌈ln β / ln(1 − ε)⌉ = {n_zero} for ε = {eps:g}, β = {beta:g}; "
                          f"even with no failure it could not certify (expected 0 or ≥ "
                          f"{n_zero})")
    batch = certify["batch"]
    n_plan = -(-n_target // batch) * batch
    # the gains by content, not by path: a moved study resumes, an edited gains file does not
    text = json.dumps({"spec": {k: v for k, v in raw.items() if k != "gains"},
                       "overrides": list(overrides),
                       "gains": pathlib.Path(gains_file).read_text() if gains_file else None},
                      sort_keys=True, default=str)
    return CertifySpec(cfg, dist, certify, modes, gains_file, n_plan, n_zero, text)
