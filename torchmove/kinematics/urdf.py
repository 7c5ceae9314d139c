"""Reading a URDF: its text from a path, str or bytes, and its kinematic content, in float64.

The document is read once, by pytorch-kinematics' bundled parser
(:mod:`pytorch_kinematics.urdf_parser_py.urdf`), which returns origins, axes, limits and ``<mimic>`` as
Python floats (``axis`` None when absent; the URDF default is then x). Its XML is parsed with lxml (the
parser's own XML library) with entity expansion and network access off. A file the parser refuses for
mesh, material or transmission details (iCub's ``<texture/>`` without ``filename``; a ``<limit>`` without the
``effort``/``velocity`` that kinematics never reads) is read again with every ``<visual>``, ``<collision>``
and ``<material>`` removed and those two attributes filled in. Everything is then checked here
(:func:`read_urdf`): link references, unique names, joint types, finite and bounded numbers.
"""
from __future__ import annotations

import contextlib
import copy
import io
import math
import os
import pathlib
import re
import warnings
from dataclasses import dataclass, field
from typing import Optional, Union

import numpy as np

from ..errors import DataFormatError, ModelFormatError

MOVABLE = ("revolute", "continuous", "prismatic")
KNOWN_TYPES = ("revolute", "continuous", "prismatic", "fixed", "floating", "planar")
MAX_FILE_BYTES = 64 * 2 ** 20  # URDFs of real robots are a few hundred kB
MAX_LENGTH = 1e4  # m: an origin farther than this is a unit or typing error, not a robot
MAX_ANGLE = 1e4  # rad: rpy angles beyond this lose all precision in cos/sin


@dataclass
class JointSpec:
    """One ``<joint>`` of a URDF, numbers in float64."""

    name: str
    type: str
    parent: str
    child: str
    xyz: tuple = (0.0, 0.0, 0.0)
    rpy: tuple = (0.0, 0.0, 0.0)
    axis: tuple = (1.0, 0.0, 0.0)  # unit; the URDF default x when <axis> is absent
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
    stripped: bool = False  # visual/collision/material had to be removed for the parser

    def path(self, end_link: str, base_link: Optional[str]) -> tuple[str, list]:
        """Joints from ``base_link`` (default: the root above ``end_link``) down to ``end_link``, base first."""
        if end_link not in self.links:
            raise ModelFormatError(
                f"end_link {end_link!r} is not a link of URDF robot {self.name!r}; expected one of its links, "
                f"e.g. an end link: {_some(self._leaves() or self.links)}")
        if base_link is not None and base_link not in self.links:
            raise ModelFormatError(
                f"base_link {base_link!r} is not a link of URDF robot {self.name!r}; expected one of "
                f"{_some(self._ancestors(end_link))} (the links above end_link {end_link!r})")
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
            raise ModelFormatError(
                f"end_link {end_link!r} is not below base_link {base_link!r} in URDF robot {self.name!r}; "
                f"expected base_link to be one of the links above {end_link!r}: "
                f"{_some(self._ancestors(end_link))}")
        joints.reverse()
        return base_link, joints

    def _ancestors(self, link: str) -> list:
        out, seen = [], {link}
        while link in self.parent_joint:
            link = self.parent_joint[link].parent
            if link in seen:
                break
            seen.add(link)
            out.append(link)
        return out

    def _leaves(self) -> list:
        parents = {j.parent for j in self.joints.values()}
        return [l for l in self.links if l not in parents]


def read_source(source: Union[str, bytes, os.PathLike]) -> str:
    """The URDF text of ``source``: a path (str or PathLike) or the URDF text itself (str or bytes)."""
    if isinstance(source, (bytes, bytearray)):
        if not bytes(source).strip():
            raise ModelFormatError("URDF text is empty; expected the URDF text or a path to a .urdf file")
        if len(source) > MAX_FILE_BYTES:
            raise ModelFormatError(f"URDF text has {len(source)} bytes; expected at most {MAX_FILE_BYTES}")
        try:
            return bytes(source).decode("utf-8-sig")
        except UnicodeDecodeError as e:
            raise ModelFormatError(f"URDF bytes are not UTF-8 ({e}); expected UTF-8 encoded URDF text")
    if isinstance(source, str):
        s = source.lstrip("\ufeff \t\r\n")
        if not s:
            raise ModelFormatError("URDF text is empty; expected the URDF text or a path to a .urdf file")
        if s.startswith("<"):
            if len(source) > MAX_FILE_BYTES:
                raise ModelFormatError(f"URDF text has {len(source)} characters; expected at most {MAX_FILE_BYTES}")
            return source.lstrip("\ufeff")
        if "\n" in source or len(source) > 4096:
            raise ModelFormatError(f"URDF source {source[:40]!r}... is neither XML text (it does not start with "
                                   f"'<') nor a path; expected the URDF text or a path to a .urdf file")
    if isinstance(source, (str, os.PathLike)):
        p = pathlib.Path(source)
        try:
            is_file = p.is_file()
            size = p.stat().st_size if is_file else 0
        except (OSError, ValueError):
            is_file, size = False, 0
        if not is_file:
            raise DataFormatError(f"URDF file {str(p)!r} does not exist (or is not a file); expected a path to "
                                  f"a .urdf file or the URDF text itself")
        if size > MAX_FILE_BYTES:
            raise DataFormatError(f"URDF file {str(p)!r} has {size} bytes; expected at most {MAX_FILE_BYTES}")
        try:
            text = p.read_bytes().decode("utf-8-sig")
        except (OSError, UnicodeDecodeError) as e:
            raise DataFormatError(f"cannot read URDF file {str(p)!r}: {e}; expected a readable UTF-8 text file")
        if not text.strip():
            raise DataFormatError(f"URDF file {str(p)!r} is empty; expected a URDF document")
        return text
    raise ModelFormatError(f"URDF source of type {type(source).__name__} is not supported; expected a path "
                           f"or the URDF text (str or bytes)")


def read_urdf(text: str) -> URDFModel:
    """Parse and check the URDF text. Raises ModelFormatError naming the element and field at fault."""
    node = _xml_root(text)
    for el in node.iterchildren("joint"):  # pk's parser would say only "Invalid joint type"
        if el.get("type") not in KNOWN_TYPES:
            raise ModelFormatError(f"URDF joint {el.get('name')!r} has type {el.get('type')!r}; expected one of "
                                   f"{list(KNOWN_TYPES)}")
    robot, stripped = _parse_pk(node)
    return _to_model(robot, stripped)


def pk_serial_chain(text: str, end_link: str, base_link: str):
    """pytorch-kinematics' own SerialChain ``base_link -> end_link`` built from the URDF text (float32
    constants; floating/planar joints, which pk 0.10 cannot represent, and visual/collision/material elements
    removed first when pk refuses the file as it is). For comparisons; :class:`Robot` does not use it."""
    import pytorch_kinematics as pk

    node = _xml_root(text)
    last = None
    for data in (text.encode("utf-8"), _etree().tostring(_simplified(node, fix_types=True))):
        try:
            with _quiet_pk(), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return pk.build_serial_chain_from_urdf(data, end_link, base_link)
        except Exception as e:  # noqa: BLE001 - pk raises ParseError, KeyError, ValueError, ...
            last = e
    raise ModelFormatError(f"pytorch-kinematics cannot build the chain {base_link!r} -> {end_link!r}: "
                           f"{type(last).__name__}: {last}")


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


# ------------------------------------------------------------------------------------------ private helpers
def _etree():
    from lxml import etree  # pytorch-kinematics' parser works on lxml elements

    return etree


def _xml_root(text: str):
    etree = _etree()
    parser = etree.XMLParser(resolve_entities=False, no_network=True, huge_tree=False, remove_comments=True)
    try:
        node = etree.fromstring(text.encode("utf-8"), parser)  # bytes: an XML declaration is fine
    except etree.XMLSyntaxError as e:
        raise ModelFormatError(f"malformed URDF XML: {e}; expected a well-formed <robot> document")
    if node is None or node.tag != "robot":
        tag = getattr(node, "tag", None)
        raise ModelFormatError(f"URDF root element is <{tag}>; expected <robot>")
    return node


def _parse_pk(node):
    """(pk Robot, stripped): the document as pk's parser reads it, simplified once if it refuses it."""
    from pytorch_kinematics.urdf_parser_py import urdf as pk_urdf
    from pytorch_kinematics.urdf_parser_py.xml_reflection import core

    first = None
    for stripped in (False, True):
        n = _simplified(node) if stripped else node
        try:
            with _quiet_pk():
                return pk_urdf.URDF.from_xml(n, core.Path("robot", tree=_etree().ElementTree(n))), stripped
        except core.ParseError as e:
            first = first or e
        except (AssertionError, ValueError, TypeError, KeyError) as e:  # raised outside a ParseError
            first = first or e
    where = _where(str(first.path)) if hasattr(first, "path") else "the document"
    why = first.e if hasattr(first, "e") else first
    raise ModelFormatError(f"URDF {where}: {why}; expected a valid URDF (numbers where the URDF format has "
                           f"numbers, every required element and attribute present)")


def _to_model(robot, stripped: bool) -> URDFModel:
    """Check the parsed robot and keep its kinematics as float64 :class:`JointSpec`. Duplicate names are
    found from the lists: pk's link_map/joint_map keep only the last of several elements of one name."""
    name = robot.name or "robot"
    links = [l.name for l in robot.links]
    if len(set(links)) != len(links):
        dup = sorted({l for l in links if links.count(l) > 1})
        raise ModelFormatError(f"URDF links {dup} are defined more than once; expected unique link names")
    link_set = set(links)
    joints: dict = {}
    parent_joint: dict = {}
    for j in robot.joints:
        jn, jt = j.name, j.type
        if jn in joints:
            raise ModelFormatError(f"URDF joint {jn!r} is defined more than once; expected unique joint names")
        if jt not in KNOWN_TYPES:
            raise ModelFormatError(f"URDF joint {jn!r} has type {jt!r}; expected one of {list(KNOWN_TYPES)}")
        for role, ln in (("parent", j.parent), ("child", j.child)):
            if ln not in link_set:
                raise ModelFormatError(f"URDF joint {jn!r} has {role} link {ln!r}, which is not defined; "
                                       f"expected a <link name={ln!r}>")
        xyz = _vector(j.origin.xyz if j.origin is not None else None, jn, "origin xyz", MAX_LENGTH, "m")
        rpy = _vector(j.origin.rpy if j.origin is not None else None, jn, "origin rpy", MAX_ANGLE, "rad")
        has_axis = j.axis is not None
        axis = _vector(j.axis if has_axis else (1.0, 0.0, 0.0), jn, "axis xyz", 1e12, "")
        if jt in MOVABLE:
            nrm = math.sqrt(sum(a * a for a in axis))
            if not nrm > 1e-12:
                raise ModelFormatError(f"URDF joint {jn!r} has axis xyz {list(axis)}; expected a nonzero direction")
            axis = tuple(a / nrm for a in axis)
        lower, upper = -math.inf, math.inf
        if j.limit is not None and jt in ("revolute", "prismatic"):
            lower, upper = _limit(j.limit.lower, jn, "lower"), _limit(j.limit.upper, jn, "upper")
            if lower > upper:
                raise ModelFormatError(f"URDF joint {jn!r} has limit lower={lower} > upper={upper}; expected "
                                       f"lower <= upper")
        mimic = None
        if j.mimic is not None:
            mult = 1.0 if j.mimic.multiplier is None else float(j.mimic.multiplier)
            off = 0.0 if j.mimic.offset is None else float(j.mimic.offset)
            for what, v in (("multiplier", mult), ("offset", off)):
                if not (math.isfinite(v) and abs(v) <= MAX_ANGLE):
                    raise ModelFormatError(f"URDF joint {jn!r} has mimic {what}={v}; expected a finite number "
                                           f"of magnitude <= {MAX_ANGLE:g}")
            mimic = (j.mimic.joint, mult, off)
        if j.child in parent_joint:
            raise ModelFormatError(f"URDF link {j.child!r} is the child of two joints "
                                   f"({parent_joint[j.child].name!r} and {jn!r}); expected a tree")
        spec = JointSpec(jn, jt, j.parent, j.child, xyz, rpy, axis, has_axis, lower, upper, mimic)
        joints[jn] = spec
        parent_joint[j.child] = spec
    for j in joints.values():
        if j.mimic is not None and j.mimic[0] not in joints:
            raise ModelFormatError(f"URDF joint {j.name!r} mimics joint {j.mimic[0]!r}, which is not defined; "
                                   f"expected one of {_some(joints)}")
    return URDFModel(name, links, joints, parent_joint, stripped)


def _vector(v, joint: str, what: str, bound: float, unit: str) -> tuple:
    if v is None:
        return (0.0, 0.0, 0.0)
    vals = tuple(float(x) for x in v)
    if len(vals) != 3 or not all(math.isfinite(x) and abs(x) <= bound for x in vals):
        raise ModelFormatError(f"URDF joint {joint!r} has {what} {list(vals)}; expected 3 finite numbers of "
                               f"magnitude <= {bound:g}{' ' + unit if unit else ''}")
    return vals


def _limit(v, joint: str, what: str) -> float:
    v = 0.0 if v is None else float(v)
    if math.isnan(v):
        raise ModelFormatError(f"URDF joint {joint!r} has limit {what}=nan; expected a number")
    return v


def _simplified(node, fix_types: bool = False):
    """A copy without <visual>, <collision>, <material> (no kinematics in them), with the ``effort`` and
    ``velocity`` that pk's parser requires on <limit> filled in, and (``fix_types``, for pk's chain builder)
    floating/planar joints made fixed."""
    r = copy.deepcopy(node)
    for el in list(r.iter("visual", "collision", "material")):
        el.getparent().remove(el)
    for lim in r.iter("limit"):
        for attr in ("effort", "velocity"):
            if lim.get(attr) is None:
                lim.set(attr, "0")
    if fix_types:
        for j in r.iter("joint"):
            if j.get("type") in ("floating", "planar"):
                j.set("type", "fixed")
    return r


@contextlib.contextmanager
def _quiet_pk():
    """Silence the urdf_parser_py messages ("Unknown attribute ...") that pk prints to stderr."""
    from pytorch_kinematics.urdf_parser_py.xml_reflection import core

    old = core.on_error
    core.on_error = lambda message: None
    try:
        with contextlib.redirect_stderr(io.StringIO()):
            yield
    finally:
        core.on_error = old


def _where(path: str) -> str:
    """pk's element path ``/robot[@name='r']/joint[@name='j']/origin[@xyz]`` as "joint 'j', origin xyz"."""
    parts = []
    for seg in path.strip("/").split("/")[1:]:
        m = re.match(r"([\w:.-]+)(.*)", seg)
        if not m:
            continue
        tag, rest = m.groups()
        nm = re.search(r"\[@name='([^']*)'\]", rest)
        attr = re.search(r"\[@([\w:.-]+)\]", rest)
        parts.append(f"{tag} {nm.group(1)!r}" if nm else (f"{tag} {attr.group(1)}" if attr else tag))
    return ", ".join(parts) if parts else "document"


def _some(names, k=12):
    names = list(names)
    s = ", ".join(repr(n) for n in names[:k])
    return f"[{s}{', ...' if len(names) > k else ''}] ({len(names)} in all)"
