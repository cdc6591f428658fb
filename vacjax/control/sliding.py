"""Sliding surfaces, sliding gains and switching laws (SPEC §4–5; paper Section 3).

The choice of surface, gain law, bound and switching law is static (a Python string fixed at
trace time) or traced per row (:mod:`vacjax.control.options`); the numbers they use are traced
and differentiable.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from vacjax.control import options
from vacjax.control.admittance import Reference
from vacjax.plant.linalg import matmul as mm


class Surface(NamedTuple):
    """σ: (n,) sliding variable; a_ref: (n,) reference acceleration the equivalent control
    imposes (ẍ_s for the proposed surface); xdd_s: ẍ_s of eq. 25/A7 (the equivalent acceleration,
    defined for every surface because the reachability bound and AFC use it)."""

    sigma: jax.Array
    a_ref: jax.Array
    xdd_s: jax.Array


def equivalent_acceleration(
    x: jax.Array, xdot: jax.Array, f_h: jax.Array, M: jax.Array, D: jax.Array, K: jax.Array,
    ref: Reference,
) -> jax.Array:
    """ẍ_s = ẍ_r − M_d⁻¹D_d(ẋ − ẋ_r) − M_d⁻¹K_d(x − x_r) + M_d⁻¹ f_h on the **actual** state
    (eq. 25, A7)."""
    return ref.xddot + (f_h - D * (xdot - ref.xdot) - K * (x - ref.x)) / M


def surface(
    kind: str,
    *,
    x: jax.Array,
    xdot: jax.Array,
    x_c: jax.Array,
    xdot_c: jax.Array,
    xddot_c: jax.Array,
    xdot_s: jax.Array,
    xdd_s: jax.Array,
    Lambda: jax.Array,
) -> Surface:
    """The three surfaces of SPEC §4.

    * ``conventional`` (eq. 9): σ = (ẋ − ẋ_c) + Λ(x − x_c); a_ref = ẍ_c − Λ(ẋ − ẋ_c).
    * ``velocity`` (eq. 11): σ = ẋ − ẋ_c; a_ref = ẍ_c.
    * ``proposed`` (eq. 26): σ = ẋ − ẋ_s, ẋ_s = ∫ẍ_s dt; a_ref = ẍ_s.
    """
    if kind == "conventional":
        return Surface((xdot - xdot_c) + Lambda * (x - x_c), xddot_c - Lambda * (xdot - xdot_c), xdd_s)
    if kind == "velocity":
        return Surface(xdot - xdot_c, xddot_c, xdd_s)
    if kind == "proposed":
        return Surface(xdot - xdot_s, xdd_s, xdd_s)
    raise ValueError(f"controller.surface = {kind!r}: expected conventional|velocity|proposed")


def xdd_s_bound(
    kind: str,
    *,
    xdd_s: jax.Array,
    xdot: jax.Array,
    x: jax.Array,
    f_h: jax.Array,
    ref: Reference,
    D_max: jax.Array,
    K_max: jax.Array,
    M_min: jax.Array,
) -> jax.Array:
    """Per-axis bound b_i ≥ |ẍ_s,i| used by the reachability gain (eq. 31–32).

    Per-axis reading (every gain is a vector, SPEC §2): with diagonal M, D, K the i-th component
    of eq. A7 is bounded term by term.

    * ``measured``: |ẍ_s,i| itself.
    * ``paper`` (eq. 32 as printed): D_max/M_min |ẋ − ẋ_r| + K_max/M_min |x − x_r| — it drops the
      f_h and ẍ_r terms because eq. 44 flips an inequality, so it is *not* a bound in general.
    * ``corrected`` (triangle inequality): |ẍ_r| + D_max/M_min |ẋ − ẋ_r| + K_max/M_min |x − x_r|
      + |f_h|/M_min.
    """
    if kind == "measured":
        return jnp.abs(xdd_s)
    paper = D_max / M_min * jnp.abs(xdot - ref.xdot) + K_max / M_min * jnp.abs(x - ref.x)
    if kind == "paper":
        return paper
    if kind == "corrected":
        return jnp.abs(ref.xddot) + paper + jnp.abs(f_h) / M_min
    raise ValueError(f"controller.bound = {kind!r}: expected measured|paper|corrected")


def reachability_gain(
    bound: jax.Array, delta_H: jax.Array, delta_S: jax.Array, delta_G: jax.Array,
    delta: jax.Array, eta: jax.Array,
) -> jax.Array:
    """K⁰ = δ_H b + δ_S + δ_G + δ + η per axis (eq. 31, b the bound on |ẍ_s|)."""
    return delta_H * bound + delta_S + delta_G + delta + eta


def surface_integral(
    antiwindup: str, *, xdot_s: jax.Array, xdd_s: jax.Array, sigma: jax.Array, phi: jax.Array,
    dt: float, T_t: jax.Array | None = None,
) -> jax.Array:
    """ẋ_s after the step (n,): the proposed surface's integral ẋ_s = ∫ẍ_s dt (eq. 26), with
    anti-windup while σ = ẋ − ẋ_s is outside its layer (|σ_i| > φ_i, the switching term
    saturated) — at a wall ẋ stays 0 while ẍ_s ≈ f_h/M_d, so the plain integral grows without
    bound (Åström & Hägglund, *Advanced PID Control*, 2006, §3.5; Åström & Murray, *Feedback
    Systems*, §10.4):

    * ``none``: ẋ_s + Δt ẍ_s;
    * ``conditional`` (conditional integration): hold ẋ_s,i where σ_i is outside the layer and
      the increment would push it further out (σ_i ẍ_s,i < 0);
    * ``back-calculation``: ẋ_s + Δt (ẍ_s + e/T_t), e = σ − φ sat(σ/φ) the excess beyond the
      layer, so ẋ_s tracks the layer's edge with time constant T_t (at a wall |σ_i| settles at
      φ_i + T_t |ẍ_s,i|)."""
    if antiwindup == "none":
        return xdot_s + dt * xdd_s
    if antiwindup == "conditional":
        winding = (jnp.abs(sigma) > phi) & (sigma * xdd_s < 0)
        return jnp.where(winding, xdot_s, xdot_s + dt * xdd_s)
    if antiwindup == "back-calculation":
        excess = sigma - phi * saturation(sigma / phi)
        return xdot_s + dt * (xdd_s + excess / T_t)
    raise ValueError(f"controller.antiwindup = {antiwindup!r}: expected "
                     f"none|conditional|back-calculation")


def saturation(z: jax.Array) -> jax.Array:
    """sat(z) of eq. 47."""
    return jnp.clip(z, -1.0, 1.0)


def switching(kind: str, sigma: jax.Array, phi: jax.Array) -> jax.Array:
    """s(σ): ``sign``; ``saturation`` and ``variable`` both sat(σ/φ) (eq. 47), with φ constant or
    the variable layer's φ(t)."""
    if kind == "sign":
        return jnp.sign(sigma)
    if kind in ("saturation", "variable"):
        return saturation(sigma / phi)
    raise ValueError(f"controller.switching = {kind!r}: expected sign|saturation|variable")


def boundary_layer_init(K0: jax.Array, lam: jax.Array) -> jax.Array:
    """φ(0) = K⁰(0)/λ (eq. 48's initial condition, Slotine & Li §7.2)."""
    return K0 / lam


def boundary_layer_step(phi: jax.Array, K0: jax.Array, lam: jax.Array, dt: float) -> jax.Array:
    """One step of φ̇ + λφ = K⁰ (eq. 48), discretised exactly for K⁰ held over the step
    (zero-order hold): φ⁺ = e^{−λΔt} φ + (1 − e^{−λΔt}) K⁰/λ. Stable for any λΔt, and K = λφ
    (eq. 50) is the first-order low-pass of K⁰ at λ (eq. 51). λ's unit is that of K/φ (N·s/m,
    N·m·s/rad); eq. 48 as printed equates φ̇ with a force, so its number is also the bandwidth
    in 1/s (per unit mass)."""
    a = jnp.exp(-lam * dt)
    return a * phi + (1.0 - a) * K0 / lam


def reachability_gain_rows(
    bound: jax.Array, delta_H_rows: jax.Array, delta_S: jax.Array, delta_G: jax.Array,
    delta: jax.Array, eta: jax.Array,
) -> jax.Array:
    """K⁰_i = Σ_j δ_H,ij b_j + δ_S,i + δ_G,i + δ_i + η_i: eq. 31 for each row of the coupled
    task dynamics. Row i of the mismatch is (ΔH_w ẍ_s + ΔS_w + ΔG_w)_i, and by the triangle
    inequality |Σ_j ΔH_w,ij ẍ_s,j| ≤ Σ_j |ΔH_w,ij| |ẍ_s,j| ≤ Σ_j δ_H,ij b_j, so every row —
    the rotational one included — meets the η-reaching condition whenever |ΔH_w,ij| ≤ δ_H,ij
    and the bias error is inside δ_S + δ_G + δ. The per-axis form drops the j ≠ i terms."""
    return mm(delta_H_rows, bound) + delta_S + delta_G + delta + eta


def friction_bound_rows(T: jax.Array, bound: jax.Array) -> jax.Array:
    """δ_F,i = Σ_j |T_ij| F_j (n,): a bound on row i of the task-space force T τ_f of a joint
    friction with |τ_f,j| ≤ F_j (triangle inequality); T maps joint torques to the task
    (:func:`vacjax.plant.dynamics.torque_to_task`, on the controller's model)."""
    return mm(jnp.abs(T), bound)


def sliding_gain(
    gain: str, bound: str, mode: str, params, *, xdd_s: jax.Array, xdot: jax.Array,
    x: jax.Array, f_h: jax.Array, ref: Reference, coupling: str = "axis",
    friction: jax.Array | None = None,
) -> jax.Array:
    """K⁰ per axis: the constant ``controller.K`` or the reachability gain of eq. 31 on the
    chosen bound of |ẍ_s| (eq. 32), with the admittance's extreme D and K (eq. A7); per axis
    (``coupling = axis``) or per row with the cross terms (``rows``). ``friction``: the bound
    δ_F (n,) of the joint friction the controller is told (:func:`friction_bound_rows`), a
    disturbance of the task dynamics like δ, added to K⁰; None: unknown, left out."""
    if gain == "constant":
        return params.K
    D_max = jnp.maximum(params.f_n / params.xdot_min, params.bound_f_max / params.xdot_max)
    K_max = params.K_c + params.gamma * params.bound_f_max
    K_max = K_max if mode == "following" else jnp.zeros_like(K_max)
    b = xdd_s_bound(
        bound, xdd_s=xdd_s, xdot=xdot, x=x, f_h=f_h, ref=ref, D_max=D_max, K_max=K_max,
        M_min=params.M,
    )
    s = params.delta_scale
    if coupling == "rows":
        K0 = reachability_gain_rows(
            b, s * params.delta_H_rows, s * params.delta_S, s * params.delta_G, s * params.delta,
            params.eta,
        )
    else:
        K0 = reachability_gain(
            b, s * params.delta_H, s * params.delta_S, s * params.delta_G, s * params.delta,
            params.eta,
        )
    return K0 if friction is None else K0 + friction


class Sliding(NamedTuple):
    """One step of the sliding-mode stage, each (n,): ẍ_s (eq. 25), the surface, the gain K⁰
    and the gain in use (λφ with the variable layer, eq. 50), the layer φ now and next, s(σ)."""

    xdd_s: jax.Array
    surface: Surface
    K0: jax.Array
    K_eff: jax.Array
    phi: jax.Array
    phi_next: jax.Array
    s_sigma: jax.Array


def slide(
    setup, params, adm, *, x: jax.Array, xdot: jax.Array, f_meas: jax.Array, x_c: jax.Array,
    xdot_c: jax.Array, xdot_s: jax.Array, phi_state: jax.Array, first: jax.Array, dt: float,
    friction: jax.Array | None = None,
) -> Sliding:
    """The sliding stage (SPEC §4–5): ẍ_s, σ of the chosen surface, K⁰ (with the told friction
    bound ``friction``, see :func:`sliding_gain`), the boundary layer (constant φ, or
    φ̇ + λφ = K⁰ started at K⁰(0)/λ) and the switching function."""
    xdd_s = equivalent_acceleration(x, xdot, f_meas, params.M, adm.D, adm.K_d, adm.ref)
    surf = options.choose(setup, params, "surface", lambda kind: surface(
        kind, x=x, xdot=xdot, x_c=x_c, xdot_c=xdot_c, xddot_c=adm.xdd_c,
        xdot_s=xdot_s, xdd_s=xdd_s, Lambda=params.Lambda,
    ))
    K0 = options.choose(setup, params, ("gain", "bound", "mode"), lambda g, b, m: sliding_gain(
        g, b, m, params, xdd_s=xdd_s, xdot=xdot, x=x, f_h=f_meas, ref=adm.ref,
        coupling=setup.bound_coupling, friction=friction,
    ))

    def layer(kind):
        if kind == "variable":
            phi = jnp.where(first, boundary_layer_init(K0, params.lam), phi_state)
            K_eff = params.lam * phi  # eq. 50
            phi_next = boundary_layer_step(phi, K0, params.lam, dt)
        else:
            phi = params.phi
            K_eff = K0
            phi_next = phi_state
        return phi, K_eff, phi_next, switching(kind, surf.sigma, phi)

    phi, K_eff, phi_next, s_sigma = options.choose(setup, params, "switching", layer)
    return Sliding(xdd_s=xdd_s, surface=surf, K0=K0, K_eff=K_eff, phi=phi, phi_next=phi_next,
                   s_sigma=s_sigma)
