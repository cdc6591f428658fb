"""The tuning spec: the ``[objective]``, ``[train]`` and ``[heldout]`` tables as schema fields,
and a TOML spec read and validated into a :class:`TuneSpec` before anything is traced."""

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

from .risk import CONSTRAINABLE, RISK_MEASURES, parse_constraints
from .trainable import Param, parse_params


SCHEDULES = ("constant", "cosine")

# The spec's tables as schema fields (listed by ``vacjax config --list`` and docs/config.md).
OBJECTIVE_FIELDS: dict[str, Field] = {
    "vel_mse": Field("float", 1.0, "weight of mean ‖ẋ − ẋ_c‖² (over its value at the initial "
                     "gains when normalize)", min=0.0),
    "chatter_tv": Field("float", 0.0, "weight of the smooth total variation of u per second",
                        min=0.0),
    "overspeed": Field("float", 0.0, "weight of mean Σ relu(|ẋ_i|/ẋ_max,i − 1)²", min=0.0),
    "torque": Field("float", 0.0, "weight of mean Σ relu(|τ_cmd,j|/τ_lim,j − 1)²", min=0.0),
    "diverged": Field("float", 10.0, "weight of the fraction of steps after divergence",
                      min=0.0),
    "chatter_eps": Field("float", 1e-3, "ε of the smooth |Δu| = √(Δu² + ε²) − ε", units="N",
                         gt=0.0),
    "normalize": Field("bool", True, "divide vel_mse and chatter_tv by their batch means at "
                       "the initial gains (dimensionless weights)"),
}
TRAIN_FIELDS: dict[str, Field] = {
    "seed": Field("int", 0, "seed of the training instances", min=0),
    "batch": Field("int", 16, "instances per optimiser step", min=1),
    "duration": Field("float", 1.0, "training horizon", units="s", gt=0.0),
    "steps": Field("int", 100, "optimiser steps", min=1),
    "lr": Field("float", 0.05, "peak learning rate of Adam (on the unconstrained z)", gt=0.0),
    "schedule": Field("str", "cosine", "learning-rate schedule (cosine: warm-up, then decay to "
                      "end_lr_frac·lr)", choices=SCHEDULES),
    "warmup": Field("int", 5, "warm-up steps of the cosine schedule", min=0),
    "end_lr_frac": Field("float", 0.1, "final learning rate as a fraction of lr", min=0.0),
    "clip": Field("float", 1.0, "global-norm gradient clip (0: off)", min=0.0),
    "checkpoint_every": Field("int", 10, "optimiser steps between checkpoints", min=0),
    "segment": Field("int", 0, "simulation steps per jax.checkpoint segment (0: √n_steps)",
                     units="steps", min=0),
    "patience": Field("int", 0, "early stop after that many steps without improvement (0: off)",
                      min=0),
    "min_delta": Field("float", 1e-4, "relative improvement that resets the patience", min=0.0),
    "resample": Field("bool", False, "a fresh batch every step from (seed, step)"),
    "log_every": Field("int", 1, "steps between progress updates", min=1),
}
HELDOUT_FIELDS: dict[str, Field] = {
    "seed": Field("int", 1001, "seed of the held-out instances (≠ train.seed)", min=0),
    "batch": Field("int", 64, "held-out instances (≥ 30 for a trustworthy 95 % CI)", min=2),
    "duration": Field("float", 0.0, "held-out horizon (0: the training horizon)", units="s",
                      min=0.0),
}
# [tune]: the risk measure of the batch and the constraints (vacjax.studies.tune.risk)
TUNE_FIELDS: dict[str, Field] = {
    "objective": Field("str", "mean", "risk measure of the batch's per-instance losses (cvar: "
                       "mean of the worst alpha fraction; worst: the maximum)",
                       choices=RISK_MEASURES),
    "alpha": Field("float", 0.2, "tail fraction of the CVaR, in (0, 1] (1: the mean)", gt=0.0,
                   max=1.0),
    "constraints": Field("strs", (), "constraints on the batch's worst instance, e.g. "
                         "\"overspeed_max <= 0.005\", \"diverged = 0\" (augmented Lagrangian; "
                         "metrics: " + ", ".join(sorted(CONSTRAINABLE)) + ")"),
    "penalty": Field("float", 10.0, "penalty ρ of the augmented Lagrangian (on the relative "
                     "violation (c − b)/|b|)", gt=0.0),
}
TUNE_KEYS = {k: f.default for k, f in TUNE_FIELDS.items()}
# [evaluation]: held-out *distributions* (vacjax.studies.tune.heldout.evaluate_shift)
EVALUATION_FIELDS: dict[str, Field] = {
    "seed": Field("int", 3001, "seed of the held-out instances (distribution j draws "
                  "randomize.cell_keys(seed, j, i))", min=0),
    "batch": Field("int", 64, "instances per held-out distribution", min=2),
    "alpha": Field("float", None, "tail fraction of the reported CVaR (default: tune.alpha)",
                   gt=0.0, max=1.0, optional=True),
    "metrics": Field("strs", ("vel_rmse", "chatter_tv", "overspeed_max",
                              "reachability_violation_frac"), "metrics reported"),
    "gains": Field("table", {}, "further gain sets beside the paper's and the tuned: name = "
                   "path of a gains.toml (relative to the spec)"),
    "distributions": Field("table", {}, "held-out distributions: name = {config = {...}, "
                           "random = {...}} (config overrides and a [random] table)"),
}
OBJECTIVE_KEYS = {k: f.default for k, f in OBJECTIVE_FIELDS.items()}
TRAIN_KEYS = {k: f.default for k, f in TRAIN_FIELDS.items()}
HELDOUT_KEYS = {k: f.default for k, f in HELDOUT_FIELDS.items()}


@dataclasses.dataclass(frozen=True)
class TuneSpec:
    cfg: config_lib.Config  # base config with the train horizon
    dist: dict
    params: tuple[Param, ...]
    objective: dict
    train: dict
    heldout: dict
    heldout_dist: dict
    text: str  # canonical JSON of the spec (for the resume check)
    tune: dict = dataclasses.field(default_factory=lambda: dict(TUNE_KEYS))
    constraints: tuple = ()
    evaluation: dict | None = None  # [evaluation]: held-out distributions (not in the digest)

    @property
    def digest(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()[:16]


def _check_schedule(train: Mapping[str, Any], objective: Mapping[str, Any]) -> None:
    """Values each key accepts alone but that leave nothing to train or nothing saved."""
    if train["checkpoint_every"] < 1:
        raise ConfigError(f"train.checkpoint_every = {train['checkpoint_every']!r}: expected at "
                          f"least 1 optimiser step between checkpoints")
    if train["end_lr_frac"] > 1:
        raise ConfigError(f"train.end_lr_frac = {train['end_lr_frac']!r}: expected at most 1 "
                          f"(the schedule decays from lr to end_lr_frac·lr)")
    if train["schedule"] == "cosine" and train["warmup"] >= train["steps"]:
        raise ConfigError(f"train.warmup = {train['warmup']!r}: expected fewer warm-up steps "
                          f"than train.steps = {train['steps']!r}")
    weights = {k: objective[k] for k, f in OBJECTIVE_FIELDS.items()
               if f.doc.startswith("weight") and k in objective}
    if weights and not any(v > 0 for v in weights.values()):
        raise ConfigError(f"objective = {weights!r}: every weight is 0; expected at least one "
                          f"positive weight (nothing to minimise)")


def load_spec(source: str | os.PathLike | Mapping[str, Any],
              overrides: tuple[str, ...] = ()) -> TuneSpec:
    """Read and validate a tuning spec (a TOML path or an already-parsed mapping). Every error
    is a :class:`ConfigError` raised here, before anything is traced."""
    if isinstance(source, Mapping):
        raw = dict(source)
    else:
        raw = schema.read_toml(source, "tune spec")[1]
    known = ("scenario", "config", "random", "params", "objective", "train", "heldout", "tune",
             "evaluation")
    for k in raw:
        if k not in known:
            raise schema.unknown_key(f"tune spec: {k}", raw[k], known, what="top-level key",
                                     key=k)
    if "params" not in raw:
        raise ConfigError("tune spec: missing [params] (which gains to train)")
    train = schema.check_table("train", raw.get("train", {}), TRAIN_FIELDS)
    heldout_raw = dict(raw.get("heldout", {}))
    heldout_random = heldout_raw.pop("random", None)
    heldout = schema.check_table("heldout", heldout_raw, HELDOUT_FIELDS)
    objective = schema.check_table("objective", raw.get("objective", {}), OBJECTIVE_FIELDS)
    if train["schedule"] not in SCHEDULES:
        raise ConfigError(f"train.schedule = {train['schedule']!r}: expected one of "
                          f"{list(SCHEDULES)}")
    for k in ("batch", "steps"):
        if train[k] < 1:
            raise ConfigError(f"train.{k} = {train[k]!r}: expected at least 1")
    for name, table in (("train", train), ("heldout", heldout)):
        if not table["seed"] < 2**63:
            raise ConfigError(f"{name}.seed = {table['seed']!r}: expected an integer in "
                              f"[0, 2**63)")
    if heldout["batch"] < 2:
        raise ConfigError(f"heldout.batch = {heldout['batch']!r}: expected at least 2 "
                          f"(for confidence intervals)")
    if not train["duration"] > 0 or not train["lr"] > 0:
        raise ConfigError(f"train.duration = {train['duration']!r}, train.lr = "
                          f"{train['lr']!r}: expected positive numbers")
    if heldout["seed"] == train["seed"]:
        raise ConfigError(f"heldout.seed = {heldout['seed']!r}: expected a seed different from "
                          f"train.seed (the held-out batch must not be the training batch)")
    _check_schedule(train, objective)
    scenario = raw.get("scenario")
    if scenario is not None and not isinstance(scenario, str):
        raise ConfigError(f"scenario = {scenario!r}: expected a scenario name")
    cfg_over = config_lib.flatten(raw.get("config", {}))
    cfg_over["sim.duration"] = train["duration"]
    cfg = config_lib.load(scenario, (), {**cfg_over, **dict(
        config_lib.parse_override(o) for o in overrides)})
    # validated now (errors before any work); kept raw, as randomize's functions take them
    dist = dict(raw.get("random", {}))
    heldout_dist = dict(heldout_random if heldout_random is not None else dist)
    for name, d in (("random", dist), ("heldout.random", heldout_dist)):
        randomize.validate(d, cfg)
        try:  # one draw: catches what only the profile generator checks (e.g. knots vs horizon)
            randomize.draw_batch(cfg, d, randomize.cell_keys(0, 0, np.arange(1)))
        except ValueError as e:
            if isinstance(e, ConfigError):
                raise
            raise ConfigError(f"[{name}] = {d!r}: {e}") from None
    params = parse_params(raw["params"], cfg)
    if cfg.n_steps <= int(round(cfg["metrics.transient"] / cfg["sim.dt"])):
        raise ConfigError(f"train.duration = {train['duration']!r}: expected a horizon longer "
                          f"than metrics.transient = {cfg['metrics.transient']!r} s")
    tune, constraints = _check_tune(raw.get("tune", {}))
    base_dir = pathlib.Path(source).parent if not isinstance(source, Mapping) else pathlib.Path(".")
    evaluation = _check_evaluation(raw.get("evaluation"), cfg, dist, tune, base_dir)
    text = json.dumps({"spec": {k: v for k, v in raw.items() if k != "evaluation"},
                       "overrides": list(overrides)}, sort_keys=True, default=str)
    return TuneSpec(cfg, dist, params, objective, train, heldout, heldout_dist, text, tune,
                    constraints, evaluation)


def _check_evaluation(table, cfg, dist, tune, base_dir: pathlib.Path) -> dict | None:
    """The [evaluation] table: each held-out distribution's config overrides and [random]
    table validated (one draw each), the extra gain files read, the metrics known. A
    distribution identical to the training one is kept and flagged (``same_as_training``):
    it measures nothing a held-out batch of the training distribution would not."""
    if table is None:
        return None
    from vacjax.sim import metrics as met

    ev = schema.check_table("evaluation", table, EVALUATION_FIELDS)
    if ev["alpha"] is None:
        ev["alpha"] = tune["alpha"]
    known = met.applicable(cfg["force.profile"] == "human" or bool(cfg["env.wall"]))
    for i, m in enumerate(ev["metrics"]):
        if m not in known:
            raise ConfigError(f"evaluation.metrics[{i}] = {m!r}: unknown metric; expected one "
                              f"of {sorted(known)}", key=f"evaluation.metrics[{i}]", value=m,
                              expected=f"one of {sorted(known)}")
    if not ev["distributions"]:
        raise ConfigError("evaluation.distributions = {}: expected at least one held-out "
                          "distribution (name = {config = {...}, random = {...}})")
    dists = {}
    for name, d in ev["distributions"].items():
        where = f"evaluation.distributions.{name}"
        if not isinstance(d, Mapping) or set(d) - {"config", "random"}:
            raise ConfigError(f"{where} = {d!r}: expected a table with 'config' (overrides) "
                              f"and/or 'random' (a distribution)", key=where, value=d,
                              expected="{config = {...}, random = {...}}")
        over = config_lib.flatten(d.get("config", {}))
        for k in over:
            if k in ("sim.model", "sim.duration", "sim.dt"):
                raise ConfigError(f"{where}.config.{k}: changes the program the gains were "
                                  f"tuned on (axes, horizon or step); expected plant, sensor, "
                                  f"force, human or surface keys", key=f"{where}.config.{k}")
        try:
            cfg_d = cfg.replace(**over)
        except ConfigError as e:
            raise ConfigError(f"{where}.config: {e}") from None
        rnd = dict(d.get("random", dist))
        randomize.validate(rnd, cfg_d)
        try:
            randomize.draw_batch(cfg_d, rnd, randomize.cell_keys(0, 0, np.arange(1)))
        except ValueError as e:
            if isinstance(e, ConfigError):
                raise
            raise ConfigError(f"{where}.random = {rnd!r}: {e}") from None
        same = cfg_d.to_dict() == cfg.to_dict() and rnd == dist
        dists[name] = {"config": over, "random": rnd, "same_as_training": same}
    ev["distributions"] = dists
    gains = {}
    for name, path in ev["gains"].items():
        if name in ("paper", "tuned"):
            raise ConfigError(f"evaluation.gains.{name}: the name is taken (paper: the base "
                              f"config's gains; tuned: this study's); choose another")
        p = pathlib.Path(path) if isinstance(path, str) else None
        if p is None:
            raise ConfigError(f"evaluation.gains.{name} = {path!r}: expected a path")
        p = p if p.is_absolute() else base_dir / p
        if not p.exists():
            raise ConfigError(f"evaluation.gains.{name} = {path!r}: file {str(p)!r} not found",
                              key=f"evaluation.gains.{name}", value=path,
                              expected="an existing gains.toml")
        over = config_lib.load_toml(p)
        cfg.replace(**over)  # validated against the config
        gains[name] = {"path": str(p), "overrides": over}
    ev["gains"] = gains
    return ev


def _check_tune(table) -> tuple[dict, tuple]:
    """The [tune] table: risk measure, α in (0, 1], constraints on known metrics."""
    if isinstance(table, Mapping) and "alpha" in table:
        a = table["alpha"]
        if isinstance(a, bool) or not isinstance(a, (int, float)) or not 0 < a <= 1:
            raise ConfigError(f"tune.alpha = {a!r}: expected a number in (0, 1] (the tail "
                              f"fraction of the CVaR)", key="tune.alpha", value=a,
                              expected="a number in (0, 1]")
    if isinstance(table, Mapping) and isinstance(table.get("constraints"), (list, tuple)):
        # parsed first: an unknown metric names the metric, not the schema's "strs" type
        parse_constraints(table["constraints"])
    tune = schema.check_table("tune", table, TUNE_FIELDS)
    return tune, parse_constraints(list(tune["constraints"]))
