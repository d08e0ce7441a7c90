"""One factor per sensor (docs/architecture.md): each sensor's measurement
model, with its frame validation, noise, linearisation, gate units and
checkpoint record, behind one protocol (:class:`.base.Factor`). The
calibrator and the estimators reach a sensor only through its factor."""

from __future__ import annotations

from ..model.cameras import CameraRig
from ..model.config import FilterConfig
from ..model.devices import DeviceSetup
from .base import Factor
from .device import DeviceFactor
from .pixels import PixelFactor
from .stereo import StereoFactor

__all__ = ["DeviceFactor", "Factor", "PixelFactor", "StereoFactor", "factor_for"]


def factor_for(setup, cfg: FilterConfig | None = None) -> Factor:
    """The factor of ``setup``'s sensor: a device's (``[measurement]``), pixel
    cameras' (``[[camera]]``) or a stereo rig's (``[stereo]``); ``cfg`` the
    filter config the frames are validated for (None: the defaults)."""
    if isinstance(setup, DeviceSetup):
        return DeviceFactor(setup)
    if isinstance(setup.rig, CameraRig):
        return PixelFactor(setup, cfg)
    return StereoFactor(setup)
