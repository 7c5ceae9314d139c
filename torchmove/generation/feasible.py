"""Can any movement in the weight box meet the joint limits? An exact answer by linear programming.

Per request b and joint j the trajectory at the M instants is linear in that joint's normalised weights
u_j (p,) (:meth:`Problem.q`: ``q_tj = q_start_j + base_tj + D_tj · u_j``), and the joints are independent in
the constraints: the weight box (widened by ``box_scale``), the equality rows (goal, via-points) and the
offset slab only involve u_j. So the least joint-limit violation that any movement allowed by the
constraints reaches is, per (request, joint), the small linear program

    min t   s.t.  low_j − t <= q_tj(u_j) <= high_j + t  (all k),  E_j u_j = e_j,  s_lo <= g_j·u_j <= s_hi,
                  box_lo <= u_j <= box_hi,  t >= t_min

(scipy's HiGHS; p + 1 variables and 2M + 2 inequality rows). With ``t_min = 0`` its value is the least
violation (0: some movement meets the joint's limits); with ``t_min = −inf`` the minimiser is the point
farthest inside the limits (the most negative t; used as a limit-feasible starting point). The request's
least violation is the maximum over its joints (they are independent).

The programmes of all the (request, joint) pairs asked for are solved as one block-diagonal programme
(one HiGHS call; each pair on its own where that one has no optimum). They are only run for the requests
that end with their limits violated (to tell "no movement in the box meets them" from a miss of the
optimiser) and by the tests / benchmarks as an oracle.
"""
from __future__ import annotations

import math
from typing import Optional

import torch

__all__ = ["least_violation", "interior_point", "reachable_range", "explain_limits"]


def _joint_lp_parts(problem, b: int, j: int, t_min: float):
    """The LP of the module doc for request b and joint j as (c, A_ub, b_ub, A_eq, b_eq, bounds) numpy
    arrays (A_ub / A_eq with p + 1 columns, possibly no rows; bounds a list of p + 1 (low, high) pairs)."""
    import numpy as np

    f64 = lambda x: x.detach().to(torch.float64).cpu().numpy()  # noqa: E731
    D = f64(problem.D[:, j])                                             # (M, p)
    M, p = D.shape
    shift = f64(problem.q_start[b, j] + problem.base[:, j])              # (M,) q at u = 0
    lo_b, hi_b = problem.box(torch.tensor([b], device=problem.D.device))
    lo_b = f64(lo_b[0, j] if lo_b.dim() == 3 else lo_b[j])
    hi_b = f64(hi_b[0, j] if hi_b.dim() == 3 else hi_b[j])
    low, high = float(problem.low[b, j]), float(problem.high[b, j])
    rows, rhs = [np.zeros((0, p + 1))], [np.zeros(0)]
    if math.isfinite(high):
        rows.append(np.hstack([D, -np.ones((M, 1))]))
        rhs.append(high - shift)
    if math.isfinite(low):
        rows.append(np.hstack([-D, -np.ones((M, 1))]))
        rhs.append(shift - low)
    g = f64(problem.g_u[j])
    s_lo, s_hi = float(problem.s_lo[b, j]), float(problem.s_hi[b, j])
    if math.isfinite(s_hi):
        rows.append(np.append(g, 0.0)[None])
        rhs.append(np.array([s_hi]))
    if math.isfinite(s_lo):
        rows.append(np.append(-g, 0.0)[None])
        rhs.append(np.array([-s_lo]))
    E, e = problem.rows(torch.tensor([b], device=problem.D.device))
    E, e = f64(E[0, j]), f64(e[0, j])
    keep = np.abs(E).sum(-1) > 0
    A_eq = np.hstack([E[keep], np.zeros((int(keep.sum()), 1))])
    b_eq = e[keep]
    c = np.zeros(p + 1)
    c[-1] = 1.0
    # a joint without finite limits: t has no rows, so bound it (its value is then t_min or 0)
    t_lo = None if not math.isfinite(t_min) else float(t_min)
    if len(rows) == 1:   # only the empty (0, p + 1) block
        t_lo = 0.0 if t_lo is None else t_lo
    bounds = [(float(lo_b[i]), float(hi_b[i])) for i in range(p)] + [(t_lo, None)]
    return c, np.vstack(rows), np.concatenate(rhs), A_eq, b_eq, bounds


def _solve_lp(c, A_ub, b_ub, A_eq, b_eq, bounds):
    from scipy.optimize import linprog

    return linprog(c, A_ub=A_ub if A_ub.shape[0] else None, b_ub=b_ub if A_ub.shape[0] else None,
                   A_eq=A_eq if A_eq.shape[0] else None, b_eq=b_eq if A_eq.shape[0] else None, bounds=bounds,
                   method="highs")


def _lp_result(res, p: int):
    if res.status == 3:   # unbounded below (t_min = -inf and a joint without finite limits on one side)
        return -math.inf, None
    if res.status != 0:
        return math.inf, None
    return float(res.x[-1]), res.x[:p]


def _joint_lp(problem, b: int, j: int, t_min: float):
    """(t, u_j (p,) or None) of the LP of the module doc for request b and joint j (t = inf: the box ∩ rows ∩
    slab is empty)."""
    return _lp_result(_solve_lp(*_joint_lp_parts(problem, b, j, t_min)), problem.D.shape[-1])


def _joint_lps(problem, pairs: list, t_min: float) -> list:
    """:func:`_joint_lp` for every (b, j) of ``pairs``, as ONE linear programme: the pairs share no variable,
    so the block-diagonal programme with the sum of their t as its objective has each pair's own minimiser
    (one HiGHS call instead of one per pair: ~3 ms of scipy overhead each). Where that programme has no
    optimum (some pair's set is empty, or t is unbounded below) every pair is solved on its own."""
    if len(pairs) <= 1:
        return [_joint_lp(problem, b, j, t_min) for b, j in pairs]
    import numpy as np
    from scipy import sparse

    p = problem.D.shape[-1]
    parts = [_joint_lp_parts(problem, b, j, t_min) for b, j in pairs]
    c = np.concatenate([pt[0] for pt in parts])
    A_ub = sparse.block_diag([sparse.csr_matrix(pt[1]) for pt in parts], format="csr")
    A_eq = sparse.block_diag([sparse.csr_matrix(pt[3]) for pt in parts], format="csr")
    res = _solve_lp(c, A_ub, np.concatenate([pt[2] for pt in parts]), A_eq,
                    np.concatenate([pt[4] for pt in parts]), [bd for pt in parts for bd in pt[5]])
    if res.status != 0:
        return [_lp_result(_solve_lp(*pt), p) for pt in parts]
    x = res.x.reshape(len(pairs), p + 1)
    return [(float(xi[-1]), xi[:p]) for xi in x]


def least_violation(problem, rows: Optional[torch.Tensor] = None) -> torch.Tensor:
    """(A, J): per request of ``rows`` (A,) (None: all B) and joint, the least joint-limit violation (rad,
    against the problem's limits, which contain the boundary values) that any weights in the (widened)
    box, on the equality rows and in the offset slab reach; inf where that set is empty. The request's
    least violation is the maximum over J (the joints are independent)."""
    B, J = problem.r.shape
    rows = torch.arange(B, device=problem.r.device) if rows is None else rows
    out = torch.zeros(rows.numel(), J, dtype=problem.r.dtype, device=problem.r.device)
    pairs = [(b, j) for b in rows.tolist() for j in range(J)]
    for k, (t, _) in enumerate(_joint_lps(problem, pairs, 0.0)):
        out[k // J, k % J] = t
    return out


def explain_limits(problem, joint_names, q: torch.Tensor, status: list, reason: list, tol: float) -> list:
    """The reasons of the "limits_violated" requests, completed by the LP of the module doc: either no
    movement in the (widened) weight box meets the limits (the least violation any weights reach is more
    than ``tol``), or one does and the optimiser missed it. Only the joints whose limits the result q
    (B, M, J) violates by more than ``tol`` are checked (for the other joints q itself meets them: the
    joints are independent in the constraints). Returns the new list of B reasons."""
    out = list(reason)
    bad = [b for b, st in enumerate(status) if st == "limits_violated"]
    if not bad:
        return out
    over = torch.maximum(q - problem.high[:, None], problem.low[:, None] - q).amax(1)      # (B, J)
    pairs = [(b, j) for b in bad for j in (over[b] > tol).nonzero().flatten().tolist()]
    least = dict(zip(pairs, (t for t, _ in _joint_lps(problem, pairs, 0.0))))
    for b in bad:
        lv = {j: v for (b_, j), v in least.items() if b_ == b}
        if not lv:
            continue
        j, v = max(lv.items(), key=lambda kv: kv[1])
        box = ("the weight box" if problem.box_scale is None or float(problem.box_scale[b]) <= 1 else
               f"the weight box (widened {float(problem.box_scale[b]):.4g}x for the boundary values)")
        if v > tol:
            out[b] = (f"{reason[b]}; no movement in {box} meets the limits of joint {joint_names[j]!r}: the least "
                      f"violation any weights reach is {v:.3g} rad")
        else:
            out[b] = (f"{reason[b]}; a movement in {box} meets the limits (least violation {max(v, 0.0):.3g} rad) "
                      f"but the optimiser did not find it")
    return out


def interior_point(problem, rows: torch.Tensor) -> tuple:
    """For the requests ``rows`` (A,): the normalised weights u (A, J, p) that keep every joint's trajectory
    farthest inside its limits (the LP of the module doc with t free, per joint) and that margin t (A, J)
    (rad; <= 0: the joint meets its limits, -inf: a joint without finite limits keeps u = 0 projected
    onto its rows)."""
    J, p = problem.scale.shape
    dtype, device = problem.r.dtype, problem.r.device
    u = torch.zeros(rows.numel(), J, p, dtype=dtype, device=device)
    t = torch.zeros(rows.numel(), J, dtype=dtype, device=device)
    pairs = [(b, j) for b in rows.tolist() for j in range(J)]
    for k, (tj, uj) in enumerate(_joint_lps(problem, pairs, -math.inf)):
        t[k // J, k % J] = tj
        if uj is not None:
            u[k // J, k % J] = torch.as_tensor(uj, dtype=dtype, device=device)
    return u, t


def reachable_range(problem, basis, t: float, rows: Optional[torch.Tensor] = None) -> torch.Tensor:
    """(A, J, 2): per request of ``rows`` (None: all) and joint, the least and the greatest value (rad) that
    the joint can take at the normalised time t (0 < t < 1) with weights in the (widened) box, on the
    equality rows and in the offset slab (joint limits not imposed): the via-point values such a request
    can meet without widening its box. NaN where that set is empty."""
    import numpy as np
    from scipy.optimize import linprog

    B, J = problem.r.shape
    rows = torch.arange(B, device=problem.r.device) if rows is None else rows
    dtype = problem.r.dtype
    mean_v, comp_v = basis.evaluate(torch.tensor([float(t)], dtype=dtype, device=problem.r.device))
    f64 = lambda x: x.detach().to(torch.float64).cpu().numpy()  # noqa: E731
    row_v = f64((comp_v[0].to(dtype) - problem.comp0) * problem.scale)           # (J, p)
    shift_v = f64(mean_v[0].to(dtype) - problem.mean0)                            # (J,)
    out = torch.full((rows.numel(), J, 2), math.nan, dtype=dtype, device=problem.r.device)
    for i, b in enumerate(rows.tolist()):
        idx = torch.tensor([b], device=problem.r.device)
        lo_b, hi_b = problem.box(idx)
        E, e = problem.rows(idx)
        for j in range(J):
            lo_j = f64(lo_b[0, j] if lo_b.dim() == 3 else lo_b[j])
            hi_j = f64(hi_b[0, j] if hi_b.dim() == 3 else hi_b[j])
            Ej, ej = f64(E[0, j]), f64(e[0, j])
            keep = np.abs(Ej).sum(-1) > 0
            g = f64(problem.g_u[j])
            A_ub, b_ub = [], []
            if math.isfinite(float(problem.s_hi[b, j])):
                A_ub.append(g)
                b_ub.append(float(problem.s_hi[b, j]))
            if math.isfinite(float(problem.s_lo[b, j])):
                A_ub.append(-g)
                b_ub.append(-float(problem.s_lo[b, j]))
            bounds = list(zip(lo_j.tolist(), hi_j.tolist()))
            base = float(problem.q_start[b, j]) + float(shift_v[j])
            for side, sign in ((0, 1.0), (1, -1.0)):
                res = linprog(sign * row_v[j], A_ub=np.array(A_ub) if A_ub else None,
                              b_ub=np.array(b_ub) if b_ub else None, A_eq=Ej[keep] if keep.any() else None,
                              b_eq=ej[keep] if keep.any() else None, bounds=bounds, method="highs")
                if res.status == 0:
                    out[i, j, side] = base + float(row_v[j] @ res.x)
    return out
