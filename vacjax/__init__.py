"""vacjax — batched JAX/MuJoCo-MJX simulation of sliding-mode variable admittance control.

Quickstart::

    import vacjax
    cfg = vacjax.load_config("paper-fig8-leading")
    setup, params, instance = vacjax.from_config(cfg, record_every=10)
    metrics, trajectory = vacjax.simulate_batch(setup, params, instance)
"""

from vacjax import lazy as _lazy
from vacjax import xla_flags as _xla_flags

# XLA:CPU's fusion emitters make vacjax's 7-DoF programs thousands of times slower, and its
# YNNPACK reductions slow the planar step by a quarter; the flags that turn them off must be in
# XLA_FLAGS before the first backend starts (see vacjax/xla_flags.py for when they are added).
_xla_flags.apply()

__version__ = "0.1.0"

# The public API resolves on first use: ``import vacjax`` stays light (no JAX, no MJX), so a
# worker process that only draws figures or reads results starts in a fraction of a second.
_API = {
    "Config": ("vacjax.setup.config", "Config"),
    "ConfigError": ("vacjax.setup.config", "ConfigError"),
    "load_config": ("vacjax.setup.config", "load"),
    "from_config": ("vacjax.setup.assemble", "from_config"),
    "Instance": ("vacjax.types", "Instance"),
    "Params": ("vacjax.types", "Params"),
    "Setup": ("vacjax.types", "Setup"),
    "all_batched": ("vacjax.sim.rollout", "all_batched"),
    "batch_axes": ("vacjax.sim.rollout", "batch_axes"),
    "simulate_batch": ("vacjax.sim.rollout", "rollout"),
    "run": ("vacjax.sim.rollout", "run"),
    "METRIC_NAMES": ("vacjax.sim.metrics", "METRIC_NAMES"),
    "init": ("vacjax.api", "init"),
    "step": ("vacjax.api", "step"),
    "enable_compilation_cache": ("vacjax.provenance", "enable_compilation_cache"),
}

__all__ = list(_API)


__getattr__, __dir__ = _lazy.namespace(__name__, globals(), _API)
