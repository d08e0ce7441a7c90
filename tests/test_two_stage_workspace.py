"""The two-stage hot path (:class:`onlinecal.estimators.two_stage.workspace.TwoStageWorkspace`
and its compiled kernels) equals the reference implementation of the same
equations (:mod:`onlinecal.estimators.two_stage.equations`, :func:`reconstruct_pose`) to
rounding, on every built-in arm. Speed is measured in benchmarks, never here."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from onlinecal.estimators.two_stage.equations import (
    TranslationLayout,
    attitude,
    frame_of,
    rotation_equation,
    step_rotation,
    translation_equation,
)
from onlinecal.estimators.two_stage.kernels import frame_attitude, rotation_step, translation_step
from onlinecal.estimators.two_stage.kernels import step_rotation as fast_step_rotation
from onlinecal.estimators.two_stage.translation_stage import axis_basis
from onlinecal.estimators.two_stage.workspace import TwoStageWorkspace
from onlinecal.numerics.rotations import skew
from onlinecal_sim import build_world, stream
from onlinecal_sim.scenario import demo_config

DEMOS = ("paper", "puma560", "panda")


def close(a, b, rtol=1e-10):
    """Equal to rounding relative to the larger entries of ``b``."""
    return np.allclose(a, b, rtol=rtol, atol=rtol * max(1.0, np.abs(b).max()))


@pytest.fixture(scope="module", params=DEMOS)
def arm_frames(request):
    """The demo world of each built-in arm, 6 of its frames (reference
    reconstruction) and their samples."""
    world = build_world(demo_config(request.param).scenario)
    return world, [frame_of(world.setup, s) for s in stream(world, samples=6)], \
        list(stream(world, samples=6))


def test_reconstruction_equals_reconstruct_pose(arm_frames):
    world, frames, samples = arm_frames
    ws = TwoStageWorkspace(world.setup)
    for f, s in zip(frames, samples):
        g = ws.frame(s)
        assert close(g.H, f.H) and close(g.C, f.C, 1e-8)
        assert g.t == f.t and np.array_equal(g.q, f.q)


def test_partial_views_take_the_reference_path(arm_frames):
    world, _, samples = arm_frames
    s = samples[0]
    uv = np.array(s.uv_left)
    uv[0] = np.nan
    hidden = dataclasses.replace(s, uv_left=uv)
    ws = TwoStageWorkspace(world.setup)
    ref = frame_of(world.setup, hidden)
    assert close(ws.frame(hidden).H, ref.H)


def rotation_rows(ws, prev, cur, errors, k, m, n_prev, n_new, cols, dim):
    """Eq. (33)'s ``(h, H, R)`` between frames ``prev`` and ``cur`` at link
    ``errors`` through the kernels (:func:`.two_stage_kernels.rotation_step`)."""
    par = ws.parameters + errors
    return rotation_step(par, ws.mount, frame_attitude(par, prev.q, ws.mount, prev.H), cur.q,
                         cur.H, cur.C, k, float(m), n_prev, n_new, cols, dim)


def translation_rows(ws, cur, ref, errors, k, E, s2, cols_ad, cols1, slots1, d1, n_hat=None,
                     n_slot=-1):
    """Eq. (38)'s ``(h, H, R, H21)`` between ``ref`` and ``cur`` at link
    ``errors`` through the kernels (:func:`.two_stage_kernels.translation_step`);
    with ``n_slot >= 0`` conditioned on the current frame's rotation error."""
    return translation_step(ws.parameters + errors, ws.mount, ws.centroid, cur.q, cur.H, cur.C,
                            ref.q, ref.H, k, (cur.t - ref.t) / ws.tau, cur.t, ref.t, E, s2,
                            cols_ad, cols1, slots1, d1, ws.setup.translation_degree,
                            np.zeros(3) if n_hat is None else n_hat, n_slot)[:4]


def test_attitude_and_equations_equal_the_reference(arm_frames, rng):
    world, frames, _ = arm_frames
    setup = world.setup
    n, deg = setup.robot.n, setup.translation_degree
    ws = TwoStageWorkspace(setup)
    scale = setup.robot.reach()
    for trial in range(4):
        e = np.r_[rng.normal(0, 1e-2, 2 * n), rng.normal(0, 1e-2 * scale, 2 * n)]
        a, b = frames[trial], frames[trial + 1]
        ref_a, ref_b = attitude(setup, a, e), attitude(setup, b, e)
        fa, fb = ws.attitude(a, e), ws.attitude(b, e)
        for f, r in ((fa, ref_a), (fb, ref_b)):
            s = np.sign(f.qm @ r.qm)                 # a quaternion's sign is free
            assert close(s * f.qm, r.qm) and close(s * f.A, r.A) and close(s * f.Du, r.Du)
            assert close(f.T, r.T) and close(f.J, r.J)
        k = Rotation.from_rotvec(rng.normal(0, 0.1, 3)).as_quat()
        k *= 1 + 0.01 * trial                        # the kernels normalise like the reference
        m = trial + 1.0
        K, dK = fast_step_rotation(k, m)
        K_ref, dK_ref = step_rotation(k, m)
        assert close(K * np.sign(K @ K_ref), K_ref) and close(dK, dK_ref)
        cols = np.sort(rng.choice(2 * n, size=2 * n - 2, replace=False))
        n_prev, n_new = rng.normal(0, 0.02, 3), rng.normal(0, 0.02, 3)
        dim = 10 + cols.size
        h, H, R = rotation_rows(ws, a, b, e, k, m, n_prev, n_new, cols, dim)
        rh, Hk, Hu, Hp, Hn, qc = rotation_equation(k, m, ref_a, ref_b, n_prev, n_new, cols)
        assert close(h, rh) and close(H, np.hstack([Hk, Hu, Hp, Hn]))
        level = np.trace(ref_b.A @ b.C[:3, :3] @ ref_b.A.T) / 3
        assert close(R, level * np.outer(qc, qc))
        # eq. (38) against the reference frame frames[0]
        ref = frames[0]
        att_r = attitude(setup, ref, e)
        cols_ad = np.sort(rng.choice(2 * n, size=2 * n - 2, replace=False))
        E = axis_basis(k)
        s2 = rng.normal(0, 5, cols_ad.size + 2 + 3 * deg + 3)
        slots1 = 4 + np.arange(cols.size)
        th, tH, tR, tH21 = translation_rows(ws, b, ref, e, k, E, s2, cols_ad, cols, slots1, dim)
        rh, rH, rR, Hs1 = translation_equation(setup, b, ref, ref_b, att_r, k,
                                               TranslationLayout(E, cols_ad), s2)
        assert close(th, rh, 1e-9) and close(tH, rH) and close(tR, rR, 1e-8)
        assert close(tH21[:, :4], Hs1[:, :4], 1e-9) and close(tH21[:, slots1], Hs1[:, 4 + cols],
                                                              1e-9)
        assert not tH21[:, 4 + cols.size:].any()
        # conditioned on the frame's rotation error n (stage 1's n_new): dx = B n + w
        n_hat, slot = rng.normal(0, 0.02, 3), 7 + cols.size
        ch, cH, cR, cH21 = translation_rows(ws, b, ref, e, k, E, s2, cols_ad, cols, slots1, dim,
                                            n_hat, slot)
        x = b.H[:3, :3] @ setup.object_points.mean(axis=0) + b.H[:3, 3]
        A = np.hstack([-skew(x), np.eye(3)])
        Cxn = A @ b.C[:, :3]
        B, RT = Cxn @ np.linalg.inv(b.C[:3, :3]), ref_b.RT
        assert close(ch, rh - RT @ B @ n_hat, 1e-9) and close(cH, rH)
        assert close(cR, RT @ (A @ b.C @ A.T - B @ Cxn.T) @ RT.T, 1e-8)
        assert close(cH21[:, slot:slot + 3], -RT @ B)


def joseph(P, K, H, R):
    """The dense Joseph form, the reference of the blockwise kernels."""
    A = np.eye(P.shape[0]) - K @ H
    return A @ P @ A.T + K @ R @ K.T


def random_spd(rng, d):
    X = rng.standard_normal((d, 2 * d))
    return X @ X.T / d


def test_joint_covariance_equals_the_dense_joseph_form(rng):
    """The blockwise filter-1 follow and filter-2 update of .joint equal
    the Joseph form on the whole joint matrix (module doc of .joint)."""
    from onlinecal.estimators.two_stage.joint import (
        add2,
        follow1,
        innovation2,
        joint_covariance,
        nis2,
        update2,
    )
    d1, d2, z = 9, 7, 4
    A, C = random_spd(rng, d1), random_spd(rng, d2)
    J = joint_covariance(A, C)
    assert np.array_equal(J, np.block([[A, np.zeros((d1, d2))], [np.zeros((d2, d1)), C]]))
    P0 = random_spd(rng, d1 + d2)
    F1, Q1 = rng.standard_normal((d1, d1)), random_spd(rng, d1)
    H1, K1 = rng.standard_normal((z, d1)), rng.standard_normal((d1, z))
    R1, T1 = random_spd(rng, z), np.eye(d1) + 0.1 * rng.standard_normal((d1, d1))
    SI = np.linalg.inv(random_spd(rng, z))
    P1 = random_spd(rng, d1)
    J, K2 = follow1(P0, F1, F1 @ P0[:d1, :d1] @ F1.T + Q1, H1, K1, SI, R1, T1, P1)
    F, T = np.eye(d1 + d2), np.eye(d1 + d2)
    F[:d1, :d1], T[:d1, :d1] = F1, T1
    Q = np.zeros_like(F)
    Q[:d1, :d1] = Q1
    Pp = F @ P0 @ F.T + Q
    K2_ref = Pp[d1:, :d1] @ H1.T @ SI
    ref = T @ joseph(Pp, np.vstack([K1, K2_ref]), np.hstack([H1, np.zeros((z, d2))]), R1) @ T.T
    ref[:d1, :d1] = P1
    assert close(K2, K2_ref) and close(J, ref) and np.array_equal(J, J.T)
    q2 = rng.uniform(0, 1, d2)
    J2 = add2(J, q2)
    assert np.array_equal(J2, J + np.diag(np.r_[np.zeros(d1), q2]))
    H21, H22 = rng.standard_normal((3, d1)), rng.standard_normal((3, d2))
    R2 = random_spd(rng, 3)
    H = np.hstack([H21, H22])
    y = rng.standard_normal(3)
    HP, S = innovation2(J2, H21, H22, R2)
    assert close(HP, H @ J2) and close(S, H @ J2 @ H.T + R2) and np.array_equal(S, S.T)
    SI2 = np.linalg.inv(S)
    assert np.isclose(nis2(SI2, y), y @ np.linalg.solve(H @ J2 @ H.T + R2, y), rtol=1e-12)
    K_ref = J2 @ H.T @ np.linalg.inv(H @ J2 @ H.T + R2)
    K, J3 = update2(J2, HP, SI2)
    assert close(K, K_ref) and close(J3, joseph(J2, K_ref, H, R2)) and np.array_equal(J3, J3.T)


def test_pinning_is_the_limit_of_an_exact_measurement(rng):
    """condition_on_zero equals a Kalman update on ``x_s = 0`` with a noise
    vanishing against P (1e-14 of it), and leaves those errors at 0 with
    no variance."""
    from onlinecal.estimators.two_stage.joint import condition_on_zero
    d, s = 9, [2, 6]
    P, x = random_spd(rng, d), rng.standard_normal(d)
    H = np.eye(d)[s]
    R = 1e-14 * np.eye(len(s))
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    xc, Pc = condition_on_zero(x, P, s)
    assert close(xc, x - K @ (H @ x), 1e-9) and close(Pc, joseph(P, K, H, R), 1e-9)
    assert np.allclose(xc[s], 0.0, atol=1e-12) and np.allclose(Pc[np.ix_(s, s)], 0.0, atol=1e-12)


@pytest.mark.parametrize("reflect", [False, True])
def test_kabsch_rotation_equals_the_svd_solution(rng, reflect):
    """The polar-factor rotation of the hot path's reconstruction is
    absolute_orientation's SVD solution, also where the cross-covariance
    has a negative determinant (the SVD fallback)."""
    from onlinecal.estimators.two_stage.kernels import _kabsch_rotation
    from onlinecal.model.reconstruction import absolute_orientation
    model = rng.normal(0, 5, (6, 3))
    R = Rotation.random(random_state=3).as_matrix()
    measured = model @ R.T + rng.normal(0, 3.0 if reflect else 0.5, model.shape)
    if reflect:
        measured = -measured
    mc, Mc = model.mean(axis=0), measured.mean(axis=0)
    Hc = (model - mc).T @ (measured - Mc)
    assert (np.linalg.det(Hc) < 0) == reflect
    assert close(_kabsch_rotation(Hc), absolute_orientation(model, measured)[:3, :3], 1e-12)


def test_quaternion_renormalisation_equals_the_dense_projection(rng):
    """k back to unit norm with w >= 0, the covariance mapped by the dense
    ``T P T^T`` (T: ``s (I - kk^T) / |k|`` on k)."""
    from onlinecal.estimators.two_stage.kernels import normalise_quaternion
    x = rng.standard_normal(11)
    x[3] = -abs(x[3])                                 # the sign flips too
    P = random_spd(rng, 11)
    xn, Pn, T = normalise_quaternion(x, P)
    k = x[:4] / -np.linalg.norm(x[:4])
    assert np.allclose(xn[:4], k) and np.array_equal(xn[4:], x[4:]) and xn[3] > 0
    T_ref = np.eye(11)
    T_ref[:4, :4] = -(np.eye(4) - np.outer(k, k)) / np.linalg.norm(x[:4])
    assert close(T, T_ref) and close(Pn, T_ref @ P @ T_ref.T) and np.array_equal(Pn, Pn.T)
    assert np.abs(Pn[:4, :4] @ k).max() < 1e-12


@pytest.fixture(scope="module")
def running_two_stage():
    """A two-stage calibrator on the paper demo 80 frames in (both stages
    running, the switch's work done) and the next frame, reconstructed."""
    import onlinecal as oc
    cfg = demo_config("paper")
    world = build_world(cfg.scenario)
    samples = list(stream(world, samples=81))
    cal = oc.Calibrator(world.setup, dataclasses.replace(cfg.filter, estimator="two_stage"))
    for s in samples[:80]:
        cal.step(s)
    f = cal._filter
    assert f.stage == "translation" and f._switch is None
    return f, f.ws.frame(samples[80])


def filterpy_step(x, P, F, Q, H, h, R):
    """filterpy's ExtendedKalmanFilter predict and update (z = 0), the oracle."""
    from filterpy.kalman import ExtendedKalmanFilter
    ekf = ExtendedKalmanFilter(dim_x=x.size, dim_z=h.size)
    ekf.x, ekf.P, ekf.F, ekf.Q = x.copy(), P.copy(), F, Q
    ekf.predict()
    ekf.update(np.zeros(h.size), lambda _: H, lambda _: h, R=R)
    return ekf


def test_stage_steps_equal_filterpy(running_two_stage):
    """One compiled stage-1 step and one joint eq. (38) update equal
    filterpy's ExtendedKalmanFilter.predict/update on identical inputs (x,
    P, F, Q, H, h, R) to rounding (1e-12 relative): the compiled Joseph form
    is the textbook EKF filterpy implements. Both then renormalise k, and
    the eq. (38) step returns the frame's attitude at its updated errors."""
    from onlinecal.estimators.two_stage import rotation_stage, translation_stage
    from onlinecal.estimators.two_stage.filter import _both_stages, _translate
    from onlinecal.estimators.two_stage.kernels import frame_attitude, normalise_quaternion
    from onlinecal.estimators.two_stage.rotation_stage import with_angle_errors
    f, frame = running_two_stage
    r, s = f.rotation, f.translation
    args = r.arguments(frame, r.attitude_of_prev())
    x1, P1, nis, P_pred, H, R, K, SI, y, T = rotation_stage.step_kernel(*args)
    Q = np.zeros_like(r.P)                # process noise: k (tangent), link angles, fresh n_new
    Q[:4, :4] = args[3] * (np.eye(4) - np.outer(r.k, r.k))
    Q[r.u, r.u] = args[4] * np.eye(r.cols.size)
    Q[r.n_new, r.n_new] = frame.C[:3, :3]
    ekf = filterpy_step(r.x, r.P, r.F, Q, H, -y, R)
    assert close(P_pred, ekf.P_prior, 1e-12)
    ref_x, ref_P, ref_T = normalise_quaternion(ekf.x, ekf.P)
    assert close(x1, ref_x, 1e-12) and close(P1, ref_P, 1e-12) and close(T, ref_T, 1e-12)
    assert close(K, ekf.K, 1e-12) and close(SI, ekf.SI, 1e-12) and close(y, ekf.y, 1e-12)
    assert np.isclose(nis, ekf.y @ ekf.SI @ ekf.y, rtol=1e-12)
    # eq. (38), from the state before that step: the joint EKF over both stages
    slot, d1 = r.n_new.start, r.dim
    x1, x2, J, nis = _translate(f.joint, s.x, s.x, r.x, f.ws.parameters, r.cols, f._slots1, slot,
                                s.arguments(frame))
    q2, h, H22, R2, H21 = translation_stage.equation_kernel(
        s.x, s.x, with_angle_errors(f.ws.parameters, r.cols, r.x), r.k, r.x[slot:slot + 3], slot,
        r.cols, f._slots1, d1, *s.arguments(frame))
    ekf = filterpy_step(np.r_[r.x, s.x], f.joint, np.eye(f.dim), np.diag(np.r_[np.zeros(d1), q2]),
                        np.hstack([H21, H22]), h, R2)
    ref_x, ref_P, _ = normalise_quaternion(ekf.x, ekf.P)
    assert close(np.r_[x1, x2], ref_x, 1e-12) and close(J, ref_P, 1e-12)
    assert np.isclose(nis, ekf.y @ ekf.SI @ ekf.y, rtol=1e-12)
    # the whole frame: its attitude for the next step is at the updated errors
    x1, *_, att = _both_stages(f.joint, s.x, f._slots1, args, s.arguments(frame))
    ref_att = frame_attitude(with_angle_errors(f.ws.parameters, r.cols, x1), frame.q, f.ws.mount,
                             frame.H)
    assert all(np.array_equal(a, b) for a, b in zip(att, ref_att))
    assert q2.any() or not (f.cfg.q_link_length or f.cfg.q_translation)
