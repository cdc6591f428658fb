"""Super-twisting sliding mode (Levant 1993) on the surfaces of SPEC §4.

With u = Ĥ_w (a_ref + w) + Ŝ_w + Ĝ_w − f_h the sliding variable obeys σ̇ = w + ρ per axis, ρ
the acceleration the model error leaves (ρ = (H_w⁻¹Ĥ_w − I)(a_ref + w) + H_w⁻¹(ΔS_w + ΔG_w + Δf)).
The super-twisting term

    w = −k₁ |σ|^{1/2} sign(σ) + v,     v̇ = −k₂ sign(σ)

drives σ and σ̇ to 0 in finite time for any ρ with |ρ̇| ≤ L when k₂ > L and k₁ is large enough
(Moreno & Osorio 2012, IEEE TAC 57(4), by a strict quadratic-like Lyapunov function, with ρ
entering the v channel; Levant 1998 recommends k₁ = 1.5 √L, k₂ = 1.1 L, the defaults here). w is continuous in time: the discontinuity sits
in v̇, which is how super-twisting avoids chattering without a boundary layer.

Units: σ in m/s (rad/s), w and v in m/s² (rad/s²), L in m/s³, k₁ in (m/s)^{1/2}/s, k₂ in m/s³.

Discretisation: explicit (forward) Euler at the control rate, sign(σ_k) held over the step:
w_k = −k₁ |σ_k|^{1/2} sign(σ_k) + v_k, v_{k+1} = v_k − Δt k₂ sign(σ_k). In sliding, this keeps
|σ| = O(Δt²) and |σ̇| = O(Δt) (Levant 2007, "Principles of 2-sliding mode design", Thm. 3).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from vacjax.plant import dynamics as plant_lib
from vacjax.plant.linalg import matmul as mm


def gains(L: jax.Array, k1_factor: jax.Array, k2_factor: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(k₁, k₂) = (k1_factor √L, k2_factor L) from the bound L ≥ |ρ̇| (m/s³)."""
    return k1_factor * jnp.sqrt(L), k2_factor * L


def adaptive_bound(L0: jax.Array, K0: jax.Array, lam: jax.Array, H_w_hat: jax.Array) -> jax.Array:
    """L(t) = L₀ + λ K⁰(t) / ĥ_ii: the reachability gain K⁰ of eq. 31 (N) bounds the perturbing
    force, ĥ_ii (diagonal of Ĥ_w) turns it into an acceleration and λ (its number as the
    variable layer's bandwidth, 1/s: ``controller.lam``) is the rate it is allowed to change at. A heuristic of the reachability kind — no
    proof under the time-varying admittance is claimed (the paper sets super-twisting aside for
    the want of one)."""
    return L0 + lam * K0 / jnp.diagonal(H_w_hat)


def twist(sigma: jax.Array, v: jax.Array, k1: jax.Array, k2: jax.Array,
          dt: float) -> tuple[jax.Array, jax.Array]:
    """One explicit-Euler step: (w_k, v_{k+1}) per axis (module docstring). The square root is
    where-guarded so gradients through σ = 0 are finite (d√|σ|/dσ is unbounded there)."""
    s = jnp.sign(sigma)
    zero = sigma == 0
    root = jnp.where(zero, 0.0, jnp.sqrt(jnp.where(zero, 1.0, jnp.abs(sigma))))
    w = -k1 * root * s + v
    return w, v - dt * k2 * s


class Twist(NamedTuple):
    """u (n,) N, N·m; the next integral state v (n,) m/s²; the bound L in use (n,) m/s³."""

    u: jax.Array
    v_next: jax.Array
    L: jax.Array


def control_force(
    setup, params, td_hat: plant_lib.TaskDynamics, *, sigma: jax.Array, a_ref: jax.Array,
    f_meas: jax.Array, K0: jax.Array, v: jax.Array, dt: float,
) -> Twist:
    """u = Ĥ_w (a_ref + w) + Ŝ_w + Ĝ_w − f_h with the super-twisting w (replaces −K s(σ) of eq. 30)."""
    L = params.st_L
    if setup.st_adaptive:
        L = adaptive_bound(L, K0, params.lam, td_hat.H_w)
    k1, k2 = gains(L, params.st_k1, params.st_k2)
    w, v_next = twist(sigma, v, k1, k2, dt)
    return Twist(mm(td_hat.H_w, a_ref + w) + td_hat.SG_w - f_meas, v_next, L)
