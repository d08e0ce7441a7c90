"""ROS bags in (docs/formats.md "onlinecal track"): a ROS 1 ``.bag`` or a
ROS 2 bag (sqlite3 or MCAP) read with ``rosbags``, no ROS install needed.

``sensor_msgs/JointState`` gives the joint stream: its angles matched by
``[robot] joint_names`` when the setup lists them, else taken in message
order, at the message header's stamps (the bag's log time where a driver
left a stamp zero). ``sensor_msgs/Image`` (mono8,
mono16, rgb8, bgr8, rgba8, bgra8) or ``sensor_msgs/CompressedImage`` gives
one camera per topic, in ``[[camera]]`` order. The bag is read twice,
message by message (joints, then images): no image is kept, only its
corners, so memory grows with the frames' corners, not with the bag.

A frame is an image of the first camera, at its header stamp; another
camera's image belongs to it when its stamp is the nearest within half the
first camera's median frame interval (otherwise that camera saw nothing in
that frame).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import LogError
from .joint_stream import JointStream

__all__ = ["IMAGE_TYPES", "JOINT_TYPE", "is_bag", "read_bag_frames"]

JOINT_TYPE = "sensor_msgs/msg/JointState"
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
#: sensor_msgs/Image encodings read, and how to make them grey
_ENCODINGS = {"mono8": None, "8UC1": None, "mono16": None, "16UC1": None,
              "rgb8": cv2.COLOR_RGB2GRAY, "bgr8": cv2.COLOR_BGR2GRAY,
              "rgba8": cv2.COLOR_RGBA2GRAY, "bgra8": cv2.COLOR_BGRA2GRAY}


def is_bag(path) -> bool:
    """A ROS 1 bag file, or a ROS 2 bag folder (with ``metadata.yaml``)."""
    path = Path(path)
    return (path.is_file() and path.suffix in (".bag", ".mcap", ".db3")) or \
        (path.is_dir() and (path / "metadata.yaml").exists())


def _stamp(msg, logged: int) -> float:
    """A message's time, s: its header stamp, or where a driver left that
    zero, the time the bag logged it (``logged``, ns)."""
    stamp = msg.header.stamp
    if stamp.sec == 0 and stamp.nanosec == 0:
        return 1e-9 * logged
    return stamp.sec + 1e-9 * stamp.nanosec


def grey(msg, msgtype: str, where: str) -> np.ndarray:
    """An image message as an 8-bit grey array (16-bit images scaled by 1/256)."""
    if msgtype.endswith("CompressedImage"):
        image = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise LogError(f"{where}: a CompressedImage ({msg.format!r}) that OpenCV cannot "
                           "decode")
        return image
    if msg.encoding not in _ENCODINGS:
        raise LogError(f"{where}: image encoding {msg.encoding!r} is not read (known: "
                       f"{sorted(_ENCODINGS)})")
    sixteen = msg.encoding in ("mono16", "16UC1")
    dtype = np.dtype((">u2" if msg.is_bigendian else "<u2") if sixteen else "u1")
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}.get(msg.encoding, 1)
    row = msg.width * channels * dtype.itemsize
    data = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.step)[:, :row]
    image = data.copy().view(dtype).reshape(msg.height, msg.width, channels)
    if sixteen:
        return (image[..., 0] >> 8).astype(np.uint8)
    code = _ENCODINGS[msg.encoding]
    return image[..., 0] if code is None else cv2.cvtColor(image, code)


def _connections(reader, topic: str, types, bag) -> list:
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        topics = sorted({c.topic for c in reader.connections})
        raise LogError(f"{bag}: no topic {topic!r} (the bag has {topics})")
    wrong = [c.msgtype for c in conns if c.msgtype not in types]
    if wrong:
        raise LogError(f"{bag} {topic}: messages of type {wrong[0]}, expected "
                       f"{' or '.join(types)}")
    return conns


def _joint_stream(reader, topic: str, names, n: int, bag, names_from: str) -> JointStream:
    where = f"{bag} {topic}"
    t, q, order = [], [], None
    for conn, logged, raw in reader.messages(connections=_connections(reader, topic,
                                                                       (JOINT_TYPE,), bag)):
        msg = reader.deserialize(raw, conn.msgtype)
        if order is None:
            if names:
                missing = [j for j in names if j not in list(msg.name)]
                if missing:
                    raise LogError(f"{where}: joint {missing[0]!r} of {names_from} not in the "
                                   f"message (it names {list(msg.name)}); the JointState must "
                                   f"name every joint of {names_from}")
                order = [list(msg.name).index(j) for j in names]
            else:
                if len(msg.position) < n:
                    raise LogError(f"{where}: {len(msg.position)} joint positions, the robot "
                                   f"has {n} (list [robot] joint_names to pick them)")
                order = list(range(n))
        position = np.asarray(msg.position, float)
        t.append(_stamp(msg, logged))
        q.append(position[order])
    if len(t) < 2:
        raise LogError(f"{where}: {len(t)} JointState messages; a joint stream needs 2 or more")
    t, q = np.array(t), np.array(q)
    keep = np.concatenate([[True], np.diff(t) > 0])      # a repeated stamp: the first one
    return JointStream(t[keep], q[keep], where)


def read_bag_frames(bag, joints_topic: str, image_topics, detect, n: int, joint_names=(),
                    progress=None, names_from: str = "[robot] joint_names"):
    """Read ``bag``: returns ``(stream, t, corners)``, the joint stream, the
    frame times (F,) and each camera's corners (F, C, P, D), NaN where not
    seen. ``detect(camera_index, grey_image) -> (P, D)`` finds the corners
    (their pixels and what else the detector gives of them);
    ``progress``: a stream to show the progress on (None: silent).
    ``joint_names`` (a URDF arm: its chain's joint names) pick the stream's
    columns from each JointState by name; ``names_from`` says where they
    come from in the error when the message lacks one."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    bag = Path(bag)
    store = get_typestore(Stores.ROS1_NOETIC if bag.suffix == ".bag" else Stores.ROS2_HUMBLE)
    try:
        reader = AnyReader([bag], default_typestore=store)
        reader.open()
    except (AnyReaderError, FileNotFoundError, OSError) as e:
        raise LogError(f"{bag}: not a readable ROS bag ({e})") from None
    try:
        stream = _joint_stream(reader, joints_topic, joint_names, n, bag, names_from)
        conns = [_connections(reader, topic, IMAGE_TYPES, bag) for topic in image_topics]
        camera_of = {c.id: k for k, cs in enumerate(conns) for c in cs}
        per_camera = [[] for _ in image_topics]                 # (stamp, corners)
        count = sum(c.msgcount for cs in conns for c in cs)
        for done, (conn, logged, raw) in enumerate(reader.messages(
                connections=[c for cs in conns for c in cs]), 1):
            msg = reader.deserialize(raw, conn.msgtype)
            k = camera_of[conn.id]
            image = grey(msg, conn.msgtype, f"{bag} {conn.topic}")
            per_camera[k].append((_stamp(msg, logged), detect(k, image)))
            if progress is not None and (done % 10 == 0 or done == count):
                print(f"\rtrack: image {done}/{count}", end="", file=progress, flush=True)
        if progress is not None and count:
            print(file=progress)
    finally:
        reader.close()
    if not per_camera[0]:
        raise LogError(f"{bag} {image_topics[0]}: no images")
    t, corners = _frames(per_camera)
    return stream, t, corners


def _frames(per_camera) -> tuple[np.ndarray, np.ndarray]:
    """Frames at the first camera's stamps; the other cameras' images matched
    to them (module doc)."""
    first = sorted(per_camera[0], key=lambda s: s[0])
    t = np.array([s for s, _ in first])
    corners = np.full((t.size, len(per_camera)) + first[0][1].shape, np.nan)
    corners[:, 0] = [c for _, c in first]
    half = 0.5 * (np.median(np.diff(t)) if t.size > 1 else np.inf)
    for k, images in enumerate(per_camera[1:], 1):
        for stamp, c in images:
            j = int(np.argmin(np.abs(t - stamp)))
            if abs(t[j] - stamp) <= half:
                corners[j, k] = c
    return t, corners
