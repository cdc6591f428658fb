"""A paper scenario's outcome (:class:`Result`) and what the figures read of it: NumPy only, so
the processes that draw the gallery start without JAX."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from vacjax.setup import config as config_lib


@dataclasses.dataclass
class Result:
    """One scenario's outcome. ``metrics``: name → (N,) per-instance values; ``traj``: record key
    → (1 + n_sub, T, ...) with index 0 the nominal instance; ``sub_metrics`` like ``metrics`` for
    the recorded instances."""

    cfg: config_lib.Config
    metrics: dict[str, np.ndarray]
    traj: dict[str, np.ndarray]
    sub_metrics: dict[str, np.ndarray]


def abs_vel_error(res: Result) -> np.ndarray:
    """Pooled ‖ẋ − ẋ_c‖ samples (translational axes, after the transient) of the recorded draws."""
    trans = np.array(res.cfg.spec.translational)
    e = res.traj["xdot"][1:, :, trans] - res.traj["xdot_c"][1:, :, trans]
    skip = int(round(res.cfg["metrics.transient"] / res.cfg["sim.dt"]))
    return np.linalg.norm(e[:, skip:], axis=-1).ravel()
