"""Reference (numpy) functions against their compiled twins, pair by pair:
each compiled kernel that has a readable numpy counterpart computes the
same thing on the same input.

The pairs tested elsewhere, beside the equations they implement:
tests/test_ekf_kernels.py (gated update and prediction against the
textbook formulas), tests/test_two_stage_workspace.py (the two-stage
kernels against onlinecal.estimators.two_stage.equations and filterpy),
tests/test_models.py (the frame workspace against
onlinecal.model.measurement), tests/test_small_matrices.py."""

import copy

import numpy as np
import pytest

import onlinecal as oc
from onlinecal.estimators import ekf_kernels
from onlinecal.estimators.full import core as full_core
from onlinecal.estimators.gating import gate_frame, threshold
from onlinecal_sim import stream

PROBABILITY = 0.9999


def _spd(rng, n):
    A = rng.standard_normal((n, n))
    return A @ A.T / n + 0.1 * np.eye(n)


@pytest.mark.parametrize("points,outliers", [(4, 0), (4, 1), (8, 0), (8, 2), (8, 8)])
def test_points_pass_is_the_gate_frame_point_test(rng, points, outliers):
    """``ekf_kernels._points_pass`` (compiled: every point within its 4-dof
    gate) against ``gating.gate_frame``'s per-point test, on innovations
    drawn from S with some points moved 20 sigma off."""
    m = 4 * points
    for _ in range(20):
        S = _spd(rng, m)
        y = np.linalg.cholesky(S) @ rng.standard_normal(m)
        for j in rng.choice(points, outliers, replace=False):
            y[[2 * j, 2 * points + 2 * j]] += 20 * np.sqrt(S[2 * j, 2 * j])
        reference = gate_frame(y, S, PROBABILITY)
        assert ekf_kernels._points_pass(S, y, threshold(4, PROBABILITY)) == \
            bool(reference.keep.all())


@pytest.fixture(scope="module")
def running_filter(paper_world):
    """A full-information filter past its iterated frames, and the next frame."""
    setup = paper_world.setup
    cal = oc.Calibrator(setup, oc.Config())
    frames = list(stream(paper_world, samples=80))
    for s in frames[:-1]:
        cal.step(s)
    f = cal._filter
    assert f.frames >= f.identify_after + f.cfg.iterated_frames
    return f, frames[-1]


def test_the_compiled_update_equals_the_general_path(running_filter, monkeypatch):
    """One frame through the full estimator's compiled update
    (``ekf_kernels.gated_update``) and, from the same state, through its
    general numpy path (forced by a compiled gate that reports a point beyond
    it; every point is within the numpy gate, one iteration): the same state,
    covariance and NIS to rounding."""
    f, frame = running_filter
    f.predict(frame.t)
    compiled, general = copy.deepcopy(f), copy.deepcopy(f)
    nis_c = compiled.update(frame)
    empty = (np.empty(0), np.empty((0, 0)))
    monkeypatch.setattr(full_core, "gated_update",
                        lambda *a: (ekf_kernels.POINT, np.inf, *empty))
    nis_g = general.update(frame)
    assert not isinstance(nis_c, str) and not isinstance(nis_g, str)
    assert nis_c[1] == nis_g[1] and np.isclose(nis_c[0], nis_g[0], rtol=1e-9)
    assert np.allclose(compiled.x, general.x, rtol=1e-9, atol=1e-12 * np.abs(f.x).max())
    assert np.allclose(compiled.R, general.R, rtol=0, atol=1e-12)
    scale = np.sqrt(np.outer(np.diag(general.P), np.diag(general.P)))
    assert np.abs(compiled.P - general.P).max() <= 1e-9 * scale.max()
    assert np.all(np.abs(compiled.P - general.P) <= 1e-8 * scale)


def _unit(rng):
    q = rng.standard_normal(4)
    return q / np.linalg.norm(q)


@pytest.mark.parametrize("pair", ["skew", "gmat", "lmat", "rmat", "left_jacobian", "rotvec"])
def test_two_stage_helpers_equal_their_references(rng, pair):
    """The two-stage kernels' small helpers against the readable references
    they stand for (onlinecal.numerics.rotations, two_stage.equations, scipy).
    The matrix builders are exact element placements; the left Jacobian is
    the same closed form arranged as products (to rounding), down to the
    series branch below |phi| = 1e-2."""
    from scipy.spatial.transform import Rotation

    from onlinecal.estimators.two_stage import equations
    from onlinecal.estimators.two_stage import kernels as k
    from onlinecal.numerics import rotations
    for scale in (1.0, 1e-3):
        v, q = scale * rng.standard_normal(3), _unit(rng)
        if pair == "skew":
            assert np.array_equal(k._skew(v), rotations.skew(v))
        elif pair in ("gmat", "lmat", "rmat"):
            ref = getattr(equations, pair)(q)
            assert np.allclose(getattr(k, f"_{pair}")(q), ref, rtol=0, atol=1e-16)
        elif pair == "left_jacobian":
            assert np.allclose(k._left_jacobian(v), rotations.left_jacobian_vector(v),
                               rtol=1e-14, atol=1e-16)
        else:
            q = Rotation.from_rotvec(v).as_quat()
            assert np.allclose(k.rotvec(q), v, rtol=1e-12, atol=1e-18)


def test_two_stage_rank_rows_equal_the_reference_rank_test(paper_world):
    """Stage 2's rank test at the switch, its rows from the compiled
    stage-2 step (spread over steps), against
    ``two_stage.identifiability.translation_identifiability`` (the
    equations in numpy) on the same frames: the same verdicts, and the
    residual ratios to 1e-8 (rounding through a whitening and a QR-like sweep)."""
    import dataclasses

    from onlinecal.estimators.two_stage.identifiability import translation_identifiability
    cfg = dataclasses.replace(oc.Config().filter, estimator="two_stage")
    cal = oc.Calibrator(paper_world.setup, cfg)
    f = cal._filter
    run = iter(stream(paper_world, samples=cfg.stage_switch + 20))
    for _ in range(cfg.stage_switch):
        cal.step(next(run))
    frames, k = list(f._frames), f.rotation.k            # stage 1 waits during the switch
    while f._ident2 is None:
        cal.step(next(run))
    ref = translation_identifiability(paper_world.setup, frames[0], frames[1:], k,
                                      cfg.identifiability_threshold)
    assert f._ident2.identifiable == ref.identifiable
    for name, ratio in ref.ratio.items():
        assert abs(f._ident2.ratio[name] - ratio) <= 1e-8 * max(1.0, ratio), name


def test_two_stage_stage1_rank_rows_equal_the_reference_rank_test(paper_world):
    """Stage 1's rank test at its start, its rows from one compiled kernel
    per pair of frames (``two_stage.identifiability.rotation_rank``) and its
    k from the compiled mean rate, against
    ``two_stage.identifiability.rotation_identifiability`` (the equations in
    numpy, attitudes from ``equations.attitude``) on the same frames: the
    same verdicts, and the residual ratios to 1e-8 (rounding through a
    whitening and a QR-like sweep)."""
    import dataclasses

    from scipy.spatial.transform import Rotation

    from onlinecal.estimators.two_stage.equations import attitude, intervals, lmat
    from onlinecal.estimators.two_stage.identifiability import (
        rotation_identifiability,
        rotation_rank,
    )
    cfg = dataclasses.replace(oc.Config().filter, estimator="two_stage")
    cal = oc.Calibrator(paper_world.setup, cfg)
    f = cal._filter
    run = iter(stream(paper_world, samples=30))
    while f.rotation is None:
        cal.step(next(run))
    frames = [f.ws.frame(s) for s in stream(paper_world, samples=cfg.identification_frames(
        paper_world.setup.motion_model))]
    e = np.zeros(4 * paper_world.setup.robot.n)
    atts = [attitude(paper_world.setup, fr, e) for fr in frames]
    # k from the averaged relative rotations, through scipy
    rel = [Rotation.from_quat(lmat(b.qm) @ (a.qm * [-1, -1, -1, 1])).as_rotvec()
           / intervals(paper_world.setup, fa.t, fb.t)
           for a, b, fa, fb in zip(atts, atts[1:], frames, frames[1:])]
    assert np.allclose(f.k0, Rotation.from_rotvec(np.mean(rel, axis=0)).as_quat(), rtol=0,
                       atol=1e-15)
    ref = rotation_identifiability(paper_world.setup, frames, atts, f.k0,
                                   cfg.identifiability_threshold)
    assert f._ident1.identifiable == ref.identifiable
    for name, ratio in ref.ratio.items():
        assert abs(f._ident1.ratio[name] - ratio) <= 1e-8 * max(1.0, ratio), name
    new, carried = rotation_rank(paper_world.setup, frames,
                                 [f.ws.attitude(fr, e) for fr in frames], f.k0,
                                 cfg.identifiability_threshold)
    assert new.ratio == f._ident1.ratio and carried == f._carried == ()
