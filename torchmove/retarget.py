"""Carry movements and boundary values from one arm to another (retargeting; Kwon & Park 2008, Sec. IV).

Two arms with other proportions, joint conventions (axis order, signs, zero pose) or extra wrist joints
share no joint values, but they can share what the HMM scores: the *normalised hand position*
``fk(q) / reach`` (and its velocity), and a humanlike posture: the directions of the upper arm (shoulder
-> elbow) and the forearm (elbow -> wrist centre). This module matches them, batched, with a few damped
Gauss-Newton (Levenberg-Marquardt) iterations in torch, within the target's joint limits:

* :func:`match_boundary` gives a robot's start/goal joint values from another arm's (the paper's
  procedure for models 2 and 3: normalised hand positions closest in least squares);
* :func:`retarget_trajectories` carries whole demonstrations into a robot's joint space by posture
  matching (warm-started from the previous instant, so the result is continuous in time);
  :meth:`torchmove.MovementPrimitive.retarget` builds a primitive for the robot from them;
* :func:`hand_floor` is, per instant, the closest the robot's normalised hand can get to a reference
  within its limits (with other proportions it is not zero), the yardstick of a retargeting's hand error.

Conventions. Both arms' hand positions are relative to their first active joint (``Robot.fk``). The
*wrist centre* is the end link's origin; the arm joints are the active joints that move it (3-DOF shoulder
+ elbow on a humanoid: found numerically), the others (wrist joints) are held. The elbow is the origin
of the most distal arm joint (read from a second :class:`~torchmove.kinematics.Robot` of the same URDF
ending at that joint's child link). Directions and positions are compared in the *source arm's base
frame*: ``base_rotation`` (3, 3) maps the target robot's base-frame coordinates into it
(``p_source = R @ p_robot``; identity when both follow the ROS convention x forward, y left, z up; see
:func:`base_rotation`).
"""
from __future__ import annotations

import math
import warnings
import xml.etree.ElementTree as ET
from numbers import Real
from typing import Any, Mapping, NamedTuple

import torch

from .errors import IncompatibleError, ParameterError, ShapeError, TorchmoveWarning, require_finite

__all__ = ["Match", "base_rotation", "match_boundary", "retarget_trajectories", "hand_floor",
           "arm_joints", "hand_error"]

_F64 = torch.float64
# pull of each tracked instant towards the previous one: weak, so that the branch chosen over the movement
# is the one that matches the posture best, not the one that moves least (a branch stuck at its limits)
_TRACK_PULL = 1e-3
_AXES = {"x": 0, "y": 1, "z": 2}


class Match(NamedTuple):
    """Result of :func:`match_boundary`: ``q`` (B, J_to) joint values of the target robot (rad) and
    ``residual`` (B,) the distance between the two normalised hand positions (fraction of the reach)."""
    q: torch.Tensor
    residual: torch.Tensor


# ------------------------------------------------------------------------------------------- frames
def _axis(spec: str, name: str) -> torch.Tensor:
    s = spec.strip().lower() if isinstance(spec, str) else None
    if not s or s.lstrip("+-") not in _AXES or len(s.lstrip("+-")) != 1 or len(s) - len(s.lstrip("+-")) > 1:
        raise ParameterError(f"{name} is {spec!r}; expected one of 'x', 'y', 'z', '-x', '-y', '-z' (the robot "
                             f"base-frame axis pointing {name})")
    v = torch.zeros(3, dtype=_F64)
    v[_AXES[s[-1]]] = -1.0 if s.startswith("-") else 1.0
    return v


def base_rotation(forward: str = "x", left: str = "y", up: str = "z") -> torch.Tensor:
    """(3, 3) rotation from a robot's base frame to the ROS frame of the bundled arms (x forward, y left,
    z up): name which robot axis points forward, left and up.

    >>> base_rotation()                                  # ROS-convention robots (G1, Romeo): identity
    >>> base_rotation(forward="x", left="-z", up="y")    # iCub ``chest``, the LAAS human model (ISB)

    Raises ParameterError for an unknown axis or a left-handed choice.
    """
    R = torch.stack([_axis(forward, "forward"), _axis(left, "left"), _axis(up, "up")])
    if abs(float(torch.linalg.det(R)) - 1.0) > 1e-12:
        raise ParameterError(f"forward={forward!r}, left={left!r}, up={up!r} do not form a right-handed frame; "
                             f"expected three different axes with forward x left = up")
    return R


def _check_rotation(R: Any, name: str = "base_rotation") -> torch.Tensor:
    if R is None:
        return torch.eye(3, dtype=_F64)
    try:
        R = torch.as_tensor(R, dtype=_F64)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise ParameterError(f"{name} could not be read as a (3, 3) matrix ({exc})") from exc
    if tuple(R.shape) != (3, 3):
        raise ShapeError(f"{name} has shape {tuple(R.shape)}; expected (3, 3) (robot base -> source frame)")
    require_finite(R, name)
    if float((R @ R.T - torch.eye(3, dtype=_F64)).abs().max()) > 1e-9 or float(torch.linalg.det(R)) < 0:
        raise ParameterError(f"{name} is not a rotation (R R^T = I, det R = +1 expected); build one with "
                             f"torchmove.retarget.base_rotation(forward=..., left=..., up=...)")
    return R


# ------------------------------------------------------------------------------------------ the arm
def _chain_joints(robot) -> list[str]:
    """Joint names from the base link to the end link, in chain order (from the URDF text)."""
    text = robot.urdf
    root = ET.fromstring(text.encode("utf-8") if isinstance(text, str) else text)
    parent_of = {}
    for j in root.iter("joint"):
        c, p = j.find("child"), j.find("parent")
        if c is not None and p is not None:
            parent_of[c.get("link")] = (j.get("name"), p.get("link"))
    out, link = [], robot.end_link
    while link != robot.base_link and link in parent_of:
        name, link = parent_of[link]
        out.append(name)
    return out[::-1]


def _child_link(robot, joint: str) -> str:
    text = robot.urdf
    root = ET.fromstring(text.encode("utf-8") if isinstance(text, str) else text)
    for j in root.iter("joint"):
        if j.get("name") == joint:
            return j.find("child").get("link")
    raise IncompatibleError(f"joint {joint!r} not found in robot {robot.name!r}'s URDF")


def _sample_box(lo: torch.Tensor, hi: torch.Tensor, n: int, seed: int = 0) -> torch.Tensor:
    """(n, J) configurations uniform in the limits (infinite limits read as [-pi, pi])."""
    g = torch.Generator().manual_seed(seed)
    a = torch.where(torch.isfinite(lo), lo, torch.full_like(lo, -math.pi))
    b = torch.where(torch.isfinite(hi), hi, torch.full_like(hi, math.pi))
    return a + (b - a) * torch.rand(n, lo.numel(), generator=g, dtype=_F64)


def arm_joints(robot, tol: float = 1e-9) -> list[str]:
    """The active joints of ``robot`` that move its end link's origin (the wrist centre), in the order of
    ``robot.joint_names``: the 3-DOF shoulder and the elbow of a humanoid arm; wrist joints whose axes pass
    through the end point are left out. Found from the position Jacobian at 16 configurations."""
    lim = robot.joint_limits.to(_F64)
    q = _sample_box(lim[:, 0], lim[:, 1], 16, seed=1)
    h = 1e-5
    E = h * torch.eye(robot.dof, dtype=_F64)[:, None, :]
    d = (robot.fk(q[None] + E) - robot.fk(q[None] - E)) / (2 * h)      # (dof, 16, 3)
    moves = (d.norm(dim=-1) > max(tol, 1e-7) * max(robot.reach, 1e-300)).any(-1)
    return [n for n, m in zip(robot.joint_names, moves.tolist()) if m]


class _Arm:
    """A robot seen as shoulder -> elbow -> wrist centre, in the source frame (see the module docstring)."""

    def __init__(self, robot, rotation: Any = None):
        from .kinematics import Robot

        self.robot = robot
        self.R = _check_rotation(rotation)
        self.reach = float(robot.reach)
        if not (math.isfinite(self.reach) and self.reach > 0):
            raise IncompatibleError(f"robot {robot.name!r} has reach {self.reach}; expected a positive finite reach")
        names = list(robot.joint_names)
        arm = arm_joints(robot)
        if not arm:
            raise IncompatibleError(f"no joint of robot {robot.name!r} moves its end link {robot.end_link!r}")
        chain = _chain_joints(robot)
        pos = {n: chain.index(n) for n in names if n in chain}
        elbow = max(arm, key=lambda n: pos.get(n, -1))
        upstream = [n for n in chain if n in names and pos[n] <= pos[elbow]]
        held = {k: v for k, v in robot.held_joints.items() if k in chain and chain.index(k) < pos[elbow]}
        self.sub = Robot.from_urdf(robot.urdf, end_link=_child_link(robot, elbow), base_link=robot.base_link,
                                   joints=upstream, fixed_values=held or None, dtype=_F64)
        self.sub_cols = [names.index(n) for n in upstream]
        self.arm_names = arm
        self.arm_cols = [names.index(n) for n in arm]
        self.held_cols = [i for i in range(len(names)) if i not in self.arm_cols]
        self.elbow = elbow
        lim = robot.joint_limits.to(_F64)
        self.lo, self.hi = lim[:, 0], lim[:, 1]

    def points(self, q: torch.Tensor):
        """q (..., dof) -> normalised hand (..., 3), upper-arm and forearm unit directions (..., 3), in the
        source frame."""
        hand = self.robot.fk(q)
        elbow = self.sub.fk(q[..., self.sub_cols])
        fore = hand - elbow
        u = elbow / elbow.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        f = fore / fore.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        RT = self.R.to(q.dtype).T
        return (hand / self.reach) @ RT, u @ RT, f @ RT

    def hand(self, q: torch.Tensor) -> torch.Tensor:
        return (self.robot.fk(q) / self.reach) @ self.R.to(q.dtype).T

    def default_held(self, wrist_posture: Mapping[str, float] | None) -> torch.Tensor:
        """(dof,) values of the held joints: ``wrist_posture[name]``, else 0 moved into the limits."""
        wp = dict(wrist_posture or {})
        names = self.robot.joint_names
        bad = [k for k in wp if k not in names]
        if bad:
            raise IncompatibleError(f"wrist_posture names {bad}, not joints of robot {self.robot.name!r}; "
                                    f"expected some of {names}")
        arm_named = [k for k in wp if names.index(k) in self.arm_cols]
        if arm_named:
            raise ParameterError(f"wrist_posture names {arm_named}, which move the wrist centre (matched, not "
                                 f"held); expected only the held joints {[names[i] for i in self.held_cols]}")
        v = torch.zeros(len(names), dtype=_F64).clamp(self.lo, self.hi)
        for k, val in wp.items():
            if isinstance(val, bool) or not isinstance(val, Real) or not math.isfinite(float(val)):
                raise ParameterError(f"wrist_posture[{k!r}] = {val!r}; expected a finite number (rad)")
            i = names.index(k)
            if not float(self.lo[i]) <= float(val) <= float(self.hi[i]):
                raise ParameterError(f"wrist_posture[{k!r}] = {float(val):g} rad is outside the joint's limits "
                                     f"[{float(self.lo[i]):g}, {float(self.hi[i]):g}]")
            v[i] = float(val)
        return v


# ------------------------------------------------------------------------------------------- solver
def _lm(fun, x: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, iters: int, tol: float = 1e-10):
    """Box-constrained Levenberg-Marquardt, batched: min_x ||fun(x)||^2, lo <= x <= hi, x (B, n).

    Active bounds (at a bound with the gradient pointing out) are frozen for the step; the damping is per
    request (x10 on a rejected step, x0.3 on an accepted one), so requests do not affect each other.
    Returns (x, cost (B,)).
    """
    B, n = x.shape
    x = torch.minimum(torch.maximum(x, lo), hi)
    eye = torch.eye(n, dtype=x.dtype)

    h = 1e-6
    E = torch.cat([torch.zeros(1, n, dtype=x.dtype), h * eye, -h * eye], 0)[:, None, :]   # (2n+1, 1, n)

    def rj(x):
        # central differences in one batched evaluation (fun broadcasts over a leading dim); the O(h^2)
        # error (~1e-12) only slows the last digits of convergence, not its fixed point
        R = fun(x[None] + E)
        return R[0], ((R[1:n + 1] - R[n + 1:]) / (2 * h)).permute(1, 2, 0)

    r, J = rj(x)
    cost = (r * r).sum(-1)
    mu = torch.full((B,), 1e-3, dtype=x.dtype)
    done = torch.zeros(B, dtype=torch.bool)
    for _ in range(iters):
        g = (J.transpose(-1, -2) @ r[..., None])[..., 0]
        fixed = ((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0))
        freef = (~fixed).to(x.dtype)
        Jf = J * freef[:, None, :]
        H = Jf.transpose(-1, -2) @ Jf
        dg = H.diagonal(dim1=-2, dim2=-1)
        A = H + torch.diag_embed(mu[:, None] * (dg + 1e-12) + fixed.to(x.dtype)) + 1e-14 * eye
        step = -torch.linalg.solve(A, (g * freef)[..., None])[..., 0]
        xn = torch.minimum(torch.maximum(x + step, lo), hi)
        rn = fun(xn)
        cn = (rn * rn).sum(-1)
        better = (cn < cost) & ~done
        moved = (xn - x).abs().amax(-1)
        x = torch.where(better[:, None], xn, x)
        cost = torch.where(better, cn, cost)
        mu = torch.where(better, (mu * 0.3).clamp_min(1e-12), (mu * 10.0).clamp_max(1e12))
        # converged: a negligible accepted step, or no descent even with heavy damping
        done = done | (better & (moved <= tol)) | (mu >= 1e6)
        if bool(done.all()):
            break
        r, J = rj(x)
    return x, cost


def _lm_smooth(fun, X: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, smooth: float, iters: int,
               tol: float = 1e-10):
    """Box-constrained Levenberg-Marquardt over whole trajectories, batched over N:
    ``min_X sum_t ||fun(X[:, t])||^2 + smooth sum_t ||X[:, t + 1] - X[:, t]||^2``, lo <= X <= hi, X (N, M, n).

    ``fun`` maps (..., n) -> (..., R) instant by instant, so its Jacobian is block diagonal over time (2n + 1
    batched evaluations, central differences); the smoothness term couples neighbouring instants with a
    constant (tridiagonal) Hessian, so each step solves one (M n, M n) system per trajectory. Bounds and
    damping as in :func:`_lm`, per trajectory. Unlike instant-by-instant solves, this cannot leave single
    instants in another branch of the inverse kinematics. Returns (X, cost (N,)).
    """
    N, M, n = X.shape
    dt = X.dtype
    X = torch.minimum(torch.maximum(X, lo), hi)
    h = 1e-6
    eye = torch.eye(n, dtype=dt)
    E = torch.cat([torch.zeros(1, n, dtype=dt), h * eye, -h * eye], 0)[:, None, None, :]   # (2n+1,1,1,n)
    # D^T D of the first differences over time (M, M): tridiagonal [1, 2, ..., 2, 1], off-diagonal -1
    L = torch.diag(torch.cat([torch.ones(1, dtype=dt), 2 * torch.ones(max(M - 2, 0), dtype=dt),
                              torch.ones(1, dtype=dt)])[:M]) if M > 1 else torch.zeros(1, 1, dtype=dt)
    if M > 1:
        off = -torch.ones(M - 1, dtype=dt)
        L = L + torch.diag(off, 1) + torch.diag(off, -1)
    Lfull = torch.einsum("ts,ab->tasb", L, eye).reshape(M * n, M * n)
    s = float(smooth)

    def rj(X):
        R = fun(X[None] + E)                                                   # (2n+1, N, M, R)
        return R[0], ((R[1:n + 1] - R[n + 1:]) / (2 * h)).permute(1, 2, 3, 0)    # (N, M, R), (N, M, R, n)

    def total(r, X):
        d = X[:, 1:] - X[:, :-1]
        return (r * r).sum((-1, -2)) + s * (d * d).sum((-1, -2))

    r, J = rj(X)
    cost = total(r, X)
    mu = torch.full((N,), 1e-3, dtype=dt)
    done = torch.zeros(N, dtype=torch.bool)
    for _ in range(iters):
        xf = X.reshape(N, M * n)
        g = (J.transpose(-1, -2) @ r[..., None])[..., 0].reshape(N, M * n) + s * xf @ Lfull
        gx = g.reshape(N, M, n)
        fixed = ((X <= lo) & (gx > 0)) | ((X >= hi) & (gx < 0))
        free = (~fixed).to(dt).reshape(N, M * n)
        JtJ = J.transpose(-1, -2) @ J                                          # (N, M, n, n)
        H = torch.zeros(N, M, n, M, n, dtype=dt)
        idx = torch.arange(M)
        H[:, idx, :, idx, :] = JtJ.permute(1, 0, 2, 3)
        H = H.reshape(N, M * n, M * n) + s * Lfull
        H = H * free[:, :, None] * free[:, None, :]
        dg = H.diagonal(dim1=-2, dim2=-1)
        A = H + torch.diag_embed(mu[:, None] * (dg + 1e-12) + (1.0 - free)) + 1e-14 * torch.eye(M * n, dtype=dt)
        step = -torch.linalg.solve(A, (g * free)[..., None])[..., 0].reshape(N, M, n)
        Xn = torch.minimum(torch.maximum(X + step, lo), hi)
        rn = fun(Xn)
        cn = total(rn, Xn)
        better = (cn < cost) & ~done
        moved = (Xn - X).abs().amax((-1, -2))
        X = torch.where(better[:, None, None], Xn, X)
        cost = torch.where(better, cn, cost)
        mu = torch.where(better, (mu * 0.3).clamp_min(1e-12), (mu * 10.0).clamp_max(1e12))
        done = done | (better & (moved <= tol)) | (mu >= 1e6)
        if bool(done.all()):
            break
        r, J = rj(X)
    return X, cost


def _embed(x: torch.Tensor, base: torch.Tensor, cols: list[int]) -> torch.Tensor:
    """Full joint vectors: ``base`` (B, dof) with columns ``cols`` replaced by x (B, n); linear in x."""
    S = torch.zeros(len(cols), base.shape[-1], dtype=x.dtype)
    S[torch.arange(len(cols)), torch.tensor(cols)] = 1.0
    keep = 1.0 - S.sum(0)
    return base * keep + x @ S


def _posture_solve(arm: _Arm, targets, base: torch.Tensor, x0: torch.Tensor, *, w_dir: float,
                   x_ref: torch.Tensor | None, lam: float, iters: int):
    """One posture-matching solve for B instants: arm-joint values x (B, n) matching hand/u/f targets."""
    h_t, u_t, f_t = targets
    lo, hi = arm.lo[arm.arm_cols], arm.hi[arm.arm_cols]
    sl = math.sqrt(lam)

    def fun(x):
        q = _embed(x, base, arm.arm_cols)
        h, u, f = arm.points(q)
        parts = [h - h_t]
        if w_dir > 0:
            parts += [w_dir * (u - u_t), w_dir * (f - f_t)]
        if x_ref is not None and lam > 0:
            parts.append(sl * (x - x_ref))
        return torch.cat(parts, -1)

    return _lm(fun, x0, lo, hi, iters)


def _posture_polish(arm: _Arm, targets, held: torch.Tensor, X: torch.Tensor, *, w_dir: float, smooth: float,
                    iters: int, lo: torch.Tensor | None = None, hi: torch.Tensor | None = None) -> torch.Tensor:
    """Posture matching of whole trajectories X (N, M, n) at once with a smoothness term over time (weight
    ``smooth`` on the squared joint steps; see :func:`_lm_smooth`); targets (N, M, 3) each; within the arm
    joints' limits, or within lo, hi (n,) where given."""
    h_t, u_t, f_t = targets
    lo = arm.lo[arm.arm_cols] if lo is None else lo
    hi = arm.hi[arm.arm_cols] if hi is None else hi
    N, M, _ = X.shape
    base = held.expand(N, M, held.shape[-1])

    def fun(x):
        q = _embed(x, base.expand(*x.shape[:-1], base.shape[-1]), arm.arm_cols)
        hh, u, f = arm.points(q)
        parts = [hh - h_t]
        if w_dir > 0:
            parts += [w_dir * (u - u_t), w_dir * (f - f_t)]
        return torch.cat(parts, -1)

    X, _ = _lm_smooth(fun, X, lo, hi, smooth, iters)
    return X


def _multistart(arm: _Arm, targets, base: torch.Tensor, *, w_dir: float, n_starts: int, iters: int,
                extra: torch.Tensor | None = None, keep_all: bool = False):
    """Best of several starts per instant (B instants): the zero pose moved into the limits, the middle of
    the limits, ``extra`` (B, n) and uniform draws. Returns (x (B, n), cost (B,))."""
    B = base.shape[0]
    lo, hi = arm.lo[arm.arm_cols], arm.hi[arm.arm_cols]
    mid = torch.where(torch.isfinite(lo) & torch.isfinite(hi), 0.5 * (lo + hi), torch.zeros_like(lo))
    starts = [torch.zeros_like(lo).clamp(lo, hi)[None], mid[None], _sample_box(lo, hi, max(n_starts - 2, 0))]
    S = torch.cat(starts, 0)                                            # (K, n)
    K = S.shape[0]
    x0 = S[None].expand(B, K, -1).reshape(B * K, -1)
    if extra is not None:
        x0 = torch.cat([x0.reshape(B, K, -1), extra[:, None]], 1).reshape(-1, S.shape[1])
        K += 1
    rep = [t.repeat_interleave(K, 0) for t in targets]
    x, cost = _posture_solve(arm, rep, base.repeat_interleave(K, 0), x0, w_dir=w_dir, x_ref=None, lam=0.0,
                             iters=iters)
    cost = cost.reshape(B, K)
    if keep_all:
        return x.reshape(B, K, -1), cost
    best = cost.argmin(-1)
    x = x.reshape(B, K, -1)[torch.arange(B), best]
    return x, cost[torch.arange(B), best]


# ------------------------------------------------------------------------------------- correspondence
def _parse_correspondence(corr: Any, src, dst) -> list[tuple[int, int, float, float]]:
    """{source joint: robot joint | (robot joint, sign) | (robot joint, sign, offset)} or a list of
    (source joint, robot joint, sign, offset) -> [(src col, dst col, sign, offset)]."""
    items = list(corr.items()) if isinstance(corr, Mapping) else None
    if items is None:
        try:
            items = [(e[0], tuple(e[1:])) for e in corr]
        except (TypeError, IndexError) as exc:
            raise ParameterError(f"correspondence is {type(corr).__name__}; expected a dict {{source joint: "
                                 f"(robot joint, sign, offset)}} or a list of (source joint, robot joint, sign, "
                                 f"offset)") from exc
    out, used = [], set()
    sn, dn = list(src.joint_names), list(dst.joint_names)
    for s, spec in items:
        if isinstance(spec, str):
            spec = (spec,)
        spec = tuple(spec)
        if not 1 <= len(spec) <= 3:
            raise ParameterError(f"correspondence[{s!r}] = {spec!r}; expected (robot joint, sign, offset)")
        d = spec[0]
        sign = float(spec[1]) if len(spec) > 1 else 1.0
        off = float(spec[2]) if len(spec) > 2 else 0.0
        if s not in sn:
            raise IncompatibleError(f"correspondence names the source joint {s!r}; expected one of {sn}")
        if d not in dn:
            raise IncompatibleError(f"correspondence maps {s!r} to {d!r}, not a joint of robot {dst.name!r}; "
                                    f"expected one of {dn}")
        if d in used:
            raise ParameterError(f"correspondence maps two source joints to the robot joint {d!r}")
        if sign not in (-1.0, 1.0) and not (math.isfinite(sign) and sign != 0):
            raise ParameterError(f"correspondence[{s!r}] sign is {sign!r}; expected +1 or -1 (or a finite scale)")
        if not math.isfinite(off):
            raise ParameterError(f"correspondence[{s!r}] offset is {off!r}; expected a finite number (rad)")
        used.add(d)
        out.append((sn.index(s), dn.index(d), sign, off))
    if not out:
        raise ParameterError("correspondence is empty; expected at least one joint pair (or None)")
    return out


def _as_q(q: Any, robot, name: str) -> torch.Tensor:
    if not isinstance(q, torch.Tensor):
        try:
            q = torch.as_tensor(q, dtype=_F64)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ShapeError(f"{name} could not be read as joint values ({exc})") from exc
    if not q.is_floating_point():
        q = q.to(_F64)
    if q.dim() == 0 or q.shape[-1] != robot.dof:
        raise ShapeError(f"{name} has shape {tuple(q.shape)}; expected (..., {robot.dof}) joint values of "
                         f"{robot.name!r} {list(robot.joint_names)}")
    require_finite(q, name)
    return q


# --------------------------------------------------------------------------------------- public API
def match_boundary(q: Any, from_robot: Any, to_robot: Any, *, match: str = "auto", base_rotation: Any = None,
                   correspondence: Any = None, wrist_posture: Mapping[str, float] | None = None,
                   lam: float = 1e-9, iterations: int = 60, direction_weight: float = 0.1) -> Match:
    """Joint values for ``to_robot`` whose normalised hand positions match ``from_robot``'s at ``q``.

    The paper's procedure for its models 2 and 3 (Sec. IV): per pose,
    ``min_q ||R fk_to(q)/reach_to - fk_from(q_from)/reach_from||^2 + lam ||q - q0||^2`` within
    ``to_robot``'s joint limits, ``q0`` the start; the tiny ``lam`` picks, among a 4-DOF arm's
    one-parameter family of exact solutions, the one nearest to the start. Batched (damped Gauss-Newton
    on all poses at once).

    Args:
        q: (B, J_from) or (J_from,) joint values of ``from_robot`` (rad); any leading dims.
        from_robot, to_robot: :class:`torchmove.Robot` (or bundled names).
        match: ``"hand"``: start from the same joint values (clipped into the limits; the robots must share
            joint names); ``"posture"``: start from the posture matching of :func:`retarget_trajectories`
            (same upper-arm and forearm directions, several starts; for robots with another joint
            convention), then match the hand; ``"auto"``: "hand" when the joint names agree, else "posture".
        base_rotation: (3, 3) ``to_robot`` base frame -> ``from_robot`` base frame (default identity).
        correspondence: explicit joint correspondence (see :func:`retarget_trajectories`): its values are the
            start instead of the posture matching.
        wrist_posture: ``{joint: value}`` for ``to_robot``'s held (wrist) joints.
        lam: weight of the pull towards the start (dimensionless per rad^2; >= 0).
        iterations: Gauss-Newton iterations (the solve stops earlier when every pose has converged).
        direction_weight: weight of the directions in the posture start.

    Returns:
        :class:`Match` ``(q (..., J_to), residual (...,))``, ``q`` in the dtype of the input.

    Raises:
        ShapeError / NonFiniteError: bad ``q``. ParameterError: bad settings. IncompatibleError: "hand" for
        robots with other joint names.
    """
    from .primitive import _load_robot

    src, dst = _load_robot(from_robot), _load_robot(to_robot)
    q = _as_q(q, src, "q")
    if match not in ("auto", "hand", "posture"):
        raise ParameterError(f"match is {match!r}; expected 'auto', 'hand' or 'posture'")
    if isinstance(lam, bool) or not isinstance(lam, Real) or not math.isfinite(float(lam)) or lam < 0:
        raise ParameterError(f"lam is {lam!r}; expected a finite number >= 0")
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise ParameterError(f"iterations is {iterations!r}; expected an integer >= 1")
    same = list(src.joint_names) == list(dst.joint_names)
    if match == "auto":
        match = "hand" if same and correspondence is None else "posture"
    if match == "hand" and not same and correspondence is None:
        raise IncompatibleError(f"match='hand' starts from the same joint values, but {src.name!r} has joints "
                                f"{list(src.joint_names)} and {dst.name!r} {list(dst.joint_names)}; use "
                                f"match='posture' (or give a correspondence)")
    shape, out_dtype = q.shape[:-1], q.dtype
    qf = q.reshape(-1, src.dof).to(_F64)
    arm_s, arm_d = _Arm(src), _Arm(dst, base_rotation)
    with torch.no_grad():
        h_t = arm_s.hand(qf)
    if qf.shape[0] == 0:
        return Match(torch.zeros(*shape, dst.dof, dtype=out_dtype), torch.zeros(shape, dtype=out_dtype))
    if match == "hand" and correspondence is None:
        q0 = torch.minimum(torch.maximum(qf, arm_d.lo), arm_d.hi)
    else:
        q0 = retarget_trajectories(qf[:, None], src, dst, correspondence=correspondence,
                                   wrist_posture=wrist_posture, base_rotation=base_rotation,
                                   direction_weight=direction_weight)[:, 0]
    # hand matching over every active joint of the target (the start's wrist values pulled by lam)
    lo, hi = arm_d.lo, arm_d.hi
    sl = math.sqrt(float(lam))
    zero = torch.zeros_like(q0)

    def fun(x):
        return torch.cat([arm_d.hand(x) - h_t, sl * (x - q0)], -1)

    held = arm_d.held_cols
    if held:   # held joints stay where the start has them
        lo = torch.where(torch.isin(torch.arange(dst.dof), torch.tensor(held)), q0, lo.expand_as(q0))
        hi = torch.where(torch.isin(torch.arange(dst.dof), torch.tensor(held)), q0, hi.expand_as(q0))
    with torch.no_grad():
        x, _ = _lm(fun, q0 + zero, lo, hi, iterations)
        resid = (arm_d.hand(x) - h_t).norm(dim=-1)
    return Match(x.reshape(*shape, dst.dof).to(out_dtype), resid.reshape(shape).to(out_dtype))


def retarget_trajectories(q: Any, from_robot: Any, to_robot: Any, *, correspondence: Any = None,
                          wrist_posture: Mapping[str, float] | None = None, base_rotation: Any = None,
                          direction_weight: float = 0.1, continuity: float = 0.1, n_starts: int = 16,
                          iterations: int = 30, limit_margin: Any = None, init: Any = None) -> torch.Tensor:
    """Carry joint trajectories q (N, M, J_from) of ``from_robot`` into ``to_robot``'s joint space.

    Posture matching (default): per instant, ``to_robot``'s arm joints (those that move the wrist centre)
    minimise ``||h - h*||^2 + w^2 (||u - u*||^2 + ||f - f*||^2) + c ||x - x_prev||^2`` within its limits: h the
    normalised hand position, u and f the upper-arm and forearm unit directions (starred: ``from_robot``'s,
    in its base frame), ``w = direction_weight``, ``c = continuity``. The hand term reproduces the normalised
    hand path the HMM scores as closely as the arm can; the directions keep the posture (elbow swivel,
    humeral rotation) humanlike and resolve the arm's redundancy. The first instant takes the best of
    ``n_starts`` starts; every later instant starts from the previous one (warm start), so the result is
    continuous; then all instants are solved together with ``c`` on the squared joint steps between
    neighbouring instants (a smoothness term: near the robot's own shoulder singularities a humanlike posture
    can ask for a near-instant joint flip, which a larger ``c`` trades for a small posture and hand
    deviation); joints without limits are unwrapped over time. The other joints (wrists) are held at
    ``wrist_posture`` (default 0, moved into the limits).

    With ``correspondence`` — ``{source joint: (robot joint, sign, offset)}`` (sign +-1, offset rad; a
    bare robot joint name means sign +1, offset 0) — the named robot joints are
    ``sign * q_source + offset`` (clipped into the limits), the others held as above; no matching.

    ``limit_margin`` (J_to, 2) rad, >= 0 (lower, upper side; or (J_to,) for both): the matched joints are
    kept this far inside ``to_robot``'s limits (a side's margin is capped so that at least half of the
    joint's range remains); the held joints and their values are unaffected. ``init`` (N, M, J_to): an
    earlier result for the same q to start from (only the whole-trajectory solve runs, from ``init``
    moved into the tightened limits: how :meth:`torchmove.MovementPrimitive.retarget` pulls the
    demonstrations off the limits its basis overshoots).

    Returns:
        (N, M, J_to) tensor (float64).
    """
    from .primitive import _load_robot

    src, dst = _load_robot(from_robot), _load_robot(to_robot)
    q = _as_q(q, src, "q")
    if q.dim() != 3:
        raise ShapeError(f"q has shape {tuple(q.shape)}; expected (N, M, {src.dof}) joint trajectories")
    for name, v in (("direction_weight", direction_weight), ("continuity", continuity)):
        if isinstance(v, bool) or not isinstance(v, Real) or not math.isfinite(float(v)) or v < 0:
            raise ParameterError(f"{name} is {v!r}; expected a finite number >= 0")
    q = q.to(_F64)
    N, M, _ = q.shape
    arm_d = _Arm(dst, base_rotation)
    held = arm_d.default_held(wrist_posture)
    lo_m, hi_m = _tightened(arm_d, limit_margin, dst)
    if init is not None:
        init = _as_q(init, dst, "init").to(_F64)
        if tuple(init.shape) != (N, M, dst.dof):
            raise ShapeError(f"init has shape {tuple(init.shape)}; expected ({N}, {M}, {dst.dof}) (an earlier "
                             f"result of retarget_trajectories for the same q)")
    if correspondence is not None:
        pairs = _parse_correspondence(correspondence, src, dst)
        out = held.expand(N, M, dst.dof).clone()
        for s, d, sign, off in pairs:
            out[..., d] = sign * q[..., s] + off
        return torch.minimum(torch.maximum(out, lo_m), hi_m)
    arm_s = _Arm(src)
    with torch.no_grad():
        h_t, u_t, f_t = arm_s.points(q)                       # (N, M, 3) each
        if init is not None:   # only the whole-trajectory solve, from init inside the tightened limits
            X = init[..., arm_d.arm_cols]
            X = _posture_polish(arm_d, (h_t, u_t, f_t), held, X, w_dir=direction_weight, smooth=continuity,
                                iters=iterations, lo=lo_m[arm_d.arm_cols], hi=hi_m[arm_d.arm_cols])
            return _finish(arm_d, held, X, N, M, dst.dof)
        base = held.expand(N, dst.dof).clone()

        # the first instant's local minima from several starts, each tracked through the whole movement (a
        # few iterations per instant from the previous one keep its branch: continuity); per demonstration
        # the branch that fits best over the movement (one that fits the first instant best can run into a
        # limit later)
        K = n_starts
        x, _ = _multistart(arm_d, (h_t[:, 0], u_t[:, 0], f_t[:, 0]), base, w_dir=direction_weight,
                           n_starts=n_starts, iters=2 * iterations, keep_all=True)   # (N, K, n)
        K = x.shape[1]
        x = x.reshape(N * K, -1)
        baseK = base.repeat_interleave(K, 0)
        tk = [t.repeat_interleave(K, 0) for t in (h_t, u_t, f_t)]
        xs, total = [x], torch.zeros(N * K, dtype=_F64)
        for t in range(1, M):
            x, c = _posture_solve(arm_d, (tk[0][:, t], tk[1][:, t], tk[2][:, t]), baseK, x,
                                  w_dir=direction_weight, x_ref=x, lam=min(continuity, _TRACK_PULL), iters=3)
            xs.append(x)
            total = total + c
        XK = torch.stack(xs, 1).reshape(N, K, M, -1)
        best = total.reshape(N, K).argmin(-1)
        X = XK[torch.arange(N), best]                                 # (N, M, n)
        # ... then every instant converged at once, from (and pulled towards, with the tracking's own
        # weight) the tracked values: a negligible pull lets single instants fall into another branch (a
        # jump of up to 2 pi in a shoulder joint near a singularity or a limit), which no few-component
        # basis reconstructs and which then leaves the projected demonstrations outside the limits
        X = _posture_polish(arm_d, (h_t, u_t, f_t), held, X, w_dir=direction_weight, smooth=continuity,
                            iters=iterations, lo=lo_m[arm_d.arm_cols], hi=hi_m[arm_d.arm_cols])
    return _finish(arm_d, held, X, N, M, dst.dof)


def _finish(arm_d: _Arm, held: torch.Tensor, X: torch.Tensor, N: int, M: int, dof: int) -> torch.Tensor:
    out = held.expand(N, M, dof).clone()
    out[..., arm_d.arm_cols] = X
    free = ~(torch.isfinite(arm_d.lo) & torch.isfinite(arm_d.hi))
    if bool(free.any()) and M > 1:   # unwrap continuous joints: steps taken modulo 2 pi
        d = out[:, 1:, free] - out[:, :-1, free]
        d = torch.atan2(torch.sin(d), torch.cos(d))
        out[:, 1:, free] = out[:, :1, free] + d.cumsum(1)
    return out


def _tightened(arm_d: _Arm, margin: Any, robot) -> tuple[torch.Tensor, torch.Tensor]:
    """The limits (lo, hi) (J,) with ``margin`` (J, 2) / (J,) / None taken off the matched joints' finite
    sides; a side's margin is at most a quarter of the joint's range (half of the range remains)."""
    lo, hi = arm_d.lo.clone(), arm_d.hi.clone()
    if margin is None:
        return lo, hi
    J = lo.numel()
    try:
        m = torch.as_tensor(margin, dtype=_F64)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise ParameterError(f"limit_margin could not be read as numbers ({exc}); expected ({J}, 2) rad") from exc
    if m.dim() == 1 and m.numel() == J:
        m = m[:, None].expand(J, 2)
    if tuple(m.shape) != (J, 2):
        raise ShapeError(f"limit_margin has shape {tuple(m.shape)}; expected ({J}, 2) (lower, upper margin per "
                         f"joint of robot {robot.name!r}, rad) or ({J},)")
    require_finite(m, "limit_margin")
    if bool((m < 0).any()):
        raise ParameterError("limit_margin has negative entries; expected margins >= 0 rad (inside the limits)")
    span = hi - lo
    ok = torch.isfinite(span)
    cap = torch.where(ok, 0.25 * span, torch.zeros_like(span))
    on = torch.zeros(J, dtype=torch.bool)
    on[arm_d.arm_cols] = True
    on = on & ok
    lo = torch.where(on, lo + torch.minimum(m[:, 0], cap), lo)
    hi = torch.where(on, hi - torch.minimum(m[:, 1], cap), hi)
    return lo, hi


def hand_error(q_to: Any, to_robot: Any, q_from: Any, from_robot: Any, base_rotation: Any = None) -> torch.Tensor:
    """(...,) distance between the normalised hand positions of ``to_robot`` at q_to (..., J_to) and
    ``from_robot`` at q_from (..., J_from) (fraction of the reach; in ``from_robot``'s base frame)."""
    from .primitive import _load_robot

    src, dst = _load_robot(from_robot), _load_robot(to_robot)
    R = _check_rotation(base_rotation)
    a = _as_q(q_to, dst, "q_to").to(_F64)
    b = _as_q(q_from, src, "q_from").to(_F64)
    with torch.no_grad():
        return ((dst.fk(a) / dst.reach) @ R.T - src.fk(b) / src.reach).norm(dim=-1)


def hand_floor(q_from: Any, from_robot: Any, to_robot: Any, *, base_rotation: Any = None,
               start: Any = None, n_starts: int = 8, iterations: int = 60,
               wrist_posture: Mapping[str, float] | None = None) -> torch.Tensor:
    """Per pose, the closest ``to_robot``'s normalised hand gets to ``from_robot``'s at q_from (..., J_from)
    within its limits (its wrist joints held): a hand-position least squares from ``start`` (..., J_to; e.g.
    the retargeted values) and ``n_starts`` other starts, the best kept. Returns (...,) (fraction of the
    reach). With other proportions (elbow offsets, a shorter normalised reach) this floor is not zero."""
    from .primitive import _load_robot

    src, dst = _load_robot(from_robot), _load_robot(to_robot)
    qf = _as_q(q_from, src, "q_from").to(_F64)
    shape = qf.shape[:-1]
    qf = qf.reshape(-1, src.dof)
    B = qf.shape[0]
    arm_d = _Arm(dst, base_rotation)
    held = arm_d.default_held(wrist_posture)
    lo, hi = arm_d.lo[arm_d.arm_cols], arm_d.hi[arm_d.arm_cols]
    with torch.no_grad():
        h_t = _Arm(src).hand(qf)
        S = torch.cat([torch.zeros_like(lo).clamp(lo, hi)[None], _sample_box(lo, hi, max(n_starts - 1, 0), 2)])
        x0 = S[None].expand(B, -1, -1)
        if start is not None:
            st = _as_q(start, dst, "start").to(_F64).reshape(-1, dst.dof)[:, arm_d.arm_cols]
            x0 = torch.cat([st[:, None], x0], 1)
        K = x0.shape[1]
        base = held.expand(B * K, dst.dof)
        ht = h_t.repeat_interleave(K, 0)

        def fun(x):
            return arm_d.hand(_embed(x, base, arm_d.arm_cols)) - ht

        _, cost = _lm(fun, x0.reshape(B * K, -1), lo, hi, iterations)
        return cost.reshape(B, K).amin(-1).clamp_min(0).sqrt().reshape(shape)


# ------------------------------------------------------------------------------ basis within limits
MARGIN_ROUNDS = 6      # re-solves with wider margins before components are added
MARGIN_GAIN = 0.25     # a side's margin grows by this multiple of its projected overshoot per round
MARGIN_MIN_STEP = 1e-3  # ... and by at least this much (rad)


def limit_overshoot(basis, q: torch.Tensor, limits: torch.Tensor) -> torch.Tensor:
    """(J, 2): per joint the largest amount by which the trajectories q (N, M, J) projected onto ``basis``
    fall below the lower (column 0) / rise above the upper (column 1) limit of ``limits`` (J, 2) (rad; 0
    where they stay within)."""
    with torch.no_grad():
        qp = basis.trajectory(basis.project(q)).to(_F64)
        lim = limits.to(_F64)
        lo = (lim[:, 0] - qp).amax((0, 1)).clamp_min(0)
        hi = (qp - lim[:, 1]).amax((0, 1)).clamp_min(0)
    return torch.nan_to_num(torch.stack([lo, hi], -1), nan=0.0)


def own_requests_infeasible(basis, q: torch.Tensor, limits: torch.Tensor, delta: float = 0.3,
                            tol: float = 1e-9) -> torch.Tensor:
    """(J,) bool: joints for which some demonstration's own request (its start and goal, q (N, M, J)) has no
    weights in ``basis``'s weight box (margin ``delta``) meeting ``limits`` (J, 2): the exact LP of
    :mod:`torchmove.generation.feasible` per (demonstration, joint)."""
    from .generation.feasible import least_violation
    from .generation.problem import build_problem

    with torch.no_grad():
        b = basis.to(_F64)
        lim = limits.to(_F64)
        N = q.shape[0]
        qs, qg = q[:, 0].to(_F64), q[:, -1].to(_F64)
        prob = build_problem(b, qs, qg, lim[:, 0].expand(N, -1), lim[:, 1].expand(N, -1), delta)
        lv = least_violation(prob)                                   # (N, J)
    return (lv > tol).any(0)


def fit_within_limits(q: torch.Tensor, fit, limits: torch.Tensor, limit_tol: float, resolve, max_k: int):
    """A basis ``fit(k, q)`` (k: the least component count) of the retargeted demonstrations q (N, M, J) for
    which every demonstration's own request (start, goal) has weights in the box meeting ``limits`` (J, 2),
    and whose projection of them stays within the limits to ``limit_tol`` rad.

    Where the limits bind over a stretch, the matched (clipped) demonstrations have kinks that a
    few-component basis overshoots, and a request whose boundary values lie on such a stretch can then have
    no weights meeting the limits. So, up to :data:`MARGIN_ROUNDS` times, while some demonstration's own
    request is infeasible (the exact LP of :mod:`torchmove.generation.feasible`) or the projection
    overshoots a limit by more than ``limit_tol``, the demonstrations are solved again (``resolve(margin
    (J, 2)) -> q``, warm-started) with the overshooting sides of those joints held ``margin`` inside their
    limits, the margin grown each round by :data:`MARGIN_GAIN` times the side's overshoot (at least
    :data:`MARGIN_MIN_STEP`); the posture away from those limits is unchanged. Only then, while the
    projection still overshoots by more than ``limit_tol``, are components added (up to ``max_k``): more
    components mean more weights per request and many more optimiser iterations in generation (iCub's
    DHP19 raise: 9 components, ~150 evaluations per request, against 4 and ~31 with margins). Returns
    (basis, q, overshoot (float, rad), margin (J, 2), rounds)."""
    J = q.shape[-1]
    margin = torch.zeros(J, 2, dtype=_F64)
    span = (limits[:, 1] - limits[:, 0]).to(_F64)
    cap = torch.where(torch.isfinite(span), 0.25 * span, torch.zeros_like(span))[:, None].expand(J, 2)
    basis = fit(0, q)
    rounds = 0
    for rounds in range(MARGIN_ROUNDS + 1):
        bad = own_requests_infeasible(basis, q, limits)
        over = limit_overshoot(basis, q, limits)
        far = over > limit_tol
        if not (bool(bad.any()) or bool(far.any())) or rounds == MARGIN_ROUNDS:
            break
        side = bad[:, None] & (over > 0)
        side = torch.where(side.any(-1, keepdim=True), side, bad[:, None].expand(J, 2)) | far
        margin = margin + side.to(_F64) * torch.clamp(MARGIN_GAIN * over, min=MARGIN_MIN_STEP)
        margin = torch.minimum(margin, cap)       # what _tightened applies: the reported margin is the used one
        q = resolve(margin)
        basis = fit(0, q)
    o = float(over.max())                     # bad and over are those of this basis (the loop's last check)
    k = k0 = basis.n_components
    while o > limit_tol and k < max_k:
        k += 1
        basis = fit(k, q)
        o = float(limit_overshoot(basis, q, limits).max())
    still = bad if k == k0 else own_requests_infeasible(basis, q, limits)
    if bool(still.any()):
        warnings.warn(f"retarget: after {rounds} margin round(s) and {k} components, some retargeted "
                      "demonstrations' own start/goal requests have no weights in the box meeting the limits "
                      f"of joint(s) {still.nonzero().flatten().tolist()}; generate reports such requests as "
                      "limits_violated", TorchmoveWarning)
    return basis, q, o, margin, rounds
