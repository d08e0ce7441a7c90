"""The compiled small dense helpers equal numpy's operations."""

import numpy as np
import pytest

from onlinecal.numerics import small_matrices as sm


@pytest.mark.parametrize("m", [3, 4, 6])
def test_helpers_equal_numpy(rng, m):
    A, B = rng.standard_normal((m, m + 1)), rng.standard_normal((m + 1, 2))
    v, w = rng.standard_normal(m + 1), rng.standard_normal(m)
    assert np.allclose(sm.mm(A, B), A @ B, rtol=1e-14, atol=1e-14)
    assert np.allclose(sm.mv(A, v), A @ v, rtol=1e-14, atol=1e-14)
    Z = A * (rng.uniform(size=A.shape) < 0.5)      # a product that skips A's zeros
    assert np.allclose(sm.mm_sparse(Z, B), Z @ B, rtol=1e-14, atol=1e-14)
    assert np.array_equal(sm.outer(w, v), np.outer(w, v))
    assert np.array_equal(sm.matrix((2, 3), (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)),
                          np.arange(1.0, 7.0).reshape(2, 3))
    G = rng.standard_normal((m, m))
    S = G @ G.T + 0.1 * np.eye(m)
    assert np.allclose(sm.spd_inverse(S), np.linalg.inv(S), rtol=1e-10,
                       atol=1e-12 * np.abs(np.linalg.inv(S)).max())
    M = rng.standard_normal((3, 3))
    assert sm.det3(M) == pytest.approx(np.linalg.det(M), rel=1e-12)
    assert np.allclose(sm.inv3(M), np.linalg.inv(M), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("S", [np.diag([1.0, -1.0, 2.0]), np.full((3, 3), np.nan),
                               np.ones((3, 3))], ids=["indefinite", "nan", "singular"])
def test_spd_inverse_refuses_what_is_not_positive_definite(S):
    with pytest.raises(np.linalg.LinAlgError, match="not positive definite"):
        sm.spd_inverse(S)


def test_scaled_inverse_of_an_information_matrix_over_mixed_units(rng):
    """Columns scaled from 1e-4 to 1e4 (angles against lever arms, a
    condition number near 1e16): the inverse is one in every unit, ``D
    A^-1 D  D^-1 A D^-1 = I`` with ``D = diag(A)^1/2`` to 1e-10, and
    symmetric; a matrix that is not positive definite raises."""
    from onlinecal.numerics.spd import scaled_inverse
    J = rng.normal(size=(60, 6)) * np.logspace(-4, 4, 6)
    A = J.T @ J
    inv = scaled_inverse(A)
    s = np.sqrt(np.diag(A))
    np.testing.assert_allclose((inv * np.outer(s, s)) @ (A / np.outer(s, s)), np.eye(6),
                               atol=1e-10)
    np.testing.assert_array_equal(inv, inv.T)
    with pytest.raises(np.linalg.LinAlgError):
        scaled_inverse(np.diag([1.0, -1.0]))
    with pytest.raises(np.linalg.LinAlgError):
        scaled_inverse(np.array([[1.0, 2.0], [2.0, 1.0]]))
