"""The serial chain of a URDF model from a base link to an end link, resolved in float64.

:func:`resolve_chain` picks the active joints (the columns of ``q``), follows mimic joints to their masters,
holds the other movable joints at fixed values, and folds everything constant into the :class:`~.kernel.Stage`
constants of the fast kernel. A chain the fast kernel cannot express (a mimic joint that moves with ``q``
before the first active joint, so that the shoulder itself moves) gets ``stages = None`` and the reason; the
robot then evaluates it through pytorch-kinematics (:mod:`.pk_kernel`).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Mapping, Optional, Sequence

import numpy as np

from ..errors import IncompatibleError, ModelFormatError, ParameterError, TorchmoveWarning
from . import urdf as _urdf
from .kernel import Stage

__all__ = ["ChainSpec", "resolve_chain"]


@dataclass
class ChainSpec:
    """Everything a :class:`Robot` needs from its URDF, in float64."""

    base: str
    path: list  # JointSpec, base first (floating/planar ones held at their zero pose)
    active: list  # active joint names, column order of q
    drive: dict  # movable joint name -> (src index or None, multiplier, offset or held value)
    held: dict  # joint name -> value (movable joints on the chain that do not move with q)
    limits: np.ndarray  # (dof, 2)
    shoulder: np.ndarray  # (3,) origin of the first active joint at q = 0, base frame
    link_lengths: np.ndarray  # (dof,)
    chain_joint_order: list  # active joints in chain order
    stages: Optional[tuple]  # fast-kernel stages, or None
    fast_refusal: Optional[str]  # why the fast kernel does not cover the chain


def resolve_chain(model: _urdf.URDFModel, end_link: str, base_link: Optional[str],
                  joints: Optional[Sequence[str]], fixed_values: Optional[Mapping[str, float]]) -> ChainSpec:
    """Resolve the chain ``base_link -> end_link`` of ``model`` (see :meth:`Robot.from_urdf` for the
    arguments and the errors)."""
    base, path = model.path(end_link, base_link)
    chain_desc = f"{base!r} -> {end_link!r}"
    frozen = [j for j in path if j.type in ("floating", "planar")]
    if frozen:
        warnings.warn(f"the chain {chain_desc} has the {frozen[0].type} joint {frozen[0].name!r}"
                      f"{' and others' if len(frozen) > 1 else ''}; a multi-axis joint cannot be a column of q, "
                      f"so it is held at its zero pose (as a fixed joint); choose a base_link below it to avoid "
                      f"this", TorchmoveWarning, stacklevel=3)
    movable = [j for j in path if j.movable]
    if not movable:
        raise ModelFormatError(f"the chain {chain_desc} of URDF robot {model.name!r} has no movable joint "
                               f"(joints on it: {[j.name for j in path]}); expected at least one revolute, "
                               f"continuous or prismatic joint")
    movable_names = [j.name for j in movable]
    by_name = {j.name: j for j in movable}
    active = _active_joints(model, path, movable, by_name, joints, chain_desc)

    def resolve(n: str, seen: tuple = ()) -> tuple:
        """(independent joint, multiplier, offset) that joint ``n`` follows through its mimic chain."""
        j = model.joints[n]
        if j.mimic is None or n in active:
            return n, 1.0, 0.0
        if n in seen:
            raise ModelFormatError(f"mimic joints {list(seen)} form a loop; expected each chain of <mimic> "
                                   f"to end at an independent joint")
        r, m, b = resolve(j.mimic[0], seen + (n,))
        return r, j.mimic[1] * m, j.mimic[1] * b + j.mimic[2]

    fixed_values = _check_fixed_values(fixed_values, by_name, active, resolve, movable_names, chain_desc)

    def held_value(n: str) -> float:
        if n in fixed_values:
            return fixed_values[n]
        r, m, b = resolve(n)
        return m * fixed_values.get(r, 0.0) + b

    drive, held = {}, {}
    for j in movable:
        r, m, b = resolve(j.name)
        if r in active:
            drive[j.name] = (active.index(r), m, b)
        else:
            held[j.name] = held_value(j.name)
            drive[j.name] = (None, 0.0, held[j.name])

    # stages in float64; positions from the first moving joint on are accumulated relative to it (exact offsets)
    T = np.eye(4)
    raw = []  # (joint, revolute, w, origin relative to the first moving joint, src, m, b)
    first_moving = None
    for j in path:
        T = T @ _urdf.origin_matrix(j)
        if not j.movable:
            continue
        src, m_j, b_j = drive[j.name]
        if first_moving is None and src is not None:
            first_moving = T[:3, 3].copy()
            T[:3, 3] = 0.0
        if src is None:
            T = T @ _urdf.motion_matrix(j, held[j.name])
            continue
        w = T[:3, :3] @ np.asarray(j.axis, dtype=np.float64)
        raw.append((j.name, j.type != "prismatic", w, T[:3, 3].copy(), src, m_j, b_j))
    o_end = T[:3, 3].copy()

    limits = np.empty((len(active), 2), dtype=np.float64)
    for i, n in enumerate(active):
        j = by_name[n]
        limits[i] = (-math.inf, math.inf) if j.type == "continuous" else (j.lower, j.upper)
    chain_joint_order = [r[0] for r in raw if r[0] in active]

    if raw[0][0] in active:
        stages = []
        for k, (jn, rev, w, o, src, m, b) in enumerate(raw):
            nxt = raw[k + 1][3] if k + 1 < len(raw) else o_end
            wt = _snap_axis(w)
            stages.append(Stage(jn, rev, wt, tuple(float(x) for x in o), _snap_vec(nxt - o), src, float(m),
                                float(b), _aligned(wt) if rev else None))
        pts = [np.asarray(st.origin) for st in stages if st.joint in active] + [o_end]
        link_lengths = [float(np.linalg.norm(pts[i + 1] - pts[i])) for i in range(len(pts) - 1)]
        return ChainSpec(base, path, active, drive, held, limits, first_moving, np.asarray(link_lengths),
                         chain_joint_order, tuple(stages), None)

    refusal = (f"the mimic joint {raw[0][0]!r} moves with q before the first active joint on the chain "
               f"{chain_desc}, so the shoulder moves")
    shoulder, pts = _zero_pose_origins(path, active, drive)
    link_lengths = [float(np.linalg.norm(pts[i + 1] - pts[i])) for i in range(len(pts) - 1)]
    return ChainSpec(base, path, active, drive, held, limits, shoulder, np.asarray(link_lengths),
                     chain_joint_order, None, refusal)


# ------------------------------------------------------------------------------------------ private helpers
def _active_joints(model, path, movable, by_name, joints, chain_desc) -> list:
    movable_names = [j.name for j in movable]
    if joints is None:
        active = [j.name for j in movable if j.mimic is None]
        if not active:
            raise ModelFormatError(f"every movable joint on the chain {chain_desc} is a mimic joint; "
                                   f"expected an independent joint (pass joints=[...])")
        return active
    if isinstance(joints, str):
        joints = [joints]
    try:
        active = list(joints)
    except TypeError:
        raise ParameterError(f"joints = {joints!r}; expected a list of joint names or None")
    if not active:
        raise ParameterError("joints is empty; expected at least one joint name (or None for all)")
    for n in active:
        if not isinstance(n, str):
            raise ParameterError(f"joints must be joint names (str); got {n!r}; expected e.g. joints=['elbow']")
    dup = sorted({n for n in active if active.count(n) > 1})
    if dup:
        raise ParameterError(f"joints names {dup} more than once; expected each joint once")
    for n in active:
        if n not in model.joints:
            raise IncompatibleError(f"joints names {n!r}, which is not a joint of URDF robot {model.name!r}; "
                                    f"expected one of the movable joints on the chain {chain_desc}: "
                                    f"{movable_names}")
        if n not in by_name:
            jt = model.joints[n]
            why = (f"a {jt.type} joint on the chain" if any(j.name == n for j in path) else "not on the chain")
            raise IncompatibleError(f"joints names {n!r}, which is {why} {chain_desc}; expected one of the "
                                    f"movable joints on the chain: {movable_names}")
        if by_name[n].mimic is not None:
            raise ParameterError(f"joints names {n!r}, which mimics joint {by_name[n].mimic[0]!r}; expected an "
                                 f"independent joint (name {by_name[n].mimic[0]!r} instead)")
    return active


def _check_fixed_values(fixed_values, by_name, active, resolve, movable_names, chain_desc) -> dict:
    if fixed_values is not None and not isinstance(fixed_values, Mapping):
        raise ParameterError(f"fixed_values = {fixed_values!r}; expected a dict {{joint name: value}} or None")
    out = dict(fixed_values or {})
    for n, val in out.items():
        if n not in by_name:
            raise IncompatibleError(f"fixed_values names {n!r}, which is not a movable joint on the chain "
                                    f"{chain_desc}; expected one of {movable_names}")
        if n in active:
            raise ParameterError(f"fixed_values names the active joint {n!r}; expected only held joints")
        if resolve(n)[0] in active:
            raise ParameterError(f"fixed_values names {n!r}, which mimics the active joint "
                                 f"{resolve(n)[0]!r}; expected only held joints")
        try:
            val = float(val)
        except (TypeError, ValueError):
            raise ParameterError(f"fixed_values[{n!r}] = {val!r} is not a number; expected a float")
        if not math.isfinite(val):
            raise ParameterError(f"fixed_values[{n!r}] = {val}; expected a finite value")
        out[n] = val
    return out


def _zero_pose_origins(path, active, drive):
    """(shoulder, [origins of the active joints relative to it, chain order] + [end link]) at q = 0."""
    T = np.eye(4)
    shoulder, pts = None, []
    for j in path:
        T = T @ _urdf.origin_matrix(j)
        if not j.movable:
            continue
        src, m, b = drive[j.name]
        if j.name in active:
            if shoulder is None:
                shoulder = T[:3, 3].copy()
            pts.append(T[:3, 3] - shoulder)
        T = T @ _urdf.motion_matrix(j, b)  # at q = 0: m * 0 + b, or the held value
    pts.append(T[:3, 3] - shoulder)
    return shoulder, pts


def _snap_axis(w: np.ndarray) -> tuple:
    w = np.where(np.abs(w) < 1e-13, 0.0, w)
    w = w / np.linalg.norm(w)
    return tuple(float(x) for x in w)


def _aligned(w: tuple) -> Optional[tuple]:
    nz = [a for a in range(3) if w[a] != 0.0]
    if len(nz) == 1 and abs(abs(w[nz[0]]) - 1.0) < 1e-15:
        k = nz[0]
        return (k, 1.0 if w[k] > 0 else -1.0, (k + 1) % 3, (k + 2) % 3)
    return None


def _snap_vec(c: np.ndarray) -> tuple:
    return tuple(0.0 if abs(float(x)) < 1e-15 else float(x) for x in c)
