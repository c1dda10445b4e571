"""Safe URDF reading into plain, validated Python data.

:func:`read_urdf` parses a URDF with a hardened :mod:`lxml` parser (no entity expansion, no DTD
or network access), reads it with pytorch-kinematics' URDF object model and validates the
result. Every number is a Python ``float`` (float64) taken straight from the file text. Any
problem with the URDF's content raises :class:`URDFError`.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from collections import Counter
from dataclasses import dataclass
from typing import Any

from lxml import etree
from pytorch_kinematics.urdf_parser_py import xml_reflection as _xml_reflection
from pytorch_kinematics.urdf_parser_py.urdf import URDF
from pytorch_kinematics.urdf_parser_py.xml_reflection import core as _xml_core
from pytorch_kinematics.urdf_parser_py.xml_reflection.core import Path

from ._checks import caller_stacklevel, check_choice, check_flag, inertia_problem

__all__ = ["URDFError", "URDFJoint", "URDFLink", "URDFTree", "read_urdf", "SUPPORTED_JOINT_TYPES"]

SUPPORTED_JOINT_TYPES = ("revolute", "continuous", "prismatic", "fixed")
_INERTIA_KEYS = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
_ZERO3 = (0.0, 0.0, 0.0)


class URDFError(ValueError):
    """Raised for any problem with the content of a URDF document."""


@dataclass(frozen=True)
class URDFJoint:
    """One joint: its type, the links it connects, its placement, unit axis and limits."""

    name: str
    type: str
    parent: str
    child: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    axis: tuple[float, float, float]
    lower: float | None
    upper: float | None
    velocity: float | None
    effort: float | None


@dataclass(frozen=True)
class URDFLink:
    """One link's inertial data; ``inertia`` is (ixx, ixy, ixz, iyy, iyz, izz) about the COM."""

    name: str
    mass: float
    com_xyz: tuple[float, float, float]
    com_rpy: tuple[float, float, float]
    inertia: tuple[float, float, float, float, float, float]
    has_inertial: bool


@dataclass(frozen=True)
class URDFTree:
    """A validated kinematic tree.

    ``joints`` is in depth-first pre-order from ``root``; the child joints of a link are visited
    in ascending (byte-wise) order of joint name, which is the order of Pinocchio's
    ``buildModelFromUrdf`` (urdfdom keeps joints in a name-sorted map).
    """

    name: str
    root: str
    links: dict[str, URDFLink]
    joints: tuple[URDFJoint, ...]


def read_urdf(
    source: str | bytes | os.PathLike, *, mimic: str = "independent",
    check_inertia: bool = True
) -> URDFTree:
    """Read and validate a URDF given as a file path or as an XML document.

    ``source`` (a str, bytes or path) is treated as XML when, after stripping leading
    whitespace (and a byte-order mark), it starts with ``'<'`` (bytes: a file's contents
    read in binary mode, in the encoding its XML declaration names); otherwise it is a path
    (a missing file raises :class:`FileNotFoundError`).
    Links without ``<inertial>`` are massless; one :class:`UserWarning` names them all.
    Numbers must be ASCII decimal literals, and revolute and prismatic joints need a
    ``<limit>`` with velocity and effort >= 0 (as in Pinocchio's urdfdom); an ``<axis>``
    needs its ``xyz`` (Pinocchio would build a zero axis).

    Args:
        mimic: what to do with ``<mimic>`` on a moving joint: ``"independent"`` (default,
            Pinocchio's behaviour: the joint keeps its own coordinate; one warning names
            them) or ``"error"`` (raise :class:`URDFError`).  Mimic tags on fixed joints are
            ignored.
        check_inertia: raise on inertias that are not positive semi-definite or violate the
            triangle inequality (default); ``False`` downgrades that to one warning, for
            published models with degenerate inertias.
    """
    check_choice("mimic", mimic, ("independent", "error"))
    check_flag("check_inertia", check_inertia)
    robot = _build_robot(_parse_xml(_read_bytes(source)))
    bad_inertia: list[str] = []
    links = [_link(link, check_inertia, bad_inertia) for link in robot.links]
    if bad_inertia:
        warnings.warn("physically inconsistent inertias accepted (check_inertia=False): "
                      + "; ".join(bad_inertia), UserWarning, stacklevel=caller_stacklevel())
    joints = [_joint(joint, mimic == "error") for joint in robot.joints]
    mimics = [j.name for j in robot.joints if j.mimic is not None and j.type != "fixed"]
    if mimics:
        warnings.warn(f"mimic joints are treated as independent joints: {', '.join(mimics)}",
                      UserWarning, stacklevel=caller_stacklevel())
    root, ordered = _check_tree(links, joints)
    massless = [link.name for link in links if not link.has_inertial]
    if massless:
        warnings.warn(
            f"URDF links without <inertial> are treated as massless: {', '.join(massless)}",
            UserWarning,
            stacklevel=caller_stacklevel(),
        )
    return URDFTree(robot.name or "", root, {link.name: link for link in links}, ordered)


def _read_bytes(source: str | os.PathLike) -> bytes:
    """Return the document bytes of an XML string or of the file at a path."""
    if not isinstance(source, (str, bytes, os.PathLike)):
        raise TypeError("source must be a URDF file path (str, bytes or os.PathLike) or a URDF "
                        f"XML document (str or bytes), got {type(source).__name__}")
    if isinstance(source, str) and source.lstrip("\ufeff \t\r\n").startswith("<"):
        return source.encode("utf-8")
    if isinstance(source, bytes) and source.removeprefix(b"\xef\xbb\xbf").lstrip(
            b" \t\r\n").startswith(b"<"):
        return source                                    # a document read in binary mode
    with open(os.fspath(source), "rb") as f:
        return f.read()


def _parse_xml(data: bytes) -> etree._Element:
    """Parse without expanding entities or loading anything; reject entity declarations."""
    parser = etree.XMLParser(
        resolve_entities=False,
        no_network=True,
        load_dtd=False,
        dtd_validation=False,
        huge_tree=False,
        remove_comments=True,
    )
    try:
        root = etree.fromstring(data, parser)
    except etree.XMLSyntaxError as e:
        raise URDFError(f"URDF XML is malformed: {e}") from None
    dtd = root.getroottree().docinfo.internalDTD
    if dtd is not None and dtd.entities():
        raise URDFError("URDF DOCTYPE declares XML entities, which are not allowed")
    if next(root.iter(etree.Entity), None) is not None:
        raise URDFError("URDF contains XML entity references, which are not allowed")
    if root.tag != "robot":
        raise URDFError(f"URDF root element must be <robot>, found <{root.tag}>")
    for joint in root.iterfind("joint"):
        for end in ("parent", "child"):
            element = joint.find(end)
            # pytorch-kinematics would read a missing link attribute as the string 'None'.
            if element is not None and element.get("link") is None:
                raise URDFError(f"joint {joint.get('name')!r}: <{end}> has no 'link' attribute")
        axis = joint.find("axis")
        if axis is not None and axis.get("xyz") is None:
            raise URDFError(f"joint {joint.get('name')!r}: <axis> has no 'xyz' attribute")
    _check_numbers(root)
    return root


# the attributes read as numbers, by element path below <robot>
_NUMERIC = {
    "joint": {"origin": ("xyz", "rpy"), "axis": ("xyz",),
              "limit": ("lower", "upper", "effort", "velocity")},
    "link": {"inertial/origin": ("xyz", "rpy"), "inertial/mass": ("value",),
             "inertial/inertia": _INERTIA_KEYS},
}
# decimal literals, and the words of inf and nan (refused as non-finite when converted)
_NUMBER = re.compile(r"[+-]?(?:(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|inf|infinity|nan)",
                     re.IGNORECASE)
_SPACE = re.compile(r"[ \t\r\n]+")


def _check_numbers(root: etree._Element) -> None:
    """Require every number this library reads to be an ASCII decimal literal, separated by
    ASCII whitespace, as URDF parsers in C++ (Pinocchio's urdfdom) do: Python's ``float``
    also reads ``1_0`` as 10 and other scripts' digits.  Non-finite values get their own
    message from :func:`_floats`."""
    for kind, paths in _NUMERIC.items():
        for owner in root.iterfind(kind):
            for path, attributes in paths.items():
                for element in owner.iterfind(path):
                    for attribute in attributes:
                        text = (element.get(attribute) or "").strip(" \t\r\n")
                        if any(not _NUMBER.fullmatch(t) for t in _SPACE.split(text) if t):
                            raise URDFError(f"{kind} {owner.get('name')!r}: <{path.split('/')[-1]}"
                                            f" {attribute}> must be decimal numbers, found "
                                            f"{text!r}")


# notes of pytorch-kinematics' URDF object model on what this library does not read (joint
# dynamics, unknown tags and attributes): not printed
_IGNORED_NOTES = ("Unknown tag", "Unknown attribute")
# elements this library does not read, removed before the object model sees them: its
# strict rules for them (a <texture> needs a filename, a <transmission> one of two formats,
# a <mesh> a filename) would refuse files that Pinocchio loads (iCub, PR2)
_UNREAD = ("link/visual", "link/collision", "material", "transmission", "gazebo")


def _build_robot(root: etree._Element) -> Any:
    """Read the parsed document with pytorch-kinematics' URDF object model.

    The elements this library does not read (:data:`_UNREAD`: visuals, collisions,
    materials, transmissions, Gazebo tags) are removed from ``root`` first.  The model's
    notes (written to stderr by default) are collected instead: those on elements the
    library does not read are dropped, the others (e.g. a scalar element given twice)
    become one :class:`UserWarning`.  Not thread-safe (the note hook is module-global).
    """
    for path in _UNREAD:
        for element in root.findall(path):
            element.getparent().remove(element)
    notes: list[str] = []
    hooks = (_xml_core.on_error, _xml_reflection.on_error)
    _xml_core.on_error = _xml_reflection.on_error = notes.append
    try:
        robot = URDF.from_xml(root, Path(URDF.XML_REFL.tag, tree=etree.ElementTree(root)))
    except Exception as e:  # its reflection layer raises bare Exception/AssertionError subclasses
        raise URDFError(f"invalid URDF: {e}") from e
    finally:
        _xml_core.on_error, _xml_reflection.on_error = hooks
    kept = [n for n in notes if not n.startswith(_IGNORED_NOTES)]
    if kept:
        warnings.warn("URDF parser notes: " + "; ".join(kept), UserWarning,
                      stacklevel=caller_stacklevel())
    return robot


def _floats(values: Any, what: str) -> tuple[float, ...]:
    """Convert to a tuple of finite floats, or raise naming ``what``."""
    out = tuple(float(v) for v in values)
    if not all(math.isfinite(v) for v in out):
        raise URDFError(f"{what}: expected finite numbers, found {list(out)}")
    return out


def _pose(origin: Any, what: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Return the (xyz, rpy) of an ``<origin>`` element (zeros when absent)."""
    if origin is None:
        return _ZERO3, _ZERO3
    return _floats(origin.xyz, f"{what} <origin xyz>"), _floats(origin.rpy, f"{what} <origin rpy>")


def _link(link: Any, check_inertia: bool, bad_inertia: list[str]) -> URDFLink:
    """Convert and validate one pytorch-kinematics link."""
    where = f"link {link.name!r}"
    inertial = link.inertial
    if inertial is None:
        return URDFLink(link.name, 0.0, _ZERO3, _ZERO3, (0.0,) * 6, False)
    if inertial.inertia is None:
        raise URDFError(f"{where}: <inertial> has no <inertia> element")
    com_xyz, com_rpy = _pose(inertial.origin, f"{where} <inertial>")
    (mass,) = _floats([inertial.mass], f"{where} <mass value>")
    if mass < 0.0:
        raise URDFError(f"{where}: mass must be >= 0, found {mass}")
    inertia = _floats([getattr(inertial.inertia, k) for k in _INERTIA_KEYS], f"{where} <inertia>")
    try:
        _check_inertia(where, inertia)
    except URDFError as e:
        if check_inertia:
            raise URDFError(f"{e}; pass check_inertia=False to accept it") from None
        bad_inertia.append(str(e))
    return URDFLink(link.name, mass, com_xyz, com_rpy, inertia, True)


def _check_inertia(where: str, inertia: tuple[float, ...]) -> None:
    """Require a positive semi-definite inertia whose principal moments obey the triangle law."""
    ixx, ixy, ixz, iyy, iyz, izz = inertia
    problem = inertia_problem([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    if problem is not None:
        raise URDFError(f"{where}: {problem}")


def _joint(joint: Any, reject_mimic: bool) -> URDFJoint:
    """Convert and validate one pytorch-kinematics joint."""
    where = f"joint {joint.name!r}"
    if joint.type == "floating":
        raise URDFError(
            f"{where}: a 'floating' joint below the root is not supported; request a "
            "free-floating base with floating_base=True on the root instead"
        )
    if joint.type not in SUPPORTED_JOINT_TYPES:
        raise URDFError(
            f"{where}: unsupported joint type {joint.type!r}, expected one of "
            f"{', '.join(SUPPORTED_JOINT_TYPES)}"
        )
    moving = joint.type != "fixed"
    if reject_mimic and moving and joint.mimic is not None:
        raise URDFError(
            f"{where}: mimic joints are not supported (it mimics {joint.mimic.joint!r})"
        )
    xyz, rpy = _pose(joint.origin, where)
    axis = _floats(joint.axis if joint.axis is not None else (1.0, 0.0, 0.0), f"{where} <axis>")
    norm = math.hypot(*axis)
    if norm == 0.0 and moving:
        raise URDFError(f"{where}: axis must be non-zero, found {list(axis)}")
    axis = tuple(a / norm for a in axis) if norm > 0.0 else (1.0, 0.0, 0.0)
    lower = upper = velocity = effort = None
    if joint.limit is None and joint.type in ("revolute", "prismatic"):
        hint = "; an unbounded revolute joint is 'continuous'" if joint.type == "revolute" else ""
        raise URDFError(f"{where}: a {joint.type} joint needs a <limit> element (URDF "
                        f"specification{hint})")
    if joint.limit is not None:
        lim = joint.limit
        lower, upper, velocity, effort = _floats(
            [lim.lower, lim.upper, lim.velocity, lim.effort], f"{where} <limit>"
        )
        if joint.type in ("revolute", "prismatic") and lower > upper:
            raise URDFError(f"{where}: limit lower={lower} is greater than upper={upper}")
        for name, x in (("velocity", velocity), ("effort", effort)):
            if x < 0.0:
                raise URDFError(f"{where}: limit {name}={x} must be >= 0")
    return URDFJoint(
        joint.name,
        joint.type,
        joint.parent,
        joint.child,
        xyz,
        rpy,
        axis,
        lower,
        upper,
        velocity,
        effort,
    )


def _duplicates(names: list[str]) -> list[str]:
    """Names occurring more than once, in first-seen order."""
    return [name for name, count in Counter(names).items() if count > 1]


def _check_tree(
    links: list[URDFLink], joints: list[URDFJoint]
) -> tuple[str, tuple[URDFJoint, ...]]:
    """Check that links and joints form one tree; return its root and the joints in pre-order."""
    if not links:
        raise URDFError("URDF has no links")
    for kind, names in (("link", [lk.name for lk in links]), ("joint", [j.name for j in joints])):
        if _duplicates(names):
            raise URDFError(f"duplicate {kind} names: {', '.join(_duplicates(names))}")
    link_names = {link.name for link in links}
    parent_joint: dict[str, str] = {}
    for joint in joints:
        for end, link in (("parent", joint.parent), ("child", joint.child)):
            if link not in link_names:
                raise URDFError(f"joint {joint.name!r}: {end} link {link!r} does not exist")
        if joint.child in parent_joint:
            raise URDFError(
                f"link {joint.child!r} is the child of two joints: "
                f"{parent_joint[joint.child]!r} and {joint.name!r}"
            )
        parent_joint[joint.child] = joint.name
    roots = [link.name for link in links if link.name not in parent_joint]
    if not roots:
        raise URDFError("URDF has no root link: every link is a joint's child (a cycle)")
    if len(roots) > 1:
        raise URDFError(f"URDF has several root links: {', '.join(roots)}")
    children: dict[str, list[URDFJoint]] = {}
    for joint in sorted(joints, key=lambda j: j.name):
        children.setdefault(joint.parent, []).append(joint)
    ordered: list[URDFJoint] = []
    stack = children.get(roots[0], [])[::-1]
    while stack:
        joint = stack.pop()
        ordered.append(joint)
        stack.extend(children.get(joint.child, [])[::-1])
    if len(ordered) < len(joints):
        reached = {joint.name for joint in ordered}
        loop = [joint.name for joint in joints if joint.name not in reached]
        raise URDFError(f"URDF has a kinematic cycle through joints: {', '.join(loop)}")
    return roots[0], tuple(ordered)
