"""The unrolled small-matrix linear algebra (vacjax.plant.linalg) against NumPy in float64."""

import jax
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
