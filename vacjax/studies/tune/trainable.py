"""What can be trained: the trainable keys with their default bounds and when each has an effect,
and a ``[params]`` table resolved into bounded parametrisations θ = g(z) of unconstrained z."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from vacjax import types
from vacjax.setup import config as config_lib
from vacjax.setup.config import ConfigError


@dataclasses.dataclass(frozen=True)
class Trainable:
    field: str  # Params field
    per_axis: bool  # (n,) vector (trained on translational axes) or scalar
    lo: float  # default bounds, in the key's units
    hi: float
    units: str
    uses: str  # when it has an effect (checked against the config)


# every key whose declaration (vacjax.setup.config.SCHEMA) carries a trainable range
TRAINABLE: dict[str, Trainable] = {
    key: Trainable(f.train.param, f.kind == "axis", f.train.lo, f.train.hi, f.units, f.train.uses)
    for key, f in config_lib.SCHEMA.items() if f.train is not None
}
# What each control law leaves in use of the sliding-mode entries above: admittance-ct has no
# surface, gain or layer; super-twisting replaces the gain and the layer by k₁, k₂ but keeps
# the surface and the acceleration feedback, and its adaptive L reads the reachability gain K⁰
# and λ.
_LAW_USES = {
    "admittance-ct": ("always",),
    "super-twisting": ("always", "surface=conventional", "afc", "lowpass", "psmf"),
}
CATEGORICAL = tuple(k for k, s in config_lib.SCHEMA.items() if s.kind in ("str", "bool"))
TRANSFORMS = ("log", "sigmoid", "softplus")


def _uses(entry: Trainable, cfg: config_lib.Config) -> bool:
    u = entry.uses
    law = cfg["controller.law"]
    if u.startswith("law="):
        return law == u[4:]
    if law in _LAW_USES and u not in _LAW_USES[law]:
        adaptive = cfg["controller.st_adaptive"] and (
            u == "gain=reachability" or entry.field == "lam")
        return adaptive and _uses(entry, cfg.replace(**{"controller.law": "smc",
                                                        "controller.st_adaptive": False,
                                                        "controller.switching": "variable"}))
    if u == "always":
        return True
    if u == "afc":
        return cfg["controller.afc"]
    if u == "lowpass":
        return cfg["controller.afc"] and cfg["controller.filter"] in ("lowpass", "lowpass_psmf")
    if u == "psmf":
        return cfg["controller.afc"] and cfg["controller.filter"] in ("psmf", "lowpass_psmf")
    if u == "switching=saturation":
        return cfg["controller.switching"] in ("saturation",)
    k, v = u.split("=")
    return cfg[f"controller.{k}"] == v


@dataclasses.dataclass(frozen=True)
class Param:
    """One trainable key, resolved: Params ``field``, the axis indices trained (``()`` for a
    scalar field), bounds and transform. Hashable (part of the compiled program's key)."""

    key: str
    field: str
    index: tuple[int, ...]
    lo: float
    hi: float
    transform: str

    def to_theta(self, z: jax.Array) -> jax.Array:
        """Unconstrained z → bounded θ (shape of z)."""
        if self.transform == "log":
            a, b = math.log(self.lo), math.log(self.hi)
            return jnp.exp(a + (b - a) * jax.nn.sigmoid(z))
        if self.transform == "sigmoid":
            return self.lo + (self.hi - self.lo) * jax.nn.sigmoid(z)
        return self.lo + jax.nn.softplus(z)

    def to_z(self, theta: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`to_theta` (host side; θ strictly inside the bounds)."""
        theta = np.asarray(theta, float)
        if self.transform == "log":
            a, b = math.log(self.lo), math.log(self.hi)
            s = (np.log(theta) - a) / (b - a)
            return np.log(s) - np.log1p(-s)
        if self.transform == "sigmoid":
            s = (theta - self.lo) / (self.hi - self.lo)
            return np.log(s) - np.log1p(-s)
        y = theta - self.lo
        return y + np.log(-np.expm1(-y))  # softplus⁻¹


def parse_params(table: Mapping[str, Any], cfg: config_lib.Config) -> tuple[Param, ...]:
    """Validate the ``[params]`` table against the config (before any tracing)."""
    if not isinstance(table, Mapping) or not table:
        raise ConfigError(f"[params] = {table!r}: expected a table naming at least one "
                          f"trainable key (one of {sorted(TRAINABLE)})")
    flat = config_lib.flatten(table)
    spec = cfg.spec
    trans = tuple(i for i, t in enumerate(spec.translational) if t)
    out = []
    for key, value in flat.items():
        if key in CATEGORICAL:
            raise ConfigError(
                f"params.{key}: a categorical choice ({config_lib.SCHEMA[key].kind}"
                f"{', one of ' + str(list(config_lib.SCHEMA[key].choices)) if config_lib.SCHEMA[key].choices else ''})"
                f" selects code at trace time and has no gradient; set it in [config] and tune "
                f"one study per choice. Trainable keys: {sorted(TRAINABLE)}"
            )
        if key not in TRAINABLE:
            what = ("is a configuration key but not a trainable gain" if key in config_lib.SCHEMA
                    else "is not a configuration key")
            raise ConfigError(f"params.{key} = {value!r}: {what}; expected one of "
                              f"{sorted(TRAINABLE)}")
        entry = TRAINABLE[key]
        if value is True or value == {}:
            value = {}
        if not isinstance(value, Mapping):
            raise ConfigError(f"params.{key} = {value!r}: expected a table like "
                              f"{{lo = {entry.lo}, hi = {entry.hi}, transform = \"log\"}} or true")
        bad = set(value) - {"lo", "hi", "transform"}
        if bad:
            raise ConfigError(f"params.{key}: unknown field(s) {sorted(bad)}; expected lo, hi, "
                              f"transform")
        lo = value.get("lo", entry.lo)
        hi = value.get("hi", entry.hi if "transform" not in value
                       or value["transform"] != "softplus" else None)
        for name, v in (("lo", lo), ("hi", hi)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))
                                  or not math.isfinite(v)):
                raise ConfigError(f"params.{key}.{name} = {v!r}: expected a finite number")
        transform = value.get("transform")
        if transform is None:
            transform = "softplus" if hi is None else ("log" if lo > 0 else "sigmoid")
        if transform not in TRANSFORMS:
            raise ConfigError(f"params.{key}.transform = {transform!r}: expected one of "
                              f"{list(TRANSFORMS)}")
        if transform != "softplus" and (hi is None or not hi > lo):
            raise ConfigError(f"params.{key}: lo = {lo!r}, hi = {hi!r}: expected lo < hi for "
                              f"transform {transform!r}")
        if transform == "log" and not lo > 0:
            raise ConfigError(f"params.{key}.lo = {lo!r}: expected lo > 0 for transform 'log' "
                              f"(use 'sigmoid' for a bound at 0)")
        schema = config_lib.SCHEMA[key]
        floor = schema.gt if schema.gt is not None else schema.min
        if floor is not None and lo < floor or (schema.gt is not None and lo <= schema.gt
                                                and transform == "softplus"):
            raise ConfigError(f"params.{key}.lo = {lo!r}: below the key's own limit "
                              f"({'>' if schema.gt is not None else '>='} {floor})")
        if not _uses(entry, cfg):
            raise ConfigError(
                f"params.{key}: has no effect in this configuration (it is used only with "
                f"{entry.uses}; controller.surface = {cfg['controller.surface']!r}, gain = "
                f"{cfg['controller.gain']!r}, switching = {cfg['controller.switching']!r}, afc = "
                f"{cfg['controller.afc']!r}, filter = {cfg['controller.filter']!r}), so its "
                f"gradient is identically zero"
            )
        init = np.asarray(cfg[key], float)
        index = trans if entry.per_axis else ()
        vals = init[list(index)] if entry.per_axis else init.reshape(())
        hi_ = math.inf if hi is None else hi
        if np.any(vals <= lo) or np.any(vals >= hi_):
            raise ConfigError(f"params.{key}: initial value {vals.tolist()!r} (from the config) "
                              f"must lie strictly inside (lo, hi) = ({lo}, {hi})")
        out.append(Param(key, entry.field, index, float(lo),
                         math.inf if hi is None else float(hi), transform))
    return tuple(out)


def initial_z(params: tuple[Param, ...], cfg: config_lib.Config) -> dict[str, np.ndarray]:
    """Unconstrained starting point: the config's (the paper's hand-set) gains."""
    z = {}
    for p in params:
        v = np.asarray(cfg[p.key], float)
        v = v[list(p.index)] if p.index else v.reshape(())
        z[p.key] = p.to_z(v)
    return z


def apply_z(params_static: tuple[Param, ...], base: types.Params, z: Mapping[str, jax.Array]):
    """Params with the trainable entries replaced by g(z) (differentiable in z)."""
    updates = {}
    for p in params_static:
        theta = p.to_theta(z[p.key]).astype(getattr(base, p.field).dtype)
        current = updates.get(p.field, getattr(base, p.field))
        updates[p.field] = current.at[jnp.asarray(p.index)].set(theta) if p.index else theta
    return base.replace(**updates)


def theta_of(params_static, z) -> dict[str, np.ndarray]:
    return {p.key: np.asarray(p.to_theta(jnp.asarray(z[p.key]))) for p in params_static}
