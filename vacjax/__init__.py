"""vacjax — batched JAX/MuJoCo-MJX simulation of sliding-mode variable admittance control.

Quickstart::

    import vacjax
    cfg = vacjax.load_config("paper-fig8-leading")
    setup, params, instance = vacjax.from_config(cfg, record_every=10)
    metrics, trajectory = vacjax.simulate_batch(setup, params, instance)

One name per concept: :func:`run` simulates one instance (pure: jit, vmap and grad it),
:func:`simulate_batch` runs a compiled batch (``inst_axes=vacjax.all_batched(batch)``), and
:func:`init` / :func:`step` are the loop for users who drive it themselves.
"""

import importlib as _importlib
import warnings as _warnings

import lazy_loader as _lazy_loader

from vacjax import xla_flags as _xla_flags

# XLA:CPU's fusion emitters make vacjax's 7-DoF programs thousands of times slower, and its
# YNNPACK reductions slow the planar step by a quarter; the flags that turn them off must be in
# XLA_FLAGS before the first backend starts (see vacjax/xla_flags.py for when they are added).
_xla_flags.apply()

__version__ = "0.1.0"

# The public API resolves on first use: ``import vacjax`` stays light (no JAX, no MJX), so a
# worker process that only draws figures or reads results starts in a fraction of a second.
_lazy_getattr, _lazy_dir, _lazy_all = _lazy_loader.attach(
    __name__,
    submodules=["api", "bench", "cf", "cli", "compile_progress", "control", "docs", "errors",
                "experimental", "export_ros2", "outputs", "plant", "provenance", "setup", "sim",
                "simulate", "studies", "types", "xla_flags"],
    submod_attrs={
        "errors": ["ConfigError"],
        "setup.config": ["Config"],
        "setup.assemble": ["from_config"],
        "types": ["Instance", "Params", "Setup"],
        "sim.rollout": ["all_batched", "batch_axes", "run"],
        "sim.metrics": ["METRIC_NAMES"],
        "api": ["init", "step"],
        "provenance": ["enable_compilation_cache"],
    },
)
# public names whose definition carries another name: (module, attribute)
_ALIASES = {
    "load_config": ("vacjax.setup.config", "load"),
    "simulate_batch": ("vacjax.sim.rollout", "rollout"),
}
# old names, kept one release: (module, attribute, what to use instead)
_DEPRECATED = {
    "fused_run": ("vacjax.experimental.fused", "fused_run",
                  "vacjax.experimental.fused.fused_run (experimental, off the public API)"),
}

__all__ = sorted([n for n in _lazy_all if n[0].isupper() or n in (
    "all_batched", "batch_axes", "enable_compilation_cache", "from_config", "init", "run",
    "step")] + list(_ALIASES))


def __getattr__(name: str):
    if name in _ALIASES:
        module, attr = _ALIASES[name]
        value = getattr(_importlib.import_module(module), attr)
        globals()[name] = value
        return value
    if name in _DEPRECATED:
        module, attr, instead = _DEPRECATED[name]
        _warnings.warn(f"vacjax.{name} is deprecated; use {instead}", DeprecationWarning,
                       stacklevel=2)
        return getattr(_importlib.import_module(module), attr)
    return _lazy_getattr(name)


def __dir__():
    return sorted(set(_lazy_dir()) | set(_ALIASES) | set(globals()))
