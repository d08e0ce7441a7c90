"""The device filter's compiled twins against their numpy references: the
factor's rows (:func:`onlinecal.factors.device_kernels.device_rows` against
``DeviceFactor.linearise`` and ``residual``) for both sensor places, both
measurement kinds and both chain kinds, and the information kernels
(:mod:`onlinecal.estimators.device.kernels`) against the numpy
arithmetic they replace."""

from __future__ import annotations

import numpy as np
import pytest
from urdf_fixtures import FIXTURES

from onlinecal.factors.device import DeviceFactor
from onlinecal_sim.devices import DeviceScenario, build_device_world

PANDA = (str(FIXTURES["panda"][0]), "panda_link0", "panda_link8")

# The kernel and numpy sum the same products in other orders, and the
# rotation's log is Shepperd's where numpy's is scipy's: round-off apart,
# ~1e-15 relative; 1e-12 leaves three orders for the chain's ~10 products.
TOLERANCE = 1e-12


@pytest.mark.parametrize("urdf", [None, PANDA])
@pytest.mark.parametrize("kind", ["pose", "position"])
@pytest.mark.parametrize("sensor", ["flange", "world"])
def test_compiled_rows_match_the_numpy_factor(kind, sensor, urdf):
    w = build_device_world(DeviceScenario(kind=kind, sensor=sensor, samples=6, urdf=urdf))
    f = DeviceFactor(w.setup)
    z = f.predict(w.true_errors, w.q)       # noise-free measurements of the true arm
    # at errors away from zero (every pose error's rotation past the series' range)
    e = w.true_errors + np.random.default_rng(1).normal(0.0, 0.05, w.true_errors.size)
    pred, H_ref = f.linearise(e, w.q)
    r_ref = f.residual(z, pred)
    r, H = f.rows(e, w.q, z)
    assert r.shape == r_ref.shape and H.shape == H_ref.shape
    assert np.abs(r - r_ref).max() <= TOLERANCE * max(1.0, np.abs(r_ref).max())
    assert np.abs(H - H_ref).max() <= TOLERANCE * max(1.0, np.abs(H_ref).max())
    assert np.abs(r_ref).max() > 1e-3        # the residuals compared are not all ~0


def _reference_solve(L, b, c, m, sigmas, unknown, precision):
    """The MAP solve and variance-component update in numpy (the
    information's module doc)."""
    sigmas = sigmas.copy()
    for _ in range(2 if unknown.any() else 1):
        w = 1.0 / sigmas ** 2
        A = np.diag(precision) + np.einsum("g,gij->ij", w, L)
        P = np.linalg.inv(A)
        P = 0.5 * (P + P.T)
        x = P @ (w @ b)
        if not unknown.any():
            break
        for g in np.flatnonzero(unknown):
            rss = (c[g] - 2 * b[g] @ x + x @ L[g] @ x) * w[g]
            redundancy = m[g] - w[g] * np.sum(P * L[g])
            if redundancy > 0 and rss > 0:
                sigmas[g] *= np.sqrt(rss / redundancy)
    return x, P, sigmas


@pytest.mark.parametrize("unknown", [(False, False), (True, False), (True, True)])
def test_compiled_solve_matches_numpy(unknown):
    """Two noise groups of a linear model, 60 frames of 3 rows each, their
    sigmas started 3x off: the kernel's estimate, covariance and updated
    sigmas are numpy's to round-off."""
    from onlinecal.estimators.device.kernels import solve_information
    rng = np.random.default_rng(7)
    K, true_sigma = 8, np.array([1e-3, 5e-2])
    # the signal ~10 of the smaller sigma, as the filter's y = r + H x: RSS =
    # c - 2 b x + x L x cancels c / RSS ~ 100 (at 1000 sigmas it would lose 1e6
    # of round-off, and the sigmas and the P at them with it)
    x_true = rng.normal(0.0, 10.0, K) * true_sigma.min() / np.sqrt(K)
    L, b, c, m = np.zeros((2, K, K)), np.zeros((2, K)), np.zeros(2), np.zeros(2)
    for g in range(2):
        H = rng.normal(0.0, 1.0, (180, K))
        y = H @ x_true + rng.normal(0.0, true_sigma[g], 180)
        L[g], b[g], c[g], m[g] = H.T @ H, H.T @ y, y @ y, y.size
    args = (L, b, c, m, 3.0 * true_sigma, np.array(unknown), np.full(K, 1e-4))
    x, P, sigmas = solve_information(*args)
    x_ref, P_ref, sigmas_ref = _reference_solve(*args)
    assert np.abs(x - x_ref).max() <= TOLERANCE * np.abs(x_ref).max()
    assert np.abs(P - P_ref).max() <= TOLERANCE * np.abs(P_ref).max()
    assert np.abs(sigmas - sigmas_ref).max() <= TOLERANCE * sigmas_ref.max()
    # the update moved the unknown sigmas (and only those) toward the truth
    assert np.all((sigmas != args[4]) == np.array(unknown))


@pytest.mark.parametrize("jump", [0.0, 0.05])
@pytest.mark.parametrize("candidates", [8, 6])
def test_compiled_jump_search_matches_the_change_test(jump, candidates):
    """Ten frames of six whitened rows (two noise groups), a jump of
    parameter 2 from frame 6 on (or none): the kernel names the jump
    :func:`best_jump` names from :func:`jump_statistics`, with its
    statistic, size, 1-sigma and shift to round-off."""
    from scipy.stats import chi2

    from onlinecal.estimators.change import (
        CONFIRM,
        SEPARATION,
        best_jump,
        change_threshold,
        jump_statistics,
    )
    from onlinecal.estimators.device.kernels import find_jump
    rng = np.random.default_rng(3)
    W, rows, K = 10, 6, 8
    weight = np.tile([1 / 1e-3] * 3 + [1 / 1e-2] * 3, W)
    H = rng.normal(0.0, 1.0, (W * rows, K))
    x = rng.normal(0.0, 0.01, K)
    y = H @ x + rng.normal(0.0, 1.0, W * rows) / weight
    y[6 * rows:] += jump * H[6 * rows:, 2]
    A = (H * weight[:, None])
    P = np.linalg.inv(A.T @ A + np.eye(K))
    x0 = P @ (A.T @ (weight * y))
    starts = np.arange(0, W * rows + 1, rows)
    p, gate = 1e-4, 0.999
    h = jump_statistics([A[s:s + rows] for s in starts[:-1]],
                        [(weight * (y - H @ x0))[s:s + rows] for s in starts[:-1]], P,
                        candidates=candidates)
    ref = best_jump(h, p, gate)
    found = find_jump(H, y, weight, starts, x0, P, candidates, chi2.ppf(gate, W * rows - 1),
                      change_threshold(p, W * candidates), CONFIRM, SEPARATION)
    assert (ref is None) == (jump == 0.0)     # the data fire the test exactly when they jump
    if ref is None:
        assert found[0] == -1
        return
    assert found[:2] == (ref.onset, ref.parameter) and found[6] == ref.separated
    assert ref.parameter == 2
    got, want = np.array(found[2:6]), np.array(ref[2:6])
    assert np.abs(got - want).max() <= TOLERANCE * np.abs(want).max()


def _reference_rigid(T) -> bool:
    R = T[:3, :3]
    return bool(np.allclose(R.T @ R, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0
                and np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0]))


def test_compiled_rigid_check_matches_numpy():
    """Rotations, their scalings across the tolerance, a reflection, a bad
    last row and a NaN: the kernel's verdict is numpy's for each."""
    from scipy.spatial.transform import Rotation

    from onlinecal.factors.device_kernels import rigid
    rng = np.random.default_rng(5)
    cases = []
    for R in Rotation.random(20, random_state=6).as_matrix():
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, rng.normal(0.0, 1.0, 3)
        for scale in (1.0, 1 + 4e-7, 1 + 6e-7, 1 - 6e-7, 2.0, -1.0):
            S = T.copy()
            S[:3, :3] *= scale
            cases.append(S)
    bad_row, nan = np.eye(4), np.eye(4)
    bad_row[3, 0], nan[1, 1] = 1e-12, np.nan
    cases += [bad_row, nan]
    verdicts = [(rigid(T), _reference_rigid(T)) for T in cases]
    assert all(a == b for a, b in verdicts)
    assert {b for _, b in verdicts} == {True, False}


def test_rows_of_an_arm_without_a_compiled_chain_are_the_numpy_factors():
    """A flange-pose arm (no compiled chain) takes numpy's rows, each frame
    at its own errors (two eras): exactly ``linearise`` and ``residual``
    frame by frame."""
    from scipy.spatial.transform import Rotation

    from onlinecal.model.devices import DeviceSetup
    from onlinecal.model.flange_poses import FlangePoseArm
    rng = np.random.default_rng(2)
    mount, world = np.eye(4), np.eye(4)
    mount[:3, 3], world[:3, 3] = (0.05, 0.0, 0.1), (0.6, -0.5, 0.0)
    setup = DeviceSetup(robot=FlangePoseArm(mount), kind="pose", sensor="world", in_world=world,
                        sigma_position=1e-4, sigma_rotation=1e-3)
    f = DeviceFactor(setup)
    q = np.hstack([Rotation.random(5, random_state=3).as_rotvec(), rng.normal(0, 0.5, (5, 3))])
    z = f.predict(np.zeros(f.params.size), q)
    E = np.zeros((5, f.params.size))
    E[:2] = rng.normal(0.0, 0.01, f.params.size)
    r, H = f.rows(E, q, z)
    for k in range(5):
        pred, Hk = f.linearise(E[k], q[k:k + 1])
        assert np.array_equal(r[k], f.residual(z[k:k + 1], pred)[0])
        assert np.array_equal(H[k], Hk[0])
    assert np.abs(r[:2]).max() > 1e-4 and np.abs(r[2:]).max() < 1e-12
