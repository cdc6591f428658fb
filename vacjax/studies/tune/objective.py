"""The differentiable objective: a scan of :func:`vacjax.sim.step.step` with a loss accumulator
in the carry, in ``jax.checkpoint`` segments, vmapped over a batch and weighted into one loss."""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vacjax import types
from vacjax.setup import assemble
from vacjax.setup import randomize
from vacjax.sim import rollout
from vacjax.sim import step as step_lib

from . import risk as risk_lib
from .spec import TuneSpec
from .trainable import Param, apply_z


class LossAcc(NamedTuple):
    """Running sums of one instance (scalars): ‖ẋ − ẋ_c‖² (m²/s²), smooth |Δu| (N), relative
    overspeed², relative torque excess², steps after divergence; and, as diagnostics without
    gradient, the axis-steps on the low-speed rule and on the power envelope (eq. 2, 5); and,
    for constraints, the running max of (|ẋ_i| − ẋ_max,i)⁺ (m/s, the study's overspeed_max) and
    the count of steps that break the passivity condition of eq. 6 (passivity_violations)."""

    vel: jax.Array
    tv: jax.Array
    over: jax.Array
    torque: jax.Array
    dead: jax.Array
    low_speed: jax.Array
    envelope: jax.Array
    u_prev: jax.Array  # (n,) last live control force, N, N·m
    over_max: jax.Array
    passivity: jax.Array


TERMS = ("vel_mse", "chatter_tv", "overspeed", "torque", "diverged")


def _loss_step(setup: types.Setup, plant, params: types.Params, inst: types.Instance,
               chatter_eps: float, carry):
    state, L = carry
    new, rec, st = step_lib.step(setup, plant, params, inst, state)
    trans = np.array(plant.spec.translational)
    active = (state.k >= setup.transient_steps).astype(L.vel.dtype)
    live = ~rec.diverged
    w = active * live.astype(L.vel.dtype)
    e = jnp.where(trans, rec.xdot - rec.xdot_c, 0.0)
    du = jnp.where(trans, rec.u - L.u_prev, 0.0)
    tv = jnp.sum(jnp.sqrt(du * du + chatter_eps**2) - chatter_eps)
    tv = tv * (state.k > 0)
    over = jnp.sum(jnp.where(trans, jax.nn.relu(jnp.abs(rec.xdot) / params.xdot_max - 1.0),
                             0.0) ** 2)
    lim = params.torque_limit
    has = lim > 0
    excess = jax.nn.relu(jnp.abs(rec.tau_cmd) / jnp.where(has, lim, 1.0) - 1.0)
    torque = jnp.sum(jnp.where(has, excess, 0.0) ** 2)
    # the study's overspeed_max (vacjax.sim.metrics): max over steps and axes of (|ẋ_i| − ẋ_max,i)⁺
    over_abs = jnp.max(jnp.where(trans, jax.nn.relu(jnp.abs(rec.xdot) - params.xdot_max), 0.0))
    # the study's passivity_violations: ½K̇x̃² > μDx̃̇² on some axis beyond K̇'s rounding (eq. 6)
    x_tilde = rec.x_c - rec.x_r
    slack = (2.0 * jnp.finfo(L.vel.dtype).eps * (jnp.abs(rec.K_d) + jnp.abs(st.K_d_prev))
             / setup.dt * x_tilde**2)
    passivity_bad = jnp.any(st.margin < -slack - 1e-12).astype(L.vel.dtype)
    v_rel = jax.lax.stop_gradient(rec.xdot - rec.xdot_r)  # what D of eq. 2 sees
    power = jnp.abs(jax.lax.stop_gradient(rec.f_meas) * v_rel)
    L = LossAcc(
        vel=L.vel + w * jnp.sum(e * e),
        tv=L.tv + w * tv,
        over=L.over + w * over,
        torque=L.torque + w * torque,
        dead=L.dead + active * (1.0 - live.astype(L.vel.dtype)),
        low_speed=L.low_speed + jnp.sum(trans & (jnp.abs(v_rel) < params.xdot_min)),
        envelope=L.envelope + jnp.sum(trans & (power > params.f_n * params.xdot_max)),
        u_prev=jnp.where(live, rec.u, L.u_prev),
        over_max=jnp.where(w > 0, jnp.maximum(L.over_max, over_abs), L.over_max),
        passivity=L.passivity + w * jax.lax.stop_gradient(passivity_bad),
    )
    # The study metrics are not accumulated: their norms (√ at 0) and histograms would put NaN
    # into the backward pass through zero cotangents, and the loss does not need them.
    return new, L


def instance_terms(setup: types.Setup, params: types.Params, inst: types.Instance,
                   chatter_eps: float, segment: int) -> dict[str, jax.Array]:
    """Raw loss terms of one instance: vel_mse (m²/s²), chatter_tv (N/s, smooth), overspeed and
    torque (dimensionless, mean per step), diverged (fraction of steps). Differentiable; the scan
    is split into ``jax.checkpoint``-ed segments of ``segment`` steps (0: no checkpointing)."""
    plant = rollout.plant_for(setup)
    state = rollout.init_state(setup, plant, params, inst)
    dtype = state.qpos.dtype
    z = jnp.zeros((), dtype)
    carry = rollout.with_instance_axis(
        (state, LossAcc(z, z, z, z, z, z, z, jnp.zeros((plant.n,), dtype), z, z)), inst)
    body = lambda c, _: (_loss_step(setup, plant, params, inst, chatter_eps, c), None)
    n = setup.n_steps
    if segment > 0 and segment < n:
        n_seg, rem = divmod(n, segment)

        @jax.checkpoint
        def seg(c):
            return jax.lax.scan(body, c, None, length=segment)[0]

        carry, _ = jax.lax.scan(lambda c, _: (seg(c), None), carry, None, length=n_seg)
        if rem:
            carry, _ = jax.lax.scan(body, carry, None, length=rem)
    else:
        carry, _ = jax.lax.scan(body, carry, None, length=n)
    _, L = carry
    n_active = max(n - setup.transient_steps, 1)
    n_t = int(sum(plant.spec.translational))
    return {
        "vel_mse": L.vel / n_active,
        "chatter_tv": L.tv / (n_active * setup.dt),
        "overspeed": L.over / n_active,
        "torque": L.torque / n_active,
        "diverged": L.dead / n_active,
        "frac_low_speed": L.low_speed / (n * n_t),
        "frac_envelope": L.envelope / (n * n_t),
        "overspeed_max": L.over_max,
        "passivity_violations": L.passivity,
        "diverged_flag": (L.dead > 0).astype(dtype),
    }


def batch_terms(setup, params, inst, chatter_eps, segment):
    """Batch means of :func:`instance_terms` (instances vmapped, params shared)."""
    terms = jax.vmap(lambda i: instance_terms(setup, params, i, chatter_eps, segment))(inst)
    return {k: jnp.mean(v) for k, v in terms.items()}


def combine(terms: Mapping[str, jax.Array], weights: Mapping[str, float],
            norms: Mapping[str, float]) -> jax.Array:
    """Weighted sum of the terms, vel_mse and chatter_tv divided by their reference values."""
    total = 0.0
    for k in TERMS:
        total = total + weights[k] * terms[k] / norms.get(k, 1.0)
    return total


def _weights(objective):
    return {k: float(objective[k]) for k in TERMS}


@dataclasses.dataclass(frozen=True)
class _Static:
    """Everything that shapes the compiled objective (hashable → compile cache key)."""

    setup: types.Setup
    params: tuple[Param, ...]
    chatter_eps: float
    segment: int
    risk: str = "mean"
    alpha: float = 1.0
    constraints: tuple = ()


def surrogate(per: Mapping[str, jax.Array], metric: str) -> jax.Array:
    """Per-instance value (B,) of a constrainable metric (risk.CONSTRAINABLE) from the terms."""
    if metric == "vel_rmse":
        return jnp.sqrt(per["vel_mse"])
    return per[risk_lib.CONSTRAINABLE[metric][0]]


def objective_fn(static: _Static):
    """loss(z, base_params, inst, weights, norms, duals={}) → (loss, terms). Pure.

    ``terms`` are batch means of the instance terms; with constraints they also hold
    ``objective`` (the risk measure f without the augmented-Lagrangian terms) and
    ``constraints`` (each constraint's value on the batch, (J,)). ``duals``: ``lam`` (J,) and
    ``rho`` of the augmented Lagrangian (:mod:`.risk`), unused without constraints."""

    def loss(z, base, inst, weights, norms, duals=None):
        params = apply_z(static.params, base, z)
        per = jax.vmap(lambda i: instance_terms(static.setup, params, i, static.chatter_eps,
                                                static.segment))(inst)
        terms = {k: jnp.mean(v) for k, v in per.items()}  # = batch_terms
        if static.risk == "mean" or (static.risk == "cvar" and static.alpha == 1.0):
            # CVaR_1 is the mean: the same program, so α = 1 gives the mean's bits
            f = combine(terms, weights, norms)
        else:
            f = risk_lib.risk(combine(per, weights, norms), static.risk, static.alpha)
        if not static.constraints:
            return f, terms
        values = jnp.stack([c.batch_value(surrogate(per, c.metric))
                            for c in static.constraints])
        g = jnp.stack([c.g(values[j]) for j, c in enumerate(static.constraints)])
        total = f + risk_lib.penalty(g, duals["lam"], duals["rho"])
        return total, {**terms, "objective": f, "constraints": values}

    return loss


def _segment(train, n_steps):
    """train.segment, or for 0 the divisor of n_steps nearest √n_steps within a factor 2 of it
    (else √n_steps rounded). A segment that divides the horizon leaves no remainder scan, whose
    second copy of the step (forward and backward) the compiler would otherwise build."""
    seg = int(train["segment"])
    if seg > 0:
        return seg
    root = math.sqrt(n_steps)
    near = [d for d in range(max(int(root / 2), 1), int(2 * root) + 1) if n_steps % d == 0]
    return min(near, key=lambda d: (abs(d - root), d)) if near else max(int(round(root)), 1)


def static_of(spec: TuneSpec) -> _Static:
    setup = assemble.setup_from_config(spec.cfg, record_every=0)
    setup = dataclasses.replace(setup, noisy=randomize.is_noisy(spec.cfg, spec.dist),
                                fidelity=randomize.fidelity_setup(spec.cfg, spec.dist))
    return _Static(setup, spec.params, float(spec.objective["chatter_eps"]),
                   _segment(spec.train, setup.n_steps), spec.tune["objective"],
                   float(spec.tune["alpha"]), spec.constraints)
