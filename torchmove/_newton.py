"""Batched projected quasi-Newton optimiser for generation (the default ``method="quasi-newton"``).

One small problem per request: the variables are the box-normalised weights u (J, p) (n = J p = 16 for
the bundled primitives); box ∩ goal hyperplanes ∩ offset slabs is handled exactly (active set +
Euclidean projection, :mod:`torchmove.projection`), the joint limits (linear in u) by the same
augmented-Lagrangian (PHR) term as the Adam path, whose Hessian is exact and added to the model.

Iteration (per request, batched over the requests still running; ONE objective + gradient evaluation per
iteration and request, trial points of all requests evaluated in one call):

1. Binding set: masked slots, and weights at a bound whose Lagrangian gradient ``g + λ a`` (λ the goal
   hyperplane multiplier estimated on the free weights) points out of the box, plus (projected-Newton rule)
   weights at a bound that the Newton step would push out; an offset slab at its bound binds when the
   reduced descent direction leaves it. ``P`` (n, n, block-diagonal over joints) projects on the directions
   that keep binding weights, goal hyperplanes and binding slabs fixed.
2. Direction ``d = −P (P H P + I − P)⁻¹ P g`` (batched Cholesky), ``H = B + H_pen``: B a dense n × n
   (Powell-damped) BFGS approximation of the Hessian of −log P / M, started from the Gauss-Newton /
   Fisher-scoring matrix at the first iterate (:func:`gauss_newton_curvature`: with the HMM posteriors
   fixed the objective is a posterior-weighted Gaussian least-squares in the task features, so
   ``H ≈ Σ_t J_tᵀ (Σ_k γ_tk Σ_k⁻¹) J_t / M``; measured on the hand-raising problem the eigenvalues of
   ``H_GN⁻¹ ∇²f`` lie in [0.16, 1.4] while ∇²f itself has a condition number ~5e4), or from a multiple of
   the identity for other objectives; H_pen the exact Hessian of the penalty. The step is capped at
   ``MAX_STEP`` in the max norm (a trust region against long jumps into other basins).
3. Trial ``u(α) = Proj(u + α d)``, α = 1 first; Armijo test on the projection arc
   ``f(u(α)) <= f(u) + 1e-4 gᵀ(u(α) − u)``; a rejected trial is retried at the next evaluation with a
   safeguarded quadratic-interpolation step (in [0.1, 0.5] α). If a projected step is not a descent
   direction, the projected steepest-descent arc is used instead (always descent).
4. Inner convergence: an accepted step below ``XTOL`` (max norm), a reduced gradient below ``GTOL``,
   ``SLOW_STEPS`` consecutive accepted steps with relative decrease below ``SLOW_FACTOR·tol``, less than
   ``WINDOW_FACTOR·tol`` relative decrease over ``WINDOW`` evaluations, or a line search at the rounding
   floor. Then, if the joint limits are violated by more than half the feasibility tolerance (also after
   ``INNER_MAX`` evaluations without inner convergence), the PHR multipliers are updated (and the penalty
   weight grown 10x when the violation did not shrink 4x) and the iteration goes on; otherwise the request
   is finished and dropped from the computation. The best iterate (feasible first, then the objective) is
   returned.

Everything (step, line search, model, multipliers, convergence) is per request; contractions are
broadcast-and-sum or per-matrix products, so a request's iterates do not depend on the other requests in
the batch (no batch-global quantities: the only batch-level decisions skip work whose result is exactly
zero, such as the penalty while no limit is violated).
"""
from __future__ import annotations

import math
from typing import Callable, Optional

import torch

ARMIJO = 1e-4
XTOL = 1e-9          # accepted step (max norm, normalised weights) below which a request has converged
GTOL = 1e-10         # reduced-gradient max norm below which a request has converged
ALPHA_MIN = 1e-6     # line-search step below which the iteration stops (rounding floor reached)
FLOOR = 1e-14        # predicted decrease (relative) below which a rejected trial ends the iteration
ACTIVE_EPS = 1e-10   # distance to a bound (normalised weights) counted as "at the bound"
SLOW_FACTOR = 1e-5   # x tol: relative decrease of an accepted step counted as "slow"
WINDOW = 10          # evaluations per window of the stall test
WINDOW_FACTOR = 1.0  # x tol: relative decrease a window must achieve
INNER_MAX = 25       # evaluations after which an infeasible request updates its multipliers anyway
SLOW_STEPS = 2       # this many consecutive slow accepted steps end the inner iteration
MAX_STEP = 0.5       # max-norm cap of a step (normalised weights): a trust region against long jumps
FIRST_STEP = 0.5     # max-norm length of the first step without a curvature model (box is [-1, 1])
PENALTY_INIT = 100.0
PENALTY_GROWTH = 10.0
PENALTY_MAX = 1e10


def _mv(A: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """(A, n, n) @ (A, n) -> (A, n) (per-matrix products: a row's result does not depend on the others)."""
    return torch.matmul(A, x[..., None])[..., 0]


def _dot(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return (x * y).sum(-1)


def _subspace_projector(problem, u, g, idx, bind=None):
    """Block-diagonal projector P (A, n, n) onto the directions that keep binding bounds, the goal
    hyperplanes and binding slabs fixed; also returns the reduced gradient P g (A, n)."""
    A, J, p = u.shape
    lo, hi = problem.lo_u, problem.hi_u
    a = problem.a_u.expand(A, J, p)
    tiny = torch.finfo(u.dtype).tiny
    slot = hi > lo
    at_lo = (u <= lo + ACTIVE_EPS) & slot
    at_hi = (u >= hi - ACTIVE_EPS) & slot
    free0 = slot & ~at_lo & ~at_hi
    af = torch.where(free0, a, torch.zeros_like(a))
    n2 = (af * af).sum(-1)
    lam = torch.where(n2 > tiny, -(af * g).sum(-1) / torch.where(n2 > tiny, n2, torch.ones_like(n2)),
                      torch.zeros_like(n2))
    gl = g + lam[..., None] * a                       # Lagrangian gradient (hyperplane multiplier)
    release = (at_lo & (gl < 0)) | (at_hi & (gl > 0))
    free = free0 | release
    if bind is not None:
        free = free & ~bind
    eye = torch.eye(p, dtype=u.dtype, device=u.device)
    fr = free.to(u.dtype)
    P = eye * fr[..., None, :]                        # (A, J, p, p) diag(free)
    v = a * fr
    vv = (v * v).sum(-1)
    okv = vv > tiny
    P = P - torch.where(okv[..., None, None], v[..., :, None] * v[..., None, :]
                        / torch.where(okv, vv, torch.ones_like(vv))[..., None, None], torch.zeros_like(P))
    # offset slab (rarely active): binds when at its bound and the reduced descent direction leaves it
    gs = problem.g_u.expand(A, J, p)
    s_lo = problem.s_lo[idx]
    s_hi = problem.s_hi[idx]
    su = (gs * u).sum(-1)
    sc = 64 * torch.finfo(u.dtype).eps * ((gs.abs()).sum(-1) + torch.nan_to_num(s_hi.abs(), posinf=0.0) + 1.0) + 1e-12
    dsc = -(P * g[..., None, :]).sum(-1)              # reduced descent direction (A, J, p)
    w = (P * gs[..., None, :]).sum(-1)                # P g_s
    ds = (gs * dsc).sum(-1)
    bind_s = ((su >= s_hi - sc) & (ds > 0)) | ((su <= s_lo + sc) & (ds < 0))
    ww = (w * w).sum(-1)
    oks = bind_s & (ww > tiny)
    P = P - torch.where(oks[..., None, None], w[..., :, None] * w[..., None, :]
                        / torch.where(oks, ww, torch.ones_like(ww))[..., None, None], torch.zeros_like(P))
    # assemble the block-diagonal (A, n, n)
    n = J * p
    Pf = torch.zeros(A, J, p, J, p, dtype=u.dtype, device=u.device)
    jj = torch.arange(J, device=u.device)
    Pf[:, jj, :, jj, :] = P.permute(1, 0, 2, 3)
    Pf = Pf.reshape(A, n, n)
    return Pf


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
                progress: bool = False, history_fn=None, curvature=None):
    """Projected BFGS with an augmented-Lagrangian joint-limit term, per request (see the module doc).

    Same arguments and result (:class:`torchmove.generation.OptimiseOutput`) as
    :func:`torchmove.generation.optimise`; ``steps`` caps the objective evaluations per request, ``lr``
    is the max-norm length of the first step when there is no curvature model, ``tol`` scales the
    relative-decrease stopping tests. ``curvature(u (A, J, p), idx) -> (A, n, n)``: the initial Hessian
    model (e.g. :func:`gauss_newton_curvature`), None for a multiple of the identity.
    """
    from .generation import OptimiseOutput, _feasibility_tol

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
    dphi = torch.zeros(B, dtype=dtype, device=device)                # gᵀ(u_try − u) of the current trial
    fresh = torch.ones(B, dtype=torch.bool, device=device)           # next evaluation is accepted as is
    n_acc = torch.zeros(B, dtype=torch.long, device=device)          # accepted steps
    w = torch.full((B,), PENALTY_INIT, dtype=dtype, device=device)
    nu = torch.zeros(B, M, J, 2, dtype=dtype, device=device)
    last_viol = torch.full((B,), math.inf, dtype=dtype, device=device)
    best_u = u.clone()
    best_obj = torch.full((B,), math.inf, dtype=dtype, device=device)
    best_viol = torch.full((B,), math.inf, dtype=dtype, device=device)
    have_feas = torch.zeros(B, dtype=torch.bool, device=device)
    cur_obj = torch.zeros(B, dtype=dtype, device=device)
    converged = torch.zeros(B, dtype=torch.bool, device=device)
    done = empty.clone()
    req_steps = torch.zeros(B, dtype=torch.long, device=device)
    idx = (~done).nonzero().flatten()
    eye = torch.eye(n, dtype=dtype, device=device)
    slow = torch.zeros(B, dtype=torch.long, device=device)       # consecutive accepted steps with little decrease
    since_al = torch.zeros(B, dtype=torch.long, device=device)   # evaluations since the last AL update
    gc_state = torch.zeros(B, M, J, 2, dtype=dtype, device=device)   # limit constraints at u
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
        ua = u_try[idx].detach().requires_grad_(True)
        q = problem.q(ua, idx)
        obj = objective(q, idx)
        wa, nua = w[idx], nu[idx]
        with torch.no_grad():
            gcon = problem.constraint(q.detach(), idx)
            # the penalty is exactly 0 (value, gradient, Hessian) while no limit is violated and ν = 0
            pen_on = bool((gcon > 0).any()) or bool((nua > 0).any())
        (gobj,) = torch.autograd.grad(obj.sum(), ua)
        pen = torch.zeros_like(obj.detach())
        gpen = torch.zeros_like(gobj)
        if pen_on:   # only the rows with a violated limit or a multiplier (rows are independent)
            with torch.no_grad():
                pr = ((gcon > 0).flatten(1).any(-1) | (nua > 0).flatten(1).any(-1)).nonzero().flatten()
            ub = ua.detach()[pr].requires_grad_(True)
            pv = problem.penalty(problem.q(ub, idx[pr]), idx[pr], wa[pr], nua[pr])
            (gp,) = torch.autograd.grad(pv.sum(), ub)
            pen[pr] = pv.detach()
            gpen[pr] = gp
        total = obj + pen
        gt = gobj + gpen
        with torch.no_grad():
            obj = obj.detach()
            total = total.detach()
            ut = ua.detach()
            gt = torch.nan_to_num(gt, nan=0.0, posinf=0.0, neginf=0.0).reshape(A, n)
            gobj = torch.nan_to_num(gobj, nan=0.0, posinf=0.0, neginf=0.0).reshape(A, n)
            finite = torch.isfinite(total)
            viol = gcon.clamp(min=0).amax((-3, -2, -1))
            req_steps[idx] += 1
            # --- best iterate (feasible first, then objective; else least violation)
            feas_now = (viol <= feas_tol) & torch.isfinite(obj)
            hf = have_feas[idx]
            better = (feas_now & (~hf | (obj < best_obj[idx]))) | (~feas_now & ~hf & (viol < best_viol[idx]))
            bi = idx[better]
            best_u[bi] = ut[better]
            best_obj[bi] = obj[better]
            best_viol[bi] = viol[better]
            have_feas[bi] = hf[better] | feas_now[better]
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
            viol_u = torch.where(accept, viol, torch.zeros_like(viol))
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
            P = _subspace_projector(problem, u_new, g_new.reshape(A, J, p), idx)
            Pg = _mv(P, g_new)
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
            gcon_u = torch.where(accept[:, None, None, None], gcon, gc_state[idx])
            gc_state[idx] = gcon_u
            Hp = _penalty_hessian(problem, gcon_u, wa, nua) if pen_on else torch.zeros_like(Hk)
            Ht = Hk + Hp
            dn = _direction(P, Pg, Ht, eye)
            # a released weight at a bound that the (non-diagonal) Newton step pushes out of the box binds
            # (projected-Newton rule); recompute the step with it fixed
            ur = u_new.reshape(A, n)
            lo_f = problem.lo_u.reshape(n)
            hi_f = problem.hi_u.reshape(n)
            out = ((ur <= lo_f + ACTIVE_EPS) & (dn < 0)) | ((ur >= hi_f - ACTIVE_EPS) & (dn > 0))
            for _ in range(2):
                if not bool(out.any()):
                    break
                bind = (out | bind_prev) if _ else out
                bind_prev = bind
                rows = out.any(-1)
                P2 = _subspace_projector(problem, u_new, g_new.reshape(A, J, p), idx, bind.reshape(A, J, p))
                Pg2 = _mv(P2, g_new)
                dn2 = _direction(P2, Pg2, Ht, eye)
                dn = torch.where(rows[:, None], dn2, dn)
                out = rows[:, None] & (((ur <= lo_f + ACTIVE_EPS) & (dn < 0)) | ((ur >= hi_f - ACTIVE_EPS) & (dn > 0)))
            dmax = dn.abs().amax(-1)
            dn = dn * torch.where(dmax > MAX_STEP, MAX_STEP / torch.where(dmax > MAX_STEP, dmax, torch.ones_like(dmax)),
                                  torch.ones_like(dmax))[:, None]
            # --- state of each request: inner converged -> AL update or finish
            inner = (accept & (small_step | gsmall)) | ls_fail | stalled
            since = since_al[idx] + 1
            # violation at the current point
            viol_cur = gcon_u.clamp(min=0).amax((-3, -2, -1))
            infeas = viol_cur > target
            # multiplier update at inner convergence, or after INNER_MAX evaluations while infeasible
            al_upd = (inner | (since >= INNER_MAX)) & infeas & (wa < PENALTY_MAX)
            since_al[idx] = torch.where(al_upd, torch.zeros_like(since), since)
            nu_new = torch.where(al_upd[:, None, None, None], (nua + wa[:, None, None, None] * gcon_u).clamp(min=0), nua)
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
            trial = problem.project(base + al_next[:, None, None] * d_next.reshape(A, J, p), idx).x
            dphi_next = _dot(g_new, (trial - base).reshape(A, n))
            # not a descent direction after the projection: projected steepest descent (always descent)
            sd = accept & (dphi_next >= 0)
            if bool(sd.any()):
                gmax = g_new.abs().amax(-1)
                dsd = -g_new * (MAX_STEP / torch.where(gmax > 0, gmax, torch.ones_like(gmax)))[:, None]
                d_next = torch.where(sd[:, None], dsd, d_next)
                tr2 = problem.project(base + d_next.reshape(A, J, p), idx).x
                trial = torch.where(sd[:, None, None], tr2, trial)
                dphi_next = _dot(g_new, (trial - base).reshape(A, n))
            # AL update: re-evaluate the current point with the new penalty (accepted as is)
            trial = torch.where(al_upd[:, None, None], u_new, trial)
            fresh_next = al_upd
            # a trial that does not move (direction ~ 0 after projection) ends the inner iteration
            nomove = ~al_upd & ((trial - base).abs().amax((-2, -1)) == 0)
            finish = finish | (nomove & ~infeas)
            converged[idx] = converged[idx] | (nomove & ~infeas)
            # write back
            u[idx] = u_new
            f[idx] = torch.where(al_upd, torch.full_like(f_new, math.inf), f_new)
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
            nu[idx] = nu_new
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
    return OptimiseOutput(u=best_u, objective=best_obj, violation=best_viol, empty=empty, converged=converged,
                          steps=k, request_steps=req_steps, history=hist)


def _direction(P, Pg, H, eye):
    """d = −P (P H P + I − P)⁻¹ P g (A, n); falls back to −P g where the matrix is not positive definite."""
    A, n = Pg.shape
    K = _mv_mat(P, H) + (eye - P)
    L, info = torch.linalg.cholesky_ex(K)
    bad = info != 0
    if bool(bad.any()):
        L = torch.where(bad[:, None, None], eye.expand(A, n, n), L)
    dn = -_mv(P, torch.cholesky_solve(Pg[..., None], L)[..., 0])
    return torch.where(bad[:, None], -Pg, dn)


def _mv_mat(P: torch.Tensor, H: torch.Tensor) -> torch.Tensor:
    """P H P for (A, n, n) matrices (per-matrix products)."""
    return torch.matmul(torch.matmul(P, H), P)


# ------------------------------------------------------------------------------ Gauss-Newton curvature
def _fd_velocity(x: torch.Tensor, dt: float) -> torch.Tensor:
    """d/dt along dim 1 of x (A, M, ...) by the finite differences of Robot.task_features."""
    M = x.shape[1]
    if M == 2:
        dd = (x[:, 1:] - x[:, :1]) / dt
        return torch.cat([dd, dd], 1)
    h = 0.5 / dt
    mid = (x[:, 2:] - x[:, :-2]) * h
    first = (-3.0 * x[:, 0:1] + 4.0 * x[:, 1:2] - x[:, 2:3]) * h
    last = (3.0 * x[:, -1:] - 4.0 * x[:, -2:-1] + x[:, -3:-2]) * h
    return torch.cat([first, mid, last], 1)


def gauss_newton_curvature(primitive, robot, problem):
    """``curvature(u (A, J, p), idx) -> (A, n, n)``: the Gauss-Newton / Fisher-scoring matrix of −log P / M.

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

    def curvature(u: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        A = u.shape[0]
        with torch.enable_grad():
            qq = problem.q(u.detach(), idx).detach().requires_grad_(True)
            pos = robot.fk(qq)
            Jq = torch.stack([torch.autograd.grad(pos[..., i].sum(), qq, retain_graph=i < 2)[0] for i in range(3)],
                             -2) / reach                               # (A, M, 3, J)
        with torch.no_grad():
            feats = robot.task_features(qq.detach(), duration)
            gam = hmm.posteriors(feats).to(u.dtype)                    # (A, M, K)
            W = (gam[..., None, None] * prec).sum(2)                   # (A, M, 6, 6)
            Jp = (Jq[..., None] * problem.D[:, None, :, :]).reshape(A, M, 3, n)
            Jx = torch.cat([Jp, _fd_velocity(Jp, dt)], 2)              # (A, M, 6, n)
            WJ = torch.matmul(W, Jx)                                   # (A, M, 6, n)
            H = torch.matmul(Jx.reshape(A, M * 6, n).transpose(1, 2), WJ.reshape(A, M * 6, n)) / M
            return 0.5 * (H + H.transpose(1, 2))

    return curvature
