"""Calibration files users already have ([cameras] file): OpenCV
FileStorage (stereoCalibrate's K1 D1 K2 D2 R T, one camera's K D or
camera_matrix distortion_coefficients), Kalibr camchain and ROS CameraInfo
YAML; every missing or malformed key an error naming the file and key."""

import cv2
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation
from test_pixels import camera_setup

import onlinecal as oc
from onlinecal.io.logs import dumps_toml
from onlinecal.model.camera_files import read_camera_file
from onlinecal.numerics.rotations import invert, transform

K = np.array([[610.0, 0.0, 321.5], [0.0, 605.0, 239.0], [0.0, 0.0, 1.0]])
D = np.array([-0.28, 0.07, 1e-3, -5e-4, -0.01])
MOUNT = transform([1.0, 2.0, 3.0], Rotation.from_rotvec([0.1, 0.2, 0.3]).as_quat())
# right camera -> left: the right camera 60 units along the left's x, turned 5 deg about y
RIGHT_IN_LEFT = transform([60.0, 0.5, -1.0], Rotation.from_rotvec([0.0, 0.087, 0.0]).as_quat())


def write_storage(path, entries: dict):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in entries.items():
        fs.write(key, value)
    fs.release()


def check(cam, name, size, distortion, coefficients, pose):
    assert cam.name == name and (cam.width, cam.height) == size
    np.testing.assert_allclose(cam.matrix, K)
    assert cam.distortion == distortion
    np.testing.assert_allclose(cam.coefficients, coefficients)
    np.testing.assert_allclose(cam.pose, pose, atol=1e-12)


@pytest.mark.parametrize("suffix", ["yaml", "xml"])
def test_opencv_stereo_calibration(tmp_path, suffix):
    X = invert(RIGHT_IN_LEFT)                  # stereoCalibrate's R, T: left -> right
    path = tmp_path / f"stereo.{suffix}"
    write_storage(path, {"K1": K, "D1": D.reshape(1, 5), "K2": K, "D2": D.reshape(1, 5),
                         "R": X[:3, :3], "T": X[:3, 3].reshape(3, 1), "image_width": 640,
                         "image_height": 480})
    left, right = read_camera_file(path, MOUNT)
    check(left, "left", (640, 480), "radtan", D, MOUNT)
    check(right, "right", (640, 480), "radtan", D, MOUNT @ RIGHT_IN_LEFT)


@pytest.mark.parametrize("keys", [("K", "D"), ("camera_matrix", "distortion_coefficients")])
def test_opencv_single_camera(tmp_path, keys):
    path = tmp_path / "camera.yml"
    write_storage(path, {keys[0]: K, keys[1]: D[:4].reshape(4, 1)})
    (cam,) = read_camera_file(path, np.eye(4))
    # no image size in the file: 0, not known
    check(cam, "cam0", (0, 0), "radtan", np.append(D[:4], 0.0), np.eye(4))


def test_kalibr_camchain(tmp_path):
    fish = [0.01, -0.002, 0.0005, -0.0001]
    cam = {"camera_model": "pinhole", "intrinsics": [610.0, 605.0, 321.5, 239.0],
           "distortion_model": "radtan", "distortion_coeffs": D[:4].tolist(),
           "resolution": [640, 480]}
    data = {"cam0": cam, "cam1": dict(cam, distortion_model="equidistant",
                                      distortion_coeffs=fish,
                                      T_cn_cnm1=invert(RIGHT_IN_LEFT).tolist())}
    path = tmp_path / "camchain.yaml"
    path.write_text(yaml.safe_dump(data))
    c0, c1 = read_camera_file(path, MOUNT)
    check(c0, "cam0", (640, 480), "radtan", np.append(D[:4], 0.0), MOUNT)
    check(c1, "cam1", (640, 480), "equidistant", fish, MOUNT @ RIGHT_IN_LEFT)


def test_ros_camera_info(tmp_path):
    data = {"image_width": 640, "image_height": 480, "camera_name": "wrist",
            "camera_matrix": {"rows": 3, "cols": 3, "data": K.ravel().tolist()},
            "distortion_model": "plumb_bob",
            "distortion_coefficients": {"rows": 1, "cols": 5, "data": D.tolist()}}
    path = tmp_path / "wrist.yaml"
    path.write_text(yaml.safe_dump(data))
    (cam,) = read_camera_file(path, MOUNT)
    check(cam, "wrist", (640, 480), "radtan", D, MOUNT)


def test_setup_reads_a_file_relative_to_itself(tmp_path):
    write_storage(tmp_path / "stereo.yaml", {"K1": K, "D1": D, "K2": K, "D2": D,
                                             "R": np.eye(3), "T": np.array([-50.0, 0, 0])})
    data = camera_setup(cameras={"pixel_sigma": 0.2, "file": "stereo.yaml",
                                 "mount": {"translation": [0.0, 0.0, 5.0],
                                           "quaternion": [0.0, 0.0, 0.0, 1.0]}})
    del data["camera"]
    (tmp_path / "setup.toml").write_text(dumps_toml(data))
    s = oc.load_setup(tmp_path / "setup.toml")
    assert [c.name for c in s.rig.cameras] == ["left", "right"] and s.rig.image_sigma == 0.2
    np.testing.assert_allclose(s.rig.cameras[1].pose[:3, 3], [50.0, 0.0, 5.0])


@pytest.mark.parametrize("entries, message", [
    ({"K1": K, "D1": D, "K2": K, "D2": D, "R": np.eye(3)}, "T: missing"),
    ({"K": K}, "D: missing"),
    ({"camera_matrix": np.eye(2), "distortion_coefficients": D}, "camera_matrix: expected a "
                                                                 "finite 3x3"),
    ({"K": K, "D": np.array([0.1, 0, 0, 0, 0, 0.2, 0, 0])}, "D: 8 distortion coefficients"),
    ({"K": K, "D": D, "image_width": "wide"}, "image_width: expected a number"),
])
def test_opencv_file_errors_name_the_key(tmp_path, entries, message):
    path = tmp_path / "bad.yaml"
    write_storage(path, entries)
    with pytest.raises(oc.SetupError, match=f"bad.yaml {message}"):
        read_camera_file(path, np.eye(4))


@pytest.mark.parametrize("change, message", [
    ({"camera_model": "omni"}, r"cam0.camera_model: 'omni'"),
    ({"intrinsics": [600.0, 600.0, 320.0]}, r"cam0.intrinsics: expected 4"),
    ({"distortion_model": "fov"}, r"cam0.distortion_model: 'fov'"),
    ({"resolution": None}, r"cam0.resolution: expected 2"),
])
def test_kalibr_errors_name_the_key(tmp_path, change, message):
    cam = {"camera_model": "pinhole", "intrinsics": [610.0, 605.0, 321.5, 239.0],
           "distortion_model": "radtan", "distortion_coeffs": [0, 0, 0, 0],
           "resolution": [640, 480]}
    path = tmp_path / "camchain.yaml"
    path.write_text(yaml.safe_dump({"cam0": dict(cam, **change)}))
    with pytest.raises(oc.SetupError, match=f"camchain.yaml {message}"):
        read_camera_file(path, np.eye(4))
    path.write_text(yaml.safe_dump({"cam0": cam, "cam1": cam}))
    with pytest.raises(oc.SetupError, match="camchain.yaml cam1.T_cn_cnm1: missing"):
        read_camera_file(path, np.eye(4))


def test_unknown_or_missing_file_is_named(tmp_path):
    with pytest.raises(oc.SetupError, match="nope.yaml: file not found"):
        read_camera_file(tmp_path / "nope.yaml", np.eye(4))
    (tmp_path / "other.yaml").write_text("a: 1\n")
    with pytest.raises(oc.SetupError, match="other.yaml: neither an OpenCV"):
        read_camera_file(tmp_path / "other.yaml", np.eye(4))
    (tmp_path / "ros.yaml").write_text(yaml.safe_dump({"camera_matrix": {"data": [1]}}))
    with pytest.raises(oc.SetupError, match="ros.yaml distortion_model: missing"):
        read_camera_file(tmp_path / "ros.yaml", np.eye(4))
