"""The acceleration-feedback loop of eq. 52 closed within the step (``sensor.accel = exact``).

In continuous time the accelerometer reads the acceleration that the current torque produces,
so u_afc = −Ĥ_w Q (F(ẍ_meas) − F(ẍ_s)) and the plant's ẍ form an algebraic loop
(H_w + Ĥ_w Q) ẍ = …, which is well posed. A discrete controller that reads last step's ẍ
instead (``delayed``) turns it into the recursion ẍ_k ≈ … − H_w⁻¹Ĥ_w Q ẍ_{k−1}, stable only for
Q·ρ(H_w⁻¹Ĥ_w) < 1 (see :func:`spectral_radius`).

Everything on the path from u to the reading is affine in this step's u: the joint torque
(Jᵀu plus a u-independent posture torque), the actuator (feedthrough g), the plant (q̈ linear in
τ, with the friction's implicit matrix), the accelerometer's lag (feedthrough α) and a linear
filter F (feedthrough c: 1 without filter, the biquad's b0 with the low-pass). So with ẍ₁ the
acceleration the command would produce if this step's reading were its u-independent part only,
the correction δ to u solves one n×n system

    (I + c α g Ĥ_w Q B) δ = −c α Ĥ_w Q ẍ₁,      B = J (H + ΔtD)⁻¹ Jᵀ,

exactly (torque saturation, applied after, is the one non-linearity it ignores): the reading
moves by c α per unit ẍ on the right, while ẍ moves by g B per unit δ only on the left. With a
torque latency of a step or more (g = 0) this step's ẍ comes from an earlier command and does
not depend on δ, so the reading is known before u is, and δ = −c α Ĥ_w Q ẍ₁ is the exact
feedback, not a loop — the combination is solved, not refused. The PSMF's slew limit is not
affine, so ``exact`` with a PSMF filter is refused at configuration time.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vacjax.control import filters
from vacjax.plant import linalg
from vacjax.plant.linalg import matmul as mm


def filter_feedthrough(kind: str, f_c: jax.Array, dt: float) -> jax.Array:
    """∂y_k/∂u_k of the linear filter chains: 1 (``none``) or the low-pass's b0."""
    if kind == "none":
        return jnp.ones(())
    if kind == "lowpass":
        return filters.lowpass2_coefficients(f_c, dt)[0]
    raise ValueError(f"controller.filter = {kind!r}: not affine, no closed-form loop")


def task_compliance(H_eff: jax.Array, J: jax.Array) -> jax.Array:
    """B = J H_eff⁻¹ Jᵀ (n, n): ẍ per unit task force through the true plant."""
    return mm(J, linalg.spd_solve(H_eff, J.T))


def loop_correction(H_w_hat: jax.Array, Q: jax.Array, B: jax.Array, reading_gain: jax.Array,
                    plant_gain: jax.Array, xdd_1: jax.Array) -> jax.Array:
    """δ (n,) N, N·m of (I + c α g Ĥ_w Q B) δ = −c α Ĥ_w Q ẍ₁: ``reading_gain`` = c α (the
    filtered reading per unit ẍ), ``plant_gain`` = g (the applied torque per unit command)."""
    HQ = H_w_hat * Q[None, :]
    n = B.shape[0]
    A = jnp.eye(n, dtype=B.dtype) + (reading_gain * plant_gain) * mm(HQ, B)
    return linalg.solve(A, -reading_gain * mm(HQ, xdd_1))


def spectral_radius(M: jax.Array, squarings: int = 10) -> jax.Array:
    """ρ(M) of a small square matrix by Gelfand's formula ρ = lim ‖M^k‖^{1/k}, k = 2^squarings,
    each square renormalised (in log space) so nothing overflows. Matmuls only: cheap under
    vmap and on any backend (``jnp.linalg.eigvals`` is CPU-only and a LAPACK call per matrix).
    It overestimates by at most (κ√n)^{1/k} (κ the eigenvector condition number): < 0.3 % for
    κ = 10, n = 6 at k = 1024. The squarings are a rolled loop: unrolled, the 7-DoF step's ten
    6×6 products added ~2.5 s to its 29 s compile and ran no faster."""

    def square(_, carry):
        A, log_scale = carry
        s = jnp.sqrt(jnp.sum(A * A)) + 1e-30
        A = A / s
        return mm(A, A), 2.0 * (log_scale + jnp.log(s))

    A, log_scale = jax.lax.fori_loop(0, squarings, square, (M, jnp.zeros((), M.dtype)))
    k = 2.0**squarings
    return jnp.exp((log_scale + jnp.log(jnp.sqrt(jnp.sum(A * A)) + 1e-30)) / k)
