"""Validation of generation requests, and their grouping by robot (once per call, before optimising)."""
from __future__ import annotations

import json
import math
from numbers import Real
from typing import Any, Optional

import torch

from ..errors import IncompatibleError, NonFiniteError, ParameterError, ShapeError, require_finite

__all__ = ["prepare", "check_options", "parse_via", "parse_via_hand", "parse_end_velocity", "MAX_DELTA"]

MAX_DELTA = 1e3   # largest weight-box margin accepted
MAX_HAND_DISTANCE = 1e3   # m: a task-space via-point farther from the shoulder is a unit error, not an arm


def prepare(primitive, robot, q_start, q_goal, joint_limits, delta):
    """Validate inputs; returns (robots list or single, qs (B,J), qg (B,J), limits (B,J,2), robot groups)."""
    if isinstance(delta, bool) or not isinstance(delta, Real) or not math.isfinite(float(delta)) or delta < 0:
        raise ParameterError(f"delta is {delta!r}; expected a finite number >= 0 (the paper uses 0.3)")
    if float(delta) > MAX_DELTA:
        raise ParameterError(f"delta is {delta!r}; expected at most {MAX_DELTA:g} (the paper uses 0.3): a box that "
                             f"wide no longer keeps the search near the demonstrations and costs precision "
                             f"(requests the box cannot meet are widened for that request only anyway)")
    if not all(hasattr(primitive, a) for a in ("basis", "hmm", "joint_names", "M", "dtype")):
        hint = " (a file name? load it with MovementPrimitive.load(path))" if isinstance(primitive, str) else ""
        raise ParameterError(f"primitive is {type(primitive).__name__}{hint}; expected a torchmove.MovementPrimitive "
                             f"(from MovementPrimitive.learn or MovementPrimitive.load)")
    # the robot before the joint values: joint values sized for another arm are a symptom of a missing
    # retarget, which the compatibility error names
    robots_seq = None
    if isinstance(robot, (list, tuple)):
        robots_seq = [_as_robot(rb, f"robot[{i}]") for i, rb in enumerate(robot)]
        if len(robots_seq) == 0:
            raise ShapeError("robot is an empty sequence; expected a Robot or one Robot per request")
        for i, rb in enumerate(robots_seq):
            _check_compatible(primitive, rb, i)
    else:
        robot = _as_robot(robot, "robot")
        _check_compatible(primitive, robot)
    dtype, device = primitive.dtype, primitive.device
    J = len(primitive.joint_names)
    qs = _as_tensor(q_start, "q_start", dtype, device)
    qg = _as_tensor(q_goal, "q_goal", dtype, device)
    for name, t in (("q_start", qs), ("q_goal", qg)):
        if t.dim() not in (1, 2) or t.shape[-1] != J:
            raise ShapeError(f"{name} has shape {tuple(t.shape)}; expected (B, {J}) or ({J},) joint values "
                             f"(rad) for the joints {list(primitive.joint_names)}")
        require_finite(t, name)
    if qs.dim() == 2 and qg.dim() == 2 and qs.shape[0] != qg.shape[0]:
        raise ShapeError(f"q_start has {qs.shape[0]} requests but q_goal has {qg.shape[0]}; expected the same B")
    B = max(qs.shape[0] if qs.dim() == 2 else 1, qg.shape[0] if qg.dim() == 2 else 1)
    if robots_seq is not None:
        if B == 1 and len(robots_seq) > 1:
            B = len(robots_seq)
        if len(robots_seq) != B:
            raise ShapeError(f"robot is a sequence of {len(robots_seq)} robots for {B} requests; expected one "
                             f"robot per request (or a single Robot)")
    qs = qs.expand(B, J) if qs.dim() == 1 or qs.shape[0] == 1 else qs
    qg = qg.expand(B, J) if qg.dim() == 1 or qg.shape[0] == 1 else qg
    # limits
    if joint_limits is None:
        if robots_seq is None:
            lim = robot.joint_limits.to(dtype=dtype, device=device).expand(B, J, 2)
        else:
            lim = torch.stack([rb.joint_limits.to(dtype=dtype, device=device) for rb in robots_seq])
    else:
        lim = _as_tensor(joint_limits, "joint_limits", dtype, device)
        if lim.dim() == 2 and tuple(lim.shape) == (J, 2):
            lim = lim.expand(B, J, 2)
        elif not (lim.dim() == 3 and tuple(lim.shape) == (B, J, 2)):
            raise ShapeError(f"joint_limits has shape {tuple(lim.shape)}; expected ({J}, 2) or ({B}, {J}, 2) "
                             f"[low, high] in rad")
    if bool(torch.isnan(lim).any()):
        raise NonFiniteError("joint_limits contains NaN; expected [low, high] numbers (inf allowed)")
    if bool((lim[..., 0] > lim[..., 1]).any()):
        bad = (lim[..., 0] > lim[..., 1]).nonzero()[0].tolist()
        raise ParameterError(f"joint_limits have low > high (first at index {tuple(bad)}); expected low <= high")
    # groups of requests sharing a robot
    if robots_seq is None:
        groups = [(robot, torch.arange(B, device=device))]
    else:
        keys, order = {}, []
        for i, rb in enumerate(robots_seq):
            key = ("id", id(rb))
            if key not in keys:
                k2 = _robot_key(rb)
                for kk, vv in keys.items():
                    if vv[2] == k2:
                        key = kk
                        break
                else:
                    keys[key] = (rb, [], k2)
                    order.append(key)
            keys[key][1].append(i)
        groups = [(keys[k][0], torch.tensor(keys[k][1], dtype=torch.long, device=device)) for k in order]
    return qs.contiguous(), qg.contiguous(), lim.contiguous(), groups


def parse_via(via, B: int, J: int, dtype, device):
    """Joint-space via-points ``[(t, q_t), ...]`` -> times (V,) and values (B, V, J) (NaN: joint free), or
    (None, None) for None / an empty list. t: a number in (0, 1) (normalised time); q_t: (J,) or (B, J)
    joint values (rad), NaN where the joint is free at t."""
    if via is None:
        return None, None
    if isinstance(via, (str, bytes)) or not hasattr(via, "__iter__"):
        raise ParameterError(f"via is {type(via).__name__}; expected a list of (t, q_t) pairs with t in (0, 1) "
                             f"and q_t of shape ({J},) or ({B}, {J}) (rad, NaN = joint free)")
    via = list(via)
    if not via:
        return None, None
    times, values = [], []
    for i, item in enumerate(via):
        if not isinstance(item, (tuple, list)) or len(item) != 2:
            raise ParameterError(f"via[{i}] is {item!r}; expected a pair (t, q_t)")
        t, qv = item
        if torch.is_tensor(t) and t.numel() == 1:
            t = float(t)
        if isinstance(t, bool) or not isinstance(t, Real) or not math.isfinite(float(t)) or not 0 < float(t) < 1:
            raise ParameterError(f"via[{i}] has time {t!r}; expected a normalised time strictly between 0 and 1 "
                                 f"(the start and goal are q_start and q_goal)")
        qt = _as_tensor(qv, f"via[{i}] values", dtype, device)
        if qt.dim() == 1:
            qt = qt[None]
        if qt.dim() != 2 or qt.shape[-1] != J or qt.shape[0] not in (1, B):
            raise ShapeError(f"via[{i}] values have shape {tuple(qv.shape) if hasattr(qv, 'shape') else '?'}; "
                             f"expected ({J},) or ({B}, {J}) joint values (rad, NaN = joint free)")
        if bool(torch.isinf(qt).any()):
            raise NonFiniteError(f"via[{i}] values contain inf; expected joint values in rad (NaN = joint free)")
        times.append(float(t))
        values.append(qt.expand(B, J))
    return (torch.tensor(times, dtype=dtype, device=device), torch.stack(values, 1).contiguous())


def parse_via_hand(via_hand, B: int, dtype, device):
    """Task-space via-points ``[(t, xyz, tol), ...]`` -> times (V,), targets (B, V, 3) and tolerances (V,),
    or (None, None, None) for None / an empty list. t: a number in (0, 1) (normalised time); xyz: (3,) or
    (B, 3) hand position (m) relative to the shoulder in the robot's base frame (as ``Robot.fk`` returns
    it); tol: a finite number > 0 (m)."""
    if via_hand is None:
        return None, None, None
    if isinstance(via_hand, (str, bytes)) or not hasattr(via_hand, "__iter__"):
        raise ParameterError(f"via_hand is {type(via_hand).__name__}; expected a list of (t, xyz, tol) triples "
                             f"with t in (0, 1), xyz of shape (3,) or ({B}, 3) (m) and tol > 0 (m)")
    via_hand = list(via_hand)
    if not via_hand:
        return None, None, None
    times, targets, tols = [], [], []
    for i, item in enumerate(via_hand):
        if not isinstance(item, (tuple, list)) or len(item) != 3:
            raise ParameterError(f"via_hand[{i}] is {item!r}; expected a triple (t, xyz, tol)")
        t, xyz, tol = item
        if torch.is_tensor(t) and t.numel() == 1:
            t = float(t)
        if isinstance(t, bool) or not isinstance(t, Real) or not math.isfinite(float(t)) or not 0 < float(t) < 1:
            raise ParameterError(f"via_hand[{i}] has time {t!r}; expected a normalised time strictly between 0 "
                                 f"and 1")
        if torch.is_tensor(tol) and tol.numel() == 1:
            tol = float(tol)
        if isinstance(tol, bool) or not isinstance(tol, Real) or not math.isfinite(float(tol)) or not float(tol) > 0:
            raise ParameterError(f"via_hand[{i}] has tolerance {tol!r}; expected a finite distance > 0 (m)")
        x = _as_tensor(xyz, f"via_hand[{i}] position", dtype, device)
        if x.dim() == 1:
            x = x[None]
        if x.dim() != 2 or x.shape[-1] != 3 or x.shape[0] not in (1, B):
            raise ShapeError(f"via_hand[{i}] position has shape {tuple(x.shape)}; expected (3,) or ({B}, 3) "
                             f"hand positions (m) relative to the shoulder, base frame")
        if not bool(torch.isfinite(x).all()):
            raise NonFiniteError(f"via_hand[{i}] position contains NaN or inf; expected finite coordinates (m)")
        if float(x.abs().max()) > MAX_HAND_DISTANCE:
            raise ParameterError(f"via_hand[{i}] position has a coordinate of {float(x.abs().max()):g} m; expected a "
                                 f"hand position relative to the shoulder within {MAX_HAND_DISTANCE:g} m (metres, "
                                 f"not millimetres?)")
        times.append(float(t))
        targets.append(x.expand(B, 3))
        tols.append(float(tol))
    return (torch.tensor(times, dtype=dtype, device=device), torch.stack(targets, 1).contiguous(),
            torch.tensor(tols, dtype=dtype, device=device))


def parse_end_velocity(dq, name: str, B: int, J: int, dtype, device) -> Optional[torch.Tensor]:
    """An end velocity ``dq_start`` / ``dq_goal`` -> (B, J) (NaN: that joint's velocity is free), or None.
    dq: None (not constrained), a number (every joint), (J,) or (B, J): dq/dt with respect to normalised
    time (rad per unit normalised time; a velocity in rad/s times the movement's duration in s)."""
    if dq is None:
        return None
    if isinstance(dq, bool) or isinstance(dq, (str, bytes)):
        raise ParameterError(f"{name} is {dq!r}; expected None, a number or ({J},) / ({B}, {J}) velocities "
                             f"(rad per unit normalised time, NaN = free)")
    v = _as_tensor(dq, name, dtype, device)
    if v.dim() == 0:
        v = v.expand(J)
    if v.dim() == 1:
        v = v[None]
    if v.dim() != 2 or v.shape[-1] != J or v.shape[0] not in (1, B):
        raise ShapeError(f"{name} has shape {tuple(v.shape)}; expected a number, ({J},) or ({B}, {J}) joint "
                         f"velocities (rad per unit normalised time, NaN = free)")
    if bool(torch.isinf(v).any()):
        raise NonFiniteError(f"{name} contains inf; expected finite velocities (rad per unit normalised time, "
                             f"NaN = free)")
    return v.expand(B, J).contiguous()


def check_options(method, steps, lr, tol, init, generator, methods) -> None:
    """Raise :class:`~torchmove.errors.ParameterError` for an optimiser option outside its range."""
    if method not in methods:
        raise ParameterError(f"method is {method!r}; expected one of {methods}")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ParameterError(f"steps is {steps!r}; expected a positive integer")
    if isinstance(lr, bool) or not isinstance(lr, Real) or not (float(lr) > 0) or not math.isfinite(float(lr)):
        raise ParameterError(f"lr is {lr!r}; expected a finite number > 0")
    if isinstance(tol, bool) or not isinstance(tol, Real) or not (float(tol) >= 0) or not math.isfinite(float(tol)):
        raise ParameterError(f"tol is {tol!r}; expected a finite number >= 0 (a relative improvement, e.g. 1e-6)")
    if torch.is_tensor(init):
        require_finite(init, "init")
    if isinstance(init, str) and init not in ("interpolate", "mean", "random"):
        raise ParameterError(f"init is {init!r}; expected 'interpolate', 'mean', 'random' or a weight tensor")
    if generator is not None and not isinstance(generator, torch.Generator):
        raise ParameterError(f"generator is {type(generator).__name__}; expected a torch.Generator or None")


def _robot_key(robot) -> Any:
    try:
        d = robot.to_dict()
        return ("dict", json.dumps(d, sort_keys=True, default=lambda o: o.tolist() if torch.is_tensor(o) else str(o)))
    except Exception:  # noqa: BLE001 - no/odd to_dict: identity only
        return ("id", id(robot))


def _as_robot(robot: Any, name: str):
    """A Robot, or a bundled robot's name loaded; anything else is refused naming ``name``."""
    if isinstance(robot, str):
        from .. import robots
        return robots.load(robot)
    if not all(hasattr(robot, a) for a in ("joint_names", "joint_limits", "task_features")):
        raise ParameterError(f"{name} is {type(robot).__name__}; expected a torchmove.Robot (Robot.from_urdf(...) or "
                             f"tm.robots.load(name)) or a bundled robot's name such as 'humanoid2'")
    return robot


def _as_tensor(x: Any, name: str, dtype, device) -> torch.Tensor:
    kind = str(getattr(x, "dtype", ""))
    if kind.endswith("bool") or "complex" in kind:
        raise ParameterError(f"{name} has dtype {x.dtype}; expected real numbers (rad)")
    if torch.is_tensor(x):
        if x.device != torch.device(device) and not (x.device.type == torch.device(device).type
                                                     and torch.device(device).index is None):
            raise IncompatibleError(f"{name} is on {x.device} but the primitive is on {device}; "
                                    f"move it with {name}.to({str(device)!r})")
        t = x.detach().to(dtype=dtype)
    else:
        try:
            t = torch.as_tensor(x, dtype=dtype, device=device)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ShapeError(f"{name} could not be converted to a tensor ({exc}); expected (B, J) or (J,) "
                             f"joint values in radians") from exc
    return t.to(device)


def _check_compatible(primitive, robot, i: Optional[int] = None) -> None:
    what = "robot" if i is None else f"robot[{i}]"
    names = list(getattr(robot, "joint_names", []))
    if names != list(primitive.joint_names):
        raise IncompatibleError(f"{what} {getattr(robot, 'name', '?')!r} has joints {names}; the primitive was "
                                f"learned for {list(primitive.joint_names)} (same names in the same order "
                                f"expected; for another arm, carry the primitive over first: "
                                f"primitive.retarget(robot))")
    reach = getattr(robot, "reach", None)
    if reach is not None and not (math.isfinite(float(reach)) and float(reach) > 0):
        raise NonFiniteError(f"{what} {getattr(robot, 'name', '?')!r} has reach {float(reach)!r}; expected a finite "
                             f"length > 0 (m) — check the URDF's joint origins")
    pd, pdev = primitive.dtype, torch.device(primitive.device)
    rd, rdev = robot.dtype, torch.device(robot.device)
    if rd != pd or rdev != pdev:
        raise IncompatibleError(f"{what} is {rd} on {rdev} but the primitive is {pd} on {pdev}; move one of "
                                f"them, e.g. robot = robot.to(dtype={pd}, device='{pdev}') or "
                                f"primitive = primitive.to(dtype={rd}, device='{rdev}')")
