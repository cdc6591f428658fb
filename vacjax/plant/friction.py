"""Joint friction of the true plant, unknown to the controller.

τ_f = −b q̇ − F_c tanh(q̇ / v_s): viscous plus a smooth Coulomb term (regularisation velocity v_s,
``plant.friction_velocity``; tanh keeps the dynamics smooth and differentiable, and below v_s the
Coulomb force fades linearly, a stand-in for stiction). It only ever opposes the motion
(τ_f · q̇ ≤ 0 joint by joint).

Integrated linearly implicitly: the friction slope F_c/v_s (100 N·m·s/rad for 1 N·m at 0.01
rad/s) would make explicit Euler unstable on the light distal links, so the step solves
(H + Δt D) q̈ = τ − b(q, q̇) + τ_f(q̇) with D = −∂τ_f/∂q̇ ≥ 0, as MuJoCo does for joint damping
(``implicitfast``): stable for any slope, and no more work than the plain solve.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vacjax.plant import linalg


def friction_torque(qvel: jax.Array, viscous: jax.Array, coulomb: jax.Array,
                    v_s: jax.Array) -> jax.Array:
    """τ_f (nv,) N·m at joint velocities ``qvel`` (nv,) rad/s."""
    return -(viscous * qvel + coulomb * jnp.tanh(qvel / v_s))


def friction_damping(qvel: jax.Array, viscous: jax.Array, coulomb: jax.Array,
                     v_s: jax.Array) -> jax.Array:
    """D = −∂τ_f/∂q̇ (nv,) N·m·s/rad, ≥ 0 (diagonal)."""
    th = jnp.tanh(qvel / v_s)
    return viscous + coulomb / v_s * (1.0 - th * th)


def effective_mass_matrix(H: jax.Array, qvel: jax.Array, fd, dt: float) -> jax.Array:
    """H + Δt D (nv, nv): the matrix of the linearly implicit friction step."""
    D = friction_damping(qvel, fd.friction_viscous, fd.friction_coulomb, fd.friction_velocity)
    return H + dt * jnp.diag(D)


def implicit_dynamics(dyn, qvel: jax.Array, fd, dt: float):
    """The joint dynamics with friction folded in: H + Δt D and C q̇ + G − τ_f(q̇), so that any
    solve of H q̈ = τ − bias (the coupled hand/contact one included) takes the friction step."""
    tau_f = friction_torque(qvel, fd.friction_viscous, fd.friction_coulomb, fd.friction_velocity)
    return dyn._replace(H=effective_mass_matrix(dyn.H, qvel, fd, dt), bias=dyn.bias - tau_f)


def forward_dynamics(dyn, tau: jax.Array, qvel: jax.Array, fd, dt: float) -> jax.Array:
    """q̈ (nv,) of (H + Δt D) q̈ = τ − (C q̇ + G) + τ_f(q̇), τ the total applied joint torque."""
    tau_f = friction_torque(qvel, fd.friction_viscous, fd.friction_coulomb, fd.friction_velocity)
    return linalg.spd_solve(effective_mass_matrix(dyn.H, qvel, fd, dt), tau - dyn.bias + tau_f)
