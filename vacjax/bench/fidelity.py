"""Cost of the sensor/actuator/friction models: steps per second of the default (idealised)
closed loop against the experiment-like set, in one process, compile excluded.

    python -m vacjax.bench.fidelity --batch 1024 --steps 1000 --repeats 3

The study is the benchmark's (``vacjax bench`` (b): paper-fig8-leading with LPF2 → PSMF AFC,
randomised instances). Prints one JSON line per variant."""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import numpy as np


def _program(extra: dict, batch: int, steps: int):
    from vacjax.setup import assemble, config, randomize
    from vacjax.sim import rollout
    from vacjax.bench.command import DIST, LAW_OVERRIDES, SCENARIO

    cfg = config.load(SCENARIO, overrides={**LAW_OVERRIDES, **extra})
    setup = dataclasses.replace(assemble.setup_from_config(cfg, record_every=0), n_steps=steps)
    params = assemble.params_from_config(cfg)
    inst = randomize.draw_batch(cfg, DIST, randomize.cell_keys(0, 0, np.arange(batch)))
    axes = rollout.all_batched(inst)
    fn = lambda: jax.block_until_ready(rollout.rollout(setup, params, inst, None, axes))
    return fn


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--only-default", action="store_true", help="the default path alone")
    a = p.parse_args(argv)
    variants = {"default": {}}
    if not a.only_default:
        from vacjax.setup.scenarios.paper import EXPERIMENT_LIKE

        variants["experiment-like"] = EXPERIMENT_LIKE
    fns = {k: _program(v, a.batch, a.steps) for k, v in variants.items()}
    for f in fns.values():
        f()  # compile + warm-up
    times = {k: [] for k in fns}
    for _ in range(a.repeats):  # interleaved, so a change in machine load hits both alike
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t0)
    for k, ts in times.items():
        best = min(ts)
        print(json.dumps({"variant": k, "batch": a.batch, "steps": a.steps, "best_s": best,
                          "steps_per_s": a.batch * a.steps / best, "device": str(jax.devices()[0]),
                          "runs_s": ts}), flush=True)


if __name__ == "__main__":
    main()
