"""Human interaction-force profiles as data, evaluated in the loop.

A force profile is a :class:`ForceProfile` — a pytree of fixed-shape arrays — so that a batch
of simulated instances can each carry its own profile (``jax.vmap`` over the leading axis of
every leaf) and one :func:`evaluate` serves all of them, under ``jit``, ``vmap`` and ``grad``.

The profile is

    f_h(t) = PL(knot_t, knot_f)(t) + sin_amp * sin(2π sin_freq t + sin_phase)

where ``PL`` is piecewise-linear interpolation of the knots, held constant before the first
and after the last knot. Every profile has exactly :data:`N_KNOTS` knots; shorter knot lists
are padded by repeating the last knot (zero-length segments are handled exactly, so a repeated
time also expresses an ideal step: the value is right-continuous at the step).

Sign and units follow the task axes: N on translational axes, N·m on rotational ones.

The named, random and perturbed profiles and the force files that make these arrays are
:mod:`vacjax.setup.profiles` (host side, validated with the configuration).
"""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["N_KNOTS", "ForceProfile", "evaluate", "human_wrench", "pack", "stack_profiles"]

N_KNOTS = 16
"""Fixed knot count of every profile (shorter knot lists are padded with the last knot)."""


class ForceProfile(NamedTuple):
    """Human force profile on ``n`` task axes (a pytree; batch it by stacking the leaves)."""

    knot_t: jax.Array  # (N_KNOTS,) s, non-decreasing
    knot_f: jax.Array  # (N_KNOTS, n) force per task axis at each knot
    sin_amp: jax.Array  # (n,) additive sinusoid amplitude
    sin_freq: jax.Array  # (n,) Hz
    sin_phase: jax.Array  # (n,) rad
    # Recorded force data (force.profile = "file"): the force at t = i·table_dt is table[i],
    # held beyond the end. None for the built-in profiles (no leaves, no cost).
    table: Any = None  # (T, n) per task axis
    table_dt: Any = None  # () s, the sample period of the table (the simulation's step)

    @property
    def n_axes(self) -> int:
        return self.knot_f.shape[-1]


# ----------------------------------------------------------------------------------------------
# Evaluation
# ----------------------------------------------------------------------------------------------


def evaluate(profile: ForceProfile, t) -> jax.Array:
    """Force ``(n,)`` at time ``t`` (scalar, may be traced).

    Piecewise-linear interpolation of the knots (constant beyond the ends; right-continuous at
    repeated knot times) plus ``sin_amp * sin(2π sin_freq t + sin_phase)``. Differentiable in
    ``t`` and in every leaf of ``profile``; zero-length segments never divide by zero, so
    gradients stay finite. For a batch, ``jax.vmap(evaluate)(profiles, ts)`` or
    ``jax.vmap(evaluate, (0, None))(profiles, t)``.
    """
    knot_t = jnp.asarray(profile.knot_t)
    knot_f = jnp.asarray(profile.knot_f)
    t = jnp.asarray(t, dtype=knot_t.dtype)
    # Sum of segment ramps: f(t) = f₀ + Σᵢ (fᵢ − fᵢ₋₁)·clip((t − tᵢ₋₁)/(tᵢ − tᵢ₋₁), 0, 1). For
    # non-decreasing knots this is the interpolant; a zero-length segment is a step taken at
    # t ≥ tᵢ (right-continuous). No search and no gather: under vmap on XLA:CPU a searchsorted
    # compiles to a while loop and the indexed reads to gathers, both slow in the step.
    t0, t1 = knot_t[:-1], knot_t[1:]
    dt = t1 - t0
    zero_len = dt <= 0
    ramp = jnp.clip((t - t0) / jnp.where(zero_len, 1.0, dt), 0.0, 1.0)
    w = jnp.where(zero_len, (t >= t1).astype(ramp.dtype), ramp)  # (N_KNOTS − 1,)
    pl = knot_f[0] + jnp.sum(w[:, None] * (knot_f[1:] - knot_f[:-1]), axis=0)
    sin = profile.sin_amp * jnp.sin(2.0 * jnp.pi * profile.sin_freq * t + profile.sin_phase)
    if profile.table is not None:
        # Sampled at the step: t = k·Δt reads row k (one dynamic slice, no search, no
        # interpolation: the resampling was done once, host-side, by file_profile).
        last = profile.table.shape[-2] - 1
        i = jnp.clip(jnp.round(t / profile.table_dt), 0, last).astype(jnp.int32)
        pl = pl + jax.lax.dynamic_index_in_dim(profile.table, i, axis=-2, keepdims=False)
    return pl + sin


def stack_profiles(profiles: Sequence[ForceProfile]) -> ForceProfile:
    """Stack profiles (same ``n``) into one batched profile with a leading batch axis."""
    profiles = list(profiles)
    if not profiles:
        raise ValueError("stack_profiles: need at least one profile")
    n = {p.knot_f.shape[-1] for p in profiles}
    if len(n) != 1:
        raise ValueError(f"stack_profiles: profiles have different axis counts {sorted(n)}")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *profiles)


# ----------------------------------------------------------------------------------------------
# Named profiles (host side)
# ----------------------------------------------------------------------------------------------


def pack(
    times: Sequence[float],
    values: Sequence[float],
    n_axes: int,
    axis: int,
    *,
    sin_amp: float = 0.0,
    sin_freq: float = 0.0,
    sin_phase: float = 0.0,
) -> ForceProfile:
    """Knots on one axis (others zero) → padded ForceProfile with jnp leaves."""
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    assert times.shape == values.shape and 1 <= times.size <= N_KNOTS
    pad = N_KNOTS - times.size
    times = np.concatenate([times, np.full(pad, times[-1])])
    values = np.concatenate([values, np.full(pad, values[-1])])
    knot_f = np.zeros((N_KNOTS, n_axes))
    knot_f[:, axis] = values
    amp = np.zeros(n_axes)
    freq = np.zeros(n_axes)
    phase = np.zeros(n_axes)
    amp[axis], freq[axis], phase[axis] = sin_amp, sin_freq, sin_phase
    f = lambda x: jnp.asarray(x, dtype=float)  # default float dtype (float32 unless x64)
    return ForceProfile(f(times), f(knot_f), f(amp), f(freq), f(phase))


def human_wrench(inst, t: jax.Array, dtype) -> jax.Array:
    """The human's wrench on the handle at time ``t`` (n,) N, N·m: the instance's profile
    times its force scale."""
    return inst.force_scale * evaluate(inst.profile, t).astype(dtype)
