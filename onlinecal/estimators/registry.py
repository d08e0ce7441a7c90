"""Which estimator runs a sensor's frames (the factor says, by name), built
with the factor's noise model."""

from __future__ import annotations

__all__ = ["build_estimator"]


def build_estimator(factor, setup, cfg):
    """The estimator that runs ``factor``'s frames under ``cfg``
    (``factor.estimator(cfg)``): the full-information filter, Kay's two
    stages or the device filter, with the factor's noise model. Each is
    imported when chosen (the two stages' kernels load only for them)."""
    name = factor.estimator(cfg)
    if name == "device":
        from .device.filter import DeviceFilter
        return DeviceFilter(factor, setup, cfg)
    if name == "full":
        from .full.filter import FullInformationFilter
        return FullInformationFilter(factor, setup, cfg, factor.noise(cfg))
    from .two_stage.filter import TwoStageFilter
    return TwoStageFilter(factor, setup, cfg, factor.noise(cfg))
