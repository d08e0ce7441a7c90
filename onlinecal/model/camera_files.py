"""Camera calibration files users already have (``[cameras] file``,
docs/formats.md "Cameras and markers"), read into
:class:`onlinecal.model.cameras.Camera` tables:

* OpenCV ``FileStorage`` (``.xml``, or YAML with ``!!opencv-matrix``
  entries or the ``%YAML:1.0`` header): ``K1 D1 K2 D2 R T`` as ``cv2.stereoCalibrate`` returns them
  (``X_2 = R X_1 + T``; cameras ``left``, ``right``), or one camera's ``K D``
  or ``camera_matrix distortion_coefficients`` (OpenCV's calibration sample;
  camera ``cam0``), with optional ``image_width image_height``; distortion
  radtan;
* a Kalibr camchain YAML: ``cam0, cam1, ...`` with ``camera_model pinhole``,
  ``intrinsics [fu fv pu pv]``, ``distortion_model radtan|equidistant``,
  ``distortion_coeffs``, ``resolution [w h]`` and, from ``cam1`` on,
  ``T_cn_cnm1`` (camera n-1 to camera n);
* a ROS CameraInfo YAML (one camera): ``image_width image_height
  camera_matrix distortion_model distortion_coefficients`` (``data`` lists),
  ``plumb_bob``/``rational_polynomial`` read as radtan, ``equidistant``.

Files are read by OpenCV's ``FileStorage`` or PyYAML, never by hand; every
missing or malformed key is a :class:`SetupError` naming the file and key.
The first camera sits at ``mount`` (its pose in the rig frame), the others
where the file's extrinsics put them relative to it.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import yaml

from ..errors import SetupError
from ..numerics.rotations import invert
from .cameras import Camera

__all__ = ["read_camera_file"]

#: ROS distortion model names -> ours
ROS_MODELS = {"plumb_bob": "radtan", "rational_polynomial": "radtan", "equidistant": "equidistant"}


def read_camera_file(path, mount) -> list[Camera]:
    """The cameras of a calibration file, the first at pose ``mount`` (4, 4)
    in the rig frame."""
    path = Path(path)
    try:
        text = path.read_text(errors="replace")
    except FileNotFoundError:
        raise SetupError(f"{path}: file not found ([cameras] file)") from None
    if path.suffix.lower() == ".xml" or "!!opencv-matrix" in text \
            or text.lstrip().startswith("%YAML:"):
        return _opencv(path, mount)
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise SetupError(f"{path}: not valid YAML ({e})") from None
    if not isinstance(data, dict):
        raise SetupError(f"{path}: expected a YAML mapping of keys")
    if "cam0" in data:
        return _kalibr(path, data, mount)
    if "camera_matrix" in data:
        return [_ros(path, data, mount)]
    raise SetupError(f"{path}: neither an OpenCV FileStorage file (!!opencv-matrix), a Kalibr "
                     "camchain (cam0) nor a ROS CameraInfo YAML (camera_matrix)")


def _camera(path, keys, name, K, D, size, distortion, pose) -> Camera:
    """A camera from a 3x3 ``K``, coefficients ``D`` and ``(width, height)``;
    ``keys`` name K and D in the file."""
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise SetupError(f"{path} {keys[0]}: expected a finite 3x3 camera matrix")
    D = np.asarray(D, dtype=float).ravel()
    if distortion == "radtan" and D.size > 5:
        if np.any(D[5:] != 0):
            raise SetupError(f"{path} {keys[1]}: {D.size} distortion coefficients; only k1 k2 "
                             "p1 p2 [k3] (radtan) are modelled, and the rest are not zero")
        D = D[:5]
    try:
        return Camera(name, int(size[0]), int(size[1]), K[0, 0], K[1, 1], K[0, 2], K[1, 2],
                      distortion, D, pose)
    except SetupError as e:
        raise SetupError(f"{path} {keys[1]}: {e}") from None


# -- OpenCV FileStorage -----------------------------------------------------

def _opencv(path: Path, mount) -> list[Camera]:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise SetupError(f"{path}: OpenCV FileStorage cannot open it")
    try:
        size = (_fs_number(fs, path, "image_width", 0), _fs_number(fs, path, "image_height", 0))
        if not fs.getNode("K1").empty():
            left = _camera(path, ("K1", "D1"), "left", _fs_matrix(fs, path, "K1"),
                           _fs_matrix(fs, path, "D1"), size, "radtan", mount)
            R, T = _fs_matrix(fs, path, "R"), _fs_matrix(fs, path, "T")
            if R.shape != (3, 3) or T.size != 3:
                raise SetupError(f"{path} R/T: expected a 3x3 rotation and 3 translations")
            X = np.eye(4)
            X[:3, :3], X[:3, 3] = R, T.ravel()         # left camera -> right camera
            right = _camera(path, ("K2", "D2"), "right", _fs_matrix(fs, path, "K2"),
                            _fs_matrix(fs, path, "D2"), size, "radtan", mount @ invert(X))
            return [left, right]
        keys = ("K", "D") if not fs.getNode("K").empty() else \
            ("camera_matrix", "distortion_coefficients")
        return [_camera(path, keys, "cam0", _fs_matrix(fs, path, keys[0]),
                        _fs_matrix(fs, path, keys[1]), size, "radtan", mount)]
    finally:
        fs.release()


def _fs_matrix(fs, path, key) -> np.ndarray:
    node = fs.getNode(key)
    if node.empty():
        raise SetupError(f"{path} {key}: missing (an OpenCV calibration holds K1 D1 K2 D2 R T, "
                         "K D, or camera_matrix distortion_coefficients)")
    m = node.mat()
    if m is None or not np.all(np.isfinite(m)):
        raise SetupError(f"{path} {key}: expected a finite matrix (!!opencv-matrix)")
    return np.asarray(m, dtype=float)


def _fs_number(fs, path, key, default) -> int:
    node = fs.getNode(key)
    if node.empty():
        return default
    if not (node.isInt() or node.isReal()):
        raise SetupError(f"{path} {key}: expected a number")
    return int(node.real())


# -- YAML: Kalibr camchain, ROS CameraInfo ----------------------------------

def _get(path, table: dict, key: str, where: str = ""):
    if not isinstance(table, dict) or key not in table:
        raise SetupError(f"{path} {where}{key}: missing")
    return table[key]


def _numbers(path, value, key: str, size=None) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise SetupError(f"{path} {key}: expected a list of numbers, got {value!r}") from None
    if not np.all(np.isfinite(a)) or (size is not None and a.size != size):
        raise SetupError(f"{path} {key}: expected {size or ''} finite numbers, got {value!r}")
    return a


def _kalibr(path, data: dict, mount) -> list[Camera]:
    cameras, to_cam = [], np.eye(4)                 # cam0 -> camera n
    n = 0
    while f"cam{n}" in data:
        name = f"cam{n}"
        c = data[name]
        model = _get(path, c, "camera_model", f"{name}.")
        if model != "pinhole":
            raise SetupError(f"{path} {name}.camera_model: {model!r}; only pinhole is modelled")
        fu, fv, pu, pv = _numbers(path, _get(path, c, "intrinsics", f"{name}."),
                                  f"{name}.intrinsics", 4)
        distortion = _get(path, c, "distortion_model", f"{name}.")
        if distortion not in ("radtan", "equidistant"):
            raise SetupError(f"{path} {name}.distortion_model: {distortion!r} is not radtan "
                             "or equidistant")
        D = _numbers(path, _get(path, c, "distortion_coeffs", f"{name}."),
                     f"{name}.distortion_coeffs")
        size = _numbers(path, _get(path, c, "resolution", f"{name}."), f"{name}.resolution", 2)
        if n:
            T = _numbers(path, _get(path, c, "T_cn_cnm1", f"{name}."), f"{name}.T_cn_cnm1", 16)
            to_cam = T.reshape(4, 4) @ to_cam
        K = [[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]]
        cameras.append(_camera(path, (f"{name}.intrinsics", f"{name}.distortion_coeffs"), name,
                               K, D, size, distortion,
                               mount @ invert(to_cam)))
        n += 1
    return cameras


def _ros(path, data: dict, mount) -> Camera:
    def matrix(key, size=None):
        node = _get(path, data, key)
        return _numbers(path, _get(path, node, "data", f"{key}."), f"{key}.data", size)

    model = _get(path, data, "distortion_model")
    if model not in ROS_MODELS:
        raise SetupError(f"{path} distortion_model: {model!r} is not one of {list(ROS_MODELS)}")
    size = [float(_numbers(path, _get(path, data, k), k, 1)) for k in ("image_width",
                                                                      "image_height")]
    return _camera(path, ("camera_matrix", "distortion_coefficients"),
                   str(data.get("camera_name", "cam0")),
                   matrix("camera_matrix", 9).reshape(3, 3), matrix("distortion_coefficients"),
                   size, ROS_MODELS[model], mount)
