"""CMU / Acclaim ASF (skeleton) + AMC (motion) reader, mapped to the 4-DOF ``human_arm`` convention.

ASF forward kinematics (the Acclaim convention, as in CMU's viewer):

* each bone has ``direction`` (unit vector, in the ASF world axes), ``length`` (ASF units), ``axis``
  (three angles + an order, e.g. ``0 0 -20 XYZ``) and ``dof`` (a subset of ``rx ry rz`` in a given order);
* ``C = rot(axis)``: the rotations about the axes named by the order, applied in that order
  (``XYZ``: ``C = Rz(az) Ry(ay) Rx(ax)``); ``M = `` the AMC rotation values of the bone's dofs, applied in
  the dof order (``rx ry rz``: ``M = Rz Ry Rx``; missing dofs are 0);
* ``G_bone = G_parent C M C^-1`` and ``p_bone_end = p_parent_end + G_bone (length * direction)``;
  the root: ``G_root = C_root M_root C_root^-1`` with ``C_root`` from its ``orientation`` and ``axis``
  order, and position = the AMC root translation (TX TY TZ in the ``order`` line) (+ the ASF ``position``
  when the AMC has no translation).

Units: ASF ``:units length L`` means one length unit = (1/L) inch (CMU: L = 0.45), so metres = value *
0.0254 / L; angles in degrees (``angle deg``, AMC ``:DEGREES``) or radians.

The right arm's markers are the end of ``rclavicle`` (shoulder), the end of ``rhumerus`` (elbow) and the
end of ``rradius`` (wrist = the hand reference point); the body frame comes from the ends of
``lclavicle`` / ``rclavicle`` and the root (pelvis), then :func:`torchmove.data.from_markers` gives the
``human_arm`` angles. ``arm="left"`` mirrors the skeleton through its sagittal plane first, so the left
arm is expressed in the same (right-arm) convention.
"""
from __future__ import annotations

import math
import os
import pathlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from torchmove.errors import DataFormatError, ParameterError

__all__ = ["Bone", "Skeleton", "read_asf", "parse_amc", "MocapArm", "read_amc", "asf_fk", "euler_matrix"]


def _axis_rot(axis: str, ang: np.ndarray) -> np.ndarray:
    c, s = np.cos(ang), np.sin(ang)
    o, z = np.ones_like(ang), np.zeros_like(ang)
    if axis == "x":
        rows = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == "y":
        rows = [[c, z, s], [z, o, z], [-s, z, c]]
    else:
        rows = [[c, -s, z], [s, c, z], [z, z, o]]
    return np.stack([np.stack(r, -1) for r in rows], -2)


def euler_matrix(angles: np.ndarray, order: str) -> np.ndarray:
    """Rotation matrices (..., 3, 3) for rotations about the axes in ``order`` (e.g. "xyz"), applied in that
    order to column vectors: ``order = "xyz"`` -> ``Rz(angles[..., 2]) Ry(angles[..., 1]) Rx(angles[..., 0])``.
    Angles in radians."""
    angles = np.asarray(angles, dtype=np.float64)
    R = np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3)).copy()
    for k, ax in enumerate(order.lower()):
        R = _axis_rot(ax, angles[..., k]) @ R
    return R


@dataclass
class Bone:
    """One ASF bone (lengths in ASF units, angles in radians)."""

    name: str
    direction: np.ndarray
    length: float
    axis: np.ndarray
    axis_order: str
    dof: list[str]
    parent: str | None = None
    children: list[str] = field(default_factory=list)

    @property
    def C(self) -> np.ndarray:
        return euler_matrix(self.axis, self.axis_order)


@dataclass
class Skeleton:
    """A parsed ASF file. ``unit_m``: metres per ASF length unit; ``angle_deg``: angles in degrees."""

    name: str
    bones: dict[str, Bone]
    root_order: list[str]
    root_axis: str
    root_position: np.ndarray
    root_orientation: np.ndarray
    unit_m: float
    angle_deg: bool
    path: str = ""

    def chain(self, name: str) -> list[str]:
        """Bone names from the root's first child down to ``name``."""
        out = []
        while name is not None and name != "root":
            out.append(name)
            name = self.bones[name].parent
        return out[::-1]

    def length_m(self, name: str) -> float:
        return self.bones[name].length * self.unit_m


def _file(path: Any, what: str) -> pathlib.Path:
    p = pathlib.Path(path)
    if not p.is_file():
        raise DataFormatError(f"{what} file {str(p)!r} does not exist; expected a readable {what} file")
    return p


def _floats(tokens: list[str], path: pathlib.Path, lineno: int, what: str) -> list[float]:
    try:
        return [float(t) for t in tokens]
    except ValueError:
        raise DataFormatError(f"{path} line {lineno}: non-numeric {what} {tokens}; expected numbers") from None


def read_asf(path: str | os.PathLike) -> Skeleton:
    """Parse an ASF skeleton file.

    Raises:
        DataFormatError: missing file, missing sections (``:bonedata``, ``:hierarchy``), a bone without
            ``direction``/``length``/``axis``, unknown parents, non-numeric values.
    """
    p = _file(path, "ASF")
    lines = p.read_text(errors="replace").splitlines()
    name, unit_len, angle_deg = "", 1.0, True
    root_order, root_axis = ["tx", "ty", "tz", "rx", "ry", "rz"], "xyz"
    root_pos, root_ori = np.zeros(3), np.zeros(3)
    bones: dict[str, Bone] = {}
    section = None
    cur: dict[str, Any] | None = None
    hierarchy: list[tuple[int, list[str]]] = []
    seen_sections = set()
    for i, raw in enumerate(lines, start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if line.startswith(":"):
            parts = line.split()
            section = parts[0][1:].lower()
            seen_sections.add(section)
            if section == "name" and len(parts) > 1:
                name = parts[1]
            continue
        tok = line.split()
        key = tok[0].lower()
        if section == "units":
            if key == "length" and len(tok) > 1:
                unit_len = _floats(tok[1:2], p, i, "length unit")[0]
            elif key == "angle" and len(tok) > 1:
                angle_deg = tok[1].lower().startswith("deg")
        elif section == "root":
            if key == "order":
                root_order = [t.lower() for t in tok[1:]]
            elif key == "axis" and len(tok) > 1:
                root_axis = tok[1].lower()
            elif key == "position":
                root_pos = np.array(_floats(tok[1:4], p, i, "root position"))
            elif key == "orientation":
                root_ori = np.array(_floats(tok[1:4], p, i, "root orientation"))
        elif section == "bonedata":
            if key == "begin":
                cur = {"line": i}
            elif key == "end":
                if cur is None:
                    raise DataFormatError(f"{p} line {i}: 'end' without 'begin' in :bonedata")
                for need in ("name", "direction", "length", "axis"):
                    if need not in cur:
                        raise DataFormatError(f"{p}: bone starting at line {cur['line']} has no '{need}'; expected "
                                              f"name, direction, length and axis for every bone")
                bones[cur["name"]] = Bone(cur["name"], cur["direction"], cur["length"], cur["axis"],
                                          cur["axis_order"], cur.get("dof", []))
                cur = None
            elif cur is not None:
                if key == "name":
                    cur["name"] = tok[1]
                elif key == "direction":
                    d = np.array(_floats(tok[1:4], p, i, "direction"))
                    if d.shape != (3,):
                        raise DataFormatError(f"{p} line {i}: direction {tok[1:]}; expected 3 numbers")
                    cur["direction"] = d
                elif key == "length":
                    cur["length"] = _floats(tok[1:2], p, i, "length")[0]
                elif key == "axis":
                    vals = _floats(tok[1:4], p, i, "axis")
                    order = tok[4].lower() if len(tok) > 4 else "xyz"
                    if len(vals) != 3 or sorted(order) != ["x", "y", "z"]:
                        raise DataFormatError(f"{p} line {i}: axis {tok[1:]}; expected 3 angles and an order like XYZ")
                    cur["axis"], cur["axis_order"] = np.array(vals), order
                elif key == "dof":
                    dof = [t.lower() for t in tok[1:]]
                    bad = [d for d in dof if d not in ("rx", "ry", "rz", "tx", "ty", "tz", "l")]
                    if bad:
                        raise DataFormatError(f"{p} line {i}: unknown dof {bad}; expected rx ry rz (tx ty tz l)")
                    cur["dof"] = dof
        elif section == "hierarchy":
            if key in ("begin", "end"):
                continue
            hierarchy.append((i, tok))
    if cur is not None:
        raise DataFormatError(f"{p}: the file ends inside the bone starting at line {cur['line']} (truncated?)")
    for need in ("bonedata", "hierarchy"):
        if need not in seen_sections:
            raise DataFormatError(f"{p}: no :{need} section; expected an ASF skeleton file")
    if not bones:
        raise DataFormatError(f"{p}: :bonedata has no bones")
    for i, tok in hierarchy:
        par = tok[0]
        if par != "root" and par not in bones:
            raise DataFormatError(f"{p} line {i}: hierarchy parent {par!r} is not a bone")
        for ch in tok[1:]:
            if ch not in bones:
                raise DataFormatError(f"{p} line {i}: hierarchy child {ch!r} is not a bone")
            bones[ch].parent = par
            if par != "root":
                bones[par].children.append(ch)
    orphans = [b for b in bones.values() if b.parent is None]
    if orphans:
        raise DataFormatError(f"{p}: bones {[b.name for b in orphans][:5]} are not in the :hierarchy")
    ang = (lambda x: np.deg2rad(x)) if angle_deg else (lambda x: np.asarray(x, float))
    for b in bones.values():
        b.axis = ang(b.axis)
    if not unit_len > 0:
        raise DataFormatError(f"{p}: length unit {unit_len}; expected a positive number")
    return Skeleton(name, bones, root_order, root_axis, root_pos, ang(root_ori), 0.0254 / unit_len, angle_deg, str(p))


def parse_amc(path: str | os.PathLike, skeleton: Skeleton) -> tuple[np.ndarray, dict[str, np.ndarray], bool]:
    """Parse an AMC file for ``skeleton``.

    Returns:
        (frame numbers (T,), {bone name or "root": (T, n_dof) values as written}, degrees flag).

    Raises:
        DataFormatError: missing file, no frames, a value line before the first frame number, an unknown
            bone, a wrong number of values, non-numeric values, or a truncated last frame (names the
            frame and the missing bones).
    """
    p = _file(path, "AMC")
    degrees = skeleton.angle_deg
    frames: list[int] = []
    data: list[dict[str, list[float]]] = []
    expected = {"root": len(skeleton.root_order)}
    expected.update({n: len(b.dof) for n, b in skeleton.bones.items() if b.dof})
    with open(p, errors="replace") as fh:
        for i, raw in enumerate(fh, start=1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            if line.startswith(":"):
                up = line.upper()
                if up.startswith(":DEG"):
                    degrees = True
                elif up.startswith(":RAD"):
                    degrees = False
                continue
            tok = line.split()
            if len(tok) == 1 and tok[0].lstrip("-").isdigit():
                frames.append(int(tok[0]))
                data.append({})
                continue
            if not frames:
                raise DataFormatError(f"{p} line {i}: {line[:40]!r} before the first frame number; expected "
                                      f"':FULLY-SPECIFIED', ':DEGREES', then '1' and 'bone values' lines")
            bone = tok[0]
            if bone not in expected:
                raise DataFormatError(f"{p} line {i}: bone {bone!r} is not in the skeleton {skeleton.path or ''} "
                                      f"(or has no dof); expected one of the ASF bones")
            vals = _floats(tok[1:], p, i, f"values of {bone}")
            if len(vals) != expected[bone]:
                raise DataFormatError(f"{p} line {i}: {bone} has {len(vals)} values; expected {expected[bone]} "
                                      f"(its dof in the ASF) — the file may be truncated or for another skeleton")
            data[-1][bone] = vals
    if not frames:
        raise DataFormatError(f"{p}: no frames; expected an AMC motion file (frame numbers followed by bone lines)")
    need = set(expected)
    for k, d in enumerate(data):
        missing = need - set(d)
        if missing:
            where = "last" if k == len(data) - 1 else f"{k}-th"
            raise DataFormatError(
                f"{p}: frame {frames[k]} (the {where} frame) lacks bones {sorted(missing)[:6]}; expected every "
                f"frame to list all {len(need)} moving bones" + (" (the file looks truncated)" if k == len(data) - 1 else "")
            )
    out = {b: np.array([d[b] for d in data], dtype=np.float64) for b in need}
    fr = np.array(frames, dtype=np.int64)
    if fr.size > 1 and not (np.diff(fr) > 0).all():
        k = int(np.flatnonzero(np.diff(fr) <= 0)[0])
        raise DataFormatError(f"{p}: frame number {fr[k + 1]} follows {fr[k]}; expected increasing frame numbers")
    return fr, out, degrees


def asf_fk(skeleton: Skeleton, motion: dict[str, np.ndarray], degrees: bool = True,
           bones: list[str] | None = None) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """ASF forward kinematics (see the module docstring), vectorised over frames.

    Args:
        skeleton: from :func:`read_asf`. motion: from :func:`parse_amc` ({bone: (T, n_dof)}).
        degrees: whether the motion's angles are degrees. bones: compute only these and their ancestors.

    Returns:
        (positions {bone: (T, 3) end point, "root": root position}, rotations {bone: (T, 3, 3) G}) in ASF
        world axes and ASF length units.
    """
    T = next(iter(motion.values())).shape[0]
    conv = np.deg2rad if degrees else (lambda x: x)
    root = motion.get("root", np.zeros((T, len(skeleton.root_order))))
    trans = np.tile(skeleton.root_position, (T, 1)).astype(np.float64)
    rot = np.zeros((T, 3))
    rot_order = ""
    for k, ch in enumerate(skeleton.root_order):
        if ch in ("tx", "ty", "tz"):
            trans[:, "xyz".index(ch[1])] = root[:, k]
        elif ch in ("rx", "ry", "rz"):
            rot[:, len(rot_order)] = conv(root[:, k])
            rot_order += ch[1]
    Croot = euler_matrix(skeleton.root_orientation, skeleton.root_axis)
    Mroot = euler_matrix(rot[:, : len(rot_order)], rot_order) if rot_order else np.broadcast_to(np.eye(3), (T, 3, 3))
    G = {"root": Croot @ Mroot @ Croot.T}
    P = {"root": trans}
    wanted: set[str] = set()
    for b in (bones or list(skeleton.bones)):
        wanted.update(skeleton.chain(b))

    def visit(name: str) -> None:
        b = skeleton.bones[name]
        par = b.parent or "root"
        if par not in G:
            visit(par)
        C = b.C
        rdofs = [d for d in b.dof if d.startswith("r")]
        if rdofs and name in motion:
            vals = motion[name]
            idx = [k for k, d in enumerate(b.dof) if d.startswith("r")]
            M = euler_matrix(conv(vals[:, idx]), "".join(d[1] for d in rdofs))
            G[name] = G[par] @ C @ M @ C.T
        else:
            G[name] = np.broadcast_to(G[par], (T, 3, 3)).copy()  # C I C^-1 = I
        P[name] = P[par] + b.length * np.einsum("tij,j->ti", G[name], b.direction)

    for nm in sorted(wanted, key=lambda n: len(skeleton.chain(n))):
        if nm not in G:
            visit(nm)
    return P, G


@dataclass
class MocapArm:
    """The right (or mirrored left) arm read from a motion-capture file.

    Attributes:
        q: (T, 4) ``human_arm`` joint angles (rad).
        joint_names: the four joint names.
        upper_arm, forearm: the skeleton's bone lengths (m).
        rate: frame rate (Hz).
        positions: {"shoulder", "elbow", "hand", "left_shoulder", "right_shoulder", "pelvis"}: (T, 3) metres in
            the file's world axes (mirrored for the left arm).
        frames: (T,) frame numbers of the file.
        raw: {bone: (T, n_dof)} the file's own values for the arm's bones (degrees as written).
        source: the file paths.
        quality: the IK quality report (:class:`torchmove.data.ik.IKQuality`) of the take.
    """

    q: torch.Tensor
    joint_names: list[str]
    upper_arm: float
    forearm: float
    rate: float
    positions: dict[str, np.ndarray]
    frames: np.ndarray
    raw: dict[str, np.ndarray]
    source: str = ""
    quality: Any = None

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame."""
        return (self.q.shape[0] - 1) / self.rate

    def demonstrations(self, M: int | None = None, segments: list[tuple[int, int]] | None = None, **kw: Any):
        """The take (or its ``segments``) as :class:`Demonstrations` (resampled to M if given)."""
        from torchmove.data.demonstrations import Demonstrations

        segs = segments if segments is not None else [(0, self.q.shape[0])]
        meta = {"source": self.source, "upper_arm": self.upper_arm, "forearm": self.forearm}
        meta.update(kw.pop("metadata", {}))
        kw.setdefault("quality", self.quality)
        return Demonstrations.from_segments(self.q, segs, self.joint_names, M=M, rate=self.rate, metadata=meta, **kw)


_MIRROR_SIDE = {"right": ("rclavicle", "rhumerus", "rradius", "lclavicle"),
                "left": ("lclavicle", "lhumerus", "lradius", "rclavicle")}


def read_amc(asf_path: str | os.PathLike, amc_path: str | os.PathLike, arm: str = "right",
             rate: float = 120.0, robot: Any = None, **ik_kwargs: Any) -> MocapArm:
    """Read a CMU ASF/AMC pair and return the arm's ``human_arm`` angles (see the module docstring).

    Args:
        asf_path, amc_path: the skeleton and motion files.
        arm: ``"right"`` or ``"left"`` (mirrored into the right-arm convention).
        rate: frames per second (CMU: 120; AMC files do not store it).
        robot: passed to :func:`from_markers` (joint limits for the branch choice).
        ik_kwargs: further options of :func:`from_markers` (e.g. ``straight_tol``).

    Returns:
        :class:`MocapArm` (angles, bone lengths in metres, frame rate, marker positions).

    Raises:
        DataFormatError: missing/malformed/truncated files, a skeleton without the arm's bones.
        ParameterError: bad ``arm`` or ``rate``.
    """
    from torchmove.data.ik import from_markers

    if arm not in _MIRROR_SIDE:
        raise ParameterError(f"arm = {arm!r}; expected 'right' or 'left'")
    rate = float(rate)
    if not math.isfinite(rate) or rate <= 0:
        raise ParameterError(f"rate = {rate}; expected a positive frame rate in Hz")
    sk = read_asf(asf_path)
    clav, hum, rad, other_clav = _MIRROR_SIDE[arm]
    missing = [b for b in (clav, hum, rad, other_clav) if b not in sk.bones]
    if missing:
        raise DataFormatError(f"{asf_path}: skeleton has no bones {missing}; expected a CMU-style skeleton with "
                              f"lclavicle/rclavicle, {hum}, {rad}")
    frames, motion, deg = parse_amc(amc_path, sk)
    P, _ = asf_fk(sk, motion, deg, bones=[rad, other_clav])
    u = sk.unit_m
    sh, el, wr = P[clav] * u, P[hum] * u, P[rad] * u
    own, oth, pel = P[clav] * u, P[other_clav] * u, P["root"] * u
    if arm == "right":
        torso = (oth, own, pel)
    else:
        Mx = np.diag([-1.0, 1.0, 1.0])  # mirror through a vertical plane: the left arm becomes a right arm
        sh, el, wr, own, oth, pel = (x @ Mx for x in (sh, el, wr, own, oth, pel))
        torso = (oth, own, pel)  # after mirroring, the other (right) clavicle is the mirror image's left
    res = from_markers(sh, el, wr, robot=robot, torso=torso, **ik_kwargs)
    positions = {"shoulder": sh, "elbow": el, "hand": wr, "left_shoulder": torso[0], "right_shoulder": torso[1],
                 "pelvis": pel}
    raw = {b: motion[b] for b in (clav, hum, rad) if b in motion}
    return MocapArm(res.q, list(res.joint_names), sk.length_m(hum), sk.length_m(rad), rate, positions, frames, raw,
                    source=f"{asf_path} + {amc_path}", quality=res.quality)
