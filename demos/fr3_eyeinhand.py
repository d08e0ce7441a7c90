"""Import the Franka Research 3 eye-in-hand data set into a device log.

    python demos/fr3_eyeinhand.py fr3_eyeinhand.npz LOGDIR
    onlinecal calibrate LOGDIR --holdout 0.2

The data set (``shared/data/fr3_eyeinhand``): 114 frames of the arm's
joint angles and the pose of a camera on its flange in the frame of a
board fixed on the table (``camera_poses``: camera -> board, metres).
The log measures ``pose`` with the sensor on the flange: the board's pose
in the camera frame, the inverse of each camera pose. Nominal values, as
the data set states them (hand-measured, not calibrated):

* Franka's modified-DH table (theta_i = q_i), flange ``Tz(0.107)`` from
  frame {7};
* the camera in the flange frame: 90 deg about z, (94.5, -9.0, 40.55) mm;
* the board in the base frame: no rotation, (0.66025, -0.5905, -0.0097) m.

The noise of the camera poses is not stated: both sigmas are "auto".
The controller's own flange poses (``tcp_poses``) come from its nominal
model and are not measurements; they are not imported.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from onlinecal.io.logs import write_device_log
from onlinecal.model.devices import DeviceSetup
from onlinecal.numerics.rotations import invert

#: Franka Research 3, modified DH (Craig), metres
ALPHA = [0.0, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2]
A = [0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088]
D = [0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0]
FLANGE = 0.107
CAMERA_IN_FLANGE = {"translation": [0.0945, -0.009, 0.04055],
                    "quaternion": [0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)]}
BOARD_IN_BASE = {"translation": [0.66025, -0.5905, -0.0097], "quaternion": [0.0, 0.0, 0.0, 1.0]}


def fr3_setup() -> DeviceSetup:
    """The nominal world of the data set (module doc)."""
    return DeviceSetup.from_dict({
        "robot": {"alpha": ALPHA, "a": A, "theta_offset": [0.0] * 7, "d": D,
                  "mount": {"translation": [0.0, 0.0, FLANGE], "quaternion": [0, 0, 0, 1.0]}},
        "measurement": {"kind": "pose", "sensor": "flange", "sigma_position": "auto",
                        "sigma_rotation": "auto", "on_flange": CAMERA_IN_FLANGE,
                        "in_world": BOARD_IN_BASE}},
        "fr3_eyeinhand")


def import_fr3(npz, logdir) -> int:
    """Write the log; returns the number of frames."""
    with np.load(npz) as data:
        q = np.asarray(data["joint_positions"], float)
        camera_in_board = np.asarray(data["camera_poses"], float)
    board_in_camera = invert(camera_in_board)
    write_device_log(logdir, fr3_setup(), np.arange(q.shape[0], dtype=float), q,
                     board_in_camera)
    return q.shape[0]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("npz", help="fr3_eyeinhand.npz")
    p.add_argument("logdir", help="log directory to write")
    args = p.parse_args(argv)
    n = import_fr3(args.npz, args.logdir)
    print(f"wrote {args.logdir}: {n} frames, pose of the board in the camera frame")
    return 0


if __name__ == "__main__":
    sys.exit(main())
