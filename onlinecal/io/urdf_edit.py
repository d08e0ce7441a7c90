"""The user's own URDF with the calibrated joint origins
(``onlinecal calibrate --urdf-out``, ``--kinematics-yaml``).

Only the ``xyz`` and ``rpy`` attribute values of the ``<origin>`` of each
calibrated chain joint change; every other byte of the input stays as it
was. The text is edited in place, never re-serialised: expat (the parser
behind ``xml.etree``) reports where each ``<joint>`` and ``<origin>`` start
tag begins, and the attribute values are replaced inside those tags. A
joint without an ``<origin>`` gets one, after its start tag, indented like
its first child.

New values, per moving joint J with URDF origin ``O`` (ROBOTS.md):
``O Trans(x, y, z) Rz(yaw) Ry(pitch) Rx(roll) M(offset)``, the joint's zero
offset folded in as its own motion (a rotation about, or a translation
along, the axis; :meth:`JointChain.corrections`). ``rpy`` is the solution
nearest the original numbers (:func:`onlinecal.model.chain.rpy_nearest`);
numbers print as ``repr(float)``, which reads back to the same double, and
a number whose value did not change keeps its original spelling. A joint
whose correction is exactly zero is not touched.
"""

from __future__ import annotations

import re
import xml.parsers.expat
from dataclasses import dataclass

import numpy as np
import yaml

from ..errors import SetupError
from ..model.chain import JointChain, rpy_matrix, rpy_nearest
from ..model.urdf import vector_attribute
from .logs import write_atomic

__all__ = ["calibrated_origins", "calibrated_urdf", "kinematics_yaml", "write_calibrated_urdf"]

#: a start tag from its '<': name, attributes (quoted values), optional '/', '>'
_TAG = re.compile(rb"""<[^\s/>]+(?:\s+[^\s=/>]+\s*=\s*(?:"[^"]*"|'[^']*'))*\s*/?>""")
_ATTRIBUTE = re.compile(rb"""\s+([^\s=/>]+)\s*=\s*("[^"]*"|'[^']*')""")
_NAME = re.compile(rb"<[^\s/>]+")


@dataclass
class _Joint:
    """Where a top-level ``<joint>`` and its first ``<origin>`` are in the bytes."""

    after_tag: int                  # just past the joint's start tag
    indent: bytes = b"\n    "       # whitespace before its first child
    origin: tuple | None = None     # (start, end) of the <origin .../> start tag
    attributes: dict | None = None  # the origin's attributes (None: no origin)
    children: int = 0


def _scan(data: bytes, where: str) -> dict[str, _Joint]:
    """The top-level joints of a URDF's bytes by name (the first of a name),
    located by expat's byte offsets."""
    parser = xml.parsers.expat.ParserCreate(encoding="utf-8")
    joints, stack, inside = {}, [], [None]

    def start(name, attributes):
        at, depth = parser.CurrentByteIndex, len(stack)
        stack.append(name)
        tag = _TAG.match(data, at)
        if tag is None:
            raise SetupError(f"{where}: cannot read the <{name}> start tag at byte {at}")
        if depth == 1 and name == "joint" and stack[0] == "robot":
            inside[0] = _Joint(tag.end())
            joints.setdefault(attributes.get("name"), inside[0])
        elif depth == 2 and inside[0] is not None:
            joint = inside[0]
            gap = data[joint.after_tag:at]
            if joint.children == 0 and not gap.strip():
                joint.indent = gap
            joint.children += 1
            if name == "origin" and joint.origin is None:
                joint.origin, joint.attributes = (at, tag.end()), dict(attributes)

    def end(name):
        stack.pop()
        if len(stack) == 1:
            inside[0] = None

    parser.StartElementHandler, parser.EndElementHandler = start, end
    try:
        parser.Parse(data, True)
    except xml.parsers.expat.ExpatError as e:
        raise SetupError(f"{where}: not valid XML ({e}); fix the file") from None
    return joints


def _number(value: float, old: str | None) -> str:
    """``repr`` of a double, or ``old`` when it spells the same value."""
    try:
        if old is not None and float(old) == value:
            return old
    except ValueError:
        pass
    return repr(float(value))


def _triple(values, old: str | None) -> str:
    tokens = old.split() if old is not None else []
    tokens = tokens if len(tokens) == 3 else [None] * 3
    return " ".join(_number(v, t) for v, t in zip(values, tokens))


def _located(text: str, chain: JointChain, where: str) -> tuple[bytes, dict[str, _Joint]]:
    data = text.encode("utf-8")
    joints = _scan(data, where)
    missing = [j for j in chain.names if j not in joints]
    if missing:
        raise SetupError(f"{where}: the chain's joint {missing[0]!r} is not a <joint> of this "
                         "file; write the calibrated URDF from the file the chain was read from")
    return data, joints


def calibrated_origins(text: str, chain: JointChain, errors, where: str = "urdf") -> dict:
    """``{joint: (xyz, rpy)}``: each chain joint's calibrated ``<origin>`` in
    the URDF ``text`` the chain was read from (module doc)."""
    _, joints = _located(text, chain, where)
    return {name: (xyz, rpy) for name, (xyz, rpy, _) in
            _new_origins(joints, chain, errors, where).items()}


def _new_origins(joints, chain: JointChain, errors, where: str) -> dict:
    """``{joint: (xyz, rpy, changed)}`` of the chain's joints."""
    out = {}
    for name, correction in zip(chain.names, chain.corrections(errors)):
        attributes = joints[name].attributes or {}
        at = f"{where}: <joint name={name!r}> <origin>"
        xyz = vector_attribute(attributes, "xyz", (0, 0, 0), at)
        rpy = vector_attribute(attributes, "rpy", (0, 0, 0), at)
        if np.array_equal(correction, np.eye(4)):
            out[name] = (xyz, rpy, False)
            continue
        O = np.eye(4)
        O[:3, :3], O[:3, 3] = rpy_matrix(rpy), xyz
        T = O @ correction
        out[name] = (T[:3, 3], rpy_nearest(T[:3, :3], rpy), True)
    return out


def _edit_origin(data: bytes, span: tuple, attributes: dict, xyz, rpy) -> list:
    """``(start, end, bytes)`` replacements of an ``<origin>`` tag's xyz and rpy."""
    start, end = span
    found = {m.group(1): m for m in _ATTRIBUTE.finditer(data, start, end)}
    last = max((m.end() for m in found.values()), default=_NAME.match(data, start).end())
    quote = next((m.group(2)[:1] for m in found.values()), b'"')     # the tag's own quotes
    edits = []
    for key, values in ((b"xyz", xyz), (b"rpy", rpy)):
        old = attributes.get(key.decode())
        new = _triple(values, old).encode()
        if key in found:
            m = found[key]
            edits.append((m.start(2) + 1, m.end(2) - 1, new))
        else:
            edits.append((last, last, b" " + key + b"=" + quote + new + quote))
    return edits


def calibrated_urdf(text: str, chain: JointChain, errors, where: str = "urdf") -> str:
    """``text`` (the URDF the chain was read from; a xacro's expansion) with
    only the chain joints' origins changed to their calibrated values."""
    data, joints = _located(text, chain, where)
    edits = []
    for name, (xyz, rpy, changed) in _new_origins(joints, chain, errors, where).items():
        joint = joints[name]
        if not changed:
            continue
        if joint.origin is not None:
            edits += _edit_origin(data, joint.origin, joint.attributes, xyz, rpy)
        else:
            tag = f'<origin xyz="{_triple(xyz, None)}" rpy="{_triple(rpy, None)}"/>'
            edits.append((joint.after_tag, joint.after_tag, joint.indent + tag.encode()))
    for start, end, new in sorted(edits, reverse=True):
        data = data[:start] + new + data[end:]
    return data.decode("utf-8")


def kinematics_yaml(origins: dict) -> str:
    """The calibrated origins as YAML, ``joint: {x, y, z, roll, pitch, yaw}``
    per joint (the per-joint kinematics file a xacro can read)."""
    table = {name: dict(zip(("x", "y", "z", "roll", "pitch", "yaw"),
                            (float(v) for v in (*xyz, *rpy))))
             for name, (xyz, rpy) in origins.items()}
    return yaml.safe_dump(table, sort_keys=False)


def write_calibrated_urdf(path, text: str, chain: JointChain, errors, where: str = "urdf",
                          kinematics=None) -> None:
    """Write :func:`calibrated_urdf` to ``path`` and, with ``kinematics`` a
    path, :func:`kinematics_yaml` of the calibrated origins there."""
    write_atomic(path, calibrated_urdf(text, chain, errors, where))
    if kinematics is not None:
        write_atomic(kinematics, kinematics_yaml(calibrated_origins(text, chain, errors, where)))
