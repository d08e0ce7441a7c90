"""The estimators' contract (onlinecal.estimators.contract): every estimator
provides what the calibrator calls, and StepResult reads an update's outcome."""

import dataclasses

import numpy as np
import pytest

import onlinecal as oc
from onlinecal.estimators.contract import Estimator, StepResult, evolved
from onlinecal_sim import stream
from onlinecal_sim.devices import DeviceScenario, build_device_world


@pytest.mark.parametrize("estimator", ["full", "two_stage", "device"])
def test_every_estimator_keeps_the_contract(paper_world, estimator):
    cfg = oc.Config()
    if estimator == "device":
        world = build_device_world(DeviceScenario(samples=60))
        setup, frames = world.setup, world.frames()
    else:
        cfg = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter,
                                                                  estimator=estimator))
        setup, frames = paper_world.setup, list(stream(paper_world, samples=60))
    cal = oc.Calibrator(setup, cfg)
    f = cal._filter
    assert isinstance(f, Estimator)
    results = [f.step(s) for s in frames]
    assert all(isinstance(r, StepResult) for r in results)
    used = [r for r in results if r.reason is None and r.nis is not None]
    # dof: 4 per point used (full); eq. (33)'s 3, with eq. (38)'s 3 from the
    # switch (two_stage); a pose's 6 (device)
    dofs = {r.dof for r in used}
    assert used and (dofs <= {3, 6} if estimator == "two_stage" else {6} if estimator == "device"
                     else all(d % 4 == 0 and d >= 12 for d in dofs))
    assert (f.layout is None) == (estimator == "device") == (f.motion_point() is None)
    params, slots = f.link_slots()
    assert params.size == slots.size and f.x is not None and f.P.shape == (f.dim, f.dim)
    assert len(f.state_names) == f.dim


def test_step_result_reads_an_outcome():
    assert StepResult.of("outlier_frame") == StepResult(reason="outlier_frame")
    assert StepResult.of(None) == StepResult()
    r = StepResult.of((12.5, 16), points_dropped=1, late_rejected=2)
    assert (r.reason, r.nis, r.dof, r.points_dropped, r.late_rejected) == (None, 12.5, 16, 1, 2)
    with pytest.raises(AttributeError):
        r.nis = 0.0                                       # frozen
    assert not hasattr(r, "__dict__") and np.isfinite(r.nis)


def test_evolved_equals_dataclasses_replace():
    """The work records' fast replace gives what ``dataclasses.replace``
    gives, leaves the record it copies alone, stays frozen, and refuses an
    unknown field as that does."""
    from onlinecal.estimators.full.window_fit import WindowFit
    from onlinecal.estimators.two_stage.filter import SwitchReplay
    a = np.arange(3.0)
    records = [(WindowFit(0.0, np.eye(3), a, a, a, a, a, np.eye(3), a, a, True, True),
                {"done": 3, "A": np.eye(2), "passes": 2}),
               (SwitchReplay(5, {"x": a}), {"phase": "replay", "done": 1})]
    for record, changes in records:
        before = dict(vars(record))
        new, ref = evolved(record, **changes), dataclasses.replace(record, **changes)
        assert type(new) is type(ref) and vars(new).keys() == vars(ref).keys()
        assert all(vars(new)[k] is vars(ref)[k] for k in vars(ref))
        assert vars(record) == before
        with pytest.raises(dataclasses.FrozenInstanceError):
            new.done = 0
        with pytest.raises(TypeError, match="no field"):
            evolved(record, not_a_field=1)

