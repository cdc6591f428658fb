"""``vacjax sweep --dry-run``: the grid, programs, chunks and calls of a plan, with its memory,
disk and time estimates (from a hint, or from a short timing run of one call)."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from .evaluate import _call_inputs
from .memory import available_memory_mb, bytes_per_instance
from .plan import Plan
from .store import _free_mb, store_bytes


# Rough closed-loop throughput of a sweep (instance-steps per second, compile excluded) on the
# 2-core CPU of the development machine with the fixed-width program (plan.program_width): the
# shipped gen3_planar3 studies 1.2–1.6 M on 256 lanes (0.7–1.0 M on 64), the 7-DoF
# sweeps/gen3_spatial.toml 0.13 M (64 lanes; 0.25 M on 256); planar2 taken as no slower than
# gen3_planar3. Used only for the --dry-run time estimate.
RATE_HINT = {"gen3_planar3": 1.2e6, "planar2": 1.2e6, "gen3": 1.3e5}
COMPILE_HINT_S = 25.0


def calibrate(plan: Plan, steps: int = 50) -> tuple[float, float]:
    """(compile s, instance-steps/s) of the first group's program on one full call of
    ``steps`` steps: a short run of the real batch, to estimate a sweep's time."""
    from vacjax.sim import rollout

    setup = dataclasses.replace(plan.setups[0], n_steps=steps,
                                transient_steps=min(plan.setups[0].transient_steps, steps // 2))
    cells = [c for c in range(plan.spec.n_cells) if plan.group_of_cell[c] == 0]
    units = [(c, b) for c in cells for b in range(plan.chunks_per_cell)][: plan.n_devices * plan.units]
    params, inst = _call_inputs(plan, units)
    import jax

    fn = rollout.batched_run(setup, rollout.all_batched(params), rollout.all_batched(inst),
                              devices=plan.n_devices, metrics_only=True, lanes=plan.lanes,
                              metric_names=tuple(plan.spec.metrics))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(params, inst))
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(fn(params, inst))
    run = time.perf_counter() - t0
    rows = plan.n_devices * plan.call_batch
    return t_compile, rows * steps / max(run, 1e-9)


def describe(plan: Plan, calibrate: bool = False) -> str:
    spec = plan.spec
    cfg = plan.configs[0]
    n_inst = spec.n_cells * spec.instances
    steps = sum(plan.setups[plan.group_of_cell[c]].n_steps for c in range(spec.n_cells))
    inst_steps = steps * spec.instances
    rate = RATE_HINT.get(cfg["sim.model"], 1e5)
    bpi = bytes_per_instance(plan.setups[0], cfg)
    lines = [
        f"sweep {spec.name}: {spec.n_cells} cells × {spec.instances} instances = {n_inst} "
        f"instances (scenario {spec.scenario}, model {cfg['sim.model']}, seed {spec.seed})",
        "axes (C order; cell = flat index):",
    ]
    for a in spec.axes:
        vals = ", ".join(str(v) for v in a.values)
        lines.append(f"  {a.name:28s} ({len(a.values)}): {vals}")
    lines.append(f"programs: {len(plan.setups)} distinct Setup(s), one compile each")
    for i, s in enumerate(plan.setups):
        n = int(np.sum(plan.group_of_cell == i))
        lines.append(f"  [{i}] {n} cells: surface={s.surface} gain={s.gain} bound={s.bound} "
                     f"switching={s.switching} afc={s.afc} noisy={s.noisy} "
                     f"{s.n_steps} steps of {s.dt} s")
    n_calls = len(plan.calls(plan.jobs()))
    lines += [
        f"chunk: {plan.chunk} instances (the unit of storage and resume); "
        f"{plan.chunks_per_cell} chunk(s) per cell, {spec.n_cells * plan.chunks_per_cell} in all",
        f"calls: {n_calls}, each {plan.units} chunk(s) = {plan.call_batch} instances per device "
        f"on {plan.n_devices} device(s), spanning the cells of one program",
        f"memory: ≈ {bpi / 1024:.0f} kB per instance in flight → ≈ "
        f"{bpi * plan.call_batch / 2**20:.0f} MB per device and call (+ ~0.8 GB runtime) of "
        f"≈ {available_memory_mb(fraction=1.0):.0f} MB available to each",
        f"store: ≤ {store_bytes(plan) / 2**20:.1f} MB on disk (uncompressed float32)",
        *([f"WARNING: the store may not fit the {_free_mb():.0f} MB free here"]
          if store_bytes(plan) / 2**20 > _free_mb() else []),
    ]
    if calibrate:
        t_c, measured = globals()["calibrate"](plan)
        # what the calls run: every row of every call, the padding of short slots and calls too
        rows = plan.n_devices * plan.call_batch
        run = sum(rows * plan.setups[plan.group_of_cell[call[0][0]]].n_steps
                  for call in plan.calls(plan.jobs()))
        lines.append(
            f"time: {inst_steps:.3g} instance-steps ({run:.3g} run, padding included) ≈ "
            f"{run / measured:.1f} s at {measured:.3g} row-steps/s (measured: one call of 50 "
            f"steps on this device) + ≈ {t_c * len(plan.setups):.0f} s compile ({t_c:.1f} s "
            "measured for one program)")
    else:
        lines.append(
            f"time: {inst_steps:.3g} instance-steps ≈ {inst_steps / rate:.0f} s at {rate:.2g} "
            f"instance-steps/s (2-core CPU hint) + ≈ {COMPILE_HINT_S * len(plan.setups):.0f} s "
            f"compile")
    return "\n".join(lines)
