"""Data parallelism over the instance axis: shard a batch's leading axis over all local devices.

Under ``jit`` a batch placed with a ``NamedSharding`` over a 1-D device mesh is partitioned by
GSPMD: every device simulates its slice of the instances, and reductions over the instance
axis (a tuning loss's mean) become all-reduces. Same program, same per-instance arithmetic, so
per-instance results equal a single device's; reductions agree up to summation order.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from vacjax.sim.rollout import INSTANCE_AXIS as AXIS
from vacjax.sim.rollout import instance_mesh


def launch_bound() -> bool:
    """Whether the backend pays per call rather than per instance at a study's small batches
    (any accelerator: its 8 000-step calls cost their kernel launches whatever the batch), so
    studies batch more per call there; the CPU keeps its one-by-one layout and its bits
    (XLA:CPU compiles each batch size and program its own way)."""
    return jax.default_backend() != "cpu"


def even_devices(rows: int) -> int:
    """Local devices a batch of ``rows`` shards over: all of them where there are several and
    they divide the rows, else 0 (one device, unsharded) — the ``devices`` argument of
    :func:`vacjax.sim.rollout.batched_run`."""
    n = jax.local_device_count()
    return n if n > 1 and rows % n == 0 else 0


def shard_batch(tree: Any, devices=None) -> Any:
    """Place every leaf's leading (instance) axis across the local devices.

    A no-op on one device, or when the batch does not divide evenly (then it stays on one
    device: still correct, just not parallel)."""
    devices = jax.local_devices() if devices is None else devices
    n = len(devices)
    leaves = jax.tree.leaves(tree)
    if n <= 1 or not leaves or any(np.ndim(x) == 0 or np.shape(x)[0] % n for x in leaves):
        return tree
    mesh = instance_mesh(devices)

    def put(x):
        spec = PartitionSpec(AXIS, *([None] * (np.ndim(x) - 1)))
        return jax.device_put(x, NamedSharding(mesh, spec))

    return jax.tree.map(put, tree)
