"""Unrolled linear algebra for the small (n ≤ 7) systems of the control step.

Why: under ``vmap`` on XLA:CPU, ``jnp.linalg.solve``/``cho_factor``/``det``/``inv`` on a batch of
3×3 or 7×7 matrices lower to one LAPACK call per matrix, ~0.5 µs each — more than the rest of
the step. Written as scalar expressions over the (static) matrix entries, the same Cholesky is a
chain of elementwise ops that XLA fuses into one loop over the batch: ~300× faster in a
microbenchmark (4096 × 3×3: 600 ns → 2 ns per solve), exact to rounding, and differentiable.

All functions take matrices with the two matrix axes last (``(..., n, n)``) and are pure.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vacjax.plant.chain import barrier


def cholesky_factor(A: jax.Array) -> list[list[jax.Array | None]]:
    """Lower Cholesky factor of SPD ``A`` as a nested list of (...)-shaped entries."""
    n = A.shape[-1]
    L: list[list[jax.Array | None]] = [[None] * n for _ in range(n)]
    for j in range(n):
        s = A[..., j, j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        L[j][j] = jnp.sqrt(jnp.maximum(s, 1e-30))  # PSD-safe pivot (finite gradients)
        inv = 1.0 / L[j][j]
        for i in range(j + 1, n):
            t = A[..., i, j]
            for k in range(j):
                t = t - L[i][k] * L[j][k]
            L[i][j] = t * inv
    # One materialised factor for every solve that uses it (see vacjax.plant.chain.barrier): fused
    # into a multi-column solve, the factor would be re-evaluated for every column.
    return barrier(L)


def _solve_factored(L, b: list[jax.Array]) -> list[jax.Array]:
    n = len(L)
    y: list[jax.Array] = []
    for i in range(n):
        t = b[i]
        for k in range(i):
            t = t - L[i][k] * y[k]
        y.append(t / L[i][i])
    x: list[jax.Array | None] = [None] * n
    for i in reversed(range(n)):
        t = y[i]
        for k in range(i + 1, n):
            t = t - L[k][i] * x[k]
        x[i] = t / L[i][i]
    return x  # type: ignore[return-value]


def spd_solve(A: jax.Array, B: jax.Array) -> jax.Array:
    """A⁻¹ B for SPD A (..., n, n) and B (..., n) or (..., n, m)."""
    return factored_solve(cholesky_factor(A), B)


def factored_solve(L, B: jax.Array) -> jax.Array:
    """A⁻¹ B from A's :func:`cholesky_factor` ``L`` (B (..., n) or (..., n, m), the leading axes
    A's): one factorisation for several right-hand sides."""
    n = len(L)
    if B.ndim == jnp.ndim(L[0][0]) + 1:
        return jnp.stack(_solve_factored(L, [B[..., i] for i in range(n)]), axis=-1)
    cols = []
    for c in range(B.shape[-1]):
        cols.append(jnp.stack(_solve_factored(L, [B[..., i, c] for i in range(n)]), axis=-1))
    return jnp.stack(cols, axis=-1)


def spd_inverse(A: jax.Array) -> jax.Array:
    """A⁻¹ for SPD A, exactly symmetric: column c from L y = e_c, Lᵀ x = y, where y_i = 0 for
    i < c and the entries x_i, i ≥ c (the lower triangle) need only x_k, k > i — a third of
    the work of solving for the identity's columns and symmetrising."""
    L = cholesky_factor(A)
    n = A.shape[-1]
    X: list[list[jax.Array | None]] = [[None] * n for _ in range(n)]
    for c in range(n):
        y = {c: 1.0 / L[c][c]}
        for i in range(c + 1, n):
            t = -L[i][c] * y[c]
            for k in range(c + 1, i):
                t = t - L[i][k] * y[k]
            y[i] = t / L[i][i]
        x: dict[int, jax.Array] = {}
        for i in reversed(range(c, n)):
            t = y[i]
            for k in range(i + 1, n):
                t = t - L[k][i] * x[k]
            x[i] = t / L[i][i]
        for i in range(c, n):
            X[i][c] = X[c][i] = x[i]
    return jnp.stack([jnp.stack(row, axis=-1) for row in X], axis=-2)


def spd_det(A: jax.Array) -> jax.Array:
    """det A = Π L_ii² for SPD A (0 stays finite: sqrt of a tiny pivot, squared back)."""
    L = cholesky_factor(A)
    d = L[0][0] ** 2
    for i in range(1, A.shape[-1]):
        d = d * L[i][i] ** 2
    return d


def solve(A: jax.Array, b: jax.Array) -> jax.Array:
    """A⁻¹ b for a general (non-symmetric) square A (..., n, n) and b (..., n): Gaussian
    elimination with partial pivoting (LAPACK's getrf/getrs algorithm), unrolled. The pivot
    search is a chain of compare-and-swap selects, so a row exchange costs element-wise
    operations, not a gather; the solution does not depend on the order of the other rows."""
    n = A.shape[-1]
    a = [[A[..., i, j] for j in range(n)] + [b[..., i]] for i in range(n)]
    for k in range(n - 1):  # the last row has nothing below it to eliminate
        for i in range(k + 1, n):  # row k ends holding the largest |a_ik|, i ≥ k
            swap = jnp.abs(a[i][k]) > jnp.abs(a[k][k])
            for j in range(k, n + 1):
                a[k][j], a[i][j] = (jnp.where(swap, a[i][j], a[k][j]),
                                    jnp.where(swap, a[k][j], a[i][j]))
        inv = 1.0 / a[k][k]
        for i in range(k + 1, n):
            l_ik = a[i][k] * inv
            for j in range(k + 1, n + 1):
                a[i][j] = a[i][j] - l_ik * a[k][j]
    x: list[jax.Array | None] = [None] * n
    for i in reversed(range(n)):
        t = a[i][n]
        for j in range(i + 1, n):
            t = t - a[i][j] * x[j]
        x[i] = t / a[i][i]
    return jnp.stack(x, axis=-1)


def matmul(A: jax.Array, B: jax.Array) -> jax.Array:
    """A @ B for small static shapes, unrolled (fuses with neighbouring elementwise ops).

    Each entry is sliced out once and reused by every product that reads it: the 7-DoF step
    holds dozens of these products, and slicing per use tripled their share of the traced
    program (and of the compile time)."""
    m, n = A.shape[-2], A.shape[-1]
    a = [[A[..., i, k] for k in range(n)] for i in range(m)]
    if B.ndim == A.ndim - 1:  # matrix-vector
        b = [B[..., k] for k in range(n)]
        rows = []
        for i in range(m):
            t = a[i][0] * b[0]
            for k in range(1, n):
                t = t + a[i][k] * b[k]
            rows.append(t)
        return jnp.stack(rows, axis=-1)
    p = B.shape[-1]
    b = [[B[..., k, j] for j in range(p)] for k in range(n)]
    out = []
    for i in range(m):
        row = []
        for j in range(p):
            t = a[i][0] * b[0][j]
            for k in range(1, n):
                t = t + a[i][k] * b[k][j]
            row.append(t)
        out.append(jnp.stack(row, axis=-1))
    return jnp.stack(out, axis=-2)
