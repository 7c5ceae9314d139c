"""The result of a generation call, and the per-request checks that fill it."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import torch

from .problem import boundary_tol, feasibility_tol

__all__ = ["GenerationResult", "STATUSES", "assess", "explain", "merge_histories"]

#: Per-request outcomes of :func:`torchmove.generate` (``GenerationResult.status``).
STATUSES = {
    "ok": "boundary values, via-points and joint limits met inside the weight box",
    "box_widened": "as ok, but the weight box had to be widened (box_scale > 1) to meet the boundary values "
                   "or via-points",
    "limits_violated": "boundary values met, but the joint limits are violated by more than the tolerance "
                       "(1e-4 rad in float64) somewhere; the reason says whether any movement in the weight box "
                       "meets them (an exact LP per violated joint)",
    "start_outside_limits": "a start value lies outside its joint limits (the movement starts there anyway)",
    "goal_outside_limits": "a goal value lies outside its joint limits (the movement ends there anyway)",
    "via_unreachable": "a via-point cannot be met by any weights (that joint was left free at that time), or "
                       "the hand ends farther than tol from a task-space via-point (via_hand)",
    "velocity_unreachable": "an end velocity (dq_start / dq_goal) cannot be met by any weights (that joint's "
                            "velocity was left free)",
    "goal_unreachable": "strict_box=True and the goal cannot be reached inside the weight box",
    "not_finite": "the movement or its log-likelihood is not finite",
}


@dataclass
class GenerationResult:
    """Result of :func:`generate` (B requests, M instants, J joints, p components).

    Attributes:
        q: (B, M, J) joint trajectories at the primitive's M instants (rad).
        weights: (B, J, p + 1) basis weights (p component weights, constant offset last).
        log_likelihood: (B,) HMM log-likelihood of the hand trajectory on the request's robot.
        boundary_error: (B,) max |q(0) − q_start|, |q(1) − q_goal| (rad).
        limit_violation: (B,) max over instants and joints of the joint-limit violation (rad; 0 inside).
        feasible: (B,) bool: boundary values inside the limits, box ∩ equalities non-empty, boundary
            error and limit violation within tolerance (1e-9 / 1e-4 rad in float64).
        converged: (B,) bool: feasible, and the optimiser met its convergence test (its stopping
            rule ended the request before the step cap).
        steps: number of optimiser iterations run (the most any request needed).
        history: per-iteration mean log-likelihood over the batch (frozen requests keep their last value)
            — or the mean objective for the baseline criteria.
        request_steps: (B,) iterations each request ran before it was frozen.
        objective: (B,) final objective value (−log_likelihood / M for :func:`generate`).
        via_error: (B,) max |q(t_v) − q_v| over the joint-space via-points (rad; 0 without via-points).
        velocity_error: (B,) max |dq/dt(0) − dq_start|, |dq/dt(1) − dq_goal| (rad per unit normalised time;
            0 without end velocities).
        via_hand_error: (B,) max over the task-space via-points of the distance ‖fk(q(t)) − xyz‖ (m; 0
            without them). A request whose distance exceeds a via-point's tol is infeasible.
        status: list of B strings from :data:`STATUSES` (the first that applies, in that order of
            severity: "not_finite", "start_outside_limits", "goal_outside_limits", "via_unreachable",
            "velocity_unreachable", "goal_unreachable", "limits_violated", "box_widened", "ok").
        reason: list of B sentences naming the joint, the value and the limit ("" for "ok").
        box_scale: (B,) factor by which each request's weight box was widened (1.0 = not widened).
    """

    q: torch.Tensor
    weights: torch.Tensor
    log_likelihood: torch.Tensor
    boundary_error: torch.Tensor
    limit_violation: torch.Tensor
    feasible: torch.Tensor
    converged: torch.Tensor
    steps: int
    history: list = field(default_factory=list)
    request_steps: Optional[torch.Tensor] = None
    objective: Optional[torch.Tensor] = None
    via_error: Optional[torch.Tensor] = None
    status: Optional[list] = None
    reason: Optional[list] = None
    box_scale: Optional[torch.Tensor] = None
    via_hand_error: Optional[torch.Tensor] = None
    velocity_error: Optional[torch.Tensor] = None

    def __len__(self) -> int:
        return int(self.q.shape[0])

    def to_numpy(self) -> dict:
        """A dict of numpy arrays (tensors) and plain Python values (steps, history)."""
        out = {}
        for k, v in self.__dict__.items():
            out[k] = v.detach().cpu().numpy() if torch.is_tensor(v) else v
        return out


def assess(log_likelihood, q: torch.Tensor, q_start: torch.Tensor, q_goal: torch.Tensor, low: torch.Tensor,
           high: torch.Tensor, empty: Optional[torch.Tensor] = None, q_via: Optional[torch.Tensor] = None,
           via_q: Optional[torch.Tensor] = None) -> dict:
    """Per-request checks of trajectories q (B, M, J) against the requests (start / goal (B, J), limits
    low / high (B, J)): ``log_likelihood`` (B,) (NaN -> -inf), ``boundary_error``, ``limit_violation`` (rad)
    and ``feasible`` (boundary values inside the limits, constraint set not ``empty``, boundary error and
    violation within tolerance, finite log-likelihood) — and, with via-points (trajectories at their times
    q_via and their values via_q (B, V, J), NaN = free), ``via_error`` (within the boundary tolerance)."""
    dtype = q.dtype
    berr = torch.maximum((q[:, 0] - q_start).abs().amax(-1), (q[:, -1] - q_goal).abs().amax(-1))
    viol = torch.maximum((q - high[:, None]).clamp(min=0), (low[:, None] - q).clamp(min=0)).amax((-2, -1))
    inside = ((q_start >= low) & (q_start <= high) & (q_goal >= low) & (q_goal <= high)).all(-1)
    feas = inside & (berr <= boundary_tol(dtype)) & (viol <= feasibility_tol(dtype)) & torch.isfinite(log_likelihood)
    if empty is not None:
        feas = feas & ~empty
    out = dict(log_likelihood=torch.nan_to_num(log_likelihood, nan=-math.inf), boundary_error=berr,
               limit_violation=viol, feasible=feas)
    if q_via is not None:
        verr = torch.nan_to_num((q_via - via_q).abs(), nan=0.0).flatten(1).amax(-1)
        out["via_error"] = verr
        out["feasible"] = feas & (verr <= boundary_tol(dtype))
    return out


def merge_histories(histories: list, n_steps: int) -> list:
    """One history from per-group histories [(group size, history)]: the size-weighted mean per step (a
    finished group keeps its last value)."""
    if len(histories) == 1:
        return histories[0][1]
    hist = []
    total = sum(n for n, _ in histories)
    for s in range(n_steps):
        hist.append(sum(n * (h[min(s, len(h) - 1)] if h else 0.0) for n, h in histories) / total)
    return hist


def explain(joint_names, q, q_start, q_goal, low, high, checks: dict, box_scale: torch.Tensor,
            via_t: Optional[torch.Tensor] = None, via_q: Optional[torch.Tensor] = None,
            q_via: Optional[torch.Tensor] = None, hand_t: Optional[torch.Tensor] = None,
            hand_dist: Optional[torch.Tensor] = None, hand_tol: Optional[torch.Tensor] = None,
            velocities: Optional[tuple] = None) -> tuple:
    """Per-request (status, reason) lists for B requests (see :data:`STATUSES`), from the trajectories q
    (B, M, J), the requests (B, J), the checks of :func:`assess` and the box factors (B,); for task-space
    via-points their times hand_t (V,), the distances hand_dist (B, V) and tolerances hand_tol (V,) (m);
    for end velocities (requested (B, 2, J), NaN = free; reached (B, 2, J)) at t = 0, 1."""
    dtype = q.dtype
    B = q.shape[0]
    finite = torch.isfinite(q).flatten(1).all(-1) & torch.isfinite(checks["log_likelihood"])
    s_out = (q_start < low) | (q_start > high)
    g_out = (q_goal < low) | (q_goal > high)
    btol = boundary_tol(dtype)
    via_bad = checks.get("via_error", torch.zeros(B, dtype=dtype, device=q.device)) > btol
    goal_bad = checks["boundary_error"] > btol
    lim_bad = checks["limit_violation"] > feasibility_tol(dtype)
    widened = box_scale > 1
    hand_bad = (torch.zeros(B, dtype=torch.bool, device=q.device) if hand_t is None
                else (hand_dist > hand_tol).any(-1))
    vel_bad = checks.get("velocity_error", torch.zeros(B, dtype=dtype, device=q.device)) > btol
    # the tests as Python lists, once (indexing B tensors per request cost ~20 ms at B = 1,000)
    ok_ = (finite & ~s_out.any(-1) & ~g_out.any(-1) & ~via_bad & ~hand_bad & ~vel_bad & ~goal_bad & ~lim_bad
           & ~widened).tolist()
    status, reason = ["ok"] * B, [""] * B
    for b in range(B):
        if ok_[b]:
            continue
        if not bool(finite[b]):
            st, why = "not_finite", "the movement or its log-likelihood is not finite"
        elif bool(s_out[b].any()) or bool(g_out[b].any()):
            which = "start" if bool(s_out[b].any()) else "goal"
            vals = q_start if which == "start" else q_goal
            j = int((s_out if which == "start" else g_out)[b].nonzero()[0])
            v, lo_, hi_ = float(vals[b, j]), float(low[b, j]), float(high[b, j])
            side = f"above its upper limit {hi_:.4g} rad" if v > hi_ else f"below its lower limit {lo_:.4g} rad"
            st, why = f"{which}_outside_limits", f"{which} value of joint {joint_names[j]!r} is {v:.4g} rad, {side}"
        elif bool(via_bad[b]) and via_t is not None:
            err = torch.nan_to_num((q_via[b] - via_q[b]).abs(), nan=0.0)       # (V, J)
            v_, j = divmod(int(err.argmax()), err.shape[-1])
            st = "via_unreachable"
            why = (f"via-point at t = {float(via_t[v_]):.4g}: joint {joint_names[j]!r} should be "
                   f"{float(via_q[b, v_, j]):.4g} rad but no weights reach it (it ends at "
                   f"{float(q_via[b, v_, j]):.4g} rad)")
        elif bool(hand_bad[b]):
            over = hand_dist[b] - hand_tol
            v_ = int(over.argmax())
            st = "via_unreachable"
            why = (f"task-space via-point via_hand[{v_}] at t = {float(hand_t[v_]):.4g}: the hand ends "
                   f"{float(hand_dist[b, v_]):.4g} m from its target, more than the tolerance "
                   f"{float(hand_tol[v_]):.4g} m")
        elif bool(vel_bad[b]) and velocities is not None:
            want, got = velocities
            err = torch.nan_to_num((got[b] - want[b]).abs(), nan=0.0)           # (2, J)
            end, j = divmod(int(err.argmax()), err.shape[-1])
            st = "velocity_unreachable"
            why = (f"{'start' if end == 0 else 'goal'} velocity of joint {joint_names[j]!r} should be "
                   f"{float(want[b, end, j]):.4g} rad per unit normalised time but no weights reach it (it is "
                   f"{float(got[b, end, j]):.4g})")
        elif bool(goal_bad[b]):
            e_ = (q[b, -1] - q_goal[b]).abs()
            j = int(e_.argmax())
            st = "goal_unreachable"
            why = (f"goal value {float(q_goal[b, j]):.4g} rad of joint {joint_names[j]!r} is not reachable inside "
                   f"the weight box (the movement ends at {float(q[b, -1, j]):.4g} rad); pass strict_box=False "
                   f"or a larger delta")
        elif bool(lim_bad[b]):
            over = torch.maximum(q[b] - high[b], low[b] - q[b])                # (M, J)
            t_, j = divmod(int(over.argmax()), over.shape[-1])
            v = float(q[b, t_, j])
            lim_txt = (f"upper limit {float(high[b, j]):.4g} rad" if v > float(high[b, j])
                       else f"lower limit {float(low[b, j]):.4g} rad")
            st = "limits_violated"
            why = (f"joint {joint_names[j]!r} reaches {v:.4g} rad at t = {t_ / (q.shape[1] - 1):.3g}, beyond its "
                   f"{lim_txt} by {float(over[t_, j]):.3g} rad")
        elif bool(widened[b]):
            st = "box_widened"
            why = (f"the weight box was widened {float(box_scale[b]):.4g}x to meet the boundary values"
                   f"{' and via-points' if via_t is not None else ''}"
                   f"{' and end velocities' if velocities is not None else ''} exactly")
        else:   # not reached: ok_ covers it
            st, why = "ok", ""
        status[b] = st
        reason[b] = why
    return status, reason
