"""The early window's screening (``frame_check.screen_window``): a
window the fit cannot explain loses the one frame whose deletion explains
it; when several deletions would, nothing is guessed and the first fit
waits, while a refit deletes together the frames each beyond their own
gate (``frame_check.verdict_of``, ``full.window_fit``'s trimming)."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

import onlinecal as oc
from onlinecal.estimators.frame_check import (
    coordinates,
    deletion_drops,
    screen_window,
    verdict_of,
)
from onlinecal_sim import build_world, stream
from onlinecal_sim.faults import expected_counts, inject, standard_faults

PROBABILITY = 0.9999


@pytest.fixture
def rng():
    return np.random.default_rng(11)


def line_frames(times, offsets, rng):
    """Frames of 4 points whose 16 coordinates are ``t`` (a line of slope 1
    in time) plus unit noise plus the frame's offset (in sigma)."""
    out = []
    for t, off in zip(times, offsets):
        uv = t + off + rng.standard_normal((2, 4, 2))
        out.append(oc.Sample(float(t), np.zeros(3), uv[0], uv[1]))
    return out


def design(frames):
    return np.stack([np.ones(16 * len(frames)),
                     np.concatenate([np.full(16, s.t) for s in frames])], axis=1)


def fit_line(frames, start=None):
    """The toy model's least-squares fit: intercept and slope of the
    coordinates against time (unit sigma), in ``batch.fit``'s return shape."""
    z = np.concatenate([np.stack([s.uv_left, s.uv_right]).ravel() for s in frames])
    A = design(frames)
    coef = np.linalg.lstsq(A, z, rcond=None)[0]
    return None, coef, None, z - A @ coef


def linearise_line(frames, fitted):
    A = design(frames)
    return A, np.linalg.inv(A.T @ A)


def screen(frames):
    return screen_window(frames, fit_line, linearise_line, PROBABILITY)


def test_clean_window_is_kept_whole(rng):
    frames = line_frames(np.arange(10.0), np.zeros(10), rng)
    kept, _ = screen(frames)
    assert kept == frames and coordinates(kept) == 160


def test_the_one_frame_that_explains_the_window_goes(rng):
    """10 frames, one 10 sigma off in every coordinate (non-centrality 1600
    against a chi2(160) gate): its deletion alone explains the other nine.
    The deletion diagnostics of a linear fit are exact: each equals the drop
    of the sum of squares refitting without the frame."""
    frames = line_frames(np.arange(10.0), [0, 0, 0, 10, 0, 0, 0, 0, 0, 0], rng)
    kept, _ = screen(frames)
    assert kept == frames[:3] + frames[4:]
    fitted = fit_line(frames)
    drops = deletion_drops(fitted[3], *linearise_line(frames, fitted),
                           [coordinates([s]) for s in frames])
    refits = [fitted[3] @ fitted[3] - fit_line(frames[:k] + frames[k + 1:])[3] @
              fit_line(frames[:k] + frames[k + 1:])[3] for k in range(10)]
    np.testing.assert_allclose(drops, refits, rtol=1e-9)


def test_ambiguous_window_is_not_guessed(rng):
    """3 frames of a 2-parameter line, one off: a line through any two frame
    means explains them, so each deletion passes and the window cannot tell
    which frame is bad (the masking of a short window)."""
    frames = line_frames(np.arange(3.0), [0, 10, 0], rng)
    assert screen(frames) is None
    grown = frames + line_frames(np.arange(3.0, 10.0), np.zeros(7), rng)
    kept, _ = screen(grown)
    assert kept == grown[:1] + grown[2:]


def test_glitch_the_first_fit_cannot_place_waits_for_more_frames():
    """puma560, fault seed 6: a 1-deg glitch of joint 5 in frame 6, inside
    the 10 buffered frames; ten frames cannot tell it from others (several
    deletions explain them), so the filter starts only once the window can
    (retried when it has grown by half), without it. Every fault of the first 60 frames is counted
    under its reason (the glitch under outlier_frame) and no clean frame is
    rejected or loses a point."""
    cfg = oc.load_config(Path(__file__).resolve().parents[1] / "demos" / "puma560.toml")
    world = build_world(cfg.scenario)
    clean = list(stream(world, samples=60, noise_seed=6))
    frames, faults, origin = inject(clean, standard_faults(world), seed=6)
    glitch = [f.index for f in faults if f.kind == "joint_glitch"]
    first = cfg.filter.identification_frames(world.setup.motion_model)
    assert glitch and glitch[0] in origin[:first]
    cal = oc.Calibrator(world.setup, cfg)
    stages = [cal.step(s).stage for s in frames]
    assert stages.index("full") > 10
    assert frames[origin.index(glitch[0])].t not in [s.t for s in cal._filter._window]
    expected = expected_counts(faults)
    assert dict(cal.rejected) == {"outlier_frame": expected["outlier_frame"]}
    assert cal.points_rejected == expected["points_rejected"]


def test_every_step_relinearises_at_most_the_budget_and_fits_end(monkeypatch):
    """The early window's fits are spread over steps (``full.window_fit``):
    counted in units (a frame relinearised is one; the step's own frame is
    charged first), no step relinearises more frames than its budget
    leaves (a refit's step: its ``REFIT_SHARE`` of the budget), each fit
    ends within the window (the filter starts, the window closes by frame
    70), and a smaller budget only spreads the same kind of work over more
    steps (deterministic: a count, not a time)."""
    import dataclasses

    from onlinecal.estimators.full.schedule import REFIT_SHARE
    from onlinecal.estimators.work_units import POSE_TEST_UNITS, REFIT_START_UNITS, UPDATE_UNITS
    from onlinecal.factors.stereo_workspace import FrameWorkspace
    from onlinecal.model.config import Config
    world = build_world(Config().scenario)
    frames = list(stream(world, samples=70))
    calls = []
    rows = FrameWorkspace.fit_rows                  # a frame relinearised in a window fit
    monkeypatch.setattr(FrameWorkspace, "fit_rows", lambda *a: calls.append(1) or rows(*a))
    for budget in (26, 20):
        cal = oc.Calibrator(world.setup, dataclasses.replace(Config().filter,
                                                             step_budget=budget))
        first, refits = [], []
        for s in frames:
            calls.clear()
            initial = cal._filter.x is None
            est = cal.step(s)
            (first if initial else refits).append(len(calls))
        # the most a step can relinearise: all its budget (a refit's share)
        # but its own frame's work (a pose test while initialising, an
        # update after, and a refit's start in the step that starts it)
        share = int(budget * REFIT_SHARE)
        assert 0 < max(first) <= budget - POSE_TEST_UNITS
        assert share - UPDATE_UNITS - REFIT_START_UNITS <= max(refits) <= share - UPDATE_UNITS
        assert est.stage == "full" and not est.deferred
        assert cal._filter._window == [] and cal._filter._fitting is None


def test_frames_each_beyond_their_own_gate_go_together(rng):
    """Two of 12 frames 2.5 sigma off in every coordinate (non-centrality
    100 against a gate of chi2(16) at 1 - 1e-4 / 12, about 52): each is
    beyond its own deletion gate, and deleting either brings the window
    within its chi2(192) gate, so one frame at a time cannot tell which to
    delete (None: the first fit waits for frames). A refit's screening
    (``together``, where frames waiting for it leave the state only
    predicted) deletes both at once, and the window without them is
    explained."""
    frames = line_frames(np.arange(12.0), [0, 0, 2.5, 0, 0, 0, 0, 0, 2.5, 0, 0, 0], rng)
    fitted = fit_line(frames)
    own = [coordinates([s]) for s in frames]
    total = float(fitted[3] @ fitted[3])
    drops = deletion_drops(fitted[3], *linearise_line(frames, fitted), own)
    assert verdict_of(own, total, drops, PROBABILITY, 0) is None
    assert verdict_of(own, total, drops, PROBABILITY, 0, together=True) == (2, 8)
    kept = frames[:2] + frames[3:8] + frames[9:]
    refit = fit_line(kept)
    drops = deletion_drops(refit[3], *linearise_line(kept, refit), own[:len(kept)])
    assert verdict_of(own[:len(kept)], float(refit[3] @ refit[3]), drops, PROBABILITY, 1,
                      together=True) == "explained"


def test_a_refit_trims_a_window_of_heavy_tailed_frames(monkeypatch):
    """A continuous recording (:func:`onlinecal_sim.recording.record`, seed
    0, 60 frames, pixel cameras, ``"auto"`` noise, exact corners plus 0.5
    px) in which 12 of frames 12-59 have their noise doubled (a heavier
    tail in some frames, as tracked corners have): several refit windows
    hold frames each a little beyond their own deletion gate, each of
    whose deletions explains the rest. One deletion at a time calls them
    ambiguous and leaves the frames waiting with the state only predicted;
    the refits' trimming (``window_fit._trimmed``) deletes them
    and every refit ends with a verdict. Every frame it deletes is a
    corrupted one, and the links end consistent (chi2 99.9%)."""
    from scipy.stats import chi2

    from onlinecal.estimators.full import window_fit
    from onlinecal.model.config import Config
    from onlinecal_sim.recording import record

    rec = record(dataclasses.replace(Config().scenario, seed=0), 60, time_offset=0.0)
    setup = dataclasses.replace(rec.world.setup, rig=dataclasses.replace(
        rec.world.setup.rig, image_sigma=None))
    frames = list(rec.log(0.5, 0, setup).samples())
    rng = np.random.default_rng(1)
    bad = [k for k in range(12, 60) if rng.random() < 0.3]
    for k in bad:
        frames[k] = dataclasses.replace(frames[k], pixels=frames[k].pixels + np.sqrt(3.0) * 0.5
                                        * rng.standard_normal(frames[k].pixels.shape))
    deleted, trimmed = [], window_fit._trimmed
    monkeypatch.setattr(window_fit, "_trimmed", lambda fit, verdict, kept: deleted.extend(
        kept[k].t for k in np.atleast_1d(verdict)) or trimmed(fit, verdict, kept))
    cal = oc.Calibrator(setup, Config())
    for s in frames:
        est = cal.step(s)
    assert len(bad) == 12 and cal._filter._schedule.unexplained_at is None
    assert len(deleted) >= 2 and set(deleted) <= {frames[k].t for k in bad}
    truth = rec.world.truth()["link_errors"]
    names = [n for n in est.link_errors if est.identifiable[n]]
    err = np.array([est.link_errors[n] - truth[n] for n in names])
    assert err @ np.linalg.solve(cal.link_covariance(names), err) < chi2.ppf(0.999, len(names))
