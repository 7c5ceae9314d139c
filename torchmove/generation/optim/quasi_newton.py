"""Batched projected quasi-Newton optimiser for generation (the default ``method="quasi-newton"``).

One small problem per request: the variables are the box-normalised weights u (J, p) (n = J p = 16 for
the bundled primitives); box ∩ goal hyperplanes ∩ offset slabs is handled exactly (active set +
Euclidean projection, :mod:`torchmove.generation.projection`), the joint limits (linear in u) by the same
augmented-Lagrangian (PHR) term as the Adam path, whose Hessian is exact and added to the model.

Iteration (per request, batched over the requests still running; ONE objective + gradient evaluation per
iteration and request, trial points of all requests evaluated in one call):

1. Binding set (ε-active, Bertsekas): masked slots, and weights within ε = min(1e-3, last reduced-gradient
   norm) of a bound whose Lagrangian gradient ``g + λ a`` (λ the goal-hyperplane multiplier estimated on
   the free weights) points out of the box; an offset slab at its bound binds when the reduced descent
   direction leaves it.
2. Direction: the Newton step of the model ``gᵀd + ½ dᵀHd`` with the binding weights fixed and the goal
   hyperplane (and binding slab) of every joint held, by one Cholesky of H on the free weights and a
   (2J × 2J) Schur complement for the equality multipliers (:func:`~torchmove.generation.optim.kkt.kkt_step`); a weight at a bound that
   this step pushes out of the box, or a slab that it leaves, then binds too and the step is recomputed
   for those requests (projected-Newton rule, twice at most). ``H = B + H_pen``: B a dense n × n
   (Powell-damped) BFGS approximation of the Hessian of −log P / M, started from the Gauss-Newton /
   Fisher-scoring matrix of the HMM objective at the primitive's mean movement, shared by all requests
   (:func:`~torchmove.generation.objective.gauss_newton_curvature`: with the HMM posteriors fixed the objective is a posterior-weighted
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

The paper's objective is evaluated by :class:`~torchmove.generation.objective.FusedObjective` (joint values in
the layout (J, M, A) straight into the kinematics kernel, features in the HMM's layout, hand-written
backward); other objectives through autograd, differentiated w.r.t. q and mapped to u (q is linear in u).

Everything (step, line search, model, multipliers, convergence) is per request; contractions are
per-row or per-matrix products, so a request's iterates do not depend on the other requests in
the batch (no batch-global quantities: the only batch-level decisions skip work whose result is exactly
zero, such as the penalty while no limit is violated).

On CPU without via-points the small per-request linear algebra (binding set, projected-Newton KKT step
with its re-binding rounds and the radius cap, BFGS update, the box ∩ hyperplane trial projection, the
limit repair's interior-point QP) runs in one C++ loop per request in a fixed order
(:mod:`~torchmove.generation.optim._qn_ext`, built on first use; the PyTorch code is the reference and
the fallback, and the two agree to rounding, not bitwise). There, without a task-space via-point term, the
whole per-iteration bookkeeping between two evaluations (line-search decision, BFGS update, accept, the
stopping tests, ε-active set, radius, the KKT step with the penalty's exact Hessian, the multiplier
updates, the next trial with its projection and descent fallback, the best iterate) is two C++ calls per
iteration working per request in place on the full-batch state (:func:`_kernel_iteration`); the PyTorch
loop below is its reference (``loop_ext=False`` or ``USE_KERNEL_LOOP = False``) and the fallback.
"""
from __future__ import annotations

import math
from typing import Callable, Optional

import torch

from ..problem import feasibility_tol
from .best import BestIterate, OptimiseOutput
from .kkt import KERNEL_MAX_JOINTS, _ext_module, _kernel_applies, active_set, newton_step
from .penalty import PENALTY_MAX, LimitPenalty
from ..limit_repair import repair_limits
from ..projection import project_box_hyperplane_slab

__all__ = ["optimise_qn", "DEFAULT_STEPS", "FIRST_STEP"]

DEFAULT_STEPS = 150  # objective + gradient evaluations per request (mean ~28; the rest keep their best)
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
AL_STALL = 0.9       # a multiplier update that leaves > this fraction of the violation has stalled
CONTINUE_STEPS = 40  # evaluations of the continued optimisation after a joint-limit repair


class _State:
    """Per-request state of the iteration (B rows; the loop works on the rows ``idx`` still running)."""

    def __init__(self, u: torch.Tensor, radius: float):
        B, J, p = u.shape
        n = J * p
        dt, dev = u.dtype, u.device
        full = lambda v, dtype=dt: torch.full((B,), v, dtype=dtype, device=dev)  # noqa: E731
        self.u = u                                   # (B, J, p) current point
        self.u_try = u.clone()                       # (B, J, p) trial point evaluated next
        self.f = full(math.inf)                      # penalised objective at u
        self.fo = full(0.0)                          # objective at u
        self.g = torch.zeros(B, n, dtype=dt, device=dev)    # gradient of the penalised objective
        self.go = torch.zeros(B, n, dtype=dt, device=dev)   # gradient of the objective
        self.H = torch.zeros(B, n, n, dtype=dt, device=dev)  # BFGS approximation (objective)
        self.d = torch.zeros(B, n, dtype=dt, device=dev)    # current direction
        self.alpha = full(1.0)                       # step of the current trial along d
        self.radius = full(radius)                   # step radius (max norm)
        self.pg_last = full(math.inf)                # reduced-gradient max norm (ε-active set)
        self.dphi = full(0.0)                        # gᵀ(u_try − u) of the current trial
        self.fresh = torch.ones(B, dtype=torch.bool, device=dev)   # next evaluation is accepted as is
        self.n_acc = torch.zeros(B, dtype=torch.long, device=dev)  # accepted steps
        self.slow = torch.zeros(B, dtype=torch.long, device=dev)   # consecutive accepted slow steps
        self.since_al = torch.zeros(B, dtype=torch.long, device=dev)  # evaluations since the last AL update
        self.viol = full(0.0)                        # joint-limit violation at u
        self.f_mark = full(math.inf)                 # objective at the last window mark
        self.modelled = torch.zeros(B, dtype=torch.bool, device=dev)  # started from the curvature model
        self.cur_obj = full(0.0)


def optimise_qn(problem, objective: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], u0: torch.Tensor,
                steps: int = DEFAULT_STEPS, lr: float = FIRST_STEP, tol: float = 1e-6,
                feas_tol: Optional[float] = None, progress: bool = False, history_fn=None, curvature=None,
                fused=None, hand=None, repair: bool = True, loop_ext: Optional[bool] = None) -> OptimiseOutput:
    """Projected BFGS with the augmented-Lagrangian joint-limit term, per request (see the module doc).

    Same arguments and result as :func:`torchmove.generation.optim.adam.optimise`; ``steps`` caps the
    objective evaluations per request, ``lr`` is the max-norm length of the first step when there is no
    curvature model, ``tol`` scales the relative-decrease stopping tests. ``curvature(u (A, J, p), idx) ->
    (A, n, n)``: the initial Hessian model (e.g.
    :func:`~torchmove.generation.objective.gauss_newton_curvature`), None for a multiple of the identity.
    ``fused``: a :class:`~torchmove.generation.objective.FusedObjective` computing the same objective in
    the batch-last layout (then ``objective`` is not called).
    ``hand``: a :class:`~torchmove.generation.optim.hand.HandPenalty` (task-space via-points) or None; its
    term shares the limit penalty's weight and multiplier-update points, and its violation (scaled to the
    feasibility tolerance) counts with the limits' one.
    ``repair``: a request whose best iterate still violates the joint limits by more than the feasibility
    tolerance is moved, joint by joint, to the nearest point that meets them together with the box, rows
    and slab (:func:`~torchmove.generation.limit_repair.repair_limits`; not with task-space via-points).
    ``loop_ext``: the per-iteration bookkeeping in C++ (:func:`_kernel_iteration`) where it applies (None:
    when ``USE_KERNEL_LOOP`` and the kernel is built; False: the PyTorch loop, the reference; True: required).
    """
    B, J, p = u0.shape
    n = J * p
    dtype, device = u0.dtype, u0.device
    feas_tol = feasibility_tol(dtype) if feas_tol is None else feas_tol
    target = 0.5 * feas_tol
    ftol = float(tol) * SLOW_FACTOR
    proj = problem.project(u0)
    empty = proj.empty.any(-1)
    st = _State(proj.x.clone(), MAX_STEP)
    pen = LimitPenalty(problem, B)
    best = BestIterate(st.u, feas_tol)
    converged = torch.zeros(B, dtype=torch.bool, device=device)
    done = empty.clone()
    req_steps = torch.zeros(B, dtype=torch.long, device=device)
    idx = (~done).nonzero().flatten()
    eye = torch.eye(n, dtype=dtype, device=device)
    history = []
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=steps, desc="generate", unit="eval")
    kmod = _loop_module(loop_ext, problem, hand, st.u)
    if kmod is not None:
        kst = _KernelState(st, pen, best, converged, done, req_steps)
    k = 0
    for k in range(1, steps + 1):
        if idx.numel() == 0:
            k -= 1
            break
        A = idx.numel()
        ut = st.u_try.index_select(0, idx)
        wa = pen.w.index_select(0, idx)
        obj, gobj, total, gt, viol = _evaluate(problem, objective, fused, pen, ut, idx, wa, hand, kmod)
        if kmod is not None:
            with torch.no_grad():
                idx = _kernel_iteration(kmod, kst, problem, pen, curvature, k, idx, ut, obj, gobj, total, gt, viol,
                                        lr, tol, ftol, feas_tol, target)
            history.append(history_fn(st.cur_obj) if history_fn is not None else st.cur_obj.mean())
            if bar is not None:
                bar.update(1)
            continue
        with torch.no_grad():
            finite = torch.isfinite(total)
            req_steps[idx] += 1
            best.update(idx, ut, obj, viol)
            # --- line search decision
            fa = st.f.index_select(0, idx)
            fr_ = st.fresh.index_select(0, idx)
            al = st.alpha.index_select(0, idx)
            dp = st.dphi.index_select(0, idx)
            accept = fr_ | (finite & (total <= fa + ARMIJO * dp))
            # --- BFGS update on accepted (non-fresh-start) steps
            # (index_select / index_copy_ on the running rows: the same values as t[idx], less overhead)
            u_cur, go_cur = st.u.index_select(0, idx), st.go.index_select(0, idx)
            n_acc, modelled = st.n_acc.index_select(0, idx), st.modelled.index_select(0, idx)
            s = ut.reshape(A, n) - u_cur.reshape(A, n)
            Hk = _bfgs_update(st.H.index_select(0, idx), s, gobj - go_cur, accept & ~fr_,
                              accept & ~fr_ & (n_acc == 0) & ~modelled, eye)
            # --- accept
            dec = fa - total
            u_new = torch.where(accept[:, None, None], ut, u_cur)
            f_new = torch.where(accept, total, fa)
            fo_new = torch.where(accept, obj, st.fo.index_select(0, idx))
            g_new = torch.where(accept[:, None], gt, st.g.index_select(0, idx))
            go_new = torch.where(accept[:, None], gobj, go_cur)
            # --- inner convergence
            smax = s.abs().amax(-1)
            slow_a = st.slow.index_select(0, idx)
            slow_a = torch.where(accept & ~fr_, torch.where(dec <= ftol * (1 + total.abs()), slow_a + 1,
                                                            torch.zeros_like(slow_a)), slow_a)
            st.slow.index_copy_(0, idx, slow_a)
            # window test: over every WINDOW evaluations the objective must decrease by WINDOW_FACTOR tol
            mark = (req_steps.index_select(0, idx) % WINDOW) == 0
            fcur = torch.where(accept, total, fa)
            f_mark = st.f_mark.index_select(0, idx)
            stalled = mark & (f_mark - fcur <= WINDOW_FACTOR * float(tol) * (1 + fcur.abs())) & ~fr_
            st.f_mark.index_copy_(0, idx, torch.where(mark, fcur, f_mark))
            small_step = accept & ~fr_ & ((smax <= XTOL) | (slow_a >= SLOW_STEPS))
            # the line search cannot decrease the objective any further (rounding floor) or gives up
            ls_fail = ~accept & ((al <= ALPHA_MIN) | (dp.abs() <= FLOOR * (1 + fa.abs())))
            # --- active set at the (new) current point
            eps = st.pg_last.index_select(0, idx).clamp(min=ACTIVE_EPS, max=ACTIVE_EPS_MAX)
            act = active_set(problem, u_new, g_new.reshape(A, J, p), idx, eps)
            Pg = act.pg.reshape(A, n)
            st.pg_last.index_copy_(0, idx, Pg.abs().amax(-1))
            gsmall = Pg.abs().amax(-1) <= GTOL * (1 + f_new.abs())
            # --- initial matrix on a fresh start of a request that has no curvature yet
            init = accept & fr_ & (n_acc == 0)
            gm = Pg.abs().amax(-1)
            c0 = torch.where(gm > 0, gm / lr, torch.ones_like(gm))
            Hk = torch.where(init[:, None, None], eye * c0[:, None, None], Hk)
            if curvature is not None and k == 1:   # every request starts (fresh) at the first evaluation
                Hc = curvature(u_new, idx)
                Hk = torch.where((init & torch.isfinite(Hc).all(-1).all(-1))[:, None, None], Hc, Hk)
                st.modelled.index_copy_(0, idx, modelled | init)
            viol_cur = torch.where(accept, viol, st.viol.index_select(0, idx))   # violation at the current point
            st.viol.index_copy_(0, idx, viol_cur)
            # --- KKT step with the penalty's exact Hessian on the rows that have a penalty term
            hr = ((viol_cur > 0) | pen.nu_any.index_select(0, idx)).nonzero().flatten()
            Ht = Hk
            if hr.numel() > 0:
                gcon_h = problem.constraint(problem.q(u_new[hr], idx[hr]), idx[hr])
                nu_h = pen.nu[idx[hr]]
                Ht = Hk.clone()
                Ht[hr] = Hk[hr] + pen.hessian(gcon_h, wa[hr], nu_h)
            if hand is not None:   # its Gauss-Newton Hessian at the current point
                Ht = Ht + hand.evaluate(u_new, idx, wa, hessian=True)[3]
            # --- step radius: shrinks to the length of a step accepted after backtracking, grows after a
            # full step that the radius had cut (no repeated long rejected trials in a bad model)
            rad = st.radius.index_select(0, idx)
            d_cur = st.d.index_select(0, idx)
            was_cut = d_cur.abs().amax(-1) >= rad * (1 - 1e-9)
            moved = accept & ~fr_
            rad = torch.where(moved & (al < 1), smax.clamp(min=RADIUS_MIN).minimum(rad), rad)
            rad = torch.where(moved & (al >= 1) & was_cut, (rad * RADIUS_GROWTH).clamp(max=RADIUS_MAX), rad)
            st.radius.index_copy_(0, idx, rad)
            dn = newton_step(problem, u_new, g_new, Ht, act, idx, rad=rad)   # capped to the radius
            # --- state of each request: inner converged -> AL update or finish
            inner = (accept & (small_step | gsmall)) | ls_fail | stalled
            since = st.since_al.index_select(0, idx) + 1
            # within the feasibility tolerance and the last multiplier update no longer reduced the
            # violation (by AL_STALL): more updates only grow the penalty, the request is done
            last_viol = pen.last_viol.index_select(0, idx)
            stalled_al = (viol_cur <= feas_tol) & (viol_cur > AL_STALL * last_viol)
            infeas = (viol_cur > target) & ~stalled_al
            # multiplier update at inner convergence, or after INNER_MAX evaluations while infeasible
            al_upd = (inner | (since >= INNER_MAX)) & infeas & (wa < PENALTY_MAX)
            st.since_al.index_copy_(0, idx, torch.where(al_upd, torch.zeros_like(since), since))
            # the rows that update their multipliers (rare: a request's inner convergence while infeasible);
            # one synchronisation for both places below, worth it: the step of those rows is recomputed
            ai = al_upd.nonzero().flatten()
            any_upd = ai.numel() > 0
            if any_upd:   # al_upd rows are infeasible, so they are among hr
                sel = al_upd[hr]
                ri = idx[hr[sel]]
                nu_r = pen.updated_multipliers(gcon_h[sel], wa[hr[sel]], nu_h[sel])
                pen.nu[ri] = nu_r
                pen.nu_any[ri] = (nu_r > 0).flatten(1).any(-1)
                if hand is not None:
                    hand.update_multipliers(u_new[ai], idx[ai], wa[ai])
            w_new = pen.grown(wa, al_upd & (viol_cur > 0.25 * last_viol))
            pen.last_viol.index_copy_(0, idx, torch.where(al_upd, viol_cur, last_viol))
            finish = inner & ~al_upd
            converged.index_copy_(0, idx, finish & ~infeas)
            # --- next trial: the new step after an accepted one, a backtracked one after a rejection
            al_next = torch.where(accept, torch.ones_like(al), _backtrack(al, total, fa, dp, finite))
            d_next = torch.where(accept[:, None], dn, d_cur)
            base = u_new
            d_next, trial, dphi_next = _project_and_fall_back(problem, base, g_new, d_next, al_next, rad, idx,
                                                              accept)
            # AL update: the penalised objective, its gradient and the step at the current point with the
            # new multipliers / weight in closed form (the objective part is unchanged: no re-evaluation)
            if any_upd:
                ri = idx[ai]
                ua_ = u_new[ai]
                qa = problem.q(ua_, ri)
                nu_a = pen.nu[ri]
                w_a = w_new[ai]
                pv, gpq = pen.value_and_grad(qa, ri, w_a, nu_a)
                f_new = f_new.clone()
                g_new = g_new.clone()
                f_new[ai] = fo_new[ai] + pv
                g_new[ai] = go_new[ai] + problem.grad_u(gpq).reshape(-1, n)
                Ht_a = Hk[ai] + pen.hessian(problem.constraint(qa, ri), w_a, nu_a)
                if hand is not None:
                    hv, hg, _, hH = hand.evaluate(ua_, ri, w_a, hessian=True)
                    f_new[ai] = f_new[ai] + hv
                    g_new[ai] = g_new[ai] + hg
                    Ht_a = Ht_a + hH
                ga = g_new[ai]
                act_a = active_set(problem, ua_, ga.reshape(-1, J, p), ri, eps[ai])
                ra = rad[ai]
                dn_a = newton_step(problem, ua_, ga, Ht_a, act_a, ri, rad=ra)
                one = torch.ones_like(ra)
                dn_a, tr_a, dp_a = _project_and_fall_back(problem, ua_, ga, dn_a, one, ra, ri,
                                                          torch.ones_like(ra, dtype=torch.bool))
                d_next = d_next.clone()
                trial = trial.clone()
                dphi_next = dphi_next.clone()
                al_next = al_next.clone()
                d_next[ai] = dn_a
                trial[ai] = tr_a
                dphi_next[ai] = dp_a
                al_next[ai] = 1.0
                st.f_mark[ri] = math.inf        # the window test restarts with the new penalty
                st.slow[ri] = 0
            # a trial that does not move (direction ~ 0 after projection) ends the inner iteration
            nomove = ~al_upd & ((trial - base).abs().amax((-2, -1)) == 0)
            finish = finish | (nomove & ~infeas)
            converged.index_copy_(0, idx, converged.index_select(0, idx) | (nomove & ~infeas))
            # --- write back
            st.u.index_copy_(0, idx, u_new)
            st.f.index_copy_(0, idx, f_new)
            st.fo.index_copy_(0, idx, fo_new)
            st.g.index_copy_(0, idx, g_new)
            st.go.index_copy_(0, idx, go_new)
            st.H.index_copy_(0, idx, Hk)
            st.d.index_copy_(0, idx, d_next)
            st.alpha.index_copy_(0, idx, al_next)
            st.dphi.index_copy_(0, idx, dphi_next)
            st.fresh.index_copy_(0, idx, torch.zeros_like(al_upd))
            st.n_acc.index_copy_(0, idx, n_acc + (accept & ~fr_).long())
            pen.w.index_copy_(0, idx, w_new)
            st.u_try.index_copy_(0, idx, trial)
            st.cur_obj.index_copy_(0, idx, fo_new)
            gave_up = inner & infeas & (wa >= PENALTY_MAX)
            done.index_copy_(0, idx, finish | gave_up | (nomove & infeas & (wa >= PENALTY_MAX)))
            history.append(history_fn(st.cur_obj) if history_fn is not None else st.cur_obj.mean())
            if bar is not None:
                bar.update(1)
            idx = idx[~done.index_select(0, idx)]
    if bar is not None:
        bar.close()
    if repair and hand is None:
        _repair(problem, objective, fused, pen, best, empty, st.u, curvature)
    # a request that is still running at the step cap keeps its best iterate
    hist = [float(h) for h in torch.stack(history).tolist()] if history else []
    return OptimiseOutput(u=best.u, objective=best.objective, violation=best.violation, empty=empty,
                          converged=converged, steps=k, request_steps=req_steps, history=hist)


USE_KERNEL_LOOP = True   # the C++ per-iteration bookkeeping where it applies (False: the PyTorch loop everywhere)

# the flags / values / state order of _qn.cpp's qn_loop_a / qn_loop_b (enum Flag, Val, St there)
(F_ACCEPT, F_FRESH, F_FINITE, F_INNER, F_HR, F_INIT, F_INFEAS, F_FINISH, F_GAVEUP, F_ALUPD, F_PY) = range(11)
N_FLAGS = 11
(V_AL, V_TOTAL, V_FA, V_DP, V_VIOL, V_EPS, V_WA) = range(7)
N_VALS = 7


def _loop_module(loop_ext, problem, hand, u):
    """The C++ module for :func:`_kernel_iteration` if the loop is to use it: CPU float32/64, no via-points,
    at most ``KERNEL_MAX_JOINTS`` joints, no task-space via-point term, not the continued optimisation
    after a limit repair (its trials are projected onto the joint limits too). ``loop_ext`` as in
    :func:`optimise_qn`."""
    if loop_ext is False or (loop_ext is None and not USE_KERNEL_LOOP):
        return None
    applies = hand is None and not getattr(problem, "exact_limits", False) and _kernel_applies(problem)
    if not applies:
        if loop_ext:
            raise RuntimeError("optimise_qn(loop_ext=True): the C++ loop covers CPU problems without via-points "
                               f"or a hand term, with at most {KERNEL_MAX_JOINTS} joints")
        return None
    return _ext_module(loop_ext, u, name="optimise_qn")


class _KernelState:
    """The full-B state tensors in the order of _qn.cpp's ``St`` (shared with :class:`_State` and the
    others: the kernel writes them in place), and the kernel's per-request scratch."""

    def __init__(self, st, pen, best, converged, done, req_steps):
        B, J, p = st.u.shape
        n = J * p
        dt, dev = st.u.dtype, st.u.device
        self.flags = torch.zeros(B, N_FLAGS, dtype=torch.bool, device=dev)
        self.vals = torch.zeros(B, N_VALS, dtype=dt, device=dev)
        self.free = torch.zeros(B, J, p, dtype=torch.bool, device=dev)
        self.at_lo = torch.zeros(B, J, p, dtype=torch.bool, device=dev)
        self.at_hi = torch.zeros(B, J, p, dtype=torch.bool, device=dev)
        self.bind_s = torch.zeros(B, J, dtype=torch.bool, device=dev)
        self.su = torch.zeros(B, J, dtype=dt, device=dev)
        self.sc = torch.zeros(B, J, dtype=dt, device=dev)
        self.n_updates = 0    # multiplier updates in the kernel, trials left to Python (tests, profiling)
        self.n_python = 0
        self.st, self.pen, self.best = st, pen, best
        self.converged, self.done, self.req_steps = converged, done, req_steps
        self.list = [st.u, st.f, st.fo, st.g, st.go, st.H, st.d, st.alpha, st.radius, st.pg_last, st.dphi, st.fresh,
                     st.n_acc, st.slow, st.since_al, st.viol, st.f_mark, st.modelled, st.cur_obj, st.u_try, req_steps,
                     converged, done, best.u, best.objective, best.violation, best.feasible, pen.w, pen.last_viol,
                     pen.nu_any, self.flags, self.vals, self.free, self.at_lo, self.at_hi, self.bind_s, self.su,
                     self.sc]


def _kernel_iteration(mod, ks, problem, pen, curvature, k, idx, ut, obj, gobj, total, gt, viol, lr, tol, ftol,
                      feas_tol, target):
    """One iteration of :func:`optimise_qn` after the evaluation (the same steps as the PyTorch loop body,
    in the same order), per request in C++ in place on the full-B state (two calls; the penalty's exact
    Hessian and the multiplier updates included). What stays in Python are the rare branches, each behind
    a test of a number the kernel returns (no work when it is 0): the curvature model at k == 1 and the
    trials whose offset slab needs projection.py's slab solve. Returns the rows still running."""
    st = ks.st
    box_scale = problem.box_scale
    mod.qn_loop_a(idx, ut, obj, gobj, total, gt, viol, ks.list, problem.lo_u, problem.hi_u, box_scale,
                  problem.a_u, problem.g_u, problem.s_lo, problem.s_hi, float(lr), float(tol), float(ftol),
                  float(feas_tol))
    if curvature is not None and k == 1:   # every request starts (fresh) at the first evaluation
        init = ks.flags[idx, F_INIT]
        Hc = curvature(st.u[idx], idx)
        ok = init & torch.isfinite(Hc).all(-1).all(-1)
        st.H[idx[ok]] = Hc[ok]
        st.modelled[idx] = st.modelled[idx] | init
    keep, n_al, n_py = mod.qn_loop_b(idx, ks.list, pen.nu, problem.lo_u, problem.hi_u, box_scale, problem.a_u,
                                     problem.g_u, problem.r, problem.s_lo, problem.s_hi, problem.D, problem.base,
                                     problem.q_start, problem.low, problem.high, float(feas_tol), float(target))
    ks.n_updates += n_al
    if n_py == 0:
        return keep
    ks.n_python += n_py
    _kernel_trials(ks, problem, idx[ks.flags[idx, F_PY]])
    return idx[~ks.done[idx]]


def _kernel_trials(ks, problem, ri):
    """The rows ri of :func:`_kernel_iteration` whose trial needs the slab solve of projection.py: the trial,
    the descent fallback and the no-move test by the PyTorch code (the kernel has set their next direction
    and step)."""
    st = ks.st
    base = st.u[ri]
    fl = ks.flags[ri]
    upd = fl[:, F_ALUPD]
    d, trial, dphi = _project_and_fall_back(problem, base, st.g[ri], st.d[ri], st.alpha[ri], st.radius[ri], ri,
                                            fl[:, F_ACCEPT] | upd)
    st.d[ri] = d
    st.u_try[ri] = trial
    st.dphi[ri] = dphi
    infeas, finish, gave_up = fl[:, F_INFEAS], fl[:, F_FINISH], fl[:, F_GAVEUP]
    nomove = ~upd & ((trial - base).abs().amax((-2, -1)) == 0)
    ks.converged[ri] = ks.converged[ri] | (nomove & ~infeas)
    ks.done[ri] = finish | (nomove & ~infeas) | gave_up | (nomove & infeas & (ks.vals[ri, V_WA] >= PENALTY_MAX))


def _repair(problem, objective, fused, pen, best, empty, last, curvature=None, continue_steps=CONTINUE_STEPS):
    """Exact joint limits for the requests whose best iterate violates them beyond the feasibility
    tolerance: the nearest point of the whole constraint set (per violating joint) to the last iterate
    ``last`` (B, J, p) (the optimiser's own end point; the least-violation iterate can be a much worse
    early one) and to the best iterate, each evaluated once and offered to the best iterate (a feasible
    point wins over every infeasible one, then the objective)."""
    rows = (~best.feasible & ~empty).nonzero().flatten()
    if rows.numel() == 0:
        return
    for start in (last[rows], best.u[rows].clone()):
        u_r, moved = repair_limits(problem, start, rows)
        sel = moved.any(-1).nonzero().flatten()
        if sel.numel() == 0:
            continue
        ri = rows[sel]
        obj, _, _, _, viol = _evaluate(problem, objective, fused, pen, u_r[sel], ri, pen.w[ri])
        best.update(ri, u_r[sel], obj.detach(), viol)
    # continued optimisation from the repaired points inside the whole set: every trial point is
    # projected onto it (the nearest point meeting the limits too), so every iterate meets them
    ri = rows[best.feasible[rows]]
    if continue_steps <= 0 or ri.numel() == 0:
        return
    sub = problem.rows_of(ri)
    sub.exact_limits = True
    obj_sub = None if objective is None else (lambda q, i: objective(q, ri[i]))
    cur_sub = None if curvature is None else (lambda u, i: curvature(u, ri[i]))
    out = optimise_qn(sub, obj_sub, best.u[ri].clone(), steps=continue_steps, fused=fused, repair=False,
                      curvature=cur_sub)
    best.update(ri, out.u, out.objective, out.violation)


def _evaluate(problem, objective, fused, pen, ut, idx, wa, hand=None, kern=None):
    """Objective, penalised objective and their gradients (A, n) at the trial points ut (A, J, p), and
    the joint-limit violation (A,). The penalty is exactly 0 (value, gradient, Hessian) while no limit is
    violated and ν = 0, so it is only computed on the other rows. ``kern``: the C++ module of the kernel
    loop; with the fused objective the violation and the penalty rows then take one call of it
    (``qn_eval_penalty``, per request; the same values to rounding, no synchronisation)."""
    A, J, p = ut.shape
    n = J * p
    if fused is not None and kern is not None:
        with torch.no_grad():
            qT = problem.q_T(ut, idx)
            obj, gqT = fused.value_and_grad(qT)
            gobj = problem.grad_u_T(gqT).reshape(A, n)
            total, gt, viol = kern.qn_eval_penalty(qT, gqT, obj.detach(), gobj, idx, wa, pen.nu, pen.nu_any,
                                                   problem.low, problem.high, problem.D)
        return obj.detach(), gobj, total, gt, viol   # (the kernel loop never runs with a hand term)
    if fused is not None:   # the fused batch-last objective (layout (J, M, A), no autograd graph)
        with torch.no_grad():
            qT = problem.q_T(ut, idx)
            viol = problem.violation_T(qT, idx)
            pr = ((viol > 0) | pen.nu_any[idx]).nonzero().flatten()   # the penalty rows (one synchronisation)
        obj, gqT = fused.value_and_grad(qT)
    else:
        with torch.no_grad():
            qv = problem.q(ut, idx)
            viol = problem.violation(qv, idx)
            pr = ((viol > 0) | pen.nu_any[idx]).nonzero().flatten()
        # the objective is differentiated w.r.t. q, then mapped to u (q is linear in u); with grad mode on
        # whatever the caller's (generate inside torch.no_grad() must work as the fused path does)
        with torch.enable_grad():
            qg = qv.detach().requires_grad_(True)
            obj = objective(qg, idx)
            (gq,) = torch.autograd.grad(obj.sum(), qg)
    with torch.no_grad():
        obj = obj.detach()
        if fused is not None:
            gobj = problem.grad_u_T(gqT).reshape(A, n)
        else:
            gq = torch.nan_to_num(gq, nan=0.0, posinf=0.0, neginf=0.0)
            gobj = problem.grad_u(gq).reshape(A, n)
        total, gt = obj, gobj
        if pr.numel() > 0:   # the penalty on every row would cost ~40 % of an objective evaluation
            if fused is not None:
                q_pr, gq_pr = qT[:, :, pr].permute(2, 1, 0), gqT[:, :, pr].permute(2, 1, 0)
            else:
                q_pr, gq_pr = qv[pr], gq[pr]
            pv, gpq = pen.value_and_grad(q_pr, idx[pr], wa[pr], pen.nu[idx[pr]])
            total = obj.clone()
            total[pr] = obj[pr] + pv
            gt = gobj.clone()
            gt[pr] = problem.grad_u(gq_pr + gpq).reshape(-1, n)
    if hand is not None:   # the hand via-point term on every row (gobj stays the objective's: BFGS models it)
        hv, hg, hviol = hand.evaluate(ut, idx, wa)
        total = total + hv
        gt = gt + hg
        viol = torch.maximum(viol, hviol)
    return obj, gobj, total, gt, viol


def _bfgs_update(Hk, s, y, upd0, rescale, eye, ext=None):
    """Powell-damped BFGS update of the models Hk (A, n, n) with steps s and gradient changes y (A, n) on
    the rows ``upd0``; on ``rescale`` rows (the first step without a curvature model) the initial matrix
    is first re-scaled to yᵀy / sᵀy (Nocedal & Wright 6.20). On CPU one call of the C++ kernel when it is
    available (per request, fixed order); ``ext=False`` forces the PyTorch code below (the reference)."""
    mod = _ext_module(ext, Hk, s, y, name="_bfgs_update")
    if mod is not None:
        return mod.qn_bfgs_update(Hk, s, y, upd0, rescale)
    sy = _dot(s, y)
    yy = _dot(y, y)
    ss = _dot(s, s)
    okscale = rescale & (sy > 0) & (yy > 0)
    scl = torch.where(okscale, yy / torch.where(okscale, sy, torch.ones_like(sy)), torch.ones_like(sy))
    Hk = torch.where(okscale[:, None, None], eye * scl[:, None, None], Hk)
    Hs = _mv(Hk, s)
    sHs = _dot(s, Hs)
    upd = upd0 & (ss > 0) & (sHs > 0)
    # Powell damping keeps the matrix positive definite
    theta = torch.where(sy >= 0.2 * sHs, torch.ones_like(sy),
                        0.8 * sHs / torch.where(sHs - sy != 0, sHs - sy, torch.ones_like(sy)))
    r = theta[:, None] * y + (1 - theta[:, None]) * Hs
    sr = _dot(s, r)
    upd = upd & (sr > 0)
    sHs_s = torch.where(upd, sHs, torch.ones_like(sHs))
    sr_s = torch.where(upd, sr, torch.ones_like(sr))
    Hnew = Hk - Hs[:, :, None] * Hs[:, None, :] / sHs_s[:, None, None] + r[:, :, None] * r[:, None, :] / sr_s[:, None, None]
    return torch.where(upd[:, None, None], Hnew, Hk)


def _backtrack(al, total, fa, dp, finite):
    """Step (A,) of the retry after a rejected trial: safeguarded quadratic interpolation (in [0.1, 0.5] α)."""
    curv = total - fa - dp
    a_q = torch.where(curv > 0, -dp * 0.5 / torch.where(curv > 0, curv, torch.ones_like(curv)),
                      0.5 * torch.ones_like(curv))
    a_q = torch.where(finite, a_q, 0.1 * torch.ones_like(a_q))
    return al * a_q.clamp(0.1, 0.5)


def _project_and_fall_back(problem, base, g, d, al, rad, idx, check):
    """Trial points ``Proj(base + al d)`` (A, J, p) and their predicted change ``gᵀ(trial − base)`` (A,);
    on the ``check`` rows where the projected step is not a descent direction, :func:`_fallback_step`
    instead. Returns (direction (A, n), trial, predicted change)."""
    A, J, p = base.shape
    n = J * p
    trial = _project_trial(problem, base + al[:, None, None] * d.reshape(A, J, p), idx)
    dphi = _dot(g, (trial - base).reshape(A, n))
    si = (check & (dphi >= 0)).nonzero().flatten()
    if si.numel() > 0:   # only those rows (rare; one synchronisation)
        d_s, tr_s, dp_s = _fallback_step(problem, base[si], g[si], d[si], rad[si], idx[si])
        d = d.clone()
        d[si] = d_s
        trial = trial.clone()
        trial[si] = tr_s
        dphi = dphi.clone()
        dphi[si] = dp_s
    return d, trial, dphi


def _project_trial(problem, y, idx):
    """:meth:`Problem.project` of trial points y (A, J, p), computed only where a point leaves the box or
    a slab or drifts off an equality row by more than rounding (the others are feasible as they are:
    steps keep the hyperplanes to rounding): without via-points per (request, joint), each joint's
    projection being its own problem; with them per request."""
    lo, hi = problem.box(idx)
    a, gs = problem.a_u, problem.g_u
    tol = 8 * torch.finfo(y.dtype).eps
    r = problem.r[idx]
    ay = (a * y).sum(-1)
    gy = (gs * y).sum(-1)
    ok = (((y >= lo) & (y <= hi)).all(-1) & (gy >= problem.s_lo[idx]) & (gy <= problem.s_hi[idx])
          & ((ay - r).abs() <= tol * ((a * y).abs().sum(-1) + r.abs() + 1.0)))
    if problem.n_via > 0:   # and the via-point rows
        E, e = problem.via_E[idx], problem.via_e[idx]
        Ey = E * y[..., None, :]
        ok = ok & ((Ey.sum(-1) - e).abs() <= tol * (Ey.abs().sum(-1) + e.abs() + 1.0)).all(-1)
    out = y
    if problem.n_via == 0:   # per (request, joint): only the joints that need it (each is its own problem)
        ra, ja = (~ok).nonzero().unbind(-1)
        if ra.numel() > 0:
            out = y.clone()
            s_lo, s_hi = problem.s_lo[idx], problem.s_hi[idx]
            lo_p, hi_p = (lo[ja], hi[ja]) if lo.dim() == 2 else (lo[ra, ja], hi[ra, ja])
            args = (y[ra, ja], a[ja], r[ra, ja], gs[ja], s_lo[ra, ja], s_hi[ra, ja], lo_p, hi_p)
            mod = _ext_module(None, y)
            if mod is None:
                out[ra, ja] = project_box_hyperplane_slab(*args).x
            else:   # the kernel; the pairs whose slab binds (or whose set is empty) by projection.py
                x, need = mod.qn_project_pairs(*args)
                nr = need.nonzero().flatten()
                if nr.numel() > 0:
                    x[nr] = project_box_hyperplane_slab(*(t[nr] for t in args)).x
                out[ra, ja] = x
    else:
        rows = (~ok.all(-1)).nonzero().flatten()
        if rows.numel() > 0:
            out = y.clone()
            out[rows] = problem.project(y[rows], idx[rows]).x
    if getattr(problem, "exact_limits", False):   # the continued optimisation after a limit repair
        out = repair_limits(problem, out, idx)[0]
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
    lo, hi = problem.box(idx)
    up = torch.where(dj > tiny, (hi - u) / torch.where(dj > tiny, dj, torch.ones_like(dj)), inf)
    dn = torch.where(dj < -tiny, (lo - u) / torch.where(dj < -tiny, dj, -torch.ones_like(dj)), inf)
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


def _mv(A: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """(A, n, n) @ (A, n) -> (A, n) (per-matrix products: a row's result does not depend on the others)."""
    return torch.matmul(A, x[..., None])[..., 0]


def _dot(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return (x * y).sum(-1)
