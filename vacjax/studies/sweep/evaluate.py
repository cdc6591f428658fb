"""Evaluation: the inputs of one call (a slot of lanes per chunk, each row with its cell's
Params), the sharded metrics-only run of the closed loop (launched without waiting, its metrics
collected later), and the metrics of chunks and cells."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from vacjax import compile_progress

from .plan import Plan


def _slot(plan: Plan, block: int) -> tuple[np.ndarray, np.ndarray]:
    """(instance index of every row of a chunk's slot, the rows that hold the chunk). Where
    the backend has a fixed width, instance i sits in lane i mod width (its bits do not depend
    on the chunk size); the other rows repeat the chunk's first instance and are discarded."""
    idx = plan.block(block)
    pos = idx - (idx[0] // plan.width) * plan.width
    row = np.full(plan.program_batch, idx[0])
    row[pos] = idx
    return row, pos


def _call_inputs(plan: Plan, units: Sequence[tuple[int, int]]):
    """Params and Instances of one call, (n_devices × call_batch,) rows: one slot per chunk
    (:func:`_slot`), each row with its own cell's Params; a short call is padded by repeating
    its last chunk, so every call of a group runs the same compiled program."""
    import jax

    from vacjax.setup import assemble
    from vacjax.setup import randomize

    spec = plan.spec
    per = plan.program_batch
    padded = list(units) + [units[-1]] * (plan.n_devices * plan.units - len(units))
    by_cell: dict[int, list[np.ndarray]] = {}
    order = []
    for cell, block in padded:
        by_cell.setdefault(cell, []).append(_slot(plan, block)[0])
        order.append((cell, len(by_cell[cell]) - 1))
    insts, params = {}, {}
    for cell, slots in by_cell.items():  # one compiled draw per cell of the call
        keys = randomize.cell_keys(spec.seed, cell, np.concatenate(slots))
        insts[cell] = jax.device_get(randomize.draw_batch(plan.configs[cell], spec.random, keys))
        params[cell] = assemble.params_from_config(plan.configs[cell], host=True)
    inst = assemble.concat_rows([jax.tree.map(lambda a: a[k * per:(k + 1) * per], insts[c])
                                 for c, k in order])
    prm = assemble.concat_rows([assemble.repeat_rows(params[c], per) for c, _ in order])
    return prm, inst


def dispatch_units(plan: Plan, units: Sequence[tuple[int, int]]):
    """Launch one call of up to ``n_devices × units`` chunks of one Setup group (any of its
    cells) without waiting for it: JAX dispatches asynchronously, so the host can draw the
    next call's instances while the device runs this one. :func:`collect_units` waits."""
    from vacjax.sim import rollout

    assert 0 < len(units) <= plan.n_devices * plan.units
    setup = plan.setups[plan.group_of_cell[units[0][0]]]
    assert all(plan.setups[plan.group_of_cell[c]] == setup for c, _ in units)
    params, inst = _call_inputs(plan, units)
    names = tuple(plan.spec.metrics)  # the store's metrics only: the rest is dead code
    fn = rollout.batched_run(setup, rollout.all_batched(params), rollout.all_batched(inst),
                              devices=plan.n_devices, metrics_only=True, lanes=plan.lanes,
                              metric_names=names)
    rows = plan.n_devices * plan.call_batch
    fn = compile_progress.compile_program(
        fn, params, inst, key=("sweep", setup, plan.n_devices, rows, plan.lanes, names),
        what=f"closed loop for {compile_progress.describe_batch(rows, setup)}"
             + (f" on {plan.n_devices} devices" if plan.n_devices > 1 else ""))
    return units, fn(params, inst)


def collect_units(plan: Plan, launched) -> list[dict[str, np.ndarray]]:
    """The metrics of a :func:`dispatch_units` call: one ``{name: (len(block),) array}`` per
    chunk."""
    units, metrics = launched
    metrics = {m: np.asarray(metrics[m]) for m in plan.spec.metrics}
    per = plan.program_batch
    out = []
    for k, (_, block) in enumerate(units):
        pos = _slot(plan, block)[1]
        out.append({m: v[k * per + pos] for m, v in metrics.items()})
    return out


def evaluate_units(plan: Plan, units: Sequence[tuple[int, int]]) -> list[dict[str, np.ndarray]]:
    """Metrics of up to ``n_devices × units`` chunks of one Setup group in one sharded call."""
    return collect_units(plan, dispatch_units(plan, units))


def evaluate_blocks(plan: Plan, cell: int, blocks: Sequence[int]) -> list[dict[str, np.ndarray]]:
    """Metrics of chunks of one cell (see :func:`evaluate_units`)."""
    per = plan.n_devices * plan.units
    out = []
    for k in range(0, len(blocks), per):
        out += evaluate_units(plan, [(cell, b) for b in blocks[k:k + per]])
    return out


def evaluate_chunk(plan: Plan, cell: int, block: int) -> dict[str, np.ndarray]:
    """Metrics of one chunk: ``{name: (len(block),) array}``."""
    return evaluate_blocks(plan, cell, [block])[0]


def evaluate_cell(plan: Plan, cell: int) -> dict[str, np.ndarray]:
    """All instances of one cell, in memory (the same chunks a sweep computes)."""
    parts = evaluate_blocks(plan, cell, list(range(plan.chunks_per_cell)))
    return {m: np.concatenate([p[m] for p in parts]) for m in plan.spec.metrics}
