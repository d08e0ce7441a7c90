"""onlinecal: online kinematic self-calibration of a serial arm from a stereo
rig on its end-effector watching a freely moving object (Kay 1995, and beyond).

Conventions, fixed for the whole package (see docs/formats.md):

* modified DH (Craig): ``A_i = Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta_i) Tz(d_i)``,
  ``theta_i = q_i + theta_offset_i``;
* link parameters ``theta{i} alpha{i-1} a{i-1} d{i}``, vectors ordered
  ``theta1..n, alpha0..n-1, a0..n-1, d1..n``;
* radians and the robot's length unit everywhere in the API and in files;
* quaternions Hamilton, scalar last ``[x, y, z, w]`` (scipy);
* frames: base {0}, links {1..n}, the stereo-rig frame reached from {n} by
  the fixed mount ``A_{n+1}``; a camera's z is its optical axis, x right,
  y down, and an image point is ``f * (x / z, y / z)``.


The public names load on first use (PEP 562): ``import onlinecal`` and the
command line's argument parsing import neither numba nor the kernels, OpenCV
or Rerun. The kernels' cache locators (``numerics.kernel_cache``) are set up
by the packages that hold kernels, before any is decorated.
"""

from importlib import import_module

from .errors import CheckpointError, ConfigError, LogError, OnlinecalError, SetupError

__version__ = "0.1.0"

#: each lazily loaded public name and the module that defines it
_LAZY = {
    "Calibrator": "calibrator",
    "Camera": "model.cameras",
    "CameraRig": "model.cameras",
    "Config": "model.config",
    "DeviceSetup": "model.devices",
    "Estimate": "estimate",
    "Measurement": "model.devices",
    "NoiseModel": "model.noise",
    "ObjectMotion": "model.motion",
    "PoseMeasurement": "model.reconstruction",
    "RobotModel": "model.kinematics",
    "Sample": "model.sample",
    "Setup": "model.setup",
    "StereoRig": "model.stereo",
    "load_config": "model.config",
    "load_setup": "model.setup",
    "reconstruct_pose": "model.reconstruction",
    "robots": "model.robots",
}


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'onlinecal' has no attribute {name!r}")
    loaded = import_module(f".{module}", __name__)
    value = loaded if module.endswith(f".{name}") else getattr(loaded, name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "Calibrator", "Camera", "CameraRig", "CheckpointError", "Config", "ConfigError",
    "DeviceSetup", "Estimate", "LogError", "Measurement", "NoiseModel", "ObjectMotion",
    "OnlinecalError", "PoseMeasurement", "RobotModel", "Sample", "Setup", "SetupError",
    "StereoRig", "__version__", "load_config", "load_setup", "reconstruct_pose", "robots",
]
