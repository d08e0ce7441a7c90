"""A serial chain read from a URDF (or a xacro) robot description.

The chain is the unique path from ``base_link`` down to ``tip_link`` in the
URDF's tree of links. Its revolute, continuous and prismatic joints are the
chain's moving joints, in order; a fixed joint on the path is folded into
the next moving joint's origin, and those after the last moving joint into
the tip transform (``JointChain.tip``). Element defaults are URDF's: no
``<origin>`` is the identity, no ``<axis>`` is ``1 0 0``; a revolute or
prismatic joint needs a ``<limit>`` (its ``lower``/``upper`` default to 0);
a continuous joint is unbounded. Joints off the path (fingers, sensors) are
not read beyond their links, so a mimic finger or a floating marker does not
matter unless it is on the path.
"""

from __future__ import annotations

import difflib
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ..errors import SetupError
from .chain import JOINT_KINDS, JointChain, rpy_matrix
from .xacro_files import expand_xacro

__all__ = ["chain_from_text", "is_xacro", "joint_origin", "read_urdf", "urdf_text",
           "vector_attribute"]


def is_xacro(path) -> bool:
    """Whether ``path`` names a xacro file (``*.xacro``, ``*.urdf.xacro``)."""
    return Path(path).suffix == ".xacro"


def urdf_text(path, packages: Mapping[str, Path] | None = None,
              xacro_args: Mapping[str, str] | None = None) -> str:
    """The URDF text of ``path``: the file itself, or what a ``.xacro``
    expands to (:func:`onlinecal.model.xacro_files.expand_xacro`)."""
    path = Path(path)
    if is_xacro(path):
        return expand_xacro(path, packages, xacro_args)
    if xacro_args:
        raise SetupError(f"{path}: xacro_args are given but the file is not a .xacro; "
                         "remove [robot] xacro_args or point urdf at the .xacro")
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SetupError(f"{path}: file not found; [robot] urdf is relative to "
                         "setup.toml's folder") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SetupError(f"{path}: cannot be read as UTF-8 text ({e})") from None


def vector_attribute(element, key: str, default, where: str) -> np.ndarray:
    """The three numbers of attribute ``key`` (``xyz``, ``rpy``) of an element
    (or of its attribute dict); ``default`` when absent."""
    text = element.get(key)
    if text is None:
        return np.array(default, dtype=float)
    try:
        v = np.array([float(s) for s in text.split()])
    except ValueError:
        v = np.empty(0)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        hint = "; it is a xacro expression: point [robot] urdf at the .xacro file" \
            if "${" in text or "$(" in text else ""
        raise SetupError(f"{where} {key}={text!r}: expected three finite numbers{hint}")
    return v


def joint_origin(joint, where: str) -> np.ndarray:
    """The (4, 4) ``<origin>`` of a ``<joint>`` element (identity when absent)."""
    origin = joint.find("origin")
    T = np.eye(4)
    if origin is not None:
        T[:3, :3] = rpy_matrix(vector_attribute(origin, "rpy", (0, 0, 0), where + " <origin>"))
        T[:3, 3] = vector_attribute(origin, "xyz", (0, 0, 0), where + " <origin>")
    return T


def _root(text: str, where: str):
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise SetupError(f"{where}: not valid XML ({e}); fix the file") from None
    if root.tag != "robot":
        raise SetupError(f"{where}: the top element is <{root.tag}>, a URDF's is <robot>")
    return root


def _link_names(root, where: str) -> set:
    names = [link.get("name") for link in root.findall("link")]
    if None in names:
        raise SetupError(f"{where}: a <link> has no name attribute; name it")
    return set(names)


def _check_link(name: str, links: set, key: str, where: str) -> None:
    if name not in links:
        close = difflib.get_close_matches(name, sorted(links), n=3)
        hint = f"did you mean {' or '.join(map(repr, close))}?" if close else \
            f"its links are {sorted(links)}"
        raise SetupError(f"{where}: [robot] {key} {name!r} is not a <link> of this URDF; {hint}")


def _parent_joints(root, links: set, where: str) -> dict:
    """Each child link's ``<joint>`` element; a link with two parents is an error."""
    parents, names = {}, set()
    for joint in root.findall("joint"):
        name = joint.get("name")
        at = f"{where}: <joint name={name!r}>"
        if name in names:
            raise SetupError(f"{at}: two joints have this name; rename one")
        names.add(name)
        ends = [joint.find(tag) for tag in ("parent", "child")]
        if name is None or any(e is None or e.get("link") is None for e in ends):
            raise SetupError(f"{at}: a joint needs a name, <parent link=...> and <child link=...>")
        for e in ends:
            _check_link(e.get("link"), links, f"joint {name} {e.tag}", where)
        child = ends[1].get("link")
        if child in parents:
            raise SetupError(f"{at}: link {child!r} is also the child of joint "
                             f"{parents[child].get('name')!r}; a URDF is a tree, each link "
                             "has one parent joint: remove one of them")
        parents[child] = joint
    return parents


def _path(root, base_link: str, tip_link: str, where: str) -> list:
    """The ``<joint>`` elements from ``base_link`` down to ``tip_link``."""
    links = _link_names(root, where)
    _check_link(base_link, links, "base_link", where)
    _check_link(tip_link, links, "tip_link", where)
    if base_link == tip_link:
        raise SetupError(f"{where}: [robot] base_link and tip_link are both {base_link!r}; "
                         "tip_link is the flange, below the base")
    parents = _parent_joints(root, links, where)
    path, link, seen = [], tip_link, {tip_link}
    while link != base_link:
        if link not in parents:
            raise SetupError(
                f"{where}: tip_link {tip_link!r} is not below base_link {base_link!r} (going "
                f"up from {tip_link!r} ends at the root {link!r}: they are on different "
                "branches); choose a base_link on the way from the root to the tip")
        joint = parents[link]
        path.append(joint)
        link = joint.find("parent").get("link")
        if link in seen:
            raise SetupError(f"{where}: the joints above link {link!r} form a loop; a URDF "
                             "is a tree: fix the parent/child links")
        seen.add(link)
    return path[::-1]


def _moving_joint(joint, where: str) -> tuple:
    """``(name, kind, axis, lower, upper)`` of a chain joint, checked."""
    name, kind = joint.get("name"), joint.get("type")
    at = f"{where}: <joint name={name!r}>"
    if kind not in JOINT_KINDS:
        raise SetupError(f"{at} has type {kind!r} and lies between base_link and tip_link; "
                         f"a calibrated chain holds {list(JOINT_KINDS)} and fixed joints: "
                         "choose base_link/tip_link so that it is outside, or make it fixed")
    if joint.find("mimic") is not None:
        raise SetupError(f"{at} mimics joint {joint.find('mimic').get('joint')!r} and lies "
                         "between base_link and tip_link; a chain's joints move independently: "
                         "choose a tip_link before it, or remove its <mimic>")
    axis_element = joint.find("axis")
    axis = np.array([1.0, 0.0, 0.0]) if axis_element is None else \
        vector_attribute(axis_element, "xyz", (1, 0, 0), at + " <axis>")
    if not np.linalg.norm(axis) > 1e-9:
        raise SetupError(f"{at} <axis xyz=...>: the axis is zero; give its direction")
    if kind == "continuous":
        return name, kind, axis, -np.inf, np.inf
    limit = joint.find("limit")
    if limit is None:
        raise SetupError(f"{at}: a {kind} joint needs <limit lower=... upper=...>; add it "
                         "(or, for an unbounded revolute joint, use type=\"continuous\")")
    try:
        lower, upper = (float(limit.get(k, "0")) for k in ("lower", "upper"))
    except ValueError:
        raise SetupError(f"{at} <limit>: lower/upper must be numbers, got "
                         f"{limit.get('lower')!r}, {limit.get('upper')!r}") from None
    return name, kind, axis, lower, upper


def chain_from_text(text: str, base_link: str, tip_link: str, where: str = "urdf",
                    mount=None) -> JointChain:
    """The :class:`JointChain` from ``base_link`` to ``tip_link`` of a URDF
    text; ``where`` (the file) starts every error, ``mount`` is the rig in
    the tip link. Raises :class:`onlinecal.SetupError`."""
    root = _root(text, where)
    pending, origins, moving = np.eye(4), [], []
    for joint in _path(root, base_link, tip_link, where):
        at = f"{where}: <joint name={joint.get('name')!r}>"
        pending = pending @ joint_origin(joint, at)
        if joint.get("type") == "fixed":
            continue
        moving.append(_moving_joint(joint, where))
        origins.append(pending)
        pending = np.eye(4)
    if not moving:
        raise SetupError(f"{where}: no revolute, continuous or prismatic joint between "
                         f"base_link {base_link!r} and tip_link {tip_link!r}; choose links "
                         "around the arm's joints")
    names, kinds, axes, lower, upper = zip(*moving)
    try:
        return JointChain.build(names, kinds, origins, axes, (lower, upper), tip=pending,
                                mount=mount, links=(base_link, tip_link))
    except SetupError as e:
        raise SetupError(f"{where}: {e}") from None


def read_urdf(path, base_link: str, tip_link: str, *, packages=None, xacro_args=None,
              mount=None) -> JointChain:
    """The chain from ``base_link`` to ``tip_link`` of a URDF or xacro file
    (:func:`urdf_text`, :func:`chain_from_text`)."""
    return chain_from_text(urdf_text(path, packages, xacro_args), base_link, tip_link,
                           str(path), mount)
