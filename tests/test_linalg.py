"""The unrolled small-matrix linear algebra (vacjax.plant.linalg) against NumPy in float64."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vacjax.plant import linalg

TOL = 1e-12  # relative, float64: a few ulps of round-off through a 7×7 factorisation


def _spd(rng, n, batch=(4,)):
    M = rng.normal(size=batch + (n, n))
    return M @ np.swapaxes(M, -1, -2) + n * np.eye(n)


@pytest.mark.parametrize("n", [1, 2, 3, 6, 7])
def test_spd_solve_inverse_det_and_matmul_match_numpy(n):
    rng = np.random.default_rng(n)
    A = _spd(rng, n)
    b, B = rng.normal(size=(4, n)), rng.normal(size=(4, n, 3))
    C = rng.normal(size=(4, 3, n))
    with jax.enable_x64(True):
        x = np.asarray(linalg.spd_solve(A, b))
        X = np.asarray(linalg.spd_solve(A, B))
        inv = np.asarray(linalg.spd_inverse(A))
        det = np.asarray(linalg.spd_det(A))
        AB = np.asarray(linalg.matmul(A, B))
        Ab = np.asarray(linalg.matmul(A, b))
        CA = np.asarray(linalg.matmul(C, A))
    assert inv.dtype == np.float64
    scale = np.max(np.abs(np.linalg.inv(A)))
    np.testing.assert_allclose(x, np.linalg.solve(A, b[..., None])[..., 0], rtol=0,
                               atol=TOL * scale * np.max(np.abs(b)))
    np.testing.assert_allclose(X, np.linalg.solve(A, B), rtol=0, atol=TOL * scale * np.max(np.abs(B)))
    np.testing.assert_allclose(inv, np.linalg.inv(A), rtol=0, atol=TOL * scale)
    np.testing.assert_array_equal(inv, np.swapaxes(inv, -1, -2))  # exactly symmetric
    np.testing.assert_allclose(det, np.linalg.det(A), rtol=TOL * n)
    np.testing.assert_allclose(AB, A @ B, rtol=TOL)
    np.testing.assert_allclose(Ab, (A @ b[..., None])[..., 0], rtol=TOL)
    np.testing.assert_allclose(CA, C @ A, rtol=TOL)


@pytest.mark.parametrize("n", [1, 2, 3, 6, 7])
def test_general_solve_matches_numpy(n):
    rng = np.random.default_rng(100 + n)
    A = rng.normal(size=(64, n, n)) + 0.5 * np.eye(n)  # non-symmetric, mostly well conditioned
    b = rng.normal(size=(64, n))
    with jax.enable_x64(True):
        x = np.asarray(linalg.solve(A, b))
    ref = np.linalg.solve(A, b[..., None])[..., 0]
    # backward-stable elimination: error ≲ cond(A) · ε, per system
    cond = np.linalg.cond(A)[:, None]
    bound = TOL * cond * np.abs(ref).max(-1, keepdims=True)
    assert np.all(np.abs(x - ref) <= bound), np.max(np.abs(x - ref) / bound)


def test_general_solve_pivots_past_a_zero_leading_entry():
    # without a row exchange the first pivot is 0 (or tiny) and elimination fails or loses
    # every digit; partial pivoting solves these exactly to rounding
    P = np.array([[0.0, 2.0, 1.0], [1.0, 1.0, 0.0], [3.0, 0.0, 1.0]])
    T = np.array([[1e-20, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    b = np.array([1.0, 2.0, 3.0])
    with jax.enable_x64(True):
        for A in (P, T):
            np.testing.assert_allclose(np.asarray(linalg.solve(A, b)), np.linalg.solve(A, b),
                                       rtol=TOL)


def test_general_solve_float32_as_accurate_as_lapack():
    # the AFC loop's system in float32: I + (small positive) Ĥ_w Q B, as jnp.linalg.solve gives it
    rng = np.random.default_rng(7)
    A = (np.eye(3) + 0.5 * rng.normal(size=(4096, 3, 3))).astype(np.float32)
    b = rng.normal(size=(4096, 3)).astype(np.float32)
    ref = np.linalg.solve(A.astype(np.float64), b.astype(np.float64)[..., None])[..., 0]
    err = lambda x: np.abs(np.asarray(x, np.float64) - ref) / np.abs(ref).max(-1, keepdims=True)  # noqa: E731
    ours = err(jax.jit(linalg.solve)(A, b))
    lapack = err(jax.jit(jax.vmap(jnp.linalg.solve))(A, b))
    assert np.quantile(ours, 0.99) <= 2.0 * np.quantile(lapack, 0.99) + 1e-7
    assert ours.max() <= 2.0 * lapack.max() + 1e-7


def test_afc_loop_correction_compiles_to_no_library_call():
    # a LAPACK call per matrix under vmap costs more than the rest of the step on the CPU
    from vacjax.control import afc_loop

    f = jax.vmap(afc_loop.loop_correction)
    args = (jnp.ones((8, 3, 3)), jnp.ones((8, 3)), jnp.ones((8, 3, 3)), jnp.ones(8), jnp.ones(8),
            jnp.ones((8, 3)))
    text = jax.jit(f).lower(*args).compile().as_text()
    assert "custom_call_target" not in text
    assert "custom_call_target" in jax.jit(jax.vmap(jnp.linalg.solve)).lower(
        args[0], args[1]).compile().as_text(), "the check sees a LAPACK call where there is one"
