"""The full estimator's change test (onlinecal.estimators.full.changes): its
innovation sums against the fit of every frame on a linear model, a
knocked joint offset of the stereo paper arm detected, named and sized, no
alarm on a steady arm, a gross outlier frame leaving the state as without
the test, and checkpoint/restore across a knock."""

import dataclasses

import numpy as np
import pytest
from restore import stepped_twins

import onlinecal as oc
from onlinecal.estimators.change import hypotheses, jump_statistics
from onlinecal.estimators.full.changes import add_frame, no_evidence
from onlinecal_sim import build_world, demo_config, stream
from onlinecal_sim.faults import inject, standard_faults

KNOCK = np.radians(0.2)           # the knock: 0.2 degree on one joint offset
AT = 80                           # at frame (and second: sample interval 1 s)


def test_innovation_sums_match_the_fit_of_every_frame():
    """A static linear state filtered frame by frame (no motion block): the
    hypotheses from its innovations equal those of the fit of every frame
    (the same likelihood ratio, module doc), and the innovations' whitened
    squares are the fit's residual squares plus its prior term."""
    rng = np.random.default_rng(5)
    k, W, m, r2 = 4, 6, 3, 0.25
    P0 = np.diag(rng.uniform(0.5, 2.0, k))
    x, P, ev = np.zeros(k), P0, no_evidence(k, k)
    A, z = [rng.normal(size=(m, k)) for _ in range(W)], [rng.normal(size=m) for _ in range(W)]
    for t, (H, zi) in enumerate(zip(A, z)):
        y = zi - H @ x
        ev, _ = add_frame(ev, (np.zeros((0, 0)), y, H, P, r2, float(t)), np.arange(k), True)
        S = H @ P @ H.T + r2 * np.eye(m)
        K = P @ H.T @ np.linalg.inv(S)
        x, P = x + K @ y, (np.eye(k) - K @ H) @ P
    h = hypotheses(ev.G, ev.C, ev.raw, 1.0 - np.diagonal(ev.phi, axis1=1, axis2=2),
                   float(ev.squares.sum()), int(ev.rows.sum()))
    s = np.sqrt(r2)
    batch = jump_statistics([H / s for H in A], [(zi - H @ x) / s for H, zi in zip(A, z)], P)
    for name in ("l", "size", "std", "shift"):
        assert np.allclose(getattr(h, name), getattr(batch, name), rtol=1e-8, atol=1e-12), name
    assert h.rows == batch.rows and np.array_equal(h.frames, batch.frames)
    prior_term = x @ np.linalg.solve(P0, x)
    assert np.allclose(h.left + h.l, batch.left + batch.l + prior_term, rtol=1e-10)


def paper_run(seed, parameter=None, samples=AT + 15, probability=None):
    """The stereo paper scenario (a knock of ``parameter`` at frame AT, or
    none) through the full estimator: ``(world, calibrator, estimates)``."""
    cfg = demo_config("paper")
    knocks = () if parameter is None else ((float(AT), parameter, KNOCK),)
    cfg = dataclasses.replace(cfg, scenario=dataclasses.replace(
        cfg.scenario, samples=samples, seed=seed, knocks=knocks))
    if probability is not None:
        cfg = dataclasses.replace(cfg, filter=dataclasses.replace(
            cfg.filter, change_probability=probability))
    world = build_world(cfg.scenario)
    cal = oc.Calibrator(world.setup, cfg)
    return world, cal, [cal.step(s) for s in stream(world)]


@pytest.mark.parametrize("seed, parameter", [(0, "theta2"), (1, "theta3")])
def test_a_knocked_joint_offset_is_detected_named_and_sized(seed, parameter):
    """Detected within 10 frames of the knock, the right joint named, the
    jump within 3 sigma of the truth (3 sigma per seed: one seed in 20 lies
    beyond 2 sigma by design; benchmarks/drift.py --full measures the
    2-sigma rate), every later frame used, and the final estimate within 3
    sigma of the moving truth."""
    world, cal, steps = paper_run(seed, parameter)
    changed = [k for k, est in enumerate(steps) if est.health == "changed"]
    assert len(changed) == 1 and AT <= changed[0] < AT + 10
    change = steps[changed[0]].change
    assert change["parameters"] == [parameter] and change["frame"] == AT
    assert abs(change["size"][parameter] - KNOCK) < 3 * change["std"][parameter]
    assert cal.changes == [change]
    assert all(est.accepted for est in steps[changed[0]:])
    truth = world.truth_errors([float(len(steps) - 1)])[0, world.truth_names.index(parameter)]
    final = steps[-1]
    assert abs(final.link_errors[parameter] - truth) < 3 * final.link_std[parameter]


def test_no_test_at_zero_probability():
    """change_probability 0: no test, the knock stays unexplained."""
    _, cal, steps = paper_run(0, "theta2", probability=0.0)
    assert cal.changes == [] and not any(est.health == "changed" for est in steps)
    assert cal._filter._evidence is None


def test_no_false_alarm_on_a_steady_arm():
    """300 steady frames at the default change_probability 1e-4: at most
    0.03 false alarms expected (the Bonferroni bound), so none on this seed."""
    _, cal, steps = paper_run(4, samples=300)
    assert cal.changes == [] and not any(est.health == "changed" for est in steps)


def test_a_gross_outlier_frame_leaves_the_state_as_without_the_test():
    """The simulator's standard faults (gross outliers among them) on a
    steady arm: the frames the gate rejects feed the test and are held, yet
    every estimate is bit-identical to the run without the test."""
    cfg = dataclasses.replace(demo_config("paper").scenario, samples=200, seed=2)
    world = build_world(cfg)
    frames, _, _ = inject(stream(world), standard_faults(world), seed=3)
    runs = []
    for probability in (1e-4, 0.0):
        fc = dataclasses.replace(oc.Config().filter, change_probability=probability)
        cal = oc.Calibrator(world.setup, fc)
        runs.append([cal.step(f) for f in frames])
    assert sum(est.reason == "outlier_frame" for est in runs[0][80:]) > 0
    for a, b in zip(*runs):
        assert a.accepted == b.accepted and a.health == b.health
        assert np.array_equal(a.errors, b.errors) and np.array_equal(a.covariance, b.covariance)


@pytest.mark.parametrize("split", [AT - 3, AT + 1])
def test_checkpoint_restore_is_bit_identical_across_a_knock(split):
    cfg = dataclasses.replace(demo_config("paper").scenario, samples=AT + 8, seed=0,
                              knocks=((float(AT), "theta2", KNOCK),))
    world = build_world(cfg)
    a, pairs = stepped_twins(world.setup, list(stream(world)), split)
    for x, y in pairs:
        assert x.health == y.health and x.change == y.change and x.accepted == y.accepted
        assert np.array_equal(x.errors, y.errors)
        assert np.array_equal(x.covariance, y.covariance)
    assert len(a.changes) == 1
