"""URDF reading for :mod:`torchmove.kinematics` (private).

The URDF is parsed twice, on purpose:

* by pytorch-kinematics (``pk.build_serial_chain_from_urdf``), which validates the file and extracts the
  serial chain (the sequence of frames and joints from the base link to the end link);
* by :mod:`xml.etree` here, to read every number of the joints on that chain in float64. pytorch-kinematics
  0.10 stores origins as float32 (a 0.30 m link becomes 0.30000001192 m), uses the z axis for a joint
  without ``<axis>`` (the URDF default is x) and ignores ``<mimic>``; torchmove needs none of that.

The two readings must agree on the chain (same joints, same order, same types); a disagreement raises
:class:`~torchmove.errors.ModelFormatError`. URDFs that pytorch-kinematics refuses for mesh or material details
(iCub's ``<texture/>`` without ``filename``) are given to it again with every ``<visual>``, ``<collision>`` and
``<material>`` element removed, since none of them affects kinematics.
"""
from __future__ import annotations

import contextlib
import io
import math
import os
import pathlib
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from typing import Optional, Union

import numpy as np

from .errors import DataFormatError, ModelFormatError

MOVABLE = ("revolute", "continuous", "prismatic")
KNOWN_TYPES = ("revolute", "continuous", "prismatic", "fixed", "floating", "planar")


@dataclass
class JointSpec:
    """One ``<joint>`` of a URDF, numbers in float64."""

    name: str
    type: str
    parent: str
    child: str
    xyz: tuple = (0.0, 0.0, 0.0)
    rpy: tuple = (0.0, 0.0, 0.0)
    axis: tuple = (1.0, 0.0, 0.0)  # URDF default when <axis> is absent
    has_axis: bool = False
    lower: float = -math.inf
    upper: float = math.inf
    mimic: Optional[tuple] = None  # (master joint name, multiplier, offset)

    @property
    def movable(self) -> bool:
        return self.type in MOVABLE


@dataclass
class URDFModel:
    """The kinematic content of a URDF: links, joints, and the tree structure."""

    name: str
    links: list
    joints: dict  # name -> JointSpec (document order preserved)
    parent_joint: dict = field(default_factory=dict)  # child link -> JointSpec

    def roots(self) -> list:
        return [l for l in self.links if l not in self.parent_joint]

    def path(self, end_link: str, base_link: Optional[str]) -> tuple[str, list]:
        """Joints from ``base_link`` (default: the root above ``end_link``) down to ``end_link``, base first."""
        if end_link not in self.links:
            raise ModelFormatError(
                f"end link {end_link!r} is not a link of URDF robot {self.name!r}; expected one of "
                f"{_some(self.links)}")
        if base_link is not None and base_link not in self.links:
            raise ModelFormatError(
                f"base link {base_link!r} is not a link of URDF robot {self.name!r}; expected one of "
                f"{_some(self.links)}")
        joints = []
        link = end_link
        seen = {link}
        while link != base_link and link in self.parent_joint:
            j = self.parent_joint[link]
            joints.append(j)
            link = j.parent
            if link in seen:
                raise ModelFormatError(f"URDF robot {self.name!r} has a kinematic loop through link {link!r}; "
                                       f"expected a tree")
            seen.add(link)
        if base_link is None:
            base_link = link
        elif link != base_link:
            ancestors = [end_link] + [j.parent for j in joints]
            raise ModelFormatError(
                f"end link {end_link!r} is not below base link {base_link!r} in URDF robot {self.name!r}; "
                f"expected base_link to be one of the ancestors of {end_link!r}: {ancestors}")
        joints.reverse()
        return base_link, joints


def _some(names, k=12):
    names = list(names)
    s = ", ".join(repr(n) for n in names[:k])
    return f"[{s}{', ...' if len(names) > k else ''}] ({len(names)} in all)"


def read_source(source: Union[str, bytes, os.PathLike]) -> str:
    """Return the URDF text of ``source``: a path (str or PathLike) or the URDF text itself (str or bytes)."""
    if isinstance(source, bytes):
        return source.decode("utf-8-sig")
    if isinstance(source, str) and source.lstrip("\ufeff \t\r\n").startswith("<"):
        return source.lstrip("\ufeff")
    if isinstance(source, (str, os.PathLike)):
        p = pathlib.Path(source)
        try:
            is_file = p.is_file()
        except (OSError, ValueError):  # e.g. a long text that is not a path
            is_file = False
        if not is_file:
            raise DataFormatError(f"URDF file {str(p)!r} does not exist (or is not a file); expected a path to "
                                  f"a .urdf file or the URDF text itself")
        try:
            return p.read_bytes().decode("utf-8-sig")
        except (OSError, UnicodeDecodeError) as e:
            raise DataFormatError(f"cannot read URDF file {str(p)!r}: {e}; expected a readable UTF-8 text file")
    raise ModelFormatError(f"URDF source of type {type(source).__name__} is not supported; expected a path "
                           f"or the URDF text (str or bytes)")


def _floats(text: Optional[str], n: int, what: str, default: tuple) -> tuple:
    if text is None:
        return default
    parts = text.split()
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        vals = ()
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise ModelFormatError(f"{what} is {text!r}; expected {n} finite numbers separated by spaces")
    return vals


def _float_attr(el, attr, what, default):
    t = el.get(attr)
    if t is None:
        return default
    try:
        v = float(t)
    except ValueError:
        raise ModelFormatError(f"{what} {attr}={t!r} is not a number; expected a number")
    if math.isnan(v):
        raise ModelFormatError(f"{what} {attr} is NaN; expected a number")
    return v


def parse_xml(text: str) -> tuple[ET.Element, URDFModel]:
    """Parse the URDF text with xml.etree (float64 numbers). Raises ModelFormatError on malformed input."""
    try:
        root = ET.fromstring(text.encode("utf-8"))  # bytes: an XML declaration with encoding is fine
    except ET.ParseError as e:
        raise ModelFormatError(f"malformed URDF XML: {e}; expected a well-formed <robot> document")
    if root.tag != "robot":
        raise ModelFormatError(f"URDF root element is <{root.tag}>; expected <robot>")
    name = root.get("name") or "robot"
    links = []
    for el in root.findall("link"):
        ln = el.get("name")
        if not ln:
            raise ModelFormatError("a URDF <link> has no name; expected <link name=\"...\">")
        links.append(ln)
    if len(set(links)) != len(links):
        dup = sorted({l for l in links if links.count(l) > 1})
        raise ModelFormatError(f"URDF links {dup} are defined more than once; expected unique link names")
    link_set = set(links)
    joints: dict = {}
    parent_joint: dict = {}
    for el in root.findall("joint"):
        jn = el.get("name")
        jt = el.get("type")
        if not jn:
            raise ModelFormatError("a URDF <joint> has no name; expected <joint name=\"...\" type=\"...\">")
        if jn in joints:
            raise ModelFormatError(f"URDF joint {jn!r} is defined more than once; expected unique joint names")
        if jt not in KNOWN_TYPES:
            raise ModelFormatError(f"URDF joint {jn!r} has type {jt!r}; expected one of {list(KNOWN_TYPES)}")
        pe, ce = el.find("parent"), el.find("child")
        if pe is None or ce is None or not pe.get("link") or not ce.get("link"):
            raise ModelFormatError(f"URDF joint {jn!r} lacks <parent link=...> or <child link=...>")
        parent, child = pe.get("link"), ce.get("link")
        for ln in (parent, child):
            if ln not in link_set:
                raise ModelFormatError(f"URDF joint {jn!r} refers to link {ln!r}, which is not defined; "
                                       f"expected a <link name={ln!r}>")
        oe = el.find("origin")
        xyz = _floats(oe.get("xyz") if oe is not None else None, 3, f"origin xyz of joint {jn!r}", (0.0, 0.0, 0.0))
        rpy = _floats(oe.get("rpy") if oe is not None else None, 3, f"origin rpy of joint {jn!r}", (0.0, 0.0, 0.0))
        ae = el.find("axis")
        has_axis = ae is not None and ae.get("xyz") is not None
        axis = _floats(ae.get("xyz") if has_axis else None, 3, f"axis of joint {jn!r}", (1.0, 0.0, 0.0))
        nrm = math.sqrt(sum(a * a for a in axis))
        if jt in MOVABLE:
            if nrm < 1e-12:
                raise ModelFormatError(f"joint {jn!r} has a zero axis {axis}; expected a nonzero direction")
            axis = tuple(a / nrm for a in axis)
        lower, upper = -math.inf, math.inf
        le = el.find("limit")
        if le is not None and jt in ("revolute", "prismatic"):
            lower = _float_attr(le, "lower", f"limit of joint {jn!r}", 0.0)
            upper = _float_attr(le, "upper", f"limit of joint {jn!r}", 0.0)
            if lower > upper:
                raise ModelFormatError(f"joint {jn!r} has limit lower={lower} > upper={upper}; expected lower <= upper")
        mimic = None
        me = el.find("mimic")
        if me is not None:
            master = me.get("joint")
            if not master:
                raise ModelFormatError(f"<mimic> of joint {jn!r} has no joint attribute; expected <mimic joint=...>")
            mimic = (master, _float_attr(me, "multiplier", f"mimic of joint {jn!r}", 1.0),
                     _float_attr(me, "offset", f"mimic of joint {jn!r}", 0.0))
        spec = JointSpec(jn, jt, parent, child, xyz, rpy, axis, has_axis, lower, upper, mimic)
        if child in parent_joint:
            raise ModelFormatError(f"link {child!r} is the child of two joints ({parent_joint[child].name!r} and "
                                   f"{jn!r}); expected a tree")
        joints[jn] = spec
        parent_joint[child] = spec
    for j in joints.values():
        if j.mimic is not None and j.mimic[0] not in joints:
            raise ModelFormatError(f"joint {j.name!r} mimics joint {j.mimic[0]!r}, which is not defined")
    return root, URDFModel(name, links, joints, parent_joint)


def _strip_visuals(root: ET.Element) -> str:
    """URDF text with every <visual>, <collision> and <material> element removed (they carry no kinematics),
    and floating/planar joints (which pk 0.10 cannot represent; callers have checked that they are not on the
    chain) turned into fixed joints."""
    import copy as _copy
    r = _copy.deepcopy(root)
    for parent in r.iter():
        for child in list(parent):
            if child.tag in ("visual", "collision", "material"):
                parent.remove(child)
    for j in r.findall("joint"):
        if j.get("type") in ("floating", "planar"):
            j.set("type", "fixed")
    return ET.tostring(r, encoding="unicode")


@contextlib.contextmanager
def _quiet_pk():
    """Silence the urdf_parser_py messages ("Unknown attribute ...") that pk prints to stderr."""
    try:
        from pytorch_kinematics.urdf_parser_py.xml_reflection import core as _core
    except Exception:  # pragma: no cover - layout of another pk version
        _core = None
    old = getattr(_core, "on_error", None)
    if _core is not None:
        _core.on_error = lambda message: None
    try:
        with contextlib.redirect_stderr(io.StringIO()):
            yield
    finally:
        if _core is not None:
            _core.on_error = old


def pk_serial_chain(text: str, root: ET.Element, end_link: str, base_link: str):
    """Build the pytorch-kinematics serial chain (float32, pk's own constants).

    Returns ``(chain, stripped)`` where ``stripped`` says whether visual/collision/material elements had to be
    removed (and off-chain floating/planar joints fixed) for pk to accept the file. Raises ModelFormatError when pk refuses the stripped file as well.
    """
    import pytorch_kinematics as pk

    attempts = [(text, False), (None, True)]
    last = None
    for data, stripped in attempts:
        if data is None:
            data = _strip_visuals(root)
        try:
            with _quiet_pk(), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                chain = pk.build_serial_chain_from_urdf(data.encode("utf-8"), end_link, base_link)
            return chain, stripped
        except Exception as e:  # pk raises ParseError, KeyError, ValueError, ...
            last = e
    raise ModelFormatError(f"pytorch-kinematics cannot build the chain {base_link!r} -> {end_link!r} even "
                           f"after removing visual/collision/material elements: {type(last).__name__}: {last}")


# ----------------------------------------------------------------------------------------- float64 geometry
def rpy_matrix(rpy) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]], dtype=np.float64)


def origin_matrix(j: JointSpec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rpy_matrix(j.rpy)
    T[:3, 3] = j.xyz
    return T


def axis_angle_matrix(axis, angle) -> np.ndarray:
    w = np.asarray(axis, dtype=np.float64)
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def motion_matrix(j: JointSpec, value: float) -> np.ndarray:
    """The joint's own motion by ``value`` (rad or m) about/along its axis, as a 4x4 transform."""
    T = np.eye(4)
    if j.type in ("revolute", "continuous"):
        T[:3, :3] = axis_angle_matrix(j.axis, value)
    elif j.type == "prismatic":
        T[:3, 3] = np.asarray(j.axis) * value
    return T
