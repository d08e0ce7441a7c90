"""Compiled kernels of the two-stage hot path (numba): one frame's
reconstruction, kinematics pass, measured attitude and the rows of eqs. (33)
and (38), straight from raw arrays.

Each kernel computes exactly what its reference in
:mod:`onlinecal.estimators.two_stage.equations` / :mod:`onlinecal.model.reconstruction` computes
(``tests/test_two_stage_workspace.py`` checks them against each other); the
references stay the readable statement of the model and serve the batch
solves and rank tests. :class:`onlinecal.estimators.two_stage.workspace.TwoStageWorkspace`
holds the constant arrays they are called with.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ...numerics.chain_kernels import mdh_frames, mdh_link_twist
from ...numerics.codes import BEHIND, NOT_ALL_SEEN, OK
from ...numerics.rotations import cross_into
from ...numerics.small_matrices import (
    cholesky_into,
    det3,
    inv3,
    matrix,
    mm,
    mv,
    outer,
    spd_inverse,
    substitute,
)

__all__ = ["arm_attitude", "centroid", "frame_attitude",
           "mean_rate", "normalise_quaternion", "reconstruct", "rotation_rank_rows",
           "rotation_rows", "rotation_step", "rotvec", "step_rotation", "translation_rows",
           "translation_step"]

_JIT = {"cache": True, "error_model": "numpy"}


@njit(**_JIT)
def _skew(v):
    return matrix((3, 3), (0.0, -v[2], v[1], v[2], 0.0, -v[0], -v[1], v[0], 0.0))


@njit(**_JIT)
def _point_map(x):
    """``[-[x x], I]`` (3, 6): the move of a point x under a left twist (delta, d)."""
    A = np.zeros((3, 6))
    A[:, :3] = -_skew(x)
    A[0, 3] = A[1, 4] = A[2, 5] = 1.0
    return A


@njit(**_JIT)
def _gmat(q):
    """``gmat`` of :mod:`onlinecal.estimators.two_stage.equations`: (0, delta) ⊗ q = G delta."""
    x, y, z, w = q[0], q[1], q[2], q[3]
    return matrix((4, 3), (w, z, -y, -z, w, x, y, -x, w, -x, -y, -z))


@njit(**_JIT)
def _lmat(a):
    x, y, z, w = a[0], a[1], a[2], a[3]
    return matrix((4, 4), (w, -z, y, x, z, w, -x, y, -y, x, w, z, -x, -y, -z, w))


@njit(**_JIT)
def _rmat(b):
    x, y, z, w = b[0], b[1], b[2], b[3]
    return matrix((4, 4), (w, z, -y, x, -z, w, x, y, y, -x, w, z, -x, -y, -z, w))


@njit(**_JIT)
def _quat_from_matrix(M):
    """scipy's ``Rotation.from_matrix(M).as_quat()`` (Shepperd's choice of the
    largest of the trace and the diagonal), Hamilton ``[x, y, z, w]``."""
    tr = M[0, 0] + M[1, 1] + M[2, 2]
    q = np.empty(4)
    i = 0
    for c in range(1, 3):
        if M[c, c] > M[i, i]:
            i = c
    if tr >= M[i, i]:
        q[0], q[1], q[2] = M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]
        q[3] = 1.0 + tr
    else:
        j, k = (i + 1) % 3, (i + 2) % 3
        q[i] = 1.0 - tr + 2.0 * M[i, i]
        q[j] = M[j, i] + M[i, j]
        q[k] = M[k, i] + M[i, k]
        q[3] = M[k, j] - M[j, k]
    return q / math.sqrt(q @ q)


@njit(**_JIT)
def rotvec(q):
    """scipy's ``Rotation.from_quat(q).as_rotvec()`` for a unit q."""
    s = 1.0 if q[3] >= 0 else -1.0
    v = s * q[:3]
    nv = math.sqrt(v @ v)
    angle = 2.0 * math.atan2(nv, s * q[3])
    if angle <= 1e-3:
        a2 = angle * angle
        scale = 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0
    else:
        scale = angle / math.sin(angle / 2.0)
    return scale * v


@njit(**_JIT)
def _quat_of_rotvec(phi):
    angle = math.sqrt(phi @ phi)
    if angle <= 1e-3:
        a2 = angle * angle
        scale = 0.5 - a2 / 48.0 + a2 * a2 / 3840.0
    else:
        scale = math.sin(angle / 2.0) / angle
    q = np.empty(4)
    q[:3] = scale * phi
    q[3] = math.cos(angle / 2.0)
    return q


@njit(**_JIT)
def _left_jacobian(phi):
    """:func:`onlinecal.numerics.rotations.left_jacobian` for one vector."""
    t2 = phi @ phi
    if t2 < 1e-4:
        a = 0.5 - t2 / 24 * (1 - t2 / 30)
        b = 1 / 6 - t2 / 120 * (1 - t2 / 42)
    else:
        t = math.sqrt(t2)
        a, b = (1 - math.cos(t)) / t2, (t - math.sin(t)) / (t2 * t)
    S = _skew(phi)
    SS = mm(S, S)
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = ((1.0 if i == j else 0.0) + a * S[i, j]) + b * SS[i, j]
    return out


@njit(**_JIT)
def _rotation_matrix(q):
    x, y, z, w = q[0], q[1], q[2], q[3]
    return matrix((3, 3), (1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)))


@njit(**_JIT)
def step_rotation(k, m):
    """:func:`onlinecal.estimators.two_stage.equations.step_rotation`: ``K = (k/|k|)^m`` and
    ``dphi_K / dk`` (3, 4)."""
    norm = math.sqrt(k @ k)
    kn = k / norm
    phi = rotvec(kn)
    K = _quat_of_rotvec(m * phi)
    J = m * mm(_left_jacobian(m * phi), inv3(_left_jacobian(phi)))
    return K, (2.0 / norm) * mm(J, _gmat(kn).T)


@njit(**_JIT)
def normalise_quaternion(x, P):
    """k (``x[:4]``) back to unit norm with w >= 0 and the covariance
    projected on its tangent: ``(x', T P T^T, T)`` with ``T`` the linear
    map of the state error, ``s (I - kk^T) / |k|`` on k, identity elsewhere
    (:meth:`onlinecal.estimators.two_stage.rotation_stage.RotationStage._normalise`)."""
    k = x[:4]
    norm = math.sqrt(k @ k)
    s = 1.0 if k[3] >= 0 else -1.0
    kn = s * k / norm
    T4 = s * (np.eye(4) - outer(kn, kn)) / norm
    xn = x.copy()
    xn[:4] = kn
    Pn = P.copy()
    top = T4 @ np.ascontiguousarray(P[:4, :])
    Pn[:4, :] = top
    Pn[:, :4] = top.T
    Pn[:4, :4] = T4 @ np.ascontiguousarray(top[:, :4]).T
    T = np.eye(x.size)
    T[:4, :4] = T4
    return xn, 0.5 * (Pn + Pn.T), T


@njit(**_JIT)
def arm_attitude(par, q, mount, RH):
    """The arm ``par`` (theta offsets, alphas, a, d: nominal + errors) at joint
    angles q: ``T`` (4, 4), the error Jacobian ``J`` (6, 4n)
    (``RobotModel.fk`` / ``error_jacobian``), and the measured attitude
    of a rig-frame pose with rotation ``RH``: ``qm``, ``A``, ``Du``
    (:func:`onlinecal.estimators.two_stage.equations.attitude`)."""
    n = q.size
    F = np.empty((n + 2, 4, 4))
    mdh_frames(par, q, mount, F)
    turn, shift = np.empty((4 * n, 3)), np.empty((4 * n, 3))
    for c in range(4 * n):
        mdh_link_twist(F, n, c, turn, shift, c)
    J = np.empty((6, 4 * n))
    J[:3], J[3:] = turn.T, shift.T
    T = F[n + 1].copy()
    RT = np.ascontiguousarray(T[:3, :3])
    qm = _quat_from_matrix(mm(RT, RH))
    G = 0.5 * _gmat(qm)
    return T, J, qm, mm(G, RT), mm(G, J[:3, :2 * n])


@njit(**_JIT)
def frame_attitude(par, q, mount, H):
    """``(qm, A, Du)`` of :func:`arm_attitude` for a frame at joint angles q
    with rig-frame pose H (4, 4)."""
    _, _, qm, A, Du = arm_attitude(par, q, mount, np.ascontiguousarray(H[:3, :3]))
    return qm, A, Du


@njit(**_JIT)
def rotation_rows(k, m, p_qm, p_A, p_Du, c_qm, c_A, c_Du, n_prev, n_new, cols, C_new, dim):
    """Eq. (33) as :meth:`onlinecal.estimators.two_stage.rotation_stage.RotationStage.step`
    uses it: ``h`` (4,), ``H`` (4, dim) over ``[k, u (cols), n_prev, n_new]``
    and ``R`` (4, 4) (:func:`onlinecal.estimators.two_stage.equations.rotation_equation`)."""
    K, dK = step_rotation(k, m)
    p = p_qm - mv(p_A, n_prev)
    LK = _lmat(K)
    Kp = mv(LK, p)
    s = 1.0 if c_qm @ Kp >= 0 else -1.0
    qc = s * c_qm
    h = Kp - qc + s * mv(c_A, n_new)
    nu = cols.size
    H = np.zeros((4, dim))
    H[:, :4] = mm(mm(_rmat(p), 0.5 * _gmat(K)), dK)
    for j in range(nu):
        c = cols[j]
        H[:, 4 + j] = mv(LK, p_Du[:, c]) - s * c_Du[:, c]
    H[:, 4 + nu:7 + nu] = -mm(LK, p_A)
    H[:, 7 + nu:10 + nu] = s * c_A
    # the fourth row's noise level (RotationStage.step)
    level = np.trace(mm(mm(c_A, C_new), c_A.T)) / 3.0
    R = level * outer(qc, qc)
    return h, H, R


@njit(**_JIT)
def rotation_rank_rows(k0, m, p_qm, p_A, p_Du, c_RT, c_J, C_prev, C_cur):
    """Stage 1's rank-test rows of a pair of frames ``m`` intervals apart
    (:func:`.identifiability.rotation_identifiability`): eq. (33) at ``k0``
    and nominal over ``[k's tangent (3), the 2n theta/alpha errors]``
    (:func:`rotation_rows`), the current frame's attitude predicted from
    the previous one's (``p_qm, p_A, p_Du``) through ``K`` (its rig
    attitude ``c_RT`` and error Jacobian ``c_J``), whitened by the pair's
    noise (``C_prev``, ``C_cur``: the frames' rotation covariances):
    (4, 3 + 2n). ``np.linalg.LinAlgError`` if that noise is not positive
    definite."""
    n2 = p_Du.shape[1]
    qm = mv(_lmat(step_rotation(k0, m)[0]), p_qm)
    G = 0.5 * _gmat(qm)
    zero = np.zeros(3)
    H, R = rotation_rows(k0, m, p_qm, p_A, p_Du, qm, mm(G, c_RT),
                         mm(G, np.ascontiguousarray(c_J[:3, :n2])), zero, zero,
                         np.arange(n2), C_cur, 10 + n2)[1:]
    Hp, Hn = np.ascontiguousarray(H[:, 4 + n2:7 + n2]), np.ascontiguousarray(H[:, 7 + n2:])
    S = mm(mm(Hp, C_prev), Hp.T) + mm(mm(Hn, C_cur), Hn.T) + R
    L = np.zeros((4, 4))
    if not cholesky_into(S, L):
        raise np.linalg.LinAlgError("eq. (33) noise not positive definite")
    rows = np.empty((4, 3 + n2))
    rows[:, :3] = mm(np.ascontiguousarray(H[:, :4]), _gmat(k0))
    rows[:, 3:] = H[:, 4:4 + n2]
    substitute(L, rows, False)
    return rows


@njit(**_JIT)
def mean_rate(qs, ms):
    """``Exp(mean_j rotvec(q_j+1 q_j^-1) / m_j)`` of unit quaternions ``qs``
    (N, 4) ``ms`` (N - 1) intervals apart (``filter.initial_step``)."""
    mean = np.zeros(3)
    for j in range(qs.shape[0] - 1):
        a = qs[j]
        conj = np.array([-a[0], -a[1], -a[2], a[3]])
        mean += rotvec(mv(_lmat(qs[j + 1]), conj)) / ms[j]
    return _quat_of_rotvec(mean / (qs.shape[0] - 1))


@njit(**_JIT)
def rotation_step(par, mount, prev, q_cur, H_cur, C_cur, k, m, n_prev, n_new, cols, dim):
    """:func:`rotation_rows` between the previous frame, whose measured
    attitude through the arm ``par`` is ``prev = (qm, A, Du)``
    (:func:`frame_attitude`), and the current one (joint angles, rig-frame
    pose ``H`` (4, 4), its pose covariance), its attitude included."""
    p_qm, p_A, p_Du = prev
    c_qm, c_A, c_Du = frame_attitude(par, q_cur, mount, H_cur)
    return rotation_rows(k, m, p_qm, p_A, p_Du, c_qm, c_A, c_Du, n_prev, n_new, cols,
                         np.ascontiguousarray(C_cur[:3, :3]), dim)


@njit(**_JIT)
def centroid(c, RH, tH, T):
    """:func:`onlinecal.estimators.two_stage.equations.translation_point` with the object's
    feature centroid ``c``: base-frame position and the point map ``A`` of
    its rig-frame position (:func:`_point_map`; its covariance
    ``A C A^T`` for the pose covariance C)."""
    x = mv(RH, c) + tH
    return mv(T[:3, :3], x) + T[:3, 3], _point_map(x)


@njit(**_JIT)
def _moved_axes(J, ad):
    """:func:`onlinecal.estimators.two_stage.equations.moved_axes`."""
    n = J.shape[1] // 4
    after = np.zeros((3, n))
    acc = np.zeros(3)
    for j in range(n - 1, -1, -1):
        acc += J[:3, j] * ad[n + j]                 # z_{j}: i >= j
        after[:, j] = acc
        acc += J[:3, n + j] * ad[j]                 # x_{j}: i > j (added after)
    out = np.empty((3, 2 * n))
    for j in range(n):
        cross_into(J[:3, j], after[:, j], out[:, j])
        cross_into(J[:3, n + j], after[:, j], out[:, n + j])
    return out


@njit(**_JIT)
def translation_rows(k, m, t, tr, P, C, Pr, T, Tr, J, Jr, E, s2, cols_ad, cols1, slots1,
                     d1, degree):
    """Eq. (38) as :meth:`.translation_stage.TranslationStage.equation`
    returns it: ``h`` (3,), ``H`` (3, len(s2)), ``R`` (3, 3) and ``H21``
    (3, d1) over the rotation stage's state (k in its first four slots,
    theta/alpha ``cols1`` at ``slots1``)
    (:func:`onlinecal.estimators.two_stage.equations.translation_equation`); ``P``, ``C``
    and ``Pr`` the current centroid, its rig-frame covariance and the
    reference centroid (:func:`centroid`), ``m = (t - tr) / tau``."""
    n = J.shape[1] // 4
    nv = cols_ad.size
    v, rho = s2[:nv], s2[nv:nv + 2]
    e_r = s2[nv + 2 + 3 * degree:]
    K, dK = step_rotation(k, m)
    Rd = _rotation_matrix(K)
    RTr = np.ascontiguousarray(Tr[:3, :3])
    D = np.empty((3, nv))
    Dr = np.empty((3, nv))
    for j in range(nv):
        D[:, j] = J[3:, 2 * n + cols_ad[j]]
        Dr[:, j] = Jr[3:, 2 * n + cols_ad[j]]
    Erho = mv(E, rho)
    bt = np.zeros(3)
    btr = np.zeros(3)
    for i in range(1, degree + 1):
        b = s2[nv + 2 + 3 * (i - 1):nv + 5 + 3 * (i - 1)]
        bt += t ** i * b
        btr += tr ** i * b
    w = Pr + mv(Dr, v) + mv(RTr, e_r) - Erho - btr
    Rw = mv(Rd, w)
    h = P + mv(D, v) - Erho - bt - Rw
    H = np.zeros((3, s2.size))
    H[:, :nv] = D - mm(Rd, Dr)
    H[:, nv:nv + 2] = -mm(np.eye(3) - Rd, E)
    for i in range(1, degree + 1):
        H[:, nv + 2 + 3 * (i - 1):nv + 5 + 3 * (i - 1)] = -(t ** i * np.eye(3) - tr ** i * Rd)
    H[:, nv + 2 + 3 * degree:] = -mm(Rd, RTr)
    va = np.zeros(2 * n)
    for j in range(nv):
        va[cols_ad[j]] = v[j]
    Jrot, Jrot_r = np.ascontiguousarray(J[:3, :2 * n]), np.ascontiguousarray(Jr[:3, :2 * n])
    point = -mm(_skew(P), Jrot) + J[3:, :2 * n] + _moved_axes(J, va)
    point_r = (-mm(_skew(Pr + mv(RTr, e_r)), Jrot_r) + Jr[3:, :2 * n]
               + _moved_axes(Jr, va))
    H21 = np.zeros((3, d1))
    H21[:, :4] = mm(_skew(Rw), dK)
    diff = point - mm(Rd, point_r)
    for j in range(cols1.size):
        H21[:, slots1[j]] = diff[:, cols1[j]]
    RT = np.ascontiguousarray(T[:3, :3])
    return h, H, mm(mm(RT, C), RT.T), H21


@njit(**_JIT)
def _kabsch_rotation(Hc):
    """``absolute_orientation``'s rotation for the cross-covariance ``Hc``
    (model^T measured): ``V D U^T`` of its SVD. With det > 0 that is the
    orthogonal polar factor of ``Hc^T``, found by the scaled Newton iteration
    ``X <- (g X + (g X)^-T) / 2`` (quadratic convergence; a few 3x3
    inverses instead of a LAPACK SVD); otherwise the SVD itself."""
    X = Hc.T.copy()
    if det3(X) > 0:
        for it in range(60):
            Xi = inv3(X)
            g = math.sqrt(math.sqrt((Xi * Xi).sum() / (X * X).sum())) if it < 6 else 1.0
            Xn = 0.5 * (g * X + Xi.T / g)
            d = np.abs(Xn - X).max()
            X = Xn
            if d < 1e-15:
                return X
    U, _, Vt = np.linalg.svd(Hc)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(Vt.T @ U.T))
    return Vt.T @ D @ U.T


@njit(**_JIT)
def translation_step(par, mount, c, q, H, C, q_ref, H_ref, k, m, t, tr, E, s2, cols_ad, cols1,
                     slots1, d1, degree, n_hat, n_slot):
    """:func:`translation_rows` between the reference frame and the current
    one (joint angles, rig-frame poses ``H`` (4, 4), the current one's pose
    covariance C: the reference centroid's error is a stage-2 state) through
    the arm ``par``, both attitudes and centroids included.

    With ``n_slot >= 0`` the current centroid's error is split into its
    regression on the frame's rotation error (stage 1's state ``n_new`` at
    ``n_slot``, estimate ``n_hat``) and an independent rest: ``dx = B n + w``,
    ``B = C_xn C_nn^-1``; the centroid is corrected by ``B n_hat``, H21 gets
    ``-R_T B`` on n_new and R the covariance of ``w``."""
    RH, RH_ref = np.ascontiguousarray(H[:3, :3]), np.ascontiguousarray(H_ref[:3, :3])
    T, J, _, _, _ = arm_attitude(par, q, mount, RH)
    Tr, Jr, _, _, _ = arm_attitude(par, q_ref, mount, RH_ref)
    P, Ac = centroid(c, RH, H[:3, 3], T)
    Cc = mm(mm(Ac, C), Ac.T)
    Pr, _ = centroid(c, RH_ref, H_ref[:3, 3], Tr)
    RT = np.ascontiguousarray(T[:3, :3])
    RB = np.zeros((3, 3))
    if n_slot >= 0:
        Cxn = mm(Ac, np.ascontiguousarray(C[:, :3]))
        B = mm(Cxn, inv3(np.ascontiguousarray(C[:3, :3])))
        Cc = Cc - mm(B, Cxn.T)
        RB = mm(RT, B)
        P = P - mv(RB, n_hat)
    h, H2, R, H21 = translation_rows(k, m, t, tr, P, Cc, Pr, T, Tr, J, Jr, E, s2, cols_ad, cols1,
                                     slots1, d1, degree)
    if n_slot >= 0:
        H21[:, n_slot:n_slot + 3] = -RB
    return h, H2, R, H21




@njit(**_JIT)
def reconstruct(cams_axes, centres, f, sigma, model, uv_left, uv_right):
    """:func:`onlinecal.model.reconstruction.reconstruct_pose` for a frame whose
    points are all seen (``uv_left``, ``uv_right`` (P, 2)): the rig-frame
    pose ``H`` (4, 4), its 6x6 covariance and a status (``OK``: every point
    in front of both cameras, ``BEHIND``, or ``NOT_ALL_SEEN``: a coordinate not finite, nothing
    computed) (``cams_axes`` (2, 3, 3) rows r1 r2 r3 of each camera in the
    rig frame, ``centres`` (2, 3); ``StereoRig.triangulate``)."""
    P = model.shape[0]
    for p in range(P):
        for kk in range(2):
            if not (np.isfinite(uv_left[p, kk]) and np.isfinite(uv_right[p, kk])):
                return np.eye(4), np.zeros((6, 6)), NOT_ALL_SEEN
    X = np.empty((P, 3))
    C = np.empty((P, 3, 3))
    front = True
    a = np.empty((4, 3))
    b = np.empty(4)
    rhs = np.empty((4, 3))
    for p in range(P):
        for c in range(2):
            uv = uv_left if c == 0 else uv_right
            for kk in range(2):
                r = 2 * c + kk
                acc = 0.0
                for j in range(3):
                    a[r, j] = f * cams_axes[c, kk, j] - uv[p, kk] * cams_axes[c, 2, j]
                    acc += a[r, j] * centres[c, j]
                b[r] = acc
        Ninv = inv3(mm(a.T, a))
        x = mv(Ninv, mv(a.T, b))
        res = b - mv(a, x)
        for r in range(4):
            c = r // 2
            depth = 0.0
            for j in range(3):
                depth += cams_axes[c, 2, j] * (x[j] - centres[c, j])
            front = front and depth > 0
            for j in range(3):
                rhs[r, j] = a[r, j] * depth - cams_axes[c, 2, j] * res[r]
        Jp = mm(Ninv, rhs.T)                                  # (3, 4)
        X[p] = x
        C[p] = sigma * sigma * mm(Jp, Jp.T)
    mc = np.zeros(3)
    Mc = np.zeros(3)
    for p in range(P):
        mc += model[p]
        Mc += X[p]
    mc /= P
    Mc /= P
    R = _kabsch_rotation(mm((model - mc).T, X - Mc))
    Hp = np.eye(4)
    Hp[:3, :3] = R
    Hp[:3, 3] = Mc - mv(R, mc)
    N = np.zeros((6, 6))
    M = np.zeros((6, 6))
    for p in range(P):
        A = _point_map(mv(R, model[p]) + Hp[:3, 3])
        N += mm(A.T, A)
        M += mm(mm(A.T, C[p]), A)
    Ni = spd_inverse(N)
    cov = mm(mm(Ni, M), Ni)
    return Hp, 0.5 * (cov + cov.T), OK if front else BEHIND
