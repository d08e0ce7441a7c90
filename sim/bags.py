"""Writing ROS bags of a recording: a ``sensor_msgs/JointState`` topic and
one image topic per camera, as a real arm's driver and cameras record them.
``rosbags`` writes ROS 2 bags (``mcap`` or ``sqlite3`` storage) and ROS 1
``.bag`` files.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

__all__ = ["write_bag"]

FORMATS = ("mcap", "sqlite3", "ros1")


def _stamp(types, t: float):
    sec = int(np.floor(t))
    return types["builtin_interfaces/msg/Time"](sec=sec, nanosec=round((t - sec) * 1e9))


def write_bag(path, fmt: str, joints_topic: str, joint_names, t_joints, q_joints,
              image_topics, frames, encoding: str = "mono8") -> Path:
    """Write ``path``: the joint states ``q_joints`` (M, n) at ``t_joints``
    and, per frame ``(t, images)``, each camera's 8-bit grey image (or None:
    not recorded) on its topic, stamped ``t``. ``encoding``: ``mono8``,
    ``rgb8``, ``bgr8`` or ``compressed`` (PNG in a CompressedImage)."""
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    ros1 = fmt == "ros1"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    types = store.types
    serialize = store.serialize_ros1 if ros1 else store.serialize_cdr
    if ros1:
        from rosbags.rosbag1 import Writer
        writer = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer
        plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=9, storage_plugin=plugin)
    image_type = ("sensor_msgs/msg/CompressedImage" if encoding == "compressed"
                  else "sensor_msgs/msg/Image")
    JointState, Header = types["sensor_msgs/msg/JointState"], types["std_msgs/msg/Header"]
    messages = []
    for t, q in zip(t_joints, q_joints):
        msg = JointState(header=_header(Header, types, t, ros1), name=list(joint_names),
                         position=np.asarray(q, float), velocity=np.zeros(0),
                         effort=np.zeros(0))
        messages.append((t, 0, msg, "sensor_msgs/msg/JointState"))
    for t, images in frames:
        for c, image in enumerate(images):
            if image is not None:
                messages.append((t, 1 + c, _image(types, Header, t, image, encoding, ros1),
                                 image_type))
    with writer:
        conns = [writer.add_connection(joints_topic, "sensor_msgs/msg/JointState",
                                       typestore=store)]
        conns += [writer.add_connection(topic, image_type, typestore=store)
                  for topic in image_topics]
        for t, c, msg, msgtype in sorted(messages, key=lambda m: (m[0], m[1])):
            writer.write(conns[c], round(t * 1e9), serialize(msg, msgtype))
    return path


def _header(Header, types, t, ros1):
    fields = dict(stamp=_stamp(types, t), frame_id="")
    return Header(seq=0, **fields) if ros1 else Header(**fields)


def _image(types, Header, t, image, encoding, ros1):
    header = _header(Header, types, t, ros1)
    if encoding == "compressed":
        _, png = cv2.imencode(".png", image)
        return types["sensor_msgs/msg/CompressedImage"](header=header, format="png",
                                                        data=png.ravel())
    data = image if encoding == "mono8" else cv2.cvtColor(
        image, cv2.COLOR_GRAY2RGB if encoding == "rgb8" else cv2.COLOR_GRAY2BGR)
    h, w = image.shape
    channels = 1 if encoding == "mono8" else 3
    return types["sensor_msgs/msg/Image"](header=header, height=h, width=w, encoding=encoding,
                                          is_bigendian=0, step=w * channels,
                                          data=np.ascontiguousarray(data).ravel())
