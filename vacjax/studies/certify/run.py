"""The certificate's sequential batches: instance keys ``randomize.cell_keys(seed, 0, i)`` in
order, one compiled program for every batch, each batch's per-instance failure metrics appended
to a resumable checkpoint, and a stop as soon as the count of failures already rules the
certificate out.

Why not the sweep's Zarr store: a sweep's plan is a grid of cells whose every chunk is run to
the end; a certificate is one cell whose length is decided by what it sees (it stops once the
failures make a certificate impossible), and what it keeps per instance is a handful of
numbers — a chunked ``.npz`` (vacjax.studies.checkpoint, replaced atomically after every batch)
holds them with no store layout to maintain.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time

import jax
import numpy as np

from vacjax import compile_progress
from vacjax.setup import assemble, randomize
from vacjax.setup.config import ConfigError
from vacjax.sim import metrics as met
from vacjax.sim import rollout
from vacjax.studies import checkpoint

from . import bounds
from .spec import MODES, CertifySpec

CHECKPOINT = "certify.npz"


def failures_of(spec: CertifySpec, values: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per mode, which instances fail it (bool arrays). A non-finite metric (a diverged
    instance) is the metric's worst value, so it fails every selected threshold."""
    out = {}
    for mode, thr in spec.modes.items():
        name = MODES[mode][0]
        v = np.asarray(values[name], float)
        if thr is None:  # a flag
            out[mode] = v > 0
        else:
            out[mode] = met.as_failures(name, v) > thr
    return out


def _devices(batch: int) -> int:
    n = len(jax.local_devices())
    return n if n > 1 and batch % n == 0 else 0


def program(spec: CertifySpec):
    """(fn, setup, params): the batched metrics program of the gain set on the distribution."""
    cfg = spec.cfg
    setup = assemble.setup_from_config(cfg, record_every=0)
    setup = dataclasses.replace(setup, noisy=randomize.is_noisy(cfg, spec.dist),
                                fidelity=randomize.fidelity_setup(cfg, spec.dist))
    params = assemble.params_from_config(cfg)
    inst = _batch(spec, 0)
    fn = rollout.batched_run(setup, None, rollout.all_batched(inst),
                             devices=_devices(spec.certify["batch"]), metrics_only=True,
                             metric_names=spec.metric_names)
    return fn, setup, params, inst


def _batch(spec: CertifySpec, b: int):
    size = spec.certify["batch"]
    keys = randomize.cell_keys(int(spec.certify["seed"]), 0, np.arange(b * size, (b + 1) * size))
    return randomize.draw_batch(spec.cfg, spec.dist, keys)


def _load(path: pathlib.Path, spec: CertifySpec) -> dict | None:
    if not path.exists():
        return None
    template = {"values": {k: np.zeros(0) for k in spec.metric_names}}
    try:
        ck = checkpoint.load(path, template)
    except (ValueError, KeyError, OSError) as e:
        raise ConfigError(f"--out {str(path.parent)!r}: unreadable {CHECKPOINT} ({e}); choose "
                          f"another directory or remove it") from None
    if ck.get("digest") != spec.digest:
        raise ConfigError(f"--out {str(path.parent)!r}: holds a certificate run of a different "
                          f"spec (digest {ck.get('digest')} ≠ {spec.digest}); choose another "
                          f"directory or remove it")
    return ck


def run(spec: CertifySpec, out: pathlib.Path, *, progress: bool = True,
        stop_after: int | None = None) -> dict:
    """Run (or resume) the batches; returns the state: ``values`` (metric → (n,) array),
    ``batches``, ``stopped`` (why it ended early, or None) and timings. ``stop_after``: stop
    after that many batches in this call (an interruption, for tests)."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / CHECKPOINT
    ck = _load(path, spec) or {"digest": spec.digest, "batches": 0, "stopped": None,
                               "seconds": 0.0,
                               "values": {k: np.zeros(0) for k in spec.metric_names}}
    size = spec.certify["batch"]
    n_batches = spec.n_plan // size
    eps, beta = spec.certify["epsilon"], spec.certify["beta"]
    if ck["batches"] >= n_batches or ck["stopped"]:
        return ck
    fn, setup, params, inst0 = program(spec)
    fn = compile_progress.compile_program(
        fn, params, inst0, key=("certify", setup, size),
        what="closed loop for " + compile_progress.describe_batch(size, setup))
    bar = compile_progress.bar(total=spec.n_plan, initial=ck["batches"] * size,
                               desc="certify", unit="inst", disable=not progress)
    done_here = 0
    while ck["batches"] < n_batches and not ck["stopped"]:
        if stop_after is not None and done_here >= stop_after:
            break
        b = ck["batches"]
        t0 = time.perf_counter()
        inst = inst0 if b == 0 else _batch(spec, b)
        m = jax.device_get(fn(params, inst))
        values = {k: np.concatenate([ck["values"][k], np.asarray(m[k], float)])
                  for k in spec.metric_names}
        fails = failures_of(spec, values)
        k = int(np.sum(np.any(np.stack(list(fails.values())), axis=0)))
        n = values["diverged"].size
        stopped = None
        # futility: k failures already put the bound at the planned n above ε (a stop that can
        # only refuse, so it costs the certificate none of its confidence)
        if b + 1 < n_batches and bounds.upper_bound(k, spec.n_plan, beta) > eps:
            stopped = (f"stopped after {n} instances: {k} failure(s) already put the bound at "
                       f"the planned {spec.n_plan} instances above ε = {eps:g}")
        ck = {**ck, "values": values, "batches": b + 1, "stopped": stopped,
              "seconds": ck["seconds"] + time.perf_counter() - t0}
        checkpoint.save(path, ck, ("values",))
        done_here += 1
        bar.update(size)
        bar.set_postfix(failures=k)
        if stopped:
            bar.write(stopped)
    bar.close()
    return ck
