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
"""

# first: numba's cache locators for the package, before any kernel is decorated
from .numerics import kernel_cache  # noqa: F401  # isort: skip
from .calibrator import Calibrator
from .errors import CheckpointError, ConfigError, LogError, OnlinecalError, SetupError
from .estimate import Estimate
from .model import robots
from .model.cameras import Camera, CameraRig
from .model.config import Config, load_config
from .model.devices import DeviceSetup, Measurement
from .model.kinematics import RobotModel
from .model.motion import ObjectMotion
from .model.noise import NoiseModel
from .model.reconstruction import PoseMeasurement, reconstruct_pose
from .model.sample import Sample
from .model.setup import Setup, load_setup
from .model.stereo import StereoRig

__version__ = "0.1.0"

__all__ = [
           "Calibrator",
           "Camera",
           "CameraRig",
           "CheckpointError",
           "Config",
           "ConfigError",
           "DeviceSetup",
           "Estimate",
           "LogError",
           "Measurement",
           "NoiseModel",
           "ObjectMotion",
           "OnlinecalError",
           "PoseMeasurement",
           "RobotModel",
           "Sample",
           "Setup",
           "SetupError",
           "StereoRig",
           "__version__",
           "load_config",
           "load_setup",
           "reconstruct_pose",
           "robots",
]
