"""A calibrator and its restored checkpoint stepped side by side (shared by
the test modules)."""

import onlinecal as oc


def stepped_twins(setup, frames, split: int):
    """Step a calibrator through ``frames[:split]``, restore its checkpoint,
    then step both through the rest; returns the original and the
    ``(original, restored)`` estimate pairs."""
    a = oc.Calibrator(setup)
    for f in frames[:split]:
        a.step(f)
    b = oc.Calibrator.restore(a.checkpoint())
    return a, [(a.step(f), b.step(f)) for f in frames[split:]]
