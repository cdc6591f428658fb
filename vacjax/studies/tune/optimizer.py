"""The optimiser: Adam with gradient clipping and a cosine or constant schedule, and the jitted
update that leaves a step with a non-finite loss or gradient unapplied."""

from __future__ import annotations

from typing import Any, Mapping

import jax
import jax.numpy as jnp

from vacjax.sim import programs

from .objective import _Static, batch_terms, objective_fn


def _global_norm(tree):
    import optax

    tree_norm = getattr(getattr(optax, "tree", None), "norm", None)
    return tree_norm(tree) if tree_norm is not None else optax.global_norm(tree)


def make_optimizer(train: Mapping[str, Any]):
    import optax

    steps, lr = int(train["steps"]), float(train["lr"])
    if train["schedule"] == "cosine":
        warmup = min(int(train["warmup"]), max(steps - 1, 0))
        schedule = optax.warmup_cosine_decay_schedule(
            init_value=lr * 0.1 if warmup else lr, peak_value=lr, warmup_steps=warmup,
            decay_steps=max(steps, warmup + 1), end_value=lr * float(train["end_lr_frac"]),
        )
    else:
        schedule = optax.constant_schedule(lr)
    chain = []
    if train["clip"] > 0:
        chain.append(optax.clip_by_global_norm(float(train["clip"])))
    chain.append(optax.adam(schedule))
    return optax.chain(*chain), schedule


def compiled_update(static: _Static, train: Mapping[str, Any]):
    """jit(update): (z, opt_state, base, inst, weights, norms, duals) → (z', opt', loss, terms,
    grad_norm, ok); ``duals`` are the augmented Lagrangian's multipliers and penalty ({} without
    constraints). A step whose loss or gradient is not finite is *not applied* (z' = z,
    opt' = opt_state) and reported with ok = False. Cached per (static, optimiser settings)."""
    hyper = tuple(sorted((k, train[k]) for k in ("steps", "lr", "schedule", "warmup",
                                                  "end_lr_frac", "clip")))
    return programs.cached(("tune-update", static, hyper), lambda: _build_update(static, train))


def _build_update(static: _Static, train: Mapping[str, Any]):
    import optax

    opt, _ = make_optimizer(train)
    loss = objective_fn(static)

    def update(z, opt_state, base, inst, weights, norms, duals):
        (value, terms), grads = jax.value_and_grad(loss, has_aux=True)(
            z, base, inst, weights, norms, duals)
        gnorm = _global_norm(grads)
        ok = jnp.isfinite(value) & jnp.isfinite(gnorm)
        safe = jax.tree.map(lambda g: jnp.where(ok, g, 0.0), grads)
        upd, new_opt = opt.update(safe, opt_state, z)
        new_z = optax.apply_updates(z, upd)
        new_z = jax.tree.map(lambda a, b: jnp.where(ok, a, b), new_z, z)
        new_opt = jax.tree.map(lambda a, b: jnp.where(ok, a, b), new_opt, opt_state)
        return new_z, new_opt, value, terms, gnorm, ok

    return jax.jit(update), opt


def compiled_terms(static: _Static):
    """jit(batch terms at params): forward only (the normalisers at the initial gains)."""
    return programs.cached(("tune-terms", static), lambda: jax.jit(
        lambda params, inst: batch_terms(static.setup, params, inst, static.chatter_eps, 0)))
