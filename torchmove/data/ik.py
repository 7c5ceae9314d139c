"""Closed-form inverse kinematics of the 4-DOF arm from shoulder / elbow / hand marker positions.

The arm convention (the bundled robots' convention, robots/README.md: base frame x forward, y left, z up, RIGHT arm, zero pose =
arm hanging straight down):

* ``R1 = rot(-x, a)`` shoulder_abduction, ``R2 = rot(-y, f)`` shoulder_flexion, ``R3 = rot(z, r)``
  shoulder_rotation, ``R4 = rot(-y, e)`` elbow_flexion;
* ``elbow = R1 R2 (0, 0, -L_upper)``, ``hand = elbow + R1 R2 R3 R4 (0, 0, -L_fore)``.

Inverse: the upper-arm direction ``d = R1 R2 (0,0,-1) = (sin f, -sin a cos f, -cos a cos f)`` gives
``f = asin(d_x)``, ``a = atan2(-d_y, -d_z)`` (or the second branch ``(a + pi, pi - f)``). The forearm
direction expressed in the upper-arm frame, ``u' = (R1 R2)^T u = (sin e cos r, sin e sin r, -cos e)``, gives
``e = acos(-u'_z)`` and ``r = atan2(u'_y, u'_x)`` (or ``(r + pi, -e)``).

Continuity over time: per frame both branches of each pair are candidates; a two-state dynamic
programme (Viterbi) over time picks the sequence of branches with the smallest total joint-space
jump plus a penalty for leaving the joint limits (the robot's, else ``human_arm``'s), then each angle is
unwrapped and shifted by the multiple of 2 pi that best fits the limits. Singular poses: where the upper
arm points straight forward/back (``cos f < singular_tol``) ``a`` is undefined, and where the arm is straight
(``sin e < straight_tol``) ``r`` is undefined; there the angle is interpolated linearly in time between the
neighbouring well-defined frames (held at the ends; 0 if never defined). FK of the result reproduces
the measured segment directions (exactly away from those tolerances).
"""
from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from torchmove.errors import DataFormatError, IncompatibleError, ParameterError, ShapeError

__all__ = ["IKResult", "IKQuality", "solve_arm_angles", "from_markers", "from_hand_path", "elbow_from_swivel", "arm_fk", "fill_gaps", "body_frame", "FRAMES", "HUMAN_ARM_LIMITS",
           "directions_to_angles"]

JOINTS = ["shoulder_abduction", "shoulder_flexion", "shoulder_rotation", "elbow_flexion"]
#: joint limits of the bundled ``human_arm`` (rad), rows in the order of :data:`JOINTS`.
HUMAN_ARM_LIMITS = np.array([[-0.5, 3.1], [-0.9, 3.1], [-1.5, 1.5], [-0.05, 2.6]])

#: Named recording frames: the 3x3 matrix R with ``p_robot = R @ p_recording`` (rows = robot x forward,
#: y left, z up, written in recording axes). All are right-handed rotations.
#:
#: * ``"robot"`` / ``"z-up"`` / ``None``: already x forward, y left, z up (ROS; a Vicon/Qualisys lab
#:   calibrated with x towards where the subject faces). Vicon's horizontal axes depend on the lab: when
#:   the subject's facing is unknown, pass ``torso=`` markers instead (the body frame then fixes it).
#: * ``"z-up-y-forward"``: z up, y forward, x to the subject's right (common Vicon/C3D convention).
#: * ``"y-up"``: y up, z forward, x to the subject's left (BVH, glTF, Unity-like right-handed mocap).
#: * ``"kinect"``: Kinect camera space: y up, z from the sensor towards the subject (the subject faces
#:   the sensor, i.e. -z), x to the sensor's left (the subject's right).
FRAMES: dict[str, np.ndarray] = {
    "robot": np.eye(3),
    "z-up": np.eye(3),
    "z-up-y-forward": np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
    "y-up": np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
    "kinect": np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
}


@dataclass
class IKResult:
    """Result of :func:`from_markers`.

    Attributes:
        q: (T, 4) or (N, T, 4) joint angles (rad) in the order of ``joint_names``.
        upper_arm: measured upper-arm length (median over time, metres after ``scale``): a float, or an
            (N,) tensor for batched input.
        forearm: measured forearm length (same conventions).
        upper_arm_lengths / forearm_lengths: per-frame lengths, (T,) or (N, T).
        joint_names: the four joint names of the ``human_arm`` convention.
        filled: per marker name, the frame indices that were filled by interpolation (NaN gaps).
        quality: :class:`IKQuality` (a list of them, one per execution, for batched input).

    Unpacks as ``q, (upper_arm, forearm) = from_markers(...)``.
    """

    q: torch.Tensor
    upper_arm: Any
    forearm: Any
    upper_arm_lengths: torch.Tensor
    forearm_lengths: torch.Tensor
    joint_names: list[str] = field(default_factory=lambda: list(JOINTS))
    filled: dict = field(default_factory=dict)
    quality: Any = None

    @property
    def lengths(self) -> tuple[Any, Any]:
        """(upper_arm, forearm) measured lengths."""
        return self.upper_arm, self.forearm

    def __iter__(self) -> Iterator[Any]:
        yield self.q
        yield self.lengths


# ---------------------------------------------------------------------------------------------- FK
def _rx(t: np.ndarray) -> np.ndarray:
    c, s = np.cos(t), np.sin(t)
    o, z = np.ones_like(t), np.zeros_like(t)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def _ry(t: np.ndarray) -> np.ndarray:
    c, s = np.cos(t), np.sin(t)
    o, z = np.ones_like(t), np.zeros_like(t)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def _rz(t: np.ndarray) -> np.ndarray:
    c, s = np.cos(t), np.sin(t)
    o, z = np.ones_like(t), np.zeros_like(t)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def arm_fk(q: Any, upper_arm: float = 0.28, forearm: float = 0.29) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed-form FK of the 4-DOF arm of that convention (torch, differentiable, any batch shape).

    Args:
        q: (..., 4) joint angles (abduction, flexion, rotation, elbow), rad.
        upper_arm, forearm: segment lengths (m), floats or tensors broadcastable to ``q[..., 0]``.

    Returns:
        (elbow, hand): each (..., 3), positions relative to the shoulder in the base frame.
    """
    if not isinstance(q, torch.Tensor):
        q = torch.as_tensor(np.asarray(q, dtype=np.float64))
    if not q.is_floating_point():
        q = q.to(torch.float64)
    if q.dim() == 0 or q.shape[-1] != 4:
        raise ShapeError(f"q has shape {tuple(q.shape)}; expected (..., 4) joint angles")
    a, f, r, e = q.unbind(-1)
    sa, ca, sf, cf = torch.sin(a), torch.cos(a), torch.sin(f), torch.cos(f)
    sr, cr, se, ce = torch.sin(r), torch.cos(r), torch.sin(e), torch.cos(e)
    # R12 = Rx(-a) @ Ry(-f): columns = images of x, y, z
    col_x = torch.stack([cf, sa * sf, ca * sf], -1)
    col_y = torch.stack([torch.zeros_like(a), ca, -sa], -1)
    col_z = torch.stack([-sf, sa * cf, ca * cf], -1)  # = -d  (d = R12 (0,0,-1))
    d = -col_z
    # forearm direction in the upper-arm frame: (sin e cos r, sin e sin r, -cos e)
    ul = (se * cr, se * sr, -ce)
    u = col_x * ul[0][..., None] + col_y * ul[1][..., None] + col_z * ul[2][..., None]
    Lu = torch.as_tensor(upper_arm, dtype=q.dtype, device=q.device)
    Lf = torch.as_tensor(forearm, dtype=q.dtype, device=q.device)
    elbow = d * Lu[..., None] if Lu.dim() else d * Lu
    hand = elbow + (u * Lf[..., None] if Lf.dim() else u * Lf)
    return elbow, hand


# ---------------------------------------------------------------------------------------------- helpers
def _to_numpy(x: Any, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ShapeError(f"{name} could not be read as numbers; expected a (T, 3) or (N, T, 3) array") from None
    if arr.ndim not in (2, 3) or arr.shape[-1] != 3:
        raise ShapeError(f"{name} has shape {arr.shape}; expected (T, 3) or (N, T, 3) marker positions")
    return arr


def _gap_runs(bad: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) runs of True in a 1-D bool array."""
    if not bad.any():
        return []
    d = np.diff(np.concatenate([[0], bad.astype(np.int8), [0]]))
    starts = np.flatnonzero(d == 1)
    stops = np.flatnonzero(d == -1)
    return list(zip(starts.tolist(), stops.tolist()))


def fill_gaps(x: Any, max_gap: int = 10, name: str = "marker") -> tuple[np.ndarray, np.ndarray]:
    """Fill short NaN gaps of one marker trajectory by linear interpolation in time.

    Args:
        x: (T, 3) positions; a frame is missing when any coordinate is NaN/inf.
        max_gap: longest gap (frames) that is filled. Gaps at the start/end are filled by holding the
            nearest valid frame (also only up to ``max_gap`` frames).
        name: marker name used in error messages.

    Returns:
        (filled (T, 3) float64 array, indices of the filled frames).

    Raises:
        DataFormatError: a gap longer than ``max_gap`` (the message lists the frame ranges), or no valid frame.
    """
    arr = np.array(x, dtype=np.float64, copy=True)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ShapeError(f"{name} has shape {arr.shape}; expected (T, 3)")
    bad = ~np.isfinite(arr).all(axis=1)
    if not bad.any():
        return arr, np.zeros(0, dtype=np.int64)
    T = arr.shape[0]
    if bad.all():
        raise DataFormatError(f"{name} has no valid frame (all {T} frames are NaN/inf); expected marker positions")
    runs = _gap_runs(bad)
    long_runs = [(a, b) for a, b in runs if b - a > max_gap]
    if long_runs:
        desc = ", ".join(f"frames {a}-{b - 1} ({b - a} frames)" for a, b in long_runs[:8])
        raise DataFormatError(
            f"{name} has NaN gaps longer than max_gap={max_gap} frames: {desc}; expected only short gaps "
            f"(cut the take around them, or raise max_gap to interpolate across)"
        )
    t = np.arange(T)
    good = ~bad
    for k in range(3):
        arr[bad, k] = np.interp(t[bad], t[good], arr[good, k])  # holds the end values outside
    return arr, np.flatnonzero(bad)


def body_frame(left_shoulder: np.ndarray, right_shoulder: np.ndarray, pelvis: np.ndarray) -> np.ndarray:
    """Per-frame body axes from torso markers: (..., 3, 3) with rows = body x (forward), y (left), z (up).

    y points from the right to the left shoulder; z from the pelvis to the shoulders' midpoint,
    made orthogonal to y; x = y cross z (forward). ``p_body = R @ p``.
    """
    y = left_shoulder - right_shoulder
    ny = np.linalg.norm(y, axis=-1, keepdims=True)
    if (ny < 1e-12).any():
        raise DataFormatError("torso: left and right shoulder markers coincide in some frame; expected distinct markers")
    y = y / ny
    up = 0.5 * (left_shoulder + right_shoulder) - pelvis
    z = up - (up * y).sum(-1, keepdims=True) * y
    nz = np.linalg.norm(z, axis=-1, keepdims=True)
    if (nz < 1e-12).any():
        raise DataFormatError("torso: pelvis lies on the shoulder line in some frame; expected a pelvis below the shoulders")
    z = z / nz
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=-2)


def _frame_matrix(frame: Any) -> np.ndarray:
    if frame is None:
        return np.eye(3)
    if isinstance(frame, str):
        key = frame.lower().replace("_", "-").replace(" ", "-")
        if key not in FRAMES:
            raise ParameterError(f"frame = {frame!r}; expected a 3x3 rotation matrix or one of {sorted(FRAMES)}")
        return FRAMES[key]
    if isinstance(frame, torch.Tensor):
        frame = frame.detach().cpu().numpy()
    R = np.asarray(frame, dtype=np.float64)
    if R.shape != (3, 3):
        raise ShapeError(f"frame has shape {R.shape}; expected a 3x3 matrix (p_robot = frame @ p_recording) or a name")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ParameterError(
            f"frame matrix is not a proper rotation (R R^T = I, det R = +1; det = {np.linalg.det(R):.3g}); "
            f"expected a right-handed axis mapping"
        )
    return R


def _wrap(x: np.ndarray) -> np.ndarray:
    return (x + np.pi) % (2 * np.pi) - np.pi


def _limit_violation(x: np.ndarray, low: float, high: float) -> np.ndarray:
    """Distance of angle x (any representative, mod 2 pi) to the interval [low, high]."""
    best = np.full(np.shape(x), np.inf)
    for k in (-2, -1, 0, 1, 2):
        v = x + 2 * np.pi * k
        best = np.minimum(best, np.maximum(low - v, 0) + np.maximum(v - high, 0))
    return best


def _choose_branches(c1: np.ndarray, c2: np.ndarray, valid1: np.ndarray, unary: np.ndarray,
                     pref: np.ndarray) -> np.ndarray:
    """Two-state Viterbi over time choosing, per frame, branch 0 or 1 of an angle pair.

    Args:
        c1: (B, T, 2) first angle of each branch (may be undefined where ``valid1`` is False).
        c2: (B, T, 2) second angle of each branch (always defined).
        valid1: (B, T) whether the first angle is defined.
        unary: (B, T, 2) cost of each branch (limit violation).
        pref: (2,) small constant preference.

    Returns:
        (B, T) int array of the chosen branch.

    Transition cost = |wrap(delta c2)| + |wrap(c1 - last defined c1 on the path)|.
    """
    B, T, _ = c1.shape
    cost = unary[:, 0] + pref[None]
    last = np.where(valid1[:, 0, None], c1[:, 0], np.nan)  # (B, 2) last defined c1 along each best path
    back = np.zeros((B, T, 2), dtype=np.int8)
    for t in range(1, T):
        # cand[b, p, s]: from previous state p to state s
        d2 = np.abs(_wrap(c2[:, t, None, :] - c2[:, t - 1, :, None]))
        d1 = np.abs(_wrap(c1[:, t, None, :] - last[:, :, None]))
        d1 = np.where(np.isnan(d1) | ~valid1[:, t, None, None], 0.0, d1)
        cand = cost[:, :, None] + d2 + d1
        arg = np.argmin(cand, axis=1)  # (B, 2)
        cost = np.take_along_axis(cand, arg[:, None, :], 1)[:, 0] + unary[:, t] + pref[None]
        back[:, t] = arg
        prev_last = np.take_along_axis(last, arg, 1)
        last = np.where(valid1[:, t, None], c1[:, t], prev_last)
    path = np.zeros((B, T), dtype=np.int64)
    path[:, -1] = np.argmin(cost, axis=1)
    for t in range(T - 1, 0, -1):
        path[:, t - 1] = np.take_along_axis(back[:, t], path[:, t, None], 1)[:, 0]
    return path


def _unwrap_fill(x: np.ndarray, valid: np.ndarray, low: float, high: float) -> np.ndarray:
    """Unwrap (B, T) angles over time through the valid frames, interpolate the invalid ones, and
    shift each row by the multiple of 2 pi that best fits [low, high]."""
    B, T = x.shape
    out = np.zeros_like(x)
    t = np.arange(T)
    for b in range(B):  # short loop over executions (IK is preprocessing)
        v = valid[b]
        if not v.any():
            out[b] = 0.0
            continue
        xv = np.unwrap(x[b, v])
        row = np.interp(t, t[v], xv) if not v.all() else xv
        # choose the 2 pi shift that minimises limit violation, then closeness of the median to 0
        best, best_key = row, None
        for k in range(-3, 4):
            r = row + 2 * np.pi * k
            viol = float((np.maximum(low - r, 0) + np.maximum(r - high, 0)).sum())
            key = (round(viol, 9), abs(float(np.median(r)) - 0.5 * (low + high)))
            if best_key is None or key < best_key:
                best, best_key = r, key
        out[b] = best
    return out


def directions_to_angles(d: np.ndarray, u: np.ndarray, limits: np.ndarray | None = None,
                         singular_tol: float = 1e-6, straight_tol: float = 1e-3,
                         limit_weight: float = 0.05) -> np.ndarray:
    """Joint angles (B, T, 4) from unit upper-arm directions d and forearm directions u, each (B, T, 3),
    in the robot's base frame (see the module docstring for the branch and singularity handling)."""
    lim = HUMAN_ARM_LIMITS if limits is None else np.asarray(limits, dtype=np.float64)
    # --- shoulder (a, f): branches (a0, f0) and (a0 + pi, pi - f0)
    cf = np.sqrt(np.maximum(d[..., 1] ** 2 + d[..., 2] ** 2, 0.0))
    a0 = np.arctan2(-d[..., 1], -d[..., 2])
    f0 = np.arctan2(d[..., 0], cf)  # = asin(d_x), accurate near +-pi/2
    valid_a = cf > singular_tol
    A = np.stack([a0, _wrap(a0 + np.pi)], -1)
    F = np.stack([f0, _wrap(np.pi - f0)], -1)
    un = limit_weight * (_limit_violation(A, *lim[0]) * valid_a[..., None] + _limit_violation(F, *lim[1]))
    br = _choose_branches(A, F, valid_a, un, np.array([0.0, 1e-9]))
    a = np.take_along_axis(A, br[..., None], -1)[..., 0]
    f = np.take_along_axis(F, br[..., None], -1)[..., 0]
    f = _unwrap_fill(f, np.ones_like(valid_a), *lim[1])
    a = _unwrap_fill(a, valid_a, *lim[0])
    # --- upper-arm frame R12 = Rx(-a) Ry(-f) with the chosen (filled) a
    R12 = _rx(-a) @ _ry(-f)
    ul = np.einsum("btji,btj->bti", R12, u)  # R12^T u
    se = np.sqrt(np.maximum(ul[..., 0] ** 2 + ul[..., 1] ** 2, 0.0))
    e0 = np.arctan2(se, -ul[..., 2])  # in [0, pi]
    r0 = np.arctan2(ul[..., 1], ul[..., 0])
    valid_r = se > straight_tol
    Rr = np.stack([r0, _wrap(r0 + np.pi)], -1)
    E = np.stack([e0, -e0], -1)
    un = limit_weight * (_limit_violation(Rr, *lim[2]) * valid_r[..., None] + _limit_violation(E, *lim[3]))
    br = _choose_branches(Rr, E, valid_r, un, np.array([0.0, 1e-9]))
    r = np.take_along_axis(Rr, br[..., None], -1)[..., 0]
    e = np.take_along_axis(E, br[..., None], -1)[..., 0]
    r = _unwrap_fill(r, valid_r, *lim[2])
    return np.stack([a, f, r, e], -1)


# ---------------------------------------------------------------------------------------------- continuous IK
@dataclass
class IKQuality:
    """Per-take quality report of :func:`from_markers` (one take; batched input gives one per execution).

    Attributes:
        confidence: (T,) confidence in [0, 1] of the humeral rotation: 1 where the elbow is bent beyond
            ``straight_band`` (the rotation is determined by the markers), going smoothly to 0 as the elbow
            straightens (the rotation is then carried through from the determined frames on both sides).
        position_residual: (T,) metres: the larger of the elbow and the hand distance between FK of the
            returned angles (with the measured segment lengths) and the measured markers (after the
            body / recording frame). 0 up to rounding where the confidence is 1.
        singular_frames: frame indices where the confidence is below 1 (straight elbow) or the upper arm
            points straight forward/back (abduction undefined).
        out_of_limit_frames: frame indices where some joint lies outside ``limits`` (no equivalent branch
            inside them exists there).
        out_of_limit_joints: per joint name, how many frames are outside its limits.
        jumps: frame indices t where some angle changes by more than ``jump_tol`` rad from frame t - 1
            while the markers' segment directions change by less than that.
        straight_band: the elbow angle (rad) above which the rotation counts as determined.
        limits: (4, 2) the joint limits used for the branch choice (rad).
    """

    confidence: np.ndarray
    position_residual: np.ndarray
    singular_frames: np.ndarray
    out_of_limit_frames: np.ndarray
    out_of_limit_joints: dict
    jumps: np.ndarray
    straight_band: float
    limits: np.ndarray
    jump_tol: float = 1.0

    @property
    def n_frames(self) -> int:
        return int(self.confidence.shape[0])

    def summary(self) -> dict:
        """A JSON-able dict: frame count, residual (max, median; m), counts and the first indices."""
        res = self.position_residual
        return {
            "n_frames": self.n_frames,
            "position_residual_max_m": float(res.max()) if res.size else 0.0,
            "position_residual_median_m": float(np.median(res)) if res.size else 0.0,
            "n_singular": int(self.singular_frames.size),
            "n_out_of_limits": int(self.out_of_limit_frames.size),
            "out_of_limit_joints": {k: int(v) for k, v in self.out_of_limit_joints.items()},
            "n_jumps": int(self.jumps.size),
            "jumps": self.jumps[:20].tolist(),
            "straight_band_rad": float(self.straight_band),
            "min_confidence": float(self.confidence.min()) if self.confidence.size else 1.0,
        }

    def subset(self, start: int, stop: int) -> "IKQuality":
        """The report of frames ``start:stop`` (indices rebased to the segment)."""
        def sel(idx: np.ndarray) -> np.ndarray:
            idx = idx[(idx >= start) & (idx < stop)]
            return idx - start

        oot = sel(self.out_of_limit_frames)
        return IKQuality(self.confidence[start:stop].copy(), self.position_residual[start:stop].copy(),
                         sel(self.singular_frames), oot, self._joint_counts(start, stop),
                         sel(self.jumps[self.jumps > start]), self.straight_band, self.limits, self.jump_tol)

    def _joint_counts(self, start: int, stop: int) -> dict:
        per = getattr(self, "_per_joint", None)
        if per is None:
            return dict(self.out_of_limit_joints)
        return {k: int(v[start:stop].sum()) for k, v in per.items()}

    def __repr__(self) -> str:
        s = self.summary()
        return (f"IKQuality(frames={s['n_frames']}, residual max {s['position_residual_max_m'] * 1e3:.2f} mm, "
                f"singular={s['n_singular']}, out_of_limits={s['n_out_of_limits']}, jumps={s['n_jumps']})")


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _direction_noise(Lu: np.ndarray, Lf: np.ndarray) -> np.ndarray:
    """Robust per-take noise level (rad) of the segment directions from the measured segment lengths
    (B, T) each: rigid segments keep their length, so the spread of a length (MAD, as a standard
    deviation) over the length is the marker noise in angle; the larger of the two segments'."""
    def rel(L: np.ndarray) -> np.ndarray:
        med = np.median(L, axis=1)
        return 1.4826 * np.median(np.abs(L - med[:, None]), axis=1) / np.maximum(med, 1e-12)

    return np.maximum(rel(Lu), rel(Lf))


def _viterbi(cand: np.ndarray, unary: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Branch choice over time: cand (B, T, K, 4) candidate angle vectors, unary (B, T, K) costs,
    weight (B, T, K, 4) per-joint trust of each candidate. Transition cost from candidate i at t-1 to j at t:
    the sum over joints of min(weight[t-1, i], weight[t, j]) |wrap(q_t,j - q_t-1,i)|, plus 1000 when one of
    these weighted steps exceeds 1 rad (a branch flip), so limits decide only among continuous paths. Returns (B, T) indices of the chosen candidates."""
    B, T, K, _ = cand.shape
    cost = unary[:, 0].copy()
    back = np.zeros((B, T, K), dtype=np.int64)
    for t in range(1, T):
        w = np.minimum(weight[:, t - 1, :, None], weight[:, t, None, :])        # (B, Kprev, K, 4)
        diff = np.abs(_wrap(cand[:, t, None, :, :] - cand[:, t - 1, :, None, :]))  # (B, Kprev, K, 4)
        wd = w * diff
        # a step of more than 1 rad in a trusted joint is a branch flip unless nothing else is possible
        tot = cost[:, :, None] + wd.sum(-1) + 1e3 * (wd.max(-1) > 1.0)
        arg = np.argmin(tot, axis=1)
        cost = np.take_along_axis(tot, arg[:, None, :], 1)[:, 0] + unary[:, t]
        back[:, t] = arg
    path = np.zeros((B, T), dtype=np.int64)
    path[:, -1] = np.argmin(cost, axis=1)
    for t in range(T - 1, 0, -1):
        path[:, t - 1] = np.take_along_axis(back[:, t], path[:, t, None], 1)[:, 0]
    return path


def _carry(x: np.ndarray, conf: np.ndarray) -> np.ndarray:
    """Continuous angle (B, T) from wrapped measurements x where each frame is trusted by conf in [0, 1]:
    unwrap through the fully determined frames (conf == 1), interpolate linearly in time between them
    (held at the ends), then move each partly determined frame towards its measurement by its confidence
    (``carried + conf * wrap(x - carried)``). No determined frame: the best-confidence frames are used;
    no confidence at all: 0."""
    B, T = x.shape
    out = np.zeros_like(x)
    t = np.arange(T)
    for b in range(B):  # short loop over executions (IK is preprocessing)
        c = conf[b]
        if not (c > 0).any():
            continue
        det = c >= 1.0 - 1e-12
        if not det.any():
            det = c >= c.max() - 1e-12
        xv = np.unwrap(x[b, det])
        base = np.interp(t, t[det], xv) if not det.all() else xv
        dev = _wrap(x[b] - base)
        # a measurement opposite to the carried angle (|dev| -> pi) fades out, so the blend stays continuous
        out[b] = base + c * _smoothstep((np.pi - np.abs(dev)) / (0.5 * np.pi)) * dev
    return out


def _smooth_rotation(r: np.ndarray, e: np.ndarray, conf: np.ndarray, noise: np.ndarray,
                     accel: float = 0.05) -> np.ndarray:
    """Inverse-variance smoothing of the carried rotation (B, T): per take, the minimiser of
    ``sum_t w_t (x_t - r_t)^2 + sum_t (D2 x)_t^2 / accel^2`` with ``w_t = conf_t sin^2(e_t) / noise^2`` (the
    rotation measured through a forearm direction of noise ``noise`` rad has std ``noise / sin e``) and D2
    the second difference over frames. Takes with no measurable noise are returned unchanged (exact
    markers determine the rotation exactly)."""
    from scipy.linalg import solveh_banded

    out = r.copy()
    B, T = r.shape
    if T < 3:
        return out
    # D2^T D2 as a symmetric banded matrix (upper form, 3 super-diagonals incl. the main)
    dtd = np.zeros((3, T))
    main = np.full(T, 6.0)
    main[[0, -1]] = 1.0
    main[[1, -2]] = 5.0
    if T == 3:
        main[1] = 4.0
    off1 = np.full(T - 1, -4.0)
    off1[[0, -1]] = -2.0
    dtd[2] = main
    dtd[1, 1:] = off1
    dtd[0, 2:] = 1.0
    for b in range(B):
        if not noise[b] > 1e-9:
            continue
        w = conf[b] * np.sin(e[b]) ** 2 / noise[b] ** 2
        ab = dtd / accel ** 2
        ab = ab.copy()
        ab[2] += w
        out[b] = solveh_banded(ab, w * r[b])
    return out


def _shift_into(x: np.ndarray, low: float, high: float) -> np.ndarray:
    """Shift each (B, T) row by the multiple of 2 pi that best fits [low, high] (least total violation,
    then the median closest to the interval's centre)."""
    out = x.copy()
    for b in range(x.shape[0]):
        best_key = None
        for k in range(-3, 4):
            r = x[b] + 2 * np.pi * k
            viol = float((np.maximum(low - r, 0) + np.maximum(r - high, 0)).sum())
            key = (round(viol, 9), abs(float(np.median(r)) - 0.5 * (low + high)))
            if best_key is None or key < best_key:
                best_key, out[b] = key, r
    return out


def solve_arm_angles(d: np.ndarray, u: np.ndarray, limits: np.ndarray | None = None, *,
                     singular_tol: float = 1e-6, straight_tol: float = 1e-3, straight_band: Any = "auto",
                     noise: Any = None, limit_weight: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous, in-limits joint angles from unit upper-arm directions d and forearm directions u.

    Args:
        d, u: (B, T, 3) unit directions in the robot's base frame.
        limits: (4, 2) joint limits (rad), default ``human_arm``'s.
        singular_tol: ``cos f`` below which the abduction is undefined (carried through from both sides).
        straight_tol: ``sin e`` below which the humeral rotation has confidence 0.
        straight_band: elbow angle (rad) above which the rotation has confidence 1 (smoothstep in
            between); ``"auto"``: 5 times ``noise`` (at least ``asin(straight_tol)``).
        noise: (B,) direction noise (rad) of each take, e.g. from the spread of the measured segment
            lengths (what :func:`from_markers` passes: ~0.1 rad for 2 cm marker noise on a human arm, 0
            for exact markers); None: 0.
        limit_weight: cost per radian outside the limits, against radians of frame-to-frame motion.

    Returns:
        (q (B, T, 4), confidence (B, T) of the rotation, band (B,) the straight band used).

    Per frame there are four equivalent solutions: the shoulder pair (a, f) / (a + pi, pi - f) (which turns
    the upper-arm frame by pi, so r -> r + pi) times the elbow pair (r, e) / (r + pi, -e). A four-state
    dynamic programme over time picks the sequence with the smallest limit violation plus
    confidence-weighted joint motion; each angle is then made continuous (:func:`_carry`) and shifted by
    the multiple of 2 pi that best fits the limits.
    """
    lim = HUMAN_ARM_LIMITS if limits is None else np.asarray(limits, dtype=np.float64)
    B, T, _ = d.shape
    cf = np.sqrt(np.maximum(d[..., 1] ** 2 + d[..., 2] ** 2, 0.0))
    a0 = np.arctan2(-d[..., 1], -d[..., 2])
    f0 = np.arctan2(d[..., 0], cf)
    conf_a = (cf > singular_tol).astype(np.float64)
    R12 = _rx(-a0) @ _ry(-f0)
    ul = np.einsum("btji,btj->bti", R12, u)
    se = np.sqrt(np.maximum(ul[..., 0] ** 2 + ul[..., 1] ** 2, 0.0))
    e0 = np.arctan2(se, -ul[..., 2])
    r0 = np.arctan2(ul[..., 1], ul[..., 0])
    lo_band = math.asin(min(max(float(straight_tol), 0.0), 1.0))
    nz = np.zeros(B) if noise is None else np.broadcast_to(np.asarray(noise, dtype=np.float64), (B,))
    if isinstance(straight_band, str):
        if straight_band != "auto":
            raise ParameterError(f"straight_band = {straight_band!r}; expected 'auto' or an elbow angle in rad")
        band = np.minimum(np.maximum(5.0 * nz, lo_band), 1.2)
    else:
        bv = float(straight_band)
        if not math.isfinite(bv) or not 0 <= bv < math.pi / 2:
            raise ParameterError(f"straight_band = {straight_band!r}; expected 'auto' or an angle in [0, pi/2) rad")
        band = np.full(B, max(bv, lo_band))
    s_hi = np.sin(band)[:, None, None]
    s_lo = min(float(straight_tol), 1.0)
    e_lo = lim[3, 0]

    def straighten(e: np.ndarray) -> np.ndarray:
        # a noisy straight arm reads as a small hyperextension: below the lower elbow limit by less than
        # the straight band, the elbow is put on the limit (the rotation then has ~no confidence)
        return np.where((e < e_lo) & (e > e_lo - np.sin(band)[:, None, None] - 1e-12), e_lo, e)

    def confidence(e: np.ndarray) -> np.ndarray:
        s = np.abs(np.sin(e))
        return np.where(s_hi > s_lo * (1 + 1e-9), _smoothstep((s - s_lo) / np.maximum(s_hi - s_lo, 1e-300)),
                        (s > s_lo).astype(np.float64))

    # four candidates (shoulder branch s, elbow branch k): (a0 + s pi, s pi + (-1)^s f0, r0 + (s + k) pi, (-1)^k e0)
    cands = []
    for s in (0, 1):
        for k in (0, 1):
            cands.append(np.stack([_wrap(a0 + s * np.pi), _wrap(s * np.pi + (1 - 2 * s) * f0),
                                   _wrap(r0 + (s + k) * np.pi), (1 - 2 * k) * e0], -1))
    C = np.stack(cands, -2)                                                  # (B, T, 4, 4)
    viol = _limit_violation(C, lim[:, 0], lim[:, 1])                          # (B, T, 4, 4)
    C[..., 3] = straighten(C[..., 3])
    conf_k = confidence(C[..., 3])                                           # (B, T, 4) per candidate
    viol[..., 0] *= conf_a[..., None]
    viol[..., 2] *= conf_k
    unary = limit_weight * viol.sum(-1) + np.array([0.0, 1e-9, 2e-9, 3e-9])  # ties: the first branch
    weight = np.stack([np.broadcast_to(conf_a[..., None], conf_k.shape), np.ones_like(conf_k), conf_k,
                       np.ones_like(conf_k)], -1)
    path = _viterbi(C, unary, weight)
    q = np.take_along_axis(C, path[..., None, None], 2)[..., 0, :]          # (B, T, 4)
    a = _shift_into(_carry(q[..., 0], conf_a), *lim[0])
    f = _shift_into(np.unwrap(q[..., 1], axis=-1), *lim[1])
    # the rotation measured in the upper-arm frame of the chosen (carried) shoulder angles
    R12 = _rx(-a) @ _ry(-f)
    ul = np.einsum("btji,btj->bti", R12, u)
    kb = (path % 2).astype(np.float64)                                       # elbow branch
    sgn = 1.0 - 2.0 * kb
    e = straighten((sgn * np.arctan2(np.sqrt(np.maximum(ul[..., 0] ** 2 + ul[..., 1] ** 2, 0.0)),
                                     -ul[..., 2]))[..., None])[..., 0]
    conf_r = confidence(e[..., None])[..., 0]
    r_meas = np.arctan2(sgn * ul[..., 1], sgn * ul[..., 0])
    r = _carry(r_meas, conf_r)
    r = _shift_into(_smooth_rotation(r, e, conf_r, nz), *lim[2])
    return np.stack([a, f, r, e], -1), conf_r, band


# ---------------------------------------------------------------------------------------------- main
def from_markers(
    shoulder: Any,
    elbow: Any,
    hand: Any,
    frame: Any = None,
    robot: Any = None,
    torso: Sequence[Any] | None = None,
    *,
    scale: float = 1.0,
    max_gap: int = 10,
    singular_tol: float = 1e-6,
    straight_tol: float = 1e-3,
    straight_band: Any = "auto",
    limits: Any = None,
    jump_tol: float = 1.0,
    check_units: bool = True,
) -> IKResult:
    """Joint angles of the 4-DOF arm (``human_arm`` convention) from shoulder, elbow and hand markers.

    Args:
        shoulder, elbow, hand: (T, 3) or (N, T, 3) positions (recording units times ``scale`` = metres).
            Frames with NaN are gaps: gaps up to ``max_gap`` frames are filled by linear interpolation,
            longer ones raise :class:`DataFormatError` naming the frames.
        frame: how the recording's axes map to the robot's (x forward, y left, z up): None (already so),
            a name in :data:`FRAMES` (``"z-up"``, ``"z-up-y-forward"``, ``"y-up"``, ``"kinect"``), or a 3x3
            rotation ``R`` with ``p_robot = R @ p_recording``.
        robot: optional Robot with the ``human_arm`` joint names; its joint limits guide the branch
            choice (default: the ``human_arm`` limits).
        torso: optional ``(left_shoulder, right_shoulder, pelvis)`` markers, each like ``shoulder``: the
            body frame of every frame (see :func:`body_frame`) replaces the fixed ``frame``, so the angles
            do not depend on where the subject stood or faced.
        scale: multiply positions by this to get metres (e.g. 0.001 for millimetres).
        max_gap: longest NaN gap (frames) filled by interpolation.
        singular_tol: ``cos f`` below which the abduction angle is undefined (interpolated in time).
        straight_tol: ``sin e`` below which the arm counts as straight (rotation confidence 0).
        straight_band: elbow angle (rad) above which the humeral rotation counts as determined
            (confidence 1; smoothstep down to 0 at ``straight_tol``); below it the rotation is carried
            through from the determined frames on both sides, weighted by the confidence. ``"auto"``
            (default): 5 times the take's direction noise, measured by the spread of the segment lengths
            (~0.5 rad for 2 cm marker noise on a human arm; ~0 for rigid, exact markers, which then
            determine the rotation exactly wherever the elbow is not straight).
        limits: (4, 2) joint limits (rad) of the demonstrator that choose among equivalent branches;
            default: ``robot``'s limits if given, else ``human_arm``'s (:data:`HUMAN_ARM_LIMITS`).
        jump_tol: frame-to-frame angle change (rad) reported as a jump in the quality report when the
            markers' directions change by less.
        check_units: refuse arms whose total length is outside [0.05, 3] m (hinting at mm/cm/inch).

    Returns:
        :class:`IKResult` (``q`` (T, 4) or (N, T, 4) in the promoted dtype of the floating torch inputs,
        else float64 (computed in float64 throughout); measured segment lengths; ``quality``: an
        :class:`IKQuality` report, a list of them for batched input). Unpacks as ``q, (upper_arm, forearm)``.

    The angles are continuous over the take (unwrapped; no jump the markers do not show) and, among the
    four equivalent solutions of each frame, inside ``limits`` wherever one is (see
    :func:`solve_arm_angles`).

    Raises:
        ShapeError, DataFormatError (long NaN gaps, coincident markers, implausible units),
        IncompatibleError (robot joints are not the 4-DOF convention), ParameterError (bad frame).
    """
    floats = [x.dtype for x in (shoulder, elbow, hand) if isinstance(x, torch.Tensor) and x.is_floating_point()]
    out_dtype = floats[0] if floats else torch.float64
    for dt in floats[1:]:
        out_dtype = torch.promote_types(out_dtype, dt)
    S, E, H = (_to_numpy(x, n) for x, n in ((shoulder, "shoulder"), (elbow, "elbow"), (hand, "hand")))
    if not (S.shape == E.shape == H.shape):
        raise ShapeError(
            f"shoulder {S.shape}, elbow {E.shape} and hand {H.shape} differ; expected the same (T, 3) or (N, T, 3)"
        )
    batched = S.ndim == 3
    if not batched:
        S, E, H = S[None], E[None], H[None]
    B, T, _ = S.shape
    if T < 1:
        raise ShapeError("the markers have 0 frames; expected at least one")
    scale = float(scale)
    if not math.isfinite(scale) or scale <= 0:
        raise ParameterError(f"scale = {scale}; expected a positive factor to metres")
    markers = {"shoulder": S, "elbow": E, "hand": H}
    if torso is not None:
        if len(torso) != 3:
            raise ShapeError("torso must be (left_shoulder, right_shoulder, pelvis); expected 3 marker arrays")
        for nm, x in zip(("left_shoulder", "right_shoulder", "pelvis"), torso):
            tx = _to_numpy(x, nm)
            tx = tx if batched else tx[None]
            if tx.shape != S.shape:
                raise ShapeError(f"torso marker {nm} has shape {tx.shape[1:] if not batched else tx.shape}; "
                                 f"expected the arm markers' shape {S.shape if batched else S.shape[1:]}")
            markers[nm] = tx
    filled: dict[str, list] = {}
    for nm in list(markers):
        x = markers[nm]
        if not np.isfinite(x).all():
            rows = []
            fixed = np.empty_like(x)
            for b in range(B):
                label = nm if B == 1 else f"{nm} (execution {b})"
                fixed[b], idx = fill_gaps(x[b], max_gap=max_gap, name=label)
                rows.append(idx)
            markers[nm] = fixed
            filled[nm] = rows if batched else rows[0]
    S, E, H = markers["shoulder"], markers["elbow"], markers["hand"]
    U = (E - S) * scale
    F = (H - E) * scale
    Lu = np.linalg.norm(U, axis=-1)
    Lf = np.linalg.norm(F, axis=-1)
    for nm, L in (("elbow-shoulder", Lu), ("hand-elbow", Lf)):
        if (L < 1e-9).any():
            b, t = np.argwhere(L < 1e-9)[0]
            raise DataFormatError(
                f"{nm} distance is zero at frame {t}" + (f" of execution {b}" if batched else "")
                + "; expected distinct shoulder, elbow and hand markers"
            )
    if check_units:
        total = float(np.median(Lu + Lf))
        if not 0.05 <= total <= 3.0:
            # the unit whose factor brings the arm closest to a typical 0.6 m (in log scale) comes first
            units = [(1e-3, "millimetres (scale=0.001)"), (1e-2, "centimetres (scale=0.01)"),
                     (0.0254, "inches (scale=0.0254)"), (1.0, "metres (scale=1)")]
            cands = [(abs(math.log(total * scale_f / 0.6)) if total > 0 else 0.0, unit)
                     for scale_f, unit in ((f / scale, u) for f, u in units)]
            best = [u for c, u in sorted(cands) if c < math.log(5.0)]
            hint = (f"The positions look like {' or '.join(best[:2])} rather than metres."
                    if best else "Check the units of the markers.")
            raise DataFormatError(
                f"the arm (upper arm + forearm) is {total:.4g} m long after scale={scale}; expected a human/robot "
                f"arm of 0.05-3 m in metres (mm vs m?). {hint} (check_units=False skips this test)"
            )
    Rf = _frame_matrix(frame)
    U = U @ Rf.T
    F = F @ Rf.T
    if torso is not None:
        Rb = body_frame(markers["left_shoulder"] @ Rf.T, markers["right_shoulder"] @ Rf.T, markers["pelvis"] @ Rf.T)
        U = np.einsum("btij,btj->bti", Rb, U)
        F = np.einsum("btij,btj->bti", Rb, F)
    lim_robot = None
    if robot is not None:
        rn = list(getattr(robot, "joint_names", []))
        if rn != JOINTS:
            raise IncompatibleError(f"robot joints {rn} are not the 4-DOF arm convention {JOINTS}; expected a "
                                    f"robot like torchmove.robots.load('human_arm')")
        lim = getattr(robot, "joint_limits", None)
        if lim is not None:
            lim_robot = np.asarray(torch.as_tensor(lim).detach().cpu().numpy(), dtype=np.float64)
    lims = _check_limits(limits) if limits is not None else (lim_robot if lim_robot is not None else HUMAN_ARM_LIMITS)
    jump_tol = float(jump_tol)
    if not math.isfinite(jump_tol) or jump_tol <= 0:
        raise ParameterError(f"jump_tol = {jump_tol}; expected a positive angle in rad")
    d = U / Lu[..., None]
    u = F / Lf[..., None]
    q, conf, band = solve_arm_angles(d, u, lims, singular_tol=singular_tol, straight_tol=straight_tol,
                                     straight_band=straight_band, noise=_direction_noise(Lu, Lf))
    quality = _quality(q, conf, band, d, u, U, F, Lu, Lf, lims, jump_tol, singular_tol)
    qt = torch.as_tensor(q, dtype=out_dtype)
    Lu_t, Lf_t = torch.as_tensor(Lu, dtype=out_dtype), torch.as_tensor(Lf, dtype=out_dtype)
    mu, mf = Lu_t.median(-1).values, Lf_t.median(-1).values
    if not batched:
        return IKResult(qt[0], float(mu[0]), float(mf[0]), Lu_t[0], Lf_t[0], filled=filled, quality=quality[0])
    return IKResult(qt, mu, mf, Lu_t, Lf_t, filled=filled, quality=quality)


def _check_limits(limits: Any) -> np.ndarray:
    if isinstance(limits, torch.Tensor):
        limits = limits.detach().cpu().numpy()
    try:
        lim = np.asarray(limits, dtype=np.float64)
    except (TypeError, ValueError):
        raise ShapeError("limits could not be read as numbers; expected a (4, 2) array of [low, high] in rad") from None
    if lim.shape != (4, 2):
        raise ShapeError(f"limits has shape {lim.shape}; expected (4, 2) = [low, high] per joint {JOINTS}, rad")
    if not np.isfinite(lim).all() or (lim[:, 0] > lim[:, 1]).any():
        raise ParameterError(f"limits = {lim.tolist()}; expected finite [low, high] with low <= high per joint")
    return lim


def _quality(q: np.ndarray, conf: np.ndarray, band: np.ndarray, d: np.ndarray, u: np.ndarray, U: np.ndarray,
             F: np.ndarray, Lu: np.ndarray, Lf: np.ndarray, lims: np.ndarray, jump_tol: float,
             singular_tol: float) -> list[IKQuality]:
    el, ha = arm_fk(torch.as_tensor(q), torch.as_tensor(Lu), torch.as_tensor(Lf))
    res = np.maximum(np.linalg.norm(el.numpy() - U, axis=-1), np.linalg.norm(ha.numpy() - (U + F), axis=-1))
    cf = np.sqrt(d[..., 1] ** 2 + d[..., 2] ** 2)
    tol = 1e-9
    outside = (q < lims[:, 0] - tol) | (q > lims[:, 1] + tol)                 # (B, T, 4)
    dq = np.abs(np.diff(q, axis=1)).max(-1)                                    # (B, T-1)
    ang = lambda x: np.arccos(np.clip((x[:, 1:] * x[:, :-1]).sum(-1), -1.0, 1.0))  # noqa: E731
    dmark = np.maximum(ang(d), ang(u)) if q.shape[1] > 1 else dq
    out = []
    for b in range(q.shape[0]):
        per = {n: outside[b, :, j] for j, n in enumerate(JOINTS)}
        rep = IKQuality(conf[b].copy(), res[b], np.flatnonzero((conf[b] < 1.0) | (cf[b] <= singular_tol)),
                        np.flatnonzero(outside[b].any(-1)), {n: int(v.sum()) for n, v in per.items()},
                        np.flatnonzero((dq[b] > jump_tol) & (dmark[b] < jump_tol)) + 1, float(band[b]), lims,
                        jump_tol)
        rep._per_joint = per
        out.append(rep)
    return out


def elbow_from_swivel(hand: np.ndarray, upper_arm: float, forearm: float, swivel: Any = 0.45,
                      clip: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Elbow positions for hand positions, resolving the arm's redundancy by a swivel angle.

    Args:
        hand: (..., T, 3) hand positions relative to the shoulder, robot base frame (m).
        upper_arm, forearm: segment lengths (m).
        swivel: scalar or array broadcastable to (..., T): the elbow lies in the plane through the
            shoulder-hand axis that contains the direction ``(0, -sin phi, -cos phi)``: phi = 0 puts the
            elbow as low as possible, phi > 0 moves it out to the side (the right, -y), rad.
        clip: move unreachable hand positions (closer than ``|L_u - L_f|`` or farther than ``L_u + L_f``)
            onto the reachable shell instead of raising.

    Returns:
        (elbow (..., T, 3), hand (..., T, 3) — clipped when ``clip``).

    Raises:
        DataFormatError: unreachable hand positions (names the first frames), or a hand on the
            swivel reference direction (the plane is undefined).
    """
    hand = np.array(hand, dtype=np.float64, copy=True)
    D = np.linalg.norm(hand, axis=-1, keepdims=True)
    lo, hi = abs(upper_arm - forearm) + 1e-9, upper_arm + forearm - 1e-9
    bad = (D[..., 0] < lo) | (D[..., 0] > hi)
    if bad.any():
        if not clip:
            idx = np.argwhere(bad)[:5].tolist()
            raise DataFormatError(
                f"{int(bad.sum())} hand position(s) are out of reach of an arm of {upper_arm} + {forearm} m "
                f"(distance from the shoulder outside [{lo:.3f}, {hi:.3f}] m), first at index {idx}; expected "
                f"reachable positions (or pass clip=True)"
            )
        Dc = np.clip(D, lo, hi)
        hand = hand / np.maximum(D, 1e-12) * Dc
        D = Dc
    uh = hand / D
    cos_al = (upper_arm ** 2 + D ** 2 - forearm ** 2) / (2 * upper_arm * D)
    sin_al = np.sqrt(np.clip(1 - cos_al ** 2, 0, 1))
    phi = np.broadcast_to(np.asarray(swivel, dtype=np.float64), hand.shape[:-1])
    ref = np.stack([np.zeros_like(phi), -np.sin(phi), -np.cos(phi)], -1)
    ref = ref - (ref * uh).sum(-1, keepdims=True) * uh
    nr = np.linalg.norm(ref, axis=-1, keepdims=True)
    if (nr < 1e-9).any():
        raise DataFormatError("a hand position lies on the swivel reference direction (the elbow plane is "
                              "undefined); expected the hand away from the line (0, -sin phi, -cos phi)")
    elbow = upper_arm * (cos_al * uh + sin_al * ref / nr)
    return elbow, hand


def from_hand_path(hand: Any, upper_arm: float = 0.28, forearm: float = 0.29, swivel: Any = 0.45,
                   robot: Any = None, clip: bool = False, **kwargs: Any) -> IKResult:
    """Joint angles for a hand path alone (the 4-DOF arm is redundant for a 3-D point: the elbow is placed
    by :func:`elbow_from_swivel`), then :func:`from_markers`.

    Args:
        hand: (T, 3) or (N, T, 3) hand positions relative to the shoulder in the robot base frame (m).
        upper_arm, forearm: the arm's segment lengths (m; default ``human_arm``).
        swivel, clip: see :func:`elbow_from_swivel`. robot, kwargs: passed to :func:`from_markers`.
    """
    if isinstance(hand, torch.Tensor):
        hand = hand.detach().cpu().numpy()
    h = np.asarray(hand, dtype=np.float64)
    if h.ndim not in (2, 3) or h.shape[-1] != 3:
        raise ShapeError(f"hand has shape {h.shape}; expected (T, 3) or (N, T, 3) positions")
    elbow, h = elbow_from_swivel(h, float(upper_arm), float(forearm), swivel, clip=clip)
    return from_markers(np.zeros_like(h), elbow, h, robot=robot, **kwargs)
