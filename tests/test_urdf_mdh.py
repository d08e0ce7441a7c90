"""A modified-DH arm written as a URDF and read through the URDF path
(``[robot] urdf``: the chain's ``J.x .. J.offset`` error model) against
the same arm's MDH table (``theta, alpha, a, d``), on the paper arm, the
PUMA 560 and the Panda, with one simulated pose-device log for both.

The two error models are two parameterisations of the same arm, so their
parameter vectors are not comparable; what is compared is what does not
depend on the parameterisation:

* the forward kinematics;
* the error Jacobian: each MDH column is a fixed combination of the
  chain's columns (``theta_i`` is ``joint_i.offset``, ``d_i`` is
  ``joint_i.z``, ``alpha_{i-1}`` and ``a_{i-1}`` are a rotation about and a
  translation along ``x_{i-1}`` on the left of joint i's origin, which the
  origin's six corrections carry as ``Ad(origin^-1)`` of that twist);
* the calibration's result in the measurements' space: the predicted
  measurements of the maximum-likelihood fit, their 1-sigma, their
  Cramér-Rao bound (the whitened projector onto the span of the
  identifiable columns at the truth), and the calibrated tool poses' RMS
  error against the truth.

Where both models identify the same number of parameters (paper arm,
Panda: 4n + 6) they span the same space and all of these agree to 1e-9
relative. The PUMA's joints 2 and 3 are parallel: MDH cannot express the
tilt of joint 3 about the common normal (its ``d2`` and ``d3`` columns
coincide), so the chain identifies one parameter more (30 against 29).
There the MDH model is a sub-model of the chain: its span lies in the
chain's, the chain's bound exceeds the MDH one by exactly one whitened
dimension, and both fits reproduce noise-free data of an MDH truth.
"""

import dataclasses

import numpy as np
import pytest

import onlinecal as oc
from onlinecal.estimators.device.fit import fit_device, whiten
from onlinecal.factors.device import DeviceFactor
from onlinecal.io.urdf import robot_urdf
from onlinecal.model.chain import JointChain
from onlinecal.model.devices import DeviceSetup, Measurement
from onlinecal_sim.devices import DeviceScenario, build_device_world

ARMS = ("paper_arm", "puma560", "panda")
#: both models identify 4n + 6 (pose device, both poses unknown)
SAME_SPAN = ("paper_arm", "panda")
TOLERANCE = 1e-9


@pytest.fixture(scope="module")
def arms(tmp_path_factory):
    """name -> (world of the MDH setup, the same setup with the arm as a URDF)."""
    folder = tmp_path_factory.mktemp("mdh_urdf")
    out = {}
    for name in ARMS:
        world = build_device_world(DeviceScenario(robot=name, kind="pose", samples=120, seed=5))
        robot = oc.robots.BUILTIN[name]()
        path = folder / f"{name}.urdf"
        path.write_text(robot_urdf(robot))
        data = world.setup.to_dict()       # the rig mount and on_flange: [measurement.on_flange]
        data["robot"] = {"urdf": str(path), "base_link": "base", "tip_link": f"link{robot.n}"}
        out[name] = world, DeviceSetup.from_dict(data, "mdh as urdf")
    return out


def _ml(setup, frames):
    """The ML fit, polished by three Gauss-Newton steps on its identifiable
    parameters: Levenberg-Marquardt stops when the cost falls by less than
    1e-10 of itself, which leaves ~1e-9 of the correction."""
    fit = fit_device(setup, frames)
    factor, e = DeviceFactor(setup), fit.errors.copy()
    for _ in range(3):
        w = whiten(factor, frames, e, fit.sigmas)
        H = w.J.reshape(-1, w.J.shape[-1])[:, fit.active]
        e[fit.active] += np.linalg.lstsq(H, w.r.ravel(), rcond=None)[0]
    return dataclasses.replace(fit, errors=e)


def _whitened_residual(factor, a, b):
    """(N, m) residual of prediction ``a`` against ``b`` over the setup's sigmas."""
    return factor.residual(a, b) / factor.sigmas({"sigma_position": 1e-4,
                                                  "sigma_rotation": 1e-3})


def _projector(setup, frames, errors, active):
    """The whitened Cramér-Rao bound of the predictions at ``errors``: the
    projector onto the span of the identifiable columns, (N m, N m)."""
    w = whiten(DeviceFactor(setup), frames, errors, {"sigma_position": 1e-4,
                                                     "sigma_rotation": 1e-3})
    Q = np.linalg.qr(w.J.reshape(-1, w.J.shape[-1])[:, active])[0]
    return Q @ Q.T


def _prediction_std(setup, fit, q):
    """(N, m) 1-sigma of the predicted measurements of ``fit`` (its covariance)."""
    _, H = DeviceFactor(setup).linearise(fit.errors, q)
    H = H[..., fit.active]
    return np.sqrt(np.einsum("kij,jl,kil->ki", H, fit.covariance, H))


def _mdh_as_chain_columns(robot):
    """(7n, 4n): the MDH columns as combinations of the chain's (module doc)."""
    n = robot.n
    origins = JointChain.from_robot(robot).origins
    L = np.zeros((7 * n, 4 * n))
    ex = np.array([1.0, 0.0, 0.0])
    for i in range(n):
        R, p = origins[i][:3, :3], origins[i][:3, 3]
        L[7 * i + 6, i] = 1.0                                   # theta_i: the offset
        L[7 * i + 2, 3 * n + i] = 1.0                           # d_i: z
        L[7 * i + 3:7 * i + 6, n + i] = R.T @ ex                # alpha_{i-1}: rotation
        L[7 * i:7 * i + 3, n + i] = R.T @ np.cross(ex, p)       # ... about x_{i-1} at o_{i-1}
        L[7 * i:7 * i + 3, 2 * n + i] = R.T @ ex                # a_{i-1}: along x_{i-1}
    return L


@pytest.mark.parametrize("name", ARMS)
def test_fk_and_the_error_jacobian_are_the_mdh_ones(arms, name):
    world, urdf = arms[name]
    mdh = world.setup
    Q = np.random.default_rng(1).uniform(-np.pi, np.pi, (200, mdh.robot.n))
    A, B = mdh.robot.fk(Q), urdf.robot.fk(Q)
    assert np.abs(A[:, :3, :3] - B[:, :3, :3]).max() <= TOLERANCE
    assert np.abs(A[:, :3, 3] - B[:, :3, 3]).max() <= TOLERANCE * mdh.robot.reach()
    Jm = mdh.robot.error_jacobian(Q)
    Jc = urdf.robot.error_jacobian(Q) @ _mdh_as_chain_columns(mdh.robot)
    scale = np.linalg.norm(Jm, axis=-2)                          # each column's size
    assert np.all(np.linalg.norm(Jc - Jm, axis=-2) <= TOLERANCE * scale)


@pytest.mark.parametrize("name", SAME_SPAN)
def test_the_calibration_is_the_mdh_one_in_the_measurements(arms, name):
    """Same log, ML fit by each model: same identifiable count, same
    predictions, 1-sigma, bound and tool-pose RMS. The online filters
    differ beyond 1e-9 (their priors are set per parameter, and they
    linearise at different points): their predictions agree within 1e-3 of
    the predictions' 1-sigma."""
    world, urdf = arms[name]
    mdh, q = world.setup, world.q
    frames = world.frames(0)
    fm, fu = _ml(mdh, frames), _ml(urdf, frames)
    assert fm.active.size == fu.active.size == 4 * mdh.robot.n + 6
    factor = DeviceFactor(mdh)
    nominal = factor.predict(np.zeros(mdh.parameters().size), q)
    truth = factor.predict(world.true_errors, q)
    pm, pu = factor.predict(fm.errors, q), DeviceFactor(urdf).predict(fu.errors, q)
    correction = np.abs(_whitened_residual(factor, pm, nominal)).max()
    assert np.abs(_whitened_residual(factor, pu, pm)).max() <= TOLERANCE * correction
    rms = [np.sqrt(np.mean(_whitened_residual(factor, p, truth) ** 2)) for p in (pm, pu)]
    # |RMS(a) - RMS(b)| <= max|a - b|: the predictions' agreement bounds it
    assert abs(rms[1] - rms[0]) <= TOLERANCE * correction
    sm, su = _prediction_std(mdh, fm, q), _prediction_std(urdf, fu, q)
    assert np.abs(su / sm - 1).max() <= TOLERANCE
    gauge = [_ml(s, [Measurement(f.t, f.q, z) for f, z in zip(frames, truth)])
             for s in (mdh, urdf)]
    Pm = _projector(mdh, frames, gauge[0].errors, gauge[0].active)
    Pu = _projector(urdf, frames, gauge[1].errors, gauge[1].active)
    assert np.abs(Pu - Pm).max() <= TOLERANCE
    online = []
    for setup in (mdh, urdf):
        cal = oc.Calibrator(setup)
        for f in frames:
            cal.step(f)
        online.append(DeviceFactor(setup).predict(cal.filter.e, q))
    gap = factor.residual(online[1], online[0]) / sm
    assert np.abs(gap).max() <= 1e-3


def test_the_puma_mdh_model_is_a_sub_model_of_its_chain(arms):
    """Parallel joints 2 and 3: the chain identifies 4n + 6 = 30, MDH 29;
    the chain's whitened bound is the MDH one plus one dimension (the
    projectors' difference has one eigenvalue 1, the others 0), and on
    noise-free data of the MDH truth both fits reproduce the measurements."""
    world, urdf = arms["puma560"]
    mdh, q = world.setup, world.q
    factor = DeviceFactor(mdh)
    truth = factor.predict(world.true_errors, q)
    clean = [Measurement(float(k), q[k], z) for k, z in enumerate(truth)]
    fm, fu = _ml(mdh, clean), _ml(urdf, clean)
    assert (fm.active.size, fu.active.size) == (4 * 6 + 5, 4 * 6 + 6)
    nominal = factor.predict(np.zeros(mdh.parameters().size), q)
    correction = np.abs(_whitened_residual(factor, truth, nominal)).max()
    for setup, fit in ((mdh, fm), (urdf, fu)):
        pred = DeviceFactor(setup).predict(fit.errors, q)
        assert np.abs(_whitened_residual(factor, pred, truth)).max() <= TOLERANCE * correction
    D = _projector(urdf, clean, fu.errors, fu.active) - _projector(mdh, clean, fm.errors,
                                                                   fm.active)
    eig = np.linalg.eigvalsh(D)
    assert abs(eig[-1] - 1.0) <= TOLERANCE
    assert np.abs(eig[:-1]).max() <= TOLERANCE
