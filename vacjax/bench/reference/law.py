"""The law a reference runs, as float64 NumPy: its static choices and numbers (:class:`Law`),
read from a vacjax ``Setup`` and ``Params``, and the instances as a flat dict of arrays."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np


ROW_INDEX = {"x": 0, "y": 1, "z": 2, "rx": 3, "ry": 4, "rz": 5}

PARAM_FIELDS = (
    "M", "f_n", "xdot_max", "xdot_min", "K_c", "gamma", "mu", "eps", "K", "phi", "lam", "Lambda",
    "Q", "filter_fc", "psmf_R", "delta_H", "delta_S", "delta_G", "delta", "eta", "delta_scale",
    "bound_f_max", "posture_kp", "posture_kd", "dls_threshold", "dls_damping", "torque_limit",
)
INSTANCE_FIELDS = (
    "true_scale", "model_scale", "force_scale", "ft_bias", "q0", "ref_amplitude", "ref_freq",
    "ref_phase",
)
PROFILE_FIELDS = ("knot_t", "knot_f", "sin_amp", "sin_freq", "sin_phase")


@dataclasses.dataclass(frozen=True)
class Law:
    """The static choices and the numbers of one control law (all numbers float64 NumPy).

    ``p`` maps :data:`PARAM_FIELDS` to arrays shaped as in :class:`vacjax.types.Params`
    ((n,) per axis, () scalar, (nv,) torque limits).
    """

    model: str
    axes: tuple[str, ...]
    translational: tuple[bool, ...]
    dynamics: str  # 'inverse' | 'operational'
    mode: str
    surface: str
    gain: str
    bound: str
    switching: str
    afc: bool
    filter: str
    dt: float
    p: dict[str, np.ndarray]

    @property
    def n(self) -> int:
        return len(self.axes)

    @property
    def rows(self) -> np.ndarray:
        return np.array([ROW_INDEX[a] for a in self.axes])


def law_from_vacjax(setup: Any, params: Any) -> Law:
    """A :class:`Law` from a vacjax ``Setup`` and (unbatched) ``Params``."""
    from vacjax.plant.models import MODEL_SPECS

    spec = MODEL_SPECS[setup.model]
    if setup.noisy:
        raise ValueError("reference: sensor noise is not reproduced; use a noise-free setup")
    return Law(
        model=setup.model, axes=tuple(spec.axes), translational=tuple(spec.translational),
        dynamics=spec.dynamics, mode=setup.mode, surface=setup.surface, gain=setup.gain,
        bound=setup.bound, switching=setup.switching, afc=bool(setup.afc), filter=setup.filter,
        dt=float(setup.dt),
        p={f: np.asarray(getattr(params, f), np.float64) for f in PARAM_FIELDS},
    )


def instances_to_numpy(inst: Any) -> dict[str, np.ndarray]:
    """A vacjax ``Instance`` (batched or not) as a flat dict of float64 arrays."""
    out = {f: np.asarray(getattr(inst, f), np.float64) for f in INSTANCE_FIELDS}
    for f in PROFILE_FIELDS:
        out[f] = np.asarray(getattr(inst.profile, f), np.float64)
    return out


def take(instances: dict[str, np.ndarray], index) -> dict[str, np.ndarray]:
    """Instances ``index`` (an int or index array) of a batched instance dict."""
    return {k: v[index] for k, v in instances.items()}
