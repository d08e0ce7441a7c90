"""The measurement equations of Kay's two-stage calibrator (Kay 1995,
eqs. (33) and (38); docs/model.md sections 4-7), derived in Hamilton form.

Quaternions are Hamilton ``[x, y, z, w]`` throughout: the paper's Wertz
quaternion is the conjugate (docs/model.md section 0), and its product
``M(q') q`` (eq. (21)) is the Hamilton ``q ⊗ q'``. Rewritten that way:

* eq. (24)-(26): a left rotation ``R' = Exp(delta) R`` moves ``q`` by
  ``dq = G(q) delta / 2`` with ``G(q) = [w I - [v x]; -v^T]`` (:func:`gmat`);
* eqs. (29)-(31): ``q(k+1) = K ⊗ q(k)`` with ``K`` the Hamilton quaternion of
  ``Exp(omega tau)`` (the conjugate of the paper's k);
* eq. (33): ``Z = q(k+1) - K ⊗ q(k) = [dZ/dk | G q Q_i(k) - G q Q_i(k+1)] [dk; u] + N``.

Each frame's measured base-frame attitude is ``R_T(q; e) R_H``: the
kinematics corrected by the current link errors ``e`` times the
reconstructed rig-frame pose ``H`` (whose rig-frame rotation error ``n``
has the reconstruction covariance, eq. (28)). ``k`` is used normalised, so
its norm is a null direction of every Jacobian here (docs/model.md section 6(c)
is then moot: the filter keeps ``|k| = 1`` and its covariance tangent).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from ...model.noise import NoiseModel
from ...model.reconstruction import reconstruct_pose
from ...model.sample import Sample
from ...model.setup import Setup
from ...numerics.rotations import left_jacobian, skew

__all__ = [
    "Attitude",
    "Frame",
    "TranslationLayout",
    "attitude",
    "frame_from",
    "frame_of",
    "frame_record",
    "gmat",
    "intervals",
    "lmat",
    "moved_axes",
    "qmul",
    "rmat",
    "rotation_equation",
    "step_rotation",
    "translation_equation",
    "translation_point",
]


class Frame(NamedTuple):
    """One reconstructed frame: time, joint angles, rig-frame object pose
    ``H`` and its 6x6 left-twist covariance (:func:`reconstruct_pose`); a
    named tuple, as :class:`..contract.StepResult`: one is made every step."""

    t: float
    q: np.ndarray
    H: np.ndarray
    C: np.ndarray


def frame_record(f: Frame) -> dict:
    """A frame as plain values and arrays (a checkpoint's)."""
    return {"t": f.t, "q": f.q, "H": f.H, "C": f.C}


def frame_from(rec: dict) -> Frame:
    """Inverse of :func:`frame_record`."""
    return Frame(float(rec["t"]), *(np.ascontiguousarray(rec[k], dtype=float)
                                    for k in ("q", "H", "C")))


def frame_of(setup: Setup, s: Sample, noise: NoiseModel | None = None) -> Frame | str:
    """The frame of a sample, its pose covariance under the noise model
    ``noise`` (None: the rig's own ``image_sigma``), or the reconstruction's
    rejection reason."""
    m = reconstruct_pose(setup.rig, setup.object_points, s.uv_left, s.uv_right, noise)
    return Frame(float(s.t), np.asarray(s.q, float), m.pose, m.cov) if m.ok else m.reason


def intervals(setup: Setup, t0: float, t1: float) -> int:
    """Whole sample intervals between two frame times (steps of eq. (30))."""
    return max(1, round((t1 - t0) / setup.sample_interval))


def qmul(a, b) -> np.ndarray:
    """Hamilton product ``a ⊗ b`` of ``[x, y, z, w]`` quaternions."""
    return lmat(a) @ b


def lmat(a) -> np.ndarray:
    """``a ⊗ b = lmat(a) b``."""
    x, y, z, w = a
    return np.array([[w, -z, y, x], [z, w, -x, y], [-y, x, w, z], [-x, -y, -z, w]])


def rmat(b) -> np.ndarray:
    """``a ⊗ b = rmat(b) a`` (the paper's ``Q_v`` of eq. (33), in Hamilton form)."""
    x, y, z, w = b
    return np.array([[w, z, -y, x], [-z, w, x, y], [y, -x, w, z], [-x, -y, -z, w]])


def gmat(q) -> np.ndarray:
    """``(0, delta) ⊗ q = gmat(q) delta``: eq. (25)'s ``Q(q)`` in Hamilton form.

    Its columns are orthonormal and orthogonal to a unit ``q``."""
    v, w = np.asarray(q[:3]), q[3]
    return np.vstack([w * np.eye(3) - skew(v), -v[None, :]])


def step_rotation(k, m: float):
    """``K = (k/|k|)^m`` (m sample intervals of eq. (30)) and
    ``dphi_K / dk`` (3, 4): the left rotation vector of K per change of k.

    With ``k = Exp(phi)``: ``Exp(m (phi + J_l(phi)^-1 e)) = Exp(m J_l(m phi)
    J_l(phi)^-1 e) Exp(m phi)`` and ``e = 2 G(k)^T dk / |k|``."""
    norm = np.linalg.norm(k)
    phi = Rotation.from_quat(k / norm).as_rotvec()
    K = Rotation.from_rotvec(m * phi).as_quat()      # its sign is free: equations align
    J = m * left_jacobian(m * phi) @ np.linalg.inv(left_jacobian(phi))
    return K, (2.0 / norm) * J @ gmat(k / norm).T


@dataclass(frozen=True, eq=False)
class Attitude:
    """A frame's measured base-frame attitude at the current link errors.

    ``qm`` its quaternion, ``A = dqm/dn`` (4, 3) per rig-frame rotation
    error of the reconstruction, ``Du = dqm/du`` (4, 2n) per theta/alpha error,
    ``RT`` the rig attitude, ``J`` the (6, 4n) error Jacobian."""

    qm: np.ndarray
    A: np.ndarray
    Du: np.ndarray
    RT: np.ndarray
    T: np.ndarray
    J: np.ndarray

    def predicted(self, qm) -> Attitude:
        """The same frame with attitude ``qm`` (e.g. the model's prediction,
        where the information matrix is evaluated, not the noisy measurement)."""
        G = 0.5 * gmat(qm)
        return Attitude(qm, G @ self.RT, G @ self.J[:3, :self.Du.shape[1]], self.RT, self.T,
                        self.J)


def attitude(setup: Setup, frame: Frame, errors) -> Attitude:
    """The measured attitude of ``frame`` through the arm with link ``errors`` (4n,).

    ``R_m = R_T R_H``; a rig-frame error ``Exp(n) R_H`` is the base-frame
    ``Exp(R_T n) R_m``, and a link error ``u`` is ``Exp(Q_i(k) u) R_m``
    (eqs. (16), (27)), hence ``A = G R_T / 2`` and ``Du = G Q_i / 2``."""
    robot = setup.robot.with_errors(errors)
    T = robot.fk(frame.q)
    J = robot.error_jacobian(frame.q)
    RT = T[:3, :3]
    qm = Rotation.from_matrix(RT @ frame.H[:3, :3]).as_quat()
    G = 0.5 * gmat(qm)
    n2 = 2 * robot.n
    return Attitude(qm, G @ RT, G @ J[:3, :n2], RT, T, J)


def rotation_equation(k, m: float, prev: Attitude, cur: Attitude, n_prev, n_new, cols):
    """Eq. (33) between two frames m intervals apart, as ``h = 0 + noise``.

    ``h = K ⊗ (q_prev - A_prev n_prev) - (q_cur - A_cur n_new)``: the true
    attitudes ``q - A n`` obey ``q(k+1) = K ⊗ q(k)``, so at the true state
    h = 0 and ``-h`` at the estimate is the paper's ``Z(k+1)``. The
    reconstruction errors n enter as states (their MA(1) correlation is then
    exact). ``q_cur`` is sign-aligned with ``K ⊗ q_prev`` (docs/model.md 6(b)).

    Returns ``h`` (4,), the Jacobians w.r.t. k (4, 4), the theta/alpha
    errors ``cols`` (4, len(cols)), ``n_prev`` and ``n_new`` (4, 3 each), and
    the aligned ``q_cur``. The dependence of A on u (second order, ``u n``)
    is neglected.
    """
    K, dK = step_rotation(k, m)
    p = prev.qm - prev.A @ n_prev
    Kp = qmul(K, p)
    s = 1.0 if cur.qm @ Kp >= 0 else -1.0
    qc, Ac = s * cur.qm, s * cur.A
    h = Kp - qc + Ac @ n_new
    LK = lmat(K)
    Hk = rmat(p) @ (0.5 * gmat(K)) @ dK
    Hu = LK @ prev.Du[:, cols] - s * cur.Du[:, cols]
    return h, Hk, Hu, -LK @ prev.A, Ac, qc


def translation_point(setup: Setup, frame: Frame, att: Attitude):
    """Base-frame position of the object's feature centroid and its rig-frame
    covariance (3, 3) from the pose covariance: ``dx = -[x x] delta + d``."""
    c = setup.object_points.mean(axis=0)
    x = frame.H[:3, :3] @ c + frame.H[:3, 3]
    A = np.hstack([-skew(x), np.eye(3)])
    return att.T[:3, :3] @ x + att.T[:3, 3], A @ frame.C @ A.T


def moved_axes(J, ad) -> np.ndarray:
    """``d(D v) / d[theta, alpha]`` (3, 2n): ``D v = sum_i x_{i-1} da_{i-1} +
    z_i dd_i`` with ``ad`` (2n) the a/d errors. A theta_j or alpha_{j-1}
    error turns frames j..n about its axis (z_j or x_{j-1}), so it turns
    the ``x_{i-1}`` with i - 1 >= j and the ``z_i`` with i >= j; ``J`` is
    the (6, 4n) error Jacobian, whose rotation rows hold those axes."""
    n = J.shape[1] // 4
    X, Z = J[:3, n:2 * n], J[:3, :n]                 # x_0..x_{n-1}, z_1..z_n
    xa, zd = X * ad[:n], Z * ad[n:]
    # after[:, j] = sum over x_{i} with i > j and z_{i} with i >= j (0-based)
    tail_x = np.cumsum(xa[:, ::-1], axis=1)[:, ::-1]
    tail_z = np.cumsum(zd[:, ::-1], axis=1)[:, ::-1]
    after = np.hstack([tail_x[:, 1:], np.zeros((3, 1))]) + tail_z
    axes = np.hstack([Z, X])                  # theta_j turns about z_j, alpha_{j-1} about x_{j-1}
    return np.cross(axes.T, np.hstack([after, after]).T).T


@dataclass(frozen=True, eq=False)
class TranslationLayout:
    """How eq. (38)'s stage-2 state ``s2 = [v (cols_ad), rho (2), b_1..b_m,
    e_r (3)]`` is laid out (:func:`translation_equation`): ``E`` the (3, 2)
    basis orthogonal to the rotation axis that the centre ``Q0 = E rho`` is
    in, ``cols_ad`` the a/d errors ``v`` stands for (indices into the 2n);
    the polynomial's degree m is the setup's ``translation_degree``. Fixed
    while a stage-2 state lives, so built once per stage."""

    E: np.ndarray
    cols_ad: np.ndarray


def translation_equation(setup: Setup, cur: Frame, ref: Frame, att_cur: Attitude,
                         att_ref: Attitude, k, layout: TranslationLayout, s2):
    """Eq. (38) for the feature centroid, between the reference frame (the
    paper's t = 0) and ``cur``, as ``h = 0 + noise``::

        h = P(t) - Exp(w dt) [P(t_r) + R_T(t_r) e_r] - (I - Exp(w dt)) E rho
            - sum_i b_i (t^i I - t_r^i Exp(w dt)),     dt = t - t_r

    where ``P`` is the measured centroid through the arm at the current link
    errors (``att_*``), ``s2 = [v - v_now (cols_ad), rho (2), b_1..b_m,
    e_r (3)]`` (``layout``): the a/d corrections (``P`` is exactly linear in
    them, via ``D(t)``), the rotation centre at t = 0 as ``Q0 = E rho`` with
    ``E`` a basis orthogonal to the axis (the along-axis part is a gauge),
    the translation polynomial in absolute time and the reference frame's
    rig-frame centroid error (a state: sample 0 enters every equation).

    Returns ``h`` (3,), ``H = dh/ds2``, the noise covariance of this frame's
    centroid (base frame) and ``Hs1`` = dh/d[k (4), theta/alpha (2n)] for the
    stage-1 uncertainty.
    """
    E, cols_ad, degree = layout.E, layout.cols_ad, setup.translation_degree
    n = setup.robot.n
    nv = len(cols_ad)
    v, rho = s2[:nv], s2[nv:nv + 2]
    b = s2[nv + 2:nv + 2 + 3 * degree].reshape(degree, 3)
    e_r = s2[nv + 2 + 3 * degree:]
    t, tr = cur.t, ref.t
    K, dK = step_rotation(k, (t - tr) / setup.sample_interval)
    Rd = Rotation.from_quat(K).as_matrix()
    P, C = translation_point(setup, cur, att_cur)
    Pr, _ = translation_point(setup, ref, att_ref)
    ad = 2 * n + np.asarray(cols_ad, int)
    D, Dr = att_cur.J[3:, ad], att_ref.J[3:, ad]
    I = np.eye(3)
    w = Pr + Dr @ v + att_ref.RT @ e_r - E @ rho - sum(tr ** i * b[i - 1]
                                                       for i in range(1, degree + 1))
    h = P + D @ v - E @ rho - sum(t ** i * b[i - 1] for i in range(1, degree + 1)) - Rd @ w
    H = np.hstack([D - Rd @ Dr, -(I - Rd) @ E]
                  + [-(t ** i * I - tr ** i * Rd) for i in range(1, degree + 1)]
                  + [-Rd @ att_ref.RT])
    # stage-1 sensitivity: a point on the rig moves by -[P x] delta + d, a
    # rig-fixed vector by -[x x] delta, D v by the rotation of the axes
    n2 = 2 * n
    va = np.zeros(n2)
    va[np.asarray(cols_ad, int)] = v
    point = (-skew(P) @ att_cur.J[:3, :n2] + att_cur.J[3:, :n2]
             + moved_axes(att_cur.J, va))
    point_r = (-skew(Pr + att_ref.RT @ e_r) @ att_ref.J[:3, :n2] + att_ref.J[3:, :n2]
               + moved_axes(att_ref.J, va))
    Hs1 = np.hstack([skew(Rd @ w) @ dK, point - Rd @ point_r])
    RT = att_cur.RT
    return h, H, RT @ C @ RT.T, Hs1
