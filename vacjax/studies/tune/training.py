"""The training loop: optimiser steps on training batches drawn from (seed, step), the best gains
kept, early stopping, and a checkpoint to resume from."""

from __future__ import annotations

import math
import os
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from vacjax import compile_progress
from vacjax.setup import assemble
from vacjax.setup import randomize
from vacjax.setup.config import ConfigError
from vacjax.studies import checkpoint, sharding

from . import risk as risk_lib
from .objective import _weights, static_of
from .optimizer import compiled_terms, compiled_update
from .spec import TuneSpec
from .trainable import initial_z, theta_of


CHECKPOINT = "checkpoint.npz"  # arrays + JSON (vacjax.studies.checkpoint), no pickle
_TREES = ("z", "best_z", "opt_state")


def _to_numpy(tree):
    return jax.tree.map(np.asarray, tree)


def _save_checkpoint(out: pathlib.Path, payload: dict) -> None:
    checkpoint.save(out / CHECKPOINT, payload, _TREES)  # atomic replace


def _load_checkpoint(out: pathlib.Path, spec: TuneSpec, z0, opt_state0) -> dict | None:
    """The checkpoint in ``out`` (None if there is none), its trees rebuilt on the structure of
    the initial parameters ``z0`` and optimiser state ``opt_state0``."""
    path = out / CHECKPOINT
    if not path.exists():
        return None
    try:
        ck = checkpoint.load(path, {"z": z0, "best_z": z0, "opt_state": opt_state0})
    except (ValueError, KeyError, OSError) as e:
        raise ConfigError(f"--out {str(out)!r}: unreadable checkpoint {CHECKPOINT} ({e}); "
                          f"choose another directory or remove it") from None
    if ck.get("digest") != spec.digest:
        raise ConfigError(
            f"--out {str(out)!r}: holds a checkpoint of a different tuning spec (digest "
            f"{ck.get('digest')} ≠ {spec.digest}); choose another directory or remove it"
        )
    return ck


def training_batch(spec: TuneSpec, step: int):
    """Instances of optimiser step ``step``: the same batch every step (train.resample = false)
    or a fresh one from (train.seed, step) — either way a function of (seed, step) alone."""
    cell = step if spec.train["resample"] else 0
    keys = randomize.cell_keys(int(spec.train["seed"]), cell, np.arange(spec.train["batch"]))
    # data-parallel over all local devices (GSPMD partitions the vmapped loss; see sharding.py)
    return sharding.shard_batch(randomize.draw_batch(spec.cfg, spec.dist, keys))


def train(spec: TuneSpec, out: str | os.PathLike, *, stop_after: int | None = None,
          progress: bool = True) -> dict:
    """Run (or resume) the optimisation; returns the state dict (z, best_z, history …).

    ``stop_after``: stop after that many optimiser steps *in this call* (an interruption, for
    tests); the checkpoint is written before returning, and a later call resumes from it."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    static = static_of(spec)
    update, opt = compiled_update(static, spec.train)
    base = assemble.params_from_config(spec.cfg)
    weights = _weights(spec.objective)
    z = {k: jnp.asarray(v, base.M.dtype) for k, v in initial_z(spec.params, spec.cfg).items()}
    ck = _load_checkpoint(out, spec, _to_numpy(z), _to_numpy(opt.init(z)))
    if ck is None:
        norms = {}
        if spec.objective["normalize"]:
            batch0 = training_batch(spec, 0)
            terms_fn = compile_progress.compile_program(
                compiled_terms(static), base, batch0, key=("tune-terms", static),
                what="loss terms for "
                     + compile_progress.describe_batch(spec.train["batch"], static.setup))
            t0 = terms_fn(base, batch0)
            for k in ("vel_mse", "chatter_tv"):
                v = float(t0[k])
                if not (math.isfinite(v) and v > 0):
                    raise ConfigError(f"objective.normalize: {k} at the initial gains is {v!r}; "
                                      f"cannot normalise (set normalize = false)")
                norms[k] = v
        ck = {"digest": spec.digest, "step": 0, "z": _to_numpy(z),
              "opt_state": _to_numpy(opt.init(z)), "norms": norms, "history": [],
              "best": math.inf, "best_z": _to_numpy(z), "best_step": -1, "since_best": 0,
              "stopped": None, "multipliers": [0.0] * len(spec.constraints),
              "best_feasible": False}
    ck.setdefault("multipliers", [0.0] * len(spec.constraints))
    ck.setdefault("best_feasible", False)
    ck["z"] = jax.tree.map(jnp.asarray, ck["z"])
    ck["opt_state"] = jax.tree.map(jnp.asarray, ck["opt_state"])
    norms = {k: jnp.asarray(v, base.M.dtype) for k, v in ck["norms"].items()}
    steps = int(spec.train["steps"])
    every = max(int(spec.train["checkpoint_every"]), 1)
    patience = int(spec.train["patience"])
    min_delta = float(spec.train["min_delta"])
    inst = None if spec.train["resample"] else training_batch(spec, 0)
    rho = float(spec.tune["penalty"])

    def duals():
        if not spec.constraints:
            return {}
        return {"lam": jnp.asarray(ck["multipliers"], base.M.dtype),
                "rho": jnp.asarray(rho, base.M.dtype)}

    def save():
        _save_checkpoint(out, {**ck, "z": _to_numpy(ck["z"]),
                               "opt_state": _to_numpy(ck["opt_state"])})

    if ck["step"] < steps and ck["stopped"] is None:
        update = compile_progress.compile_program(
            update, ck["z"], ck["opt_state"], base,
            inst if inst is not None else training_batch(spec, ck["step"]), weights, norms,
            duals(), key=("tune-update", static, id(update)),
            what="gradient step for "
                 + compile_progress.describe_batch(spec.train["batch"], static.setup))
    bar = compile_progress.bar(total=steps, initial=ck["step"], desc="tune", unit="step",
                               disable=not progress)
    done_here = 0
    try:
        while ck["step"] < steps and ck["stopped"] is None:
            if stop_after is not None and done_here >= stop_after:
                break
            k, z = ck["step"], ck["z"]
            batch = inst if inst is not None else training_batch(spec, k)
            t0 = time.perf_counter()
            z_new, opt_new, loss, terms, gnorm, ok = update(z, ck["opt_state"], base, batch,
                                                            weights, norms, duals())
            terms = dict(terms)
            values = np.asarray(terms.pop("constraints", np.zeros(0)), float)
            loss, gnorm, ok = float(loss), float(gnorm), bool(ok)
            row = {"step": k, "loss": loss, "grad_norm": gnorm, "accepted": ok,
                   "seconds": time.perf_counter() - t0,
                   **{f"term_{n}": float(v) for n, v in terms.items()},
                   **{f"param_{p}": v.tolist() for p, v in theta_of(spec.params, z).items()}}
            new = {"step": k + 1, "z": z_new, "opt_state": opt_new,
                   "history": ck["history"] + [row]}
            # the loss that ranks the gains: f alone when constrained (the AL terms move with λ)
            score = float(terms["objective"]) if spec.constraints else loss
            feasible = True
            if spec.constraints:
                g = np.array([c.g(v) for c, v in zip(spec.constraints, values)])
                feasible = bool(np.all(np.isfinite(g)) and np.all(g <= 0))
                row.update({"objective": score, "feasible": feasible,
                            "multipliers": list(ck["multipliers"]),
                            **{f"constraint_{c.metric}": float(v)
                               for c, v in zip(spec.constraints, values)}})
                if ok:  # eq. of risk.update_multipliers, once per step at the step's point
                    new["multipliers"] = risk_lib.update_multipliers(
                        ck["multipliers"], g, rho).tolist()
            if spec.constraints:  # a feasible point beats every infeasible one, which rank
                # by their largest relative violation
                score = score if feasible else float(np.max(g))
                same = feasible == ck["best_feasible"]
                better = (feasible and not ck["best_feasible"]) or same and (
                    not math.isfinite(ck["best"])
                    or score < ck["best"] - min_delta * abs(ck["best"]))
            else:
                better = (not math.isfinite(ck["best"])
                          or score < ck["best"] - min_delta * abs(ck["best"]))
            if ok and better:
                new.update(best=score, best_z=_to_numpy(z), best_step=k, since_best=0,
                           best_feasible=feasible)
            elif ok:
                new["since_best"] = ck["since_best"] + 1
            else:
                bar.write(f"step {k}: rejected (loss {loss}, grad norm {gnorm} not finite); "
                          f"parameters and optimiser state unchanged")
                if inst is not None:
                    # a fixed batch at unchanged parameters, optimiser state and multipliers:
                    # every later step would compute the same non-finite step again
                    new["stopped"] = (f"stopped at step {k}: a non-finite step on the fixed "
                                      f"batch (train.resample = false) would repeat at every "
                                      f"later step")
                    bar.write(new["stopped"])
            if patience and new.get("since_best", ck["since_best"]) >= patience:
                new["stopped"] = (f"early stop at step {k}: no relative improvement > "
                                  f"{min_delta:g} for {patience} steps")
                bar.write(new["stopped"])
            ck.update(new)  # one call: an interruption leaves the previous step or this one
            done_here += 1
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.4g}", gnorm=f"{gnorm:.3g}", best=f"{ck['best']:.4g}")
            if ck["step"] % every == 0:
                save()
    except KeyboardInterrupt:
        save()
        bar.close()
        raise
    bar.close()
    save()
    ck["z"] = _to_numpy(ck["z"])
    ck["opt_state"] = _to_numpy(ck["opt_state"])
    return ck
