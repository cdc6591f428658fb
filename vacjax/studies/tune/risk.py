"""Risk measures of a batch of per-instance losses and constraints by an augmented Lagrangian.

* ``cvar(losses, alpha)`` — the conditional value at risk of the empirical distribution of the
  batch's losses: the mean of its worst ``alpha`` fraction (Rockafellar & Uryasev, J. Risk 2000,
  eq. for a discrete distribution; Acerbi & Tasche 2002), with the boundary instance weighted by
  the fraction of it inside the tail when ``alpha·B`` is not a whole number. Differentiable
  through the sort: the gradient falls on the instances of the tail.
* Constraints ``metric <= bound`` (``>=``; ``= 0`` for a non-negative count) on the batch's
  worst instance, handled by the Powell–Hestenes–Rockafellar augmented Lagrangian for
  inequalities (Nocedal & Wright, *Numerical Optimization*, 2nd ed., §17.3 for the multiplier
  update λ ← λ − μ c, eq. 17.39, and §17.4 for its inequality form; Birgin & Martínez,
  *Practical Augmented Lagrangian Methods*, SIAM 2014, ch. 4):

      L_A(θ) = f(θ) + Σ_j [max(0, λ_j + ρ g_j(θ))² − λ_j²] / (2ρ),   g_j = (c_j − b_j)/s_j ≤ 0
      λ_j ← max(0, λ_j + ρ g_j(θ_k))   after every optimiser step

  with c_j the constraint's value on the batch, b_j its bound and s_j = |b_j| (1 in the metric's
  units when b_j = 0), so that g is relative and one ρ fits every constraint.
"""

from __future__ import annotations

import dataclasses
import math
import re
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from vacjax.setup.config import ConfigError

RISK_MEASURES = ("mean", "cvar", "worst")

# metric → (per-instance surrogate in the tuning objective, units, whether it has a gradient).
# The surrogate is the study metric of vacjax.sim.metrics computed on the same steps (after the
# transient, while live); chatter_tv is its ε-smoothed total variation (within ε/Δt per axis).
CONSTRAINABLE: dict[str, tuple[str, str, bool]] = {
    "overspeed_max": ("overspeed_max", "m/s", True),
    "chatter_tv": ("chatter_tv", "N/s", True),
    "vel_rmse": ("vel_rmse", "m/s", True),
    "passivity_violations": ("passivity_violations", "1", False),
    "diverged": ("diverged_flag", "1", False),
}
NONNEGATIVE_COUNTS = frozenset({"passivity_violations", "diverged"})


def cvar(losses: jax.Array, alpha: float) -> jax.Array:
    """CVaR_α of the empirical distribution of ``losses`` (B,): the mean of the worst α·B values,
    the (⌊α·B⌋+1)-th worst weighted by α·B − ⌊α·B⌋. α in (0, 1] (static); α = 1 is the mean."""
    b = losses.shape[0]
    m = alpha * b
    worst_first = -jnp.sort(-losses)
    w = np.clip(m - np.arange(b), 0.0, 1.0)  # 1 for the ⌊m⌋ worst, the fraction for the next
    return jnp.sum(jnp.asarray(w, losses.dtype) * worst_first) / jnp.asarray(m, losses.dtype)


def risk(losses: jax.Array, measure: str, alpha: float) -> jax.Array:
    """The risk measure of a batch of per-instance losses (B,)."""
    if measure == "worst":
        return jnp.max(losses)
    if measure == "cvar":
        return cvar(losses, alpha)
    return jnp.mean(losses)


@dataclasses.dataclass(frozen=True)
class Constraint:
    """``metric op bound`` on the batch's worst instance (hashable: part of the compiled key)."""

    metric: str
    op: str  # "<=" or ">="
    bound: float
    text: str

    @property
    def scale(self) -> float:
        return abs(self.bound) if self.bound != 0 else 1.0

    @property
    def units(self) -> str:
        return CONSTRAINABLE[self.metric][1]

    @property
    def has_gradient(self) -> bool:
        return CONSTRAINABLE[self.metric][2]

    def batch_value(self, per_instance):
        """The constraint's value on a batch: the worst instance (max for <=, min for >=)."""
        xp = jnp if isinstance(per_instance, jax.Array) else np
        return xp.max(per_instance) if self.op == "<=" else xp.min(per_instance)

    def g(self, value):
        """Relative violation (≤ 0: satisfied)."""
        d = value - self.bound if self.op == "<=" else self.bound - value
        return d / self.scale

    def holds(self, value: float) -> bool:
        return bool(math.isfinite(value) and self.g(value) <= 0)


_CONSTRAINT = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(<=|>=|==|=|≤|≥)\s*(\S+)\s*$")


def parse_constraints(value: Any, where: str = "tune.constraints") -> tuple[Constraint, ...]:
    """Validate ``tune.constraints`` (a list of strings like ``"overspeed_max <= 0.005"``)
    before anything is traced."""
    if value is None:
        return ()
    if isinstance(value, str) or not isinstance(value, Sequence):
        raise ConfigError(f"{where} = {value!r}: expected a list of strings like "
                          f"\"overspeed_max <= 0.005\"", key=where, value=value,
                          expected="a list of constraints")
    out = []
    for i, text in enumerate(value):
        w = f"{where}[{i}]"
        m = _CONSTRAINT.match(text) if isinstance(text, str) else None
        if m is None:
            raise ConfigError(f"{w} = {text!r}: expected \"METRIC <= BOUND\", \"METRIC >= BOUND\" "
                              f"or \"COUNT = 0\" with METRIC one of {sorted(CONSTRAINABLE)}",
                              key=w, value=text, expected="METRIC <= BOUND")
        metric, op, bound_s = m.groups()
        if metric not in CONSTRAINABLE:
            raise ConfigError(f"{w} = {text!r}: unknown metric {metric!r}; expected one of "
                              f"{sorted(CONSTRAINABLE)} (the metrics with a per-instance "
                              f"value in the tuning objective)", key=w, value=text,
                              expected=f"one of {sorted(CONSTRAINABLE)}")
        try:
            bound = float(bound_s)
        except ValueError:
            bound = math.nan
        if not math.isfinite(bound):
            raise ConfigError(f"{w} = {text!r}: bound {bound_s!r} is not a finite number",
                              key=w, value=text, expected="a finite bound")
        op = {"≤": "<=", "≥": ">=", "==": "=", }.get(op, op)
        if op == "=":
            if metric not in NONNEGATIVE_COUNTS or bound != 0:
                raise ConfigError(f"{w} = {text!r}: an equality is accepted only as "
                                  f"\"COUNT = 0\" for a count ({sorted(NONNEGATIVE_COUNTS)}); "
                                  f"write \"{metric} <= {bound_s}\"", key=w, value=text,
                                  expected="METRIC <= BOUND")
            op = "<="  # a count that cannot go below 0: = 0 is ≤ 0
        out.append(Constraint(metric, op, bound, text.strip()))
    metrics = [c.metric for c in out]
    if len(set(metrics)) != len(metrics):
        raise ConfigError(f"{where} = {list(value)!r}: a metric appears twice; expected one "
                          f"constraint per metric", key=where, value=value,
                          expected="one constraint per metric")
    return tuple(out)


def penalty(g: jax.Array, lam: jax.Array, rho) -> jax.Array:
    """Σ_j [max(0, λ_j + ρ g_j)² − λ_j²] / (2ρ): the PHR term of L_A (module docstring)."""
    return jnp.sum(jnp.square(jax.nn.relu(lam + rho * g)) - jnp.square(lam)) / (2.0 * rho)


def update_multipliers(lam: np.ndarray, g: np.ndarray, rho: float) -> np.ndarray:
    """λ ← max(0, λ + ρ g) (host side, after each step; a non-finite g leaves λ unchanged)."""
    lam, g = np.asarray(lam, float), np.asarray(g, float)
    return np.where(np.isfinite(g), np.maximum(0.0, lam + rho * g), lam)
