"""Batched projected quasi-Newton optimiser for generation (the default ``method="quasi-newton"``).

One small problem per request: the variables are the box-normalised weights u (J, p) (n = J p = 16 for
the bundled primitives); box ∩ goal hyperplanes ∩ offset slabs is handled exactly (active set +
Euclidean projection, :mod:`torchmove.projection`), the joint limits (linear in u) by the same
augmented-Lagrangian (PHR) term as the Adam path, whose Hessian is exact and added to the model.

Iteration (per request, batched over the requests still running; ONE objective + gradient evaluation per
iteration and request, trial points of all requests evaluated in one call):

1. Binding set (ε-active, Bertsekas): masked slots, and weights within ε = min(1e-3, last reduced-gradient
   norm) of a bound whose Lagrangian gradient ``g + λ a`` (λ the goal-hyperplane multiplier estimated on
   the free weights) points out of the box; an offset slab at its bound binds when the reduced descent
   direction leaves it.
2. Direction: the Newton step of the model ``gᵀd + ½ dᵀHd`` with the binding weights fixed and the goal
   hyperplane (and binding slab) of every joint held, by one Cholesky of H on the free weights and a
   (2J × 2J) Schur complement for the equality multipliers (:func:`_kkt_step`); a weight at a bound that
   this step pushes out of the box, or a slab that it leaves, then binds too and the step is recomputed
   for those requests (projected-Newton rule, twice at most). ``H = B + H_pen``: B a dense n × n
   (Powell-damped) BFGS approximation of the Hessian of −log P / M, started from the Gauss-Newton /
   Fisher-scoring matrix of the HMM objective at the primitive's mean movement, shared by all requests
   (:func:`gauss_newton_curvature`: with the HMM posteriors fixed the objective is a posterior-weighted
   Gaussian least-squares in the task features, so ``H ≈ Σ_t J_tᵀ (Σ_k γ_tk Σ_k⁻¹) J_t / M``), or from a
   multiple of the identity for other objectives; H_pen the exact Hessian of the penalty. The step is
   capped by a per-request radius in the max norm (``MAX_STEP`` at first; set to the length of a step
   accepted after backtracking, grown ``RADIUS_GROWTH``-fold up to ``RADIUS_MAX`` after a full step the
   radius had cut).
3. Trial ``u(α) = Proj(u + α d)``, α = 1 first (projected only where the point leaves the box or a slab
   or drifts off a hyperplane by more than rounding); Armijo test on the projection arc
   ``f(u(α)) <= f(u) + 1e-4 gᵀ(u(α) − u)``; a rejected trial is retried at the next evaluation with a
   safeguarded quadratic-interpolation step (in [0.1, 0.5] α). If a projected step is not a descent
   direction, the projected steepest-descent arc is used instead (always descent).
4. Inner convergence: an accepted step below ``XTOL`` (max norm), a reduced gradient below ``GTOL``,
   ``SLOW_STEPS`` consecutive accepted steps with relative decrease below ``SLOW_FACTOR·tol``, less than
   ``WINDOW_FACTOR·tol`` relative decrease over ``WINDOW`` evaluations, or a line search at the rounding
   floor. Then, if the joint limits are violated by more than half the feasibility tolerance (also after
   ``INNER_MAX`` evaluations without inner convergence), the PHR multipliers are updated (and the penalty
   weight grown 10x when the violation did not shrink 4x) and the iteration goes on, unless the violation
   is within the tolerance and the last update no longer reduced it (``AL_STALL``); otherwise the request
   is finished and dropped from the computation. The best iterate (feasible first, then the objective) is
   returned.

The paper's objective is evaluated by :class:`torchmove._batch_last.BatchLastObjective` (joint values in
the layout (J, M, A) straight into the kinematics kernel, features in the HMM's layout, hand-written
backward); other objectives through autograd, differentiated w.r.t. q and mapped to u (q is linear in u).

Everything (step, line search, model, multipliers, convergence) is per request; contractions are
per-row or per-matrix products, so a request's iterates do not depend on the other requests in
the batch (no batch-global quantities: the only batch-level decisions skip work whose result is exactly
zero, such as the penalty while no limit is violated).
"""
from __future__ import annotations

import math
from typing import Callable, NamedTuple, Optional

import torch

from .kinematics import fd_velocity_into

ARMIJO = 1e-4
XTOL = 1e-9          # accepted step (max norm, normalised weights) below which a request has converged
GTOL = 1e-10         # reduced-gradient max norm below which a request has converged
ALPHA_MIN = 1e-6     # line-search step below which the iteration stops (rounding floor reached)
FLOOR = 1e-14        # predicted decrease (relative) below which a rejected trial ends the iteration
ACTIVE_EPS = 1e-10   # distance to a bound (normalised weights) always counted as "at the bound"
ACTIVE_EPS_MAX = 1e-3  # ε-active set (Bertsekas): within min(this, last reduced-gradient norm) of a bound
SLOW_FACTOR = 1e-5   # x tol: relative decrease of an accepted step counted as "slow"
WINDOW = 10          # evaluations per window of the stall test
WINDOW_FACTOR = 1.0  # x tol: relative decrease a window must achieve
INNER_MAX = 25       # evaluations after which an infeasible request updates its multipliers anyway
SLOW_STEPS = 1       # this many consecutive slow accepted steps end the inner iteration
MAX_STEP = 0.5       # max-norm cap of a step (normalised weights): a trust region against long jumps
RADIUS_MAX = 1.0     # largest step radius (max norm) after successful steps
RADIUS_MIN = 1e-3    # smallest radius a shortened step sets
RADIUS_GROWTH = 4.0  # radius growth after a full step that the radius cut
FIRST_STEP = 0.5     # max-norm length of the first step without a curvature model (box is [-1, 1])
PENALTY_INIT = 1e4          # augmented-Lagrangian weight at the start (objective per rad^2 per instant)
PENALTY_GROWTH = 10.0
PENALTY_MAX = 1e10
AL_STALL = 0.9     # a multiplier update that leaves > this fraction of the violation has stalled


def _mv(A: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """(A, n, n) @ (A, n) -> (A, n) (per-matrix products: a row's result does not depend on the others)."""
    return torch.matmul(A, x[..., None])[..., 0]


def _dot(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return (x * y).sum(-1)


class _ActiveSet(NamedTuple):
    free: torch.Tensor      # (A, J, p) bool: weights the step may change
    bind_s: torch.Tensor    # (A, J) bool: offset slab held at its bound
    pg: torch.Tensor        # (A, J, p) reduced gradient (projected on the feasible directions)
    at_lo: torch.Tensor     # (A, J, p) bool
    at_hi: torch.Tensor     # (A, J, p) bool
    s_lo: torch.Tensor      # (A, J) slab bounds and value at u
    s_hi: torch.Tensor
    su: torch.Tensor
    sc: torch.Tensor        # (A, J) slab activity tolerance


def _reduce(x, fr, a, gs, bind_s):
    """Per joint: x (A, J, p) projected on {v : v_i = 0 off ``fr``, a·v = 0, and g_s·v = 0 where ``bind_s``}
    (Gram-Schmidt on the two constraint normals restricted to the free weights)."""
    tiny = torch.finfo(x.dtype).tiny
    frd = fr.to(x.dtype)
    v = a * frd
    vv = (v * v).sum(-1, keepdim=True)
    vinv = torch.where(vv > tiny, 1.0 / torch.where(vv > tiny, vv, torch.ones_like(vv)), torch.zeros_like(vv))
    xf = x * frd
    x1 = xf - (xf * v).sum(-1, keepdim=True) * vinv * v
    w = gs * frd
    w = w - (w * v).sum(-1, keepdim=True) * vinv * v
    ww = (w * w).sum(-1, keepdim=True)
    winv = torch.where((ww > tiny) & bind_s[..., None], 1.0 / torch.where(ww > tiny, ww, torch.ones_like(ww)),
                       torch.zeros_like(ww))
    return x1 - (x1 * w).sum(-1, keepdim=True) * winv * w, v, w * (winv > 0).to(x.dtype)


def _active_set(problem, u, g, idx, eps):
    """Binding set at u (A, J, p) for the gradient g (A, J, p): masked slots and weights at a bound whose
    Lagrangian gradient ``g + λ a`` (λ the goal-hyperplane multiplier on the free weights) points out of
    the box; an offset slab at its bound binds when the reduced descent direction leaves it."""
    lo, hi = problem.lo_u, problem.hi_u
    a = problem.a_u
    tiny = torch.finfo(u.dtype).tiny
    slot = hi > lo
    e = eps[:, None, None]
    at_lo = (u <= lo + e) & slot
    at_hi = (u >= hi - e) & slot
    free0 = slot & ~at_lo & ~at_hi
    af = torch.where(free0, a, torch.zeros_like(u))
    n2 = (af * af).sum(-1)
    lam = torch.where(n2 > tiny, -(af * g).sum(-1) / torch.where(n2 > tiny, n2, torch.ones_like(n2)),
                      torch.zeros_like(n2))
    gl = g + lam[..., None] * a                       # Lagrangian gradient (hyperplane multiplier)
    free = free0 | (at_lo & (gl < 0)) | (at_hi & (gl > 0))
    gs = problem.g_u
    s_lo, s_hi = problem.s_lo[idx], problem.s_hi[idx]
    su = (gs * u).sum(-1)
    sc = 64 * torch.finfo(u.dtype).eps * (gs.abs().sum(-1) + torch.nan_to_num(s_hi.abs(), posinf=0.0) + 1.0) + 1e-12
    none = torch.zeros_like(su, dtype=torch.bool)
    pg0, _, _ = _reduce(g, free, a, gs, none)
    ds = -(gs * pg0).sum(-1)                          # slab change along the reduced descent direction
    bind_s = ((su >= s_hi - sc) & (ds > 0)) | ((su <= s_lo + sc) & (ds < 0))
    pg = torch.where(bind_s[..., None], _reduce(g, free, a, gs, bind_s)[0], pg0) if bool(bind_s.any()) else pg0
    return _ActiveSet(free, bind_s, pg, at_lo, at_hi, s_lo, s_hi, su, sc)


def _kkt_step(H, g, free, bind_s, a, gs):
    """Newton step d (A, n) minimising gᵀd + ½ dᵀHd with d = 0 off ``free`` (A, J, p), a_j·d_j = 0 for every
    joint and g_s,j·d_j = 0 where ``bind_s`` (A, J): one Cholesky of H restricted to the free weights and
    a (2J × 2J) Schur complement for the equality multipliers. Falls back to the reduced gradient step
    where H restricted is not positive definite."""
    A, J, p = free.shape
    n = J * p
    dt = g.dtype
    pg, v, w = _reduce(g.reshape(A, J, p), free, a, gs, bind_s)
    f = free.reshape(A, n)
    eye = torch.eye(n, dtype=dt, device=g.device)
    Hr = torch.where(f[:, :, None] & f[:, None, :], H, eye)   # identity rows / columns for fixed weights
    L, info = torch.linalg.cholesky_ex(Hr)
    bad = info != 0
    if bool(bad.any()):
        L = torch.where(bad[:, None, None], eye.expand(A, n, n), L)
    # right-hand sides (A, n, 1 + 2J): the gradient on the free weights, then joint j's hyperplane (and
    # slab) normal on its block as columns 1 + j (and 1 + J + j)
    jj = torch.arange(J, device=g.device)
    R = torch.zeros(A, J, p, 1 + 2 * J, dtype=dt, device=g.device)
    R[..., 0] = torch.where(free, g.reshape(A, J, p), 0.0)
    R[:, jj, :, 1 + jj] = v.transpose(0, 1)
    R[:, jj, :, 1 + J + jj] = w.transpose(0, 1)
    R = R.view(A, n, 1 + 2 * J)
    C = R[..., 1:]
    X = torch.cholesky_solve(R, L)
    Xg, XC = X[..., :1], X[..., 1:]
    S = C.transpose(1, 2) @ XC                         # (A, 2J, 2J)
    unused = torch.cat([(v * v).sum(-1) == 0, (w * w).sum(-1) == 0], -1)
    S.diagonal(dim1=-2, dim2=-1).add_(unused.to(dt))
    LS, info_s = torch.linalg.cholesky_ex(S)
    bad = bad | (info_s != 0)
    mu = -torch.cholesky_solve(C.transpose(1, 2) @ Xg, LS)
    d = -(Xg + XC @ mu)[..., 0]
    ok = ~bad & torch.isfinite(d).all(-1)
    return torch.where(ok[:, None], d, -pg.reshape(A, n))


def _newton_step(problem, u, g, H, act, idx):
    """Projected-Newton step (A, n) at u (A, J, p): the KKT step on the active set ``act``; a weight at a
    bound that the (non-diagonal) step pushes out of the box, or a slab at its bound that it leaves, then
    binds too and the step is recomputed (twice at most)."""
    A, J, p = u.shape
    a, gs = problem.a_u, problem.g_u
    free, bind_s = act.free, act.bind_s
    d = _kkt_step(H, g, free, bind_s, a, gs)
    for _ in range(2):
        dj = d.reshape(A, J, p)
        out = free & ((act.at_lo & (dj < 0)) | (act.at_hi & (dj > 0)))
        ds = (gs * dj).sum(-1)
        s_out = ~bind_s & (((act.su >= act.s_hi - act.sc) & (ds > 0)) | ((act.su <= act.s_lo + act.sc) & (ds < 0)))
        rows = out.flatten(1).any(-1) | s_out.any(-1)
        if not bool(rows.any()):
            break
        free = free & ~out
        bind_s = bind_s | s_out
        r = rows.nonzero().flatten()
        d = d.clone()
        d[r] = _kkt_step(H[r], g[r], free[r], bind_s[r], a, gs)
    return d


def _project_trial(problem, y, idx):
    """:meth:`Problem.project` of trial points y (A, J, p), computed only for the rows that leave the box or
    a slab or drift off a goal hyperplane by more than rounding (the others are feasible as they are:
    steps keep the hyperplanes to rounding)."""
    lo, hi = problem.lo_u, problem.hi_u
    a, gs = problem.a_u, problem.g_u
    tol = 8 * torch.finfo(y.dtype).eps
    r = problem.r[idx]
    ay = (a * y).sum(-1)
    gy = (gs * y).sum(-1)
    ok = (((y >= lo) & (y <= hi)).all(-1) & (gy >= problem.s_lo[idx]) & (gy <= problem.s_hi[idx])
          & ((ay - r).abs() <= tol * ((a * y).abs().sum(-1) + r.abs() + 1.0)))
    rows = (~ok.all(-1)).nonzero().flatten()
    if rows.numel() == 0:
        return y
    out = y.clone()
    out[rows] = problem.project(y[rows], idx[rows]).x
    return out


def _fallback_step(problem, u, g, d, rad, idx):
    """Trial for rows whose projected step ``Proj(u + d)`` is not a descent direction (the projection bent
    it across bounds that d runs into): the step d itself up to the first bound or slab it reaches (a
    descent step wherever gᵀd < 0, and the bound it stops at binds at the next iteration); rows where d
    is not a descent direction at all take projected steepest descent of max-norm length ``rad``.
    u (R, J, p), g and d (R, n), rad (R,). Returns (direction (R, n), trial (R, J, p), gᵀ(trial − u) (R,))."""
    R, J, p = u.shape
    n = J * p
    dj = d.reshape(R, J, p)
    tiny = torch.finfo(u.dtype).tiny
    inf = torch.full_like(u, math.inf)
    # largest α in (0, 1] with lo <= u + α d <= hi and the slabs kept
    up = torch.where(dj > tiny, (problem.hi_u - u) / torch.where(dj > tiny, dj, torch.ones_like(dj)), inf)
    dn = torch.where(dj < -tiny, (problem.lo_u - u) / torch.where(dj < -tiny, dj, -torch.ones_like(dj)), inf)
    a_box = torch.minimum(up, dn).clamp(min=0).amin((-2, -1))
    gs = problem.g_u
    sd_ = (gs * dj).sum(-1)
    su = (gs * u).sum(-1)
    s_lo, s_hi = problem.s_lo[idx], problem.s_hi[idx]
    a_s = torch.where(sd_ > tiny, (s_hi - su) / torch.where(sd_ > tiny, sd_, torch.ones_like(sd_)),
                      torch.where(sd_ < -tiny, (s_lo - su) / torch.where(sd_ < -tiny, sd_, -torch.ones_like(sd_)),
                                  torch.full_like(sd_, math.inf)))
    alpha = torch.minimum(a_box, a_s.clamp(min=0).amin(-1)).clamp(max=1.0)
    gd = _dot(g, d)
    ok = (gd < 0) & (alpha > 0)
    d_b = d * alpha[:, None]
    gmax = g.abs().amax(-1)
    d_sd = -g * (rad / torch.where(gmax > 0, gmax, torch.ones_like(gmax)))[:, None]
    d_out = torch.where(ok[:, None], d_b, d_sd)
    trial = _project_trial(problem, u + d_out.reshape(R, J, p), idx)
    return d_out, trial, _dot(g, (trial - u).reshape(R, n))


def _penalty_hessian(problem, g, w, nu):
    """Exact Hessian (A, n, n) of the PHR term w.r.t. u: (w/M) Σ_{active (t, j, side)} D_tj D_tjᵀ, for the
    limit constraints g (A, M, J, 2) (q − high, low − q) and multipliers nu (A, M, J, 2)."""
    M, J, p = problem.D.shape
    A = g.shape[0]
    Hf = torch.zeros(A, J, p, J, p, dtype=g.dtype, device=g.device)
    # only rows with a violated limit or a multiplier can have active terms (rows are independent)
    rows = ((g > 0).flatten(1).any(-1) | (nu > 0).flatten(1).any(-1)).nonzero().flatten()
    if rows.numel() == 0:
        return Hf.reshape(A, J * p, J * p)
    gr, nr, wr = g[rows], nu[rows], w[rows]
    act = ((nr / wr[:, None, None, None] + gr) > 0).to(g.dtype).sum(-1)   # (R, M, J) active sides (0-2)
    D = problem.D                                                      # (M, J, p)
    DD = D[:, :, :, None] * D[:, :, None, :]
    Hj = (act[..., None, None] * DD).sum(1) * (wr / M)[:, None, None, None]   # (R, J, p, p)
    jj = torch.arange(J, device=g.device)
    Hr = torch.zeros(rows.numel(), J, p, J, p, dtype=g.dtype, device=g.device)
    Hr[:, jj, :, jj, :] = Hj.permute(1, 0, 2, 3)
    Hf[rows] = Hr
    return Hf.reshape(A, J * p, J * p)


def optimise_qn(problem, objective: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], u0: torch.Tensor,
                steps: int, lr: float = FIRST_STEP, tol: float = 1e-6, feas_tol: Optional[float] = None,
                progress: bool = False, history_fn=None, curvature=None, fast=None):
    """Projected BFGS with an augmented-Lagrangian joint-limit term, per request (see the module doc).

    Same arguments and result (:class:`torchmove.generation.OptimiseOutput`) as
    :func:`torchmove.generation.optimise`; ``steps`` caps the objective evaluations per request, ``lr``
    is the max-norm length of the first step when there is no curvature model, ``tol`` scales the
    relative-decrease stopping tests. ``curvature(u (A, J, p), idx) -> (A, n, n)``: the initial Hessian
    model (e.g. :func:`gauss_newton_curvature`), None for a multiple of the identity. ``fast``: a
    :class:`torchmove._batch_last.BatchLastObjective` computing the same objective (then ``objective``
    is not called).
    """
    from .generation import BestIterate, OptimiseOutput, _feasibility_tol

    B, J, p = u0.shape
    n = J * p
    dtype, device = u0.dtype, u0.device
    M = problem.base.shape[0]
    feas_tol = _feasibility_tol(dtype) if feas_tol is None else feas_tol
    target = 0.5 * feas_tol
    ftol = float(tol) * SLOW_FACTOR
    proj = problem.project(u0)
    u = proj.x.clone()
    empty = proj.empty.any(-1)
    u_try = u.clone()
    f = torch.full((B,), math.inf, dtype=dtype, device=device)        # penalised objective at u
    fo = torch.zeros(B, dtype=dtype, device=device)                  # objective at u
    g = torch.zeros(B, n, dtype=dtype, device=device)                # gradient of the penalised objective
    go = torch.zeros(B, n, dtype=dtype, device=device)               # gradient of the objective
    Hb = torch.zeros(B, n, n, dtype=dtype, device=device)            # BFGS approximation (objective)
    d = torch.zeros(B, n, dtype=dtype, device=device)
    alpha = torch.ones(B, dtype=dtype, device=device)
    radius = torch.full((B,), MAX_STEP, dtype=dtype, device=device)   # per-request step radius (max norm)
    pg_last = torch.full((B,), math.inf, dtype=dtype, device=device)  # reduced-gradient max norm (ε-active set)
    dphi = torch.zeros(B, dtype=dtype, device=device)                # gᵀ(u_try − u) of the current trial
    fresh = torch.ones(B, dtype=torch.bool, device=device)           # next evaluation is accepted as is
    n_acc = torch.zeros(B, dtype=torch.long, device=device)          # accepted steps
    w = torch.full((B,), PENALTY_INIT, dtype=dtype, device=device)
    nu = torch.zeros(B, M, J, 2, dtype=dtype, device=device)
    last_viol = torch.full((B,), math.inf, dtype=dtype, device=device)
    best = BestIterate(u, feas_tol)
    cur_obj = torch.zeros(B, dtype=dtype, device=device)
    converged = torch.zeros(B, dtype=torch.bool, device=device)
    done = empty.clone()
    req_steps = torch.zeros(B, dtype=torch.long, device=device)
    idx = (~done).nonzero().flatten()
    eye = torch.eye(n, dtype=dtype, device=device)
    slow = torch.zeros(B, dtype=torch.long, device=device)       # consecutive accepted steps with little decrease
    since_al = torch.zeros(B, dtype=torch.long, device=device)   # evaluations since the last AL update
    viol_state = torch.zeros(B, dtype=dtype, device=device)           # joint-limit violation at u
    nu_any = torch.zeros(B, dtype=torch.bool, device=device)          # some multiplier is non-zero
    f_mark = torch.full((B,), math.inf, dtype=dtype, device=device)   # objective at the last window mark
    modelled = torch.zeros(B, dtype=torch.bool, device=device)   # started from the curvature model
    history = []
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=steps, desc="generate", unit="eval")
    k = 0
    for k in range(1, steps + 1):
        if idx.numel() == 0:
            k -= 1
            break
        A = idx.numel()
        ut = u_try[idx]
        wa = w[idx]
        if fast is not None:   # the fused batch-last objective (layout (J, M, A), no autograd graph)
            with torch.no_grad():
                qT = problem.q_T(ut, idx)
                viol = problem.violation_T(qT, idx)
                pen_rows = (viol > 0) | nu_any[idx]
                pen_on = bool(pen_rows.any())
            obj, gqT = fast.value_and_grad(qT)
        else:
            with torch.no_grad():
                qv = problem.q(ut, idx)
                viol = problem.violation(qv, idx)
                # the penalty is exactly 0 (value, gradient, Hessian) while no limit is violated and ν = 0;
                # the (A, M, J, 2) constraint and multiplier arrays are only touched on the other rows
                pen_rows = (viol > 0) | nu_any[idx]
                pen_on = bool(pen_rows.any())
            # the objective is differentiated w.r.t. q, then mapped to u (q is linear in u)
            qg = qv.requires_grad_(True)
            obj = objective(qg, idx)
            (gq,) = torch.autograd.grad(obj.sum(), qg)
        with torch.no_grad():
            obj = obj.detach()
            if fast is not None:
                gobj = problem.grad_u_T(gqT).reshape(A, n)
            else:
                gq = torch.nan_to_num(gq, nan=0.0, posinf=0.0, neginf=0.0)
                gobj = problem.grad_u(gq).reshape(A, n)
            total, gt = obj, gobj
            if pen_on:   # only the rows with a violated limit or a multiplier (rows are independent)
                pr = pen_rows.nonzero().flatten()
                if fast is not None:
                    q_pr, gq_pr = qT[:, :, pr].permute(2, 1, 0), gqT[:, :, pr].permute(2, 1, 0)
                else:
                    q_pr, gq_pr = qv[pr], gq[pr]
                pv, gpq = problem.penalty_and_grad(q_pr, idx[pr], wa[pr], nu[idx[pr]])
                total = obj.clone()
                total[pr] = obj[pr] + pv
                gt = gobj.clone()
                gt[pr] = problem.grad_u(gq_pr + gpq).reshape(-1, n)
            finite = torch.isfinite(total)
            req_steps[idx] += 1
            best.update(idx, ut, obj, viol)
            # --- line search decision
            fa = f[idx]
            fr_ = fresh[idx]
            al = alpha[idx]
            dp = dphi[idx]
            armijo = finite & (total <= fa + ARMIJO * dp)
            accept = fr_ | armijo
            # --- BFGS update on accepted (non-fresh-start) steps
            ua_old = u[idx].reshape(A, n)
            s = ut.reshape(A, n) - ua_old
            y = gobj - go[idx]
            Hk = Hb[idx]
            first = accept & ~fr_ & (n_acc[idx] == 0)
            sy = _dot(s, y)
            yy = _dot(y, y)
            ss = _dot(s, s)
            # first step: re-scale the initial matrix to yᵀy / sᵀy (Nocedal & Wright 6.20)
            okscale = first & (sy > 0) & (yy > 0) & ~modelled[idx]
            scl = torch.where(okscale, yy / torch.where(okscale, sy, torch.ones_like(sy)), torch.ones_like(sy))
            Hk = torch.where(okscale[:, None, None], eye * scl[:, None, None], Hk)
            Hs = _mv(Hk, s)
            sHs = _dot(s, Hs)
            upd = accept & ~fr_ & (ss > 0) & (sHs > 0)
            # Powell damping keeps the matrix positive definite
            theta = torch.where(sy >= 0.2 * sHs, torch.ones_like(sy),
                                0.8 * sHs / torch.where(sHs - sy != 0, sHs - sy, torch.ones_like(sy)))
            r = theta[:, None] * y + (1 - theta[:, None]) * Hs
            sr = _dot(s, r)
            upd = upd & (sr > 0)
            sHs_s = torch.where(upd, sHs, torch.ones_like(sHs))
            sr_s = torch.where(upd, sr, torch.ones_like(sr))
            Hnew = Hk - Hs[:, :, None] * Hs[:, None, :] / sHs_s[:, None, None] + r[:, :, None] * r[:, None, :] / sr_s[:, None, None]
            Hk = torch.where(upd[:, None, None], Hnew, Hk)
            # --- accept
            dec = fa - total
            u_new = torch.where(accept[:, None, None], ut, u[idx])
            f_new = torch.where(accept, total, fa)
            fo_new = torch.where(accept, obj, fo[idx])
            g_new = torch.where(accept[:, None], gt, g[idx])
            go_new = torch.where(accept[:, None], gobj, go[idx])
            # --- inner convergence
            smax = s.abs().amax(-1)
            slow_a = slow[idx]
            slow_a = torch.where(accept & ~fr_, torch.where(dec <= ftol * (1 + total.abs()), slow_a + 1,
                                                            torch.zeros_like(slow_a)), slow_a)
            slow[idx] = slow_a
            # window test: over every WINDOW evaluations the objective must decrease by WINDOW_TOL (relative)
            mark = (req_steps[idx] % WINDOW) == 0
            fcur = torch.where(accept, total, fa)
            stalled = mark & (f_mark[idx] - fcur <= WINDOW_FACTOR * float(tol) * (1 + fcur.abs())) & ~fr_
            f_mark[idx] = torch.where(mark, fcur, f_mark[idx])
            small_step = accept & ~fr_ & ((smax <= XTOL) | (slow_a >= SLOW_STEPS))

            # the line search cannot decrease the objective any further (rounding floor) or gives up
            ls_fail = ~accept & ((al <= ALPHA_MIN) | (dp.abs() <= FLOOR * (1 + fa.abs())))
            # --- direction at the (new) current point
            eps = pg_last[idx].clamp(min=ACTIVE_EPS, max=ACTIVE_EPS_MAX)
            act = _active_set(problem, u_new, g_new.reshape(A, J, p), idx, eps)
            Pg = act.pg.reshape(A, n)
            pg_last[idx] = Pg.abs().amax(-1)
            gsmall = Pg.abs().amax(-1) <= GTOL * (1 + f_new.abs())
            # initial matrix on a fresh start of a request that has no curvature yet
            init = accept & fr_ & (n_acc[idx] == 0)
            gm = Pg.abs().amax(-1)
            c0 = torch.where(gm > 0, gm / lr, torch.ones_like(gm))
            Hk = torch.where(init[:, None, None], eye * c0[:, None, None], Hk)
            if curvature is not None and bool(init.any()):
                Hc = curvature(u_new[init], idx[init])
                Hk[init] = torch.where(torch.isfinite(Hc).all(-1).all(-1)[:, None, None], Hc, Hk[init])
                modelled[idx[init]] = True
            viol_cur = torch.where(accept, viol, viol_state[idx])        # violation at the current point
            viol_state[idx] = viol_cur
            # rows with a penalty term at the current point: its exact Hessian, and the multiplier update
            hr = ((viol_cur > 0) | nu_any[idx]).nonzero().flatten()
            Ht = Hk
            if hr.numel() > 0:
                gcon_h = problem.constraint(problem.q(u_new[hr], idx[hr]), idx[hr])
                nu_h = nu[idx[hr]]
                Ht = Hk.clone()
                Ht[hr] = Hk[hr] + _penalty_hessian(problem, gcon_h, wa[hr], nu_h)
            dn = _newton_step(problem, u_new, g_new, Ht, act, idx)
            # step radius: shrinks to the length of a step accepted after backtracking, grows after a
            # full step that the radius had cut (no repeated long rejected trials in a bad model)
            rad = radius[idx]
            was_cut = d[idx].abs().amax(-1) >= rad * (1 - 1e-9)
            moved = accept & ~fr_
            rad = torch.where(moved & (al < 1), smax.clamp(min=RADIUS_MIN).minimum(rad), rad)
            rad = torch.where(moved & (al >= 1) & was_cut, (rad * RADIUS_GROWTH).clamp(max=RADIUS_MAX), rad)
            radius[idx] = rad
            dmax = dn.abs().amax(-1)
            dn = dn * torch.where(dmax > rad, rad / torch.where(dmax > rad, dmax, torch.ones_like(dmax)),
                                  torch.ones_like(dmax))[:, None]
            # --- state of each request: inner converged -> AL update or finish
            inner = (accept & (small_step | gsmall)) | ls_fail | stalled
            since = since_al[idx] + 1
            # within the feasibility tolerance and the last multiplier update no longer reduced the
            # violation (by AL_STALL): more updates only grow the penalty, the request is done
            stalled_al = (viol_cur <= feas_tol) & (viol_cur > AL_STALL * last_viol[idx])
            infeas = (viol_cur > target) & ~stalled_al
            # multiplier update at inner convergence, or after INNER_MAX evaluations while infeasible
            al_upd = (inner | (since >= INNER_MAX)) & infeas & (wa < PENALTY_MAX)
            since_al[idx] = torch.where(al_upd, torch.zeros_like(since), since)
            if bool(al_upd.any()):   # al_upd rows are infeasible, so they are among hr
                sel = al_upd[hr]
                ri = idx[hr[sel]]
                nu_r = (nu_h[sel] + wa[hr[sel]][:, None, None, None] * gcon_h[sel]).clamp(min=0)
                nu[ri] = nu_r
                nu_any[ri] = (nu_r > 0).flatten(1).any(-1)
            grow = al_upd & (viol_cur > 0.25 * last_viol[idx])
            w_new = torch.where(grow, (wa * PENALTY_GROWTH).clamp(max=PENALTY_MAX), wa)
            last_viol[idx] = torch.where(al_upd, viol_cur, last_viol[idx])
            finish = inner & ~al_upd
            converged[idx] = finish & ~infeas
            # --- next trial
            # rejected: safeguarded quadratic interpolation of the step
            curv = total - fa - dp
            a_q = torch.where(curv > 0, -dp * 0.5 / torch.where(curv > 0, curv, torch.ones_like(curv)),
                              0.5 * torch.ones_like(curv))
            a_q = torch.where(finite, a_q, 0.1 * torch.ones_like(a_q))
            al_rej = al * a_q.clamp(0.1, 0.5)
            al_next = torch.where(accept, torch.ones_like(al), al_rej)
            d_next = torch.where(accept[:, None], dn, d[idx])
            base = u_new
            trial = _project_trial(problem, base + al_next[:, None, None] * d_next.reshape(A, J, p), idx)
            dphi_next = _dot(g_new, (trial - base).reshape(A, n))
            # not a descent direction after the projection: projected steepest descent (always descent)
            sd = accept & (dphi_next >= 0)
            if bool(sd.any()):   # only those rows
                si = sd.nonzero().flatten()
                d_s, tr_s, dp_s = _fallback_step(problem, base[si], g_new[si], d_next[si], rad[si], idx[si])
                d_next = d_next.clone()
                d_next[si] = d_s
                trial = trial.clone()
                trial[si] = tr_s
                dphi_next = dphi_next.clone()
                dphi_next[si] = dp_s
            # AL update: the penalised objective, its gradient and the step at the current point with the
            # new multipliers / weight in closed form (the objective part is unchanged: no re-evaluation)
            if bool(al_upd.any()):
                ai = al_upd.nonzero().flatten()
                ri = idx[ai]
                ua_ = u_new[ai]
                qa = problem.q(ua_, ri)
                nu_a = nu[ri]
                w_a = w_new[ai]
                pv, gpq = problem.penalty_and_grad(qa, ri, w_a, nu_a)
                f_new = f_new.clone()
                g_new = g_new.clone()
                f_new[ai] = fo_new[ai] + pv
                g_new[ai] = go_new[ai] + problem.grad_u(gpq).reshape(-1, n)
                ga = g_new[ai]
                act_a = _active_set(problem, ua_, ga.reshape(-1, J, p), ri, eps[ai])
                Ht_a = Hk[ai] + _penalty_hessian(problem, problem.constraint(qa, ri), w_a, nu_a)
                dn_a = _newton_step(problem, ua_, ga, Ht_a, act_a, ri)
                ra = rad[ai]
                dm = dn_a.abs().amax(-1)
                dn_a = dn_a * torch.where(dm > ra, ra / torch.where(dm > ra, dm, torch.ones_like(dm)),
                                          torch.ones_like(dm))[:, None]
                tr_a = _project_trial(problem, ua_ + dn_a.reshape(-1, J, p), ri)
                dp_a = _dot(ga, (tr_a - ua_).reshape(-1, n))
                down = dp_a >= 0            # not descent after the projection (see _fallback_step)
                if bool(down.any()):
                    d2, tr2, dp2 = _fallback_step(problem, ua_, ga, dn_a, ra, ri)
                    dn_a = torch.where(down[:, None], d2, dn_a)
                    tr_a = torch.where(down[:, None, None], tr2, tr_a)
                    dp_a = torch.where(down, dp2, dp_a)
                d_next = d_next.clone()
                trial = trial.clone()
                dphi_next = dphi_next.clone()
                al_next = al_next.clone()
                d_next[ai] = dn_a
                trial[ai] = tr_a
                dphi_next[ai] = dp_a
                al_next[ai] = 1.0
                f_mark[ri] = math.inf        # the window test restarts with the new penalty
                slow[ri] = 0
            fresh_next = torch.zeros_like(al_upd)
            # a trial that does not move (direction ~ 0 after projection) ends the inner iteration
            nomove = ~al_upd & ((trial - base).abs().amax((-2, -1)) == 0)
            finish = finish | (nomove & ~infeas)
            converged[idx] = converged[idx] | (nomove & ~infeas)
            # write back
            u[idx] = u_new
            f[idx] = f_new
            fo[idx] = fo_new
            g[idx] = g_new
            go[idx] = go_new
            Hb[idx] = Hk
            d[idx] = d_next
            alpha[idx] = al_next
            dphi[idx] = dphi_next
            fresh[idx] = fresh_next
            n_acc[idx] = n_acc[idx] + (accept & ~fr_).long()
            w[idx] = w_new
            u_try[idx] = trial
            cur_obj[idx] = fo_new
            gave_up = inner & infeas & (wa >= PENALTY_MAX)
            done[idx] = finish | gave_up | (nomove & infeas & (wa >= PENALTY_MAX))
            history.append(history_fn(cur_obj) if history_fn is not None else cur_obj.mean())
            if bar is not None:
                bar.update(1)
            idx = idx[~done[idx]]
    if bar is not None:
        bar.close()
    # a request that is still running at the step cap keeps its best iterate
    hist = [float(h) for h in torch.stack(history).tolist()] if history else []
    return OptimiseOutput(u=best.u, objective=best.objective, violation=best.violation, empty=empty, converged=converged,
                          steps=k, request_steps=req_steps, history=hist)


# ------------------------------------------------------------------------------ Gauss-Newton curvature
def gauss_newton_curvature(primitive, robot, problem, reference: bool = True):
    """``curvature(u (A, J, p), idx) -> (A, n, n)``: the Gauss-Newton / Fisher-scoring matrix of −log P / M.

    ``reference=True`` (what generation uses): the matrix at the primitive's mean movement
    ``q(t) = mean(t)`` on this robot, computed once and shared by every request (it depends on the
    problem's basis, box scaling and robot only, not on the requests). Measured on the hand-raising
    requests it is a better initial model than the matrix at each request's own (poor) initial point:
    28.2 instead of 29.1 evaluations per request, and it costs one trajectory instead of B.
    ``reference=False``: the matrix at each request's u.

    With the HMM posteriors γ fixed, −log P is a γ-weighted Gaussian least-squares in the features
    x_t = (fk(q_t) / reach, d/dt fk / reach); its Hessian in the features is Σ_k γ_tk Σ_k⁻¹ and
    ``H ≈ Σ_t J_tᵀ (Σ_k γ_tk Σ_k⁻¹) J_t / M`` with J_t = dx_t/du (q is linear in u: dq_t/du = D_t;
    dfk/dq by three reverse passes through the kinematics). Returns None when the primitive's HMM is not a
    single-Gaussian full/diagonal-covariance :class:`~torchmove.hmm.GaussianHMM` or the robot has no
    ``fk`` / ``reach`` (then the quasi-Newton iteration starts from a multiple of the identity).
    """
    hmm = getattr(primitive, "hmm", None)
    if not all(hasattr(hmm, a) for a in ("posteriors", "covars_", "n_mix")) or int(getattr(hmm, "n_mix", 0)) != 1:
        return None
    if not (hasattr(robot, "fk") and hasattr(robot, "reach") and hasattr(robot, "task_features")):
        return None
    duration = float(getattr(primitive, "duration", 1.0))
    M, J, p = problem.D.shape
    n = J * p
    dt = duration / (M - 1)
    reach = float(robot.reach)
    cov = hmm.covars_.detach().to(problem.D.dtype)
    if cov.dim() == 2:
        cov = torch.diag_embed(cov)
    if cov.shape[-1] != 6:
        return None
    prec = torch.linalg.inv(cov)                                     # (K, 6, 6)

    def matrix(q: torch.Tensor) -> torch.Tensor:
        """The matrix (A, n, n) at trajectories q (A, M, J)."""
        A = q.shape[0]
        with torch.enable_grad():
            qq = q.detach().requires_grad_(True)
            pos = robot.fk(qq)
            Jq = torch.stack([torch.autograd.grad(pos[..., i].sum(), qq, retain_graph=i < 2)[0] for i in range(3)],
                             -2) / reach                               # (A, M, 3, J)
        with torch.no_grad():
            feats = robot.task_features(qq.detach(), duration)
            gam = hmm.posteriors(feats).to(q.dtype)                    # (A, M, K)
            K = gam.shape[-1]
            W = torch.mm(gam.reshape(A * M, K), prec.reshape(K, 36)).reshape(A, M, 6, 6)   # Σ_k γ_tk Σ_k⁻¹
            Jx = torch.empty(A, M, 6, J, p, dtype=q.dtype, device=q.device)   # (A, M, 6, n) d features / d u
            torch.mul(Jq[..., None], problem.D[:, None, :, :], out=Jx[:, :, :3])
            Jx = Jx.view(A, M, 6, n)
            fd_velocity_into(Jx[:, :, :3].transpose(0, 1), 0.5 / dt, Jx[:, :, 3:].transpose(0, 1))
            WJ = torch.matmul(W, Jx)                                   # (A, M, 6, n)
            H = torch.matmul(Jx.reshape(A, M * 6, n).transpose(1, 2), WJ.reshape(A, M * 6, n)) / M
            return 0.5 * (H + H.transpose(1, 2))

    if not reference:
        return lambda u, idx: matrix(problem.q(u.detach(), idx))
    cache = []

    def shared(u: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        if not cache:
            cache.append(matrix((problem.mean0 + problem.base)[None]))
        return cache[0].expand(u.shape[0], n, n).clone()

    return shared
