"""Working memory: the bytes one instance needs inside the compiled step (from the shapes of its
scan carry), the budget this machine's device offers, and the check that a batch fits."""

from __future__ import annotations

import numpy as np

from vacjax.setup.config import ConfigError


DEFAULT_MEMORY_MB = 1024


# Working memory of one instance inside the compiled step, as a multiple of its scan carry
# (the step's temporaries: two models' mass matrices, Jacobians, task dynamics, filters).
WORKSPACE_FACTOR = 24


def carry_bytes(setup, cfg) -> int:
    """Bytes of one instance's scan carry (state and metrics), from shapes alone."""
    import jax

    from vacjax.setup import assemble
    from vacjax.sim import rollout

    plant = rollout.plant_for(setup)
    # shapes only: tracing the config's Params and Instance is ~20× faster than building them
    st = jax.eval_shape(lambda: (
        rollout.init_state(setup, plant, assemble.params_from_config(cfg),
                           assemble.instance_from_config(cfg)),
        rollout.init_metrics(plant, setup)))
    return int(sum(np.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(st)))


def bytes_per_instance(setup, cfg) -> int:
    return WORKSPACE_FACTOR * carry_bytes(setup, cfg) + 4096  # + inputs and outputs


def available_memory_mb(fraction: float = 0.25, per_device: bool = True) -> float:
    """A working-memory budget from what this machine has: ``fraction`` of the first local
    device's free memory (GPU: the allocator's limit minus what is in use; CPU: the kernel's
    MemAvailable, which the process's XLA:CPU devices share — split between them where
    ``per_device``). Falls back to DEFAULT_MEMORY_MB when neither can be read."""
    import jax

    dev = jax.local_devices()[0]
    try:
        stats = dev.memory_stats() or {}
    except Exception:  # noqa: BLE001 - backends without memory stats
        stats = {}
    if stats.get("bytes_limit"):
        free = stats["bytes_limit"] - stats.get("bytes_in_use", 0)
        return max(fraction * free / 2**20, 64.0)
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    share = jax.local_device_count() if per_device else 1
                    return max(fraction * int(line.split()[1]) / 1024 / share, 64.0)
    except OSError:
        pass
    return float(DEFAULT_MEMORY_MB)


def check_batch_memory(key: str, batch: int, cfg, factor: float = 1.0, setup=None,
                       rows: int | None = None) -> float:
    """Raise a ConfigError when ``batch`` (the value of the option ``key``) instances of ``cfg``
    cannot fit this machine: the estimate is ``factor`` × the sweep's working memory per
    instance (a lower bound for gradient runs, which also keep checkpointed segments) × ``rows``
    (default ``batch``: the rows of the call it sizes), for the program of ``setup`` (default
    the config's own). Returns the estimate in MB."""
    from vacjax.setup import assemble

    setup = assemble.setup_from_config(cfg, record_every=0) if setup is None else setup
    rows = batch if rows is None else rows
    need = factor * bytes_per_instance(setup, cfg) * rows / 2**20
    have = available_memory_mb(fraction=1.0, per_device=False)
    if need > have:
        per_call = "" if rows == batch else f" ({rows} instances in one call)"
        raise ConfigError(f"{key} = {batch}: needs ≈ {need:.0f} MB of working memory{per_call}, "
                          f"more than the ≈ {have:.0f} MB available on this device; use fewer "
                          "instances")
    return need
