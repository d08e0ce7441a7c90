"""The compiled EKF arithmetic (onlinecal.estimators.ekf_kernels) against the
textbook formulas written out in numpy, and its statuses."""

import numpy as np
import pytest
from scipy.stats import chi2

from onlinecal.estimators import ekf_kernels as kernels


def spd(rng, n):
    A = rng.standard_normal((n, n))
    return A @ A.T / n + 0.1 * np.eye(n)


@pytest.mark.parametrize("d,points", [(23, 4), (39, 8)])
def test_gated_update_is_the_joseph_form_update(rng, d, points):
    m = 4 * points
    P, H = spd(rng, d), rng.standard_normal((m, d))
    r2 = 0.5
    S = H @ P @ H.T + r2 * np.eye(m)
    y = np.linalg.cholesky(S) @ rng.standard_normal(m)      # a consistent innovation
    status, nis, dx, Pn = kernels.gated_update(P, H, y, r2, np.inf, np.inf)
    K = P @ H.T @ np.linalg.inv(S)
    IKH = np.eye(d) - K @ H
    assert status == kernels.OK
    assert np.isclose(nis, y @ np.linalg.solve(S, y), rtol=1e-10)
    assert np.allclose(dx, K @ y, rtol=1e-9, atol=1e-12)
    assert np.allclose(Pn, IKH @ P @ IKH.T + r2 * K @ K.T, rtol=1e-9, atol=1e-12)
    assert np.array_equal(Pn, Pn.T)


def test_gated_update_gates_points_and_frames(rng):
    d, points, r2 = 23, 4, 1.0
    m = 4 * points
    P, H = 1e-6 * np.eye(d), 1e-3 * rng.standard_normal((m, d))
    y = rng.standard_normal(m)                  # S ~ I: nis ~ chi2(m)
    point_gate, frame_gate = chi2.ppf(0.9999, 4), chi2.ppf(0.9999, m)
    assert kernels.gated_update(P, H, y, r2, point_gate, frame_gate)[0] == kernels.OK
    bad = y.copy()
    bad[[2, 3, 2 * points + 2, 2 * points + 3]] += 100.0        # point 1, both cameras
    assert kernels.gated_update(P, H, bad, r2, point_gate, frame_gate)[0] == kernels.POINT
    # every point just inside its own gate, the frame beyond its
    wide = np.full(m, np.sqrt(0.9 * point_gate / 4))
    status, nis, _, _ = kernels.gated_update(P, H, wide, r2, point_gate, chi2.ppf(0.9999, m))
    assert nis > chi2.ppf(0.9999, m) and status == kernels.FRAME
    for value in (np.nan, np.inf):
        y_bad = y.copy()
        y_bad[0] = value
        status = kernels.gated_update(P, H, y_bad, r2, np.inf, np.inf)[0]
        assert status in (kernels.POINT, kernels.NON_FINITE)
    H_bad = H.copy()
    H_bad[0, 0] = np.nan
    assert kernels.gated_update(P, H_bad, y, r2, np.inf, np.inf)[0] != kernels.OK


def test_predict_covariance_is_F_P_Ft_plus_Q(rng):
    d, m = 23, 15
    P, Fm, q = spd(rng, d), rng.standard_normal((m, m)), rng.uniform(0, 1, d)
    F = np.eye(d)
    F[:m, :m] = Fm
    out = kernels.predict_covariance(P, Fm, q)
    assert np.allclose(out, F @ P @ F.T + np.diag(q), rtol=1e-12, atol=1e-12)
    assert np.array_equal(out, out.T)


def test_pin_axis_gauge_conditions_on_axis_dot_lever(rng):
    d, omega, u, r = 23, 6, 9, 1e-12
    x, P = rng.standard_normal(d), spd(rng, d)
    w = x[omega:omega + 3] / np.linalg.norm(x[omega:omega + 3])
    x[u:u + 3] += (1e-3 - w @ x[u:u + 3]) * w        # near the constraint: h = 1e-3
    xn, Pn = kernels.pin_axis_gauge(x, P, omega, u, r)
    w, lever = x[omega:omega + 3], x[u:u + 3]
    axis = w / np.linalg.norm(w)
    h = axis @ lever
    g = np.zeros(d)
    g[u:u + 3] = axis                 # a measurement of the lever, the axis held where it is
    k = P @ g / (g @ P @ g + r)
    IKH = np.eye(d) - np.outer(k, g)
    assert np.allclose(xn, x - k * h, rtol=1e-10, atol=1e-12)
    assert np.allclose(Pn, IKH @ P @ IKH.T + r * np.outer(k, k), rtol=1e-8, atol=1e-12)
    # the lever along the axis it was pinned on is now 0 but for the
    # measurement's share, r / (g^T P g + r) of h (~1e-12 here)
    un = xn[u:u + 3]
    assert abs(axis @ un) < 1e-9 * abs(h)
    # on the constraint (h = 0) once pinned (variance within 2 r), P is left as
    # it is (r well above the rounding of g^T P g here)
    x[u:u + 3] -= 1e-3 * axis
    x1, P1 = kernels.pin_axis_gauge(x, P, omega, u, 1e-6)
    x2, P2 = kernels.pin_axis_gauge(x1, P1, omega, u, 1e-6)
    assert not np.array_equal(P1, P) and np.array_equal(P2, P1)
    assert np.allclose(x2, x, rtol=0, atol=1e-15)
