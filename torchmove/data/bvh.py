"""BVH (Biovision hierarchy) reader: hierarchy + motion, joint positions by its own FK, then IK.

Forward kinematics (the usual BVH convention):

* each joint has an ``OFFSET`` (its origin in the parent's frame) and ``CHANNELS`` in any order, e.g.
  ``Xposition Yposition Zposition Zrotation Xrotation Yrotation``;
* the local rotation is the product of the rotation channels in the order listed (``Zrotation Xrotation
  Yrotation`` -> ``R = Rz Rx Ry``), angles in degrees;
* the local translation is the ``OFFSET``; position channels, where present, replace it (for the root
  they give its position in the world);
* ``G_joint = G_parent R``, ``p_joint = p_parent + G_parent t``.

:func:`read_bvh` takes the shoulder, elbow and wrist joints (default ``RightArm``, ``RightForeArm``,
``RightHand``), their world positions times ``scale`` (metres), and maps them to the ``human_arm`` angles
with :func:`torchmove.data.from_markers`, using the body frame of the ``torso`` joints when the file
has them (default ``LeftArm``, ``RightArm``, ``Hips``), otherwise the fixed ``frame`` (default ``"y-up"``:
y up, z forward, x the character's left).
"""
from __future__ import annotations

import math
import os
import pathlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from torchmove.data.amc import MocapArm, euler_matrix
from torchmove.errors import DataFormatError, ParameterError

__all__ = ["BVHJoint", "BVH", "parse_bvh", "bvh_fk", "read_bvh"]

_CHANNELS = {"xposition", "yposition", "zposition", "xrotation", "yrotation", "zrotation"}


@dataclass
class BVHJoint:
    name: str
    parent: str | None
    offset: np.ndarray
    channels: list[str] = field(default_factory=list)
    channel_index: int = 0  # first column of its channels in the motion rows
    end_site: np.ndarray | None = None


@dataclass
class BVH:
    """A parsed BVH file: joints in file order, the motion (T, n_channels) and the frame time (s)."""

    joints: dict[str, BVHJoint]
    motion: np.ndarray
    frame_time: float
    path: str = ""

    @property
    def rate(self) -> float:
        return 1.0 / self.frame_time


def _tokens(text: str) -> list[tuple[str, int]]:
    out = []
    for i, line in enumerate(text.splitlines(), start=1):
        for t in line.replace("{", " { ").replace("}", " } ").split():
            out.append((t, i))
    return out


def parse_bvh(path: str | os.PathLike) -> BVH:
    """Parse a BVH file.

    Raises:
        DataFormatError: missing file, no HIERARCHY/MOTION, unbalanced braces, bad CHANNELS, a frame count
            or frame time that is missing or wrong, truncated motion rows, non-numeric values.
    """
    p = pathlib.Path(path)
    if not p.is_file():
        raise DataFormatError(f"BVH file {str(p)!r} does not exist; expected a readable .bvh file")
    text = p.read_text(errors="replace")
    up = text.upper()
    h = up.find("HIERARCHY")
    m = up.find("MOTION")
    if h < 0:
        raise DataFormatError(f"{p}: no HIERARCHY section; expected a BVH file")
    if m < 0:
        raise DataFormatError(f"{p}: no MOTION section (the file may be truncated); expected HIERARCHY then MOTION")
    toks = _tokens(text[h + len("HIERARCHY"): m])
    line_base = text[: h].count("\n")
    joints: dict[str, BVHJoint] = {}
    stack: list[str | None] = []
    k = 0
    ncol = 0

    def err(msg: str, line: int) -> DataFormatError:
        return DataFormatError(f"{p} line {line + line_base}: {msg}")

    def num(j: int, what: str) -> float:
        if j >= len(toks):
            raise DataFormatError(f"{p}: the hierarchy ends inside {what} (truncated?)")
        try:
            return float(toks[j][0])
        except ValueError:
            raise err(f"non-numeric {what} {toks[j][0]!r}", toks[j][1]) from None

    pending: tuple[str, str | None, int] | None = None  # (name, parent, line) of a joint before its "{"
    current: list[str | None] = []  # joint owning each open brace (None for End Site)
    while k < len(toks):
        t, line = toks[k]
        tl = t.upper()
        if tl in ("ROOT", "JOINT"):
            if k + 1 >= len(toks):
                raise err(f"{t} without a name", line)
            name = toks[k + 1][0]
            if name in joints:
                raise err(f"duplicate joint name {name!r}", line)
            parent = next((c for c in reversed(current) if c is not None), None)
            if tl == "ROOT" and current:
                raise err("ROOT inside another joint", line)
            if tl == "JOINT" and parent is None:
                raise err(f"JOINT {name} outside the ROOT", line)
            pending = (name, parent, line)
            k += 2
        elif tl == "END":
            if k + 1 < len(toks) and toks[k + 1][0].upper() == "SITE":
                k += 2
                pending = ("<end>", None, line)
            else:
                raise err("END without SITE", line)
        elif t == "{":
            if pending is None:
                raise err("'{' without a ROOT/JOINT/End Site", line)
            name, parent, _ = pending
            if name == "<end>":
                current.append(None)
            else:
                joints[name] = BVHJoint(name, parent, np.zeros(3))
                current.append(name)
            stack.append(name)
            pending = None
            k += 1
        elif t == "}":
            if not current:
                raise err("unbalanced '}'", line)
            current.pop()
            stack.pop()
            k += 1
        elif tl == "OFFSET":
            off = np.array([num(k + 1, "OFFSET"), num(k + 2, "OFFSET"), num(k + 3, "OFFSET")])
            if not current:
                raise err("OFFSET outside a joint", line)
            if current[-1] is None:
                owner = next((c for c in reversed(current) if c is not None), None)
                if owner is not None:
                    joints[owner].end_site = off
            else:
                joints[current[-1]].offset = off
            k += 4
        elif tl == "CHANNELS":
            if not current or current[-1] is None:
                raise err("CHANNELS outside a joint", line)
            try:
                n = int(toks[k + 1][0])
            except (ValueError, IndexError):
                raise err("CHANNELS without a count", line) from None
            chans = [toks[k + 2 + c][0].lower() for c in range(n) if k + 2 + c < len(toks)]
            if len(chans) != n or any(c not in _CHANNELS for c in chans):
                raise err(f"CHANNELS {n} {chans}; expected {n} of Xposition Yposition Zposition Xrotation "
                          f"Yrotation Zrotation", line)
            jt = joints[current[-1]]
            jt.channels, jt.channel_index = chans, ncol
            ncol += n
            k += 2 + n
        else:
            raise err(f"unexpected token {t!r} in the hierarchy", line)
    if current:
        raise DataFormatError(f"{p}: unbalanced braces in the hierarchy ({len(current)} not closed; truncated?)")
    if not joints:
        raise DataFormatError(f"{p}: the hierarchy has no joints")
    # --- motion
    mlines = text[m:].splitlines()
    line0 = text[:m].count("\n") + 1
    n_frames, frame_time, row0 = None, None, None
    for j, ln in enumerate(mlines[1:], start=1):
        s = ln.strip()
        if not s:
            continue
        low = s.lower()
        if low.startswith("frames:"):
            try:
                n_frames = int(s.split(":", 1)[1])
            except ValueError:
                raise DataFormatError(f"{p} line {line0 + j}: bad 'Frames:' line {s!r}") from None
        elif low.startswith("frame time:"):
            try:
                frame_time = float(s.split(":", 1)[1])
            except ValueError:
                raise DataFormatError(f"{p} line {line0 + j}: bad 'Frame Time:' line {s!r}") from None
            row0 = j + 1
            break
        else:
            raise DataFormatError(f"{p} line {line0 + j}: {s[:40]!r}; expected 'Frames: N' and 'Frame Time: dt'")
    if n_frames is None or frame_time is None:
        raise DataFormatError(f"{p}: MOTION lacks 'Frames:' or 'Frame Time:' (truncated?)")
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise DataFormatError(f"{p}: Frame Time {frame_time}; expected a positive number of seconds")
    rows = []
    for j, ln in enumerate(mlines[row0:], start=row0):
        s = ln.split()
        if not s:
            continue
        if len(s) != ncol:
            raise DataFormatError(f"{p} line {line0 + j}: frame {len(rows)} has {len(s)} values; expected {ncol} "
                                  f"(one per channel) — the file may be truncated")
        try:
            rows.append([float(v) for v in s])
        except ValueError:
            raise DataFormatError(f"{p} line {line0 + j}: non-numeric value in frame {len(rows)}") from None
    if len(rows) != n_frames:
        raise DataFormatError(f"{p}: {len(rows)} motion rows but 'Frames: {n_frames}'; the file is truncated or "
                              f"its frame count is wrong")
    if n_frames == 0:
        raise DataFormatError(f"{p}: no motion frames")
    motion = np.array(rows, dtype=np.float64).reshape(n_frames, ncol)
    if not np.isfinite(motion).all():
        raise DataFormatError(f"{p}: motion contains NaN/inf; expected finite channel values")
    return BVH(joints, motion, frame_time, str(p))


def bvh_fk(bvh: BVH, names: list[str] | None = None) -> dict[str, np.ndarray]:
    """World positions (T, 3) of the joints (all, or ``names`` and their ancestors), file units."""
    T = bvh.motion.shape[0]
    need: list[str] = []
    for n in (names or list(bvh.joints)):
        while n is not None and n not in need:
            need.append(n)
            n = bvh.joints[n].parent
    order = [n for n in bvh.joints if n in need]  # file order: parents before children
    G: dict[str, np.ndarray] = {}
    P: dict[str, np.ndarray] = {}
    for n in order:
        j = bvh.joints[n]
        cols = bvh.motion[:, j.channel_index: j.channel_index + len(j.channels)]
        t = np.tile(j.offset, (T, 1))
        rot_ch = [(c, cols[:, i]) for i, c in enumerate(j.channels) if c.endswith("rotation")]
        for i, c in enumerate(j.channels):
            if c.endswith("position"):
                t[:, "xyz".index(c[0])] = cols[:, i]
        if rot_ch:
            # listed order = multiplication order left to right: R = R_c1 R_c2 R_c3; euler_matrix applies
            # its order first-to-last (R = R_last ... R_first), so pass the reversed list
            angs = np.deg2rad(np.stack([v for _, v in rot_ch[::-1]], -1))
            R = euler_matrix(angs, "".join(c[0] for c, _ in rot_ch[::-1]))
        else:
            R = np.broadcast_to(np.eye(3), (T, 3, 3))
        if j.parent is None:
            G[n] = R
            P[n] = t
        else:
            G[n] = G[j.parent] @ R
            P[n] = P[j.parent] + np.einsum("tij,tj->ti", G[j.parent], t)
    return P


def read_bvh(path: str | os.PathLike, joints: tuple[str, str, str] = ("RightArm", "RightForeArm", "RightHand"),
             *, torso: tuple[str, str, str] | None = ("LeftArm", "RightArm", "Hips"), frame: Any = "y-up",
             scale: float = 1.0, mirror: bool = False, robot: Any = None, **ik_kwargs: Any) -> MocapArm:
    """Read a BVH file and return the arm's ``human_arm`` angles.

    Args:
        path: the .bvh file.
        joints: names of the shoulder, elbow and wrist joints.
        torso: (left shoulder, right shoulder, pelvis) joint names for the body frame; used when all exist
            in the file (None: never), else ``frame`` is used.
        frame: the file's axes (see :data:`torchmove.data.ik.FRAMES`), default ``"y-up"``.
        scale: file units to metres (e.g. 0.01 for centimetres, 0.0254 for inches).
        mirror: mirror the body through its sagittal plane (for a LEFT arm given in ``joints``; then give
            ``torso`` as usual — it is swapped for you).
        robot, ik_kwargs: passed to :func:`from_markers`.

    Returns:
        :class:`~torchmove.data.amc.MocapArm` (``upper_arm`` / ``forearm`` = the skeleton's offsets, metres).

    Raises:
        DataFormatError: missing / malformed / truncated file, joints not in the file (lists those that
            are), implausible units (a hint names the likely unit).
    """
    from torchmove.data.ik import _frame_matrix, from_markers

    bvh = parse_bvh(path)
    if len(joints) != 3:
        raise ParameterError(f"joints = {joints}; expected (shoulder, elbow, wrist) joint names")
    missing = [n for n in joints if n not in bvh.joints]
    if missing:
        raise DataFormatError(f"{path}: joints {missing} are not in the file; it has {list(bvh.joints)[:40]}")
    s, e, w = joints
    if bvh.joints[e].parent != s or bvh.joints[w].parent != e:
        raise DataFormatError(f"{path}: {joints} are not a parent-child chain (parents: {e} <- "
                              f"{bvh.joints[e].parent}, {w} <- {bvh.joints[w].parent}); expected shoulder -> elbow -> wrist")
    use_torso = torso is not None and all(n in bvh.joints for n in torso)
    P = bvh_fk(bvh, list(joints) + (list(torso) if use_torso else []))
    scale = float(scale)
    sh, el, wr = P[s] * scale, P[e] * scale, P[w] * scale
    Rf = _frame_matrix(frame)
    tor = None
    if use_torso:
        tor = tuple(P[n] * scale for n in torso)
    if mirror:
        # into robot axes first, then y -> -y (the body's left-right), so the left arm becomes a right arm
        Mr = np.diag([1.0, -1.0, 1.0]) @ Rf
        sh, el, wr = sh @ Mr.T, el @ Mr.T, wr @ Mr.T
        if tor is not None:
            tor = (tor[1] @ Mr.T, tor[0] @ Mr.T, tor[2] @ Mr.T)
        fr = None
    else:
        fr = Rf
    res = from_markers(sh, el, wr, frame=fr, robot=robot, torso=tor, **ik_kwargs)
    Lu = float(np.linalg.norm(bvh.joints[e].offset)) * scale
    Lf = float(np.linalg.norm(bvh.joints[w].offset)) * scale
    positions = {"shoulder": sh, "elbow": el, "hand": wr}
    if tor is not None:
        positions.update(left_shoulder=tor[0], right_shoulder=tor[1], pelvis=tor[2])
    frames = np.arange(bvh.motion.shape[0])
    raw = {n: bvh.motion[:, bvh.joints[n].channel_index: bvh.joints[n].channel_index + len(bvh.joints[n].channels)]
           for n in joints}
    return MocapArm(res.q, list(res.joint_names), Lu, Lf, bvh.rate, positions, frames, raw, source=str(path),
                    quality=res.quality)
