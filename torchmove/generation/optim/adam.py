"""Projected Adam for generation (``method="adam"``), per request.

Adam runs in an orthonormal basis of each joint's goal-hyperplane directions (``Problem.N``): a
per-coordinate (sign-like) Adam step taken directly in the weights would mostly point across the
hyperplane and be undone by the projection. ``lr`` (in normalised weights) is halved per request after
``PATIENCE`` steps without relative improvement ``tol``; every request ends with a polish in which the
momentum step is normalised by one scalar (Adam's diagonal preconditioning followed by a Euclidean
projection does not stop exactly at the constrained optimum when weight bounds are active) until that
step is below ``POLISH_LR_END lr`` (or ``POLISH_STEPS`` steps). The joint limits enter through the shared
augmented Lagrangian (:class:`~torchmove.generation.optim.penalty.LimitPenalty`), whose multipliers are
updated at every plateau and whose weight grows while the violation does not shrink.
"""
from __future__ import annotations

import math
from typing import Callable, Optional

import torch

from ..problem import feasibility_tol
from .best import BestIterate, OptimiseOutput
from .penalty import PENALTY_MAX, LimitPenalty

__all__ = ["optimise", "DEFAULT_STEPS", "DEFAULT_LR"]

DEFAULT_STEPS = 1500
DEFAULT_LR = 0.5            # in box-normalised weights (the box is [-1, 1]): large first steps find the
                            # better basins, then halved on stalls
BETAS = (0.9, 0.99)
ADAM_EPS = 1e-12
PATIENCE = 15               # steps without relative improvement > tol before the lr is halved
LR_MIN_FACTOR = 1e-3        # polish starts once lr <= lr0 * LR_MIN_FACTOR
LR_INFEASIBLE_FLOOR = 0.02  # (x lr0) lower bound of the step size while the joint limits are violated
CHECK_EVERY = 10            # finished requests are dropped every this many steps
POLISH_STEPS = 300          # at most this many isotropic (projected-gradient-like) steps end every request
POLISH_LR = 1e-2            # (x lr0) their initial step, halved on stalls like Adam's
POLISH_LR_END = 1e-5        # (x lr0) polish ends when the step is this small


def optimise(problem, objective: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
             u0: torch.Tensor, steps: int = DEFAULT_STEPS, lr: float = DEFAULT_LR, tol: float = 1e-6,
             feas_tol: Optional[float] = None, progress: bool = False, history_fn=None,
             hand=None) -> OptimiseOutput:
    """Projected Adam (tangent coordinates) with an augmented-Lagrangian joint-limit term, per request.

    Args:
        problem: the constraint description (:class:`Problem`).
        objective: ``objective(q, idx) -> (A,)`` cost to minimise for trajectories q (A, M, J) of the
            requests idx (A,) (indices into the batch); must be row-independent and differentiable.
        u0: (B, J, p) initial normalised weights (projected here).
        steps: maximum number of iterations. lr: initial step size (normalised weights).
        tol: relative improvement below which a step counts as "no progress" (for the lr decay).
        feas_tol: joint-limit tolerance (rad); default 1e-4 (float64) / 1e-3 (float32).
        history_fn: maps the (B,) current objective to the value logged per step (default: its mean).
        hand: a :class:`~torchmove.generation.optim.hand.HandPenalty` (task-space via-points) or None: its
            term shares the limit penalty's weight and plateau updates.
    """
    B = u0.shape[0]
    dtype, device = u0.dtype, u0.device
    M, J = problem.base.shape
    feas_tol = feasibility_tol(dtype) if feas_tol is None else feas_tol
    target = 0.5 * feas_tol
    b1, b2 = BETAS
    proj = problem.project(u0)
    u = proj.x.clone()
    empty = proj.empty.any(-1)
    m = torch.zeros_like(u)
    v = torch.zeros_like(u)
    lr_b = torch.full((B,), float(lr), dtype=dtype, device=device)
    pen = LimitPenalty(problem, B)
    w, nu, last_viol = pen.w, pen.nu, pen.last_viol
    ref = torch.full((B,), math.inf, dtype=dtype, device=device)
    stall = torch.zeros(B, dtype=torch.long, device=device)
    best = BestIterate(u, feas_tol)
    cur_obj = torch.zeros(B, dtype=dtype, device=device)
    converged = torch.zeros(B, dtype=torch.bool, device=device)
    done = torch.zeros(B, dtype=torch.bool, device=device)
    req_steps = torch.zeros(B, dtype=torch.long, device=device)
    polish = torch.zeros(B, dtype=torch.bool, device=device)
    pol_steps = torch.zeros(B, dtype=torch.long, device=device)
    idx = torch.arange(B, device=device)
    history = []
    lr_min = float(lr) * LR_MIN_FACTOR
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=steps, desc="generate", unit="step")
    k = 0
    for k in range(1, steps + 1):
        ua = u[idx].detach().requires_grad_(True)
        q = problem.q(ua, idx)
        obj = objective(q, idx)
        wa, nua = w[idx], nu[idx]
        total = obj + pen.value(q, idx, wa, nua)
        (grad,) = torch.autograd.grad(total.sum(), ua)
        with torch.no_grad():
            obj = obj.detach()
            total = total.detach()
            gcon = problem.constraint(q.detach(), idx)
            viol = gcon.clamp(min=0).amax((-3, -2, -1))
            grad_u = torch.nan_to_num(grad, nan=0.0, posinf=0.0, neginf=0.0)
            if hand is not None:   # task-space via-points: closed-form term, same weight and update points
                hv, hg, hviol = hand.evaluate(ua.detach(), idx, wa)
                total = total + hv
                grad_u = grad_u + hg.reshape(grad_u.shape)
                viol = torch.maximum(viol, hviol)
            N = problem.tangent(idx)
            grad = (N * grad_u[..., None]).sum(-2)                        # tangent coordinates
            best.update(idx, ua.detach(), obj, viol)
            cur_obj[idx] = obj
            req_steps[idx] += 1
            # --- Adam step in tangent coordinates (per element; every active request started at step 1)
            ma = b1 * m[idx] + (1 - b1) * grad
            va = b2 * v[idx] + (1 - b2) * grad * grad
            mhat = ma / (1 - b1 ** k)
            vhat = va / (1 - b2 ** k)
            lra = lr_b[idx]
            step = lra[:, None, None] * mhat / (vhat.sqrt() + ADAM_EPS)
            step_u = (N * step[..., None, :]).sum(-1)
            # --- polish phase: Adam's per-coordinate preconditioner followed by a Euclidean projection does
            # not stop exactly at the constrained optimum when weight bounds are active (its fixed points
            # are not the KKT points). Each request therefore ends with the same momentum step normalised
            # by one scalar per request (the RMS of its second moments): the step is then along the
            # (momentum) gradient, whose projected fixed points are the KKT points. No data-dependent step
            # length rule (such as Barzilai-Borwein, which amplifies rounding differences chaotically).
            pol = polish[idx]
            if bool(pol.any()):
                rms = vhat.mean((-2, -1), keepdim=True).sqrt()
                step_iso = lra[:, None, None] * mhat / (rms + ADAM_EPS)
                step_u = torch.where(pol[:, None, None], (N * step_iso[..., None, :]).sum(-1), step_u)
                pol_steps[idx] += pol.long()
            pa = problem.project(ua.detach() - step_u, idx)
            u[idx] = pa.x
            m[idx] = ma
            v[idx] = va
            # --- plateau events of the penalised objective
            r_ = ref[idx]
            improved = total < r_ - tol * (1 + total.abs())
            ref_new = torch.where(improved, total, torch.minimum(r_, total))
            st = torch.where(improved, torch.zeros_like(stall[idx]), stall[idx] + 1)
            event = st >= PATIENCE
            infeas = viol > target
            # infeasible at a plateau: multiplier update, penalty growth when the violation did not
            # shrink enough; feasible (or penalty exhausted): halve the step size
            upd = event & infeas
            # PHR multiplier update at every plateau (also shrinks the multipliers of inactive limits)
            nu[idx] = torch.where(event[:, None, None, None], pen.updated_multipliers(gcon, wa, nua), nua)
            if hand is not None and bool(event.any()):
                ev = event.nonzero().flatten()
                hand.update_multipliers(ua.detach()[ev], idx[ev], wa[ev])
            grow = upd & (viol > 0.25 * last_viol[idx]) & (wa < PENALTY_MAX)
            w[idx] = pen.grown(wa, grow)
            last_viol[idx] = torch.where(upd, viol, last_viol[idx])
            halve = event & (~infeas | (wa >= PENALTY_MAX))
            lr_new = torch.where(halve, 0.5 * lra, lra)
            # a stall while infeasible also means the step is too long for the current subproblem
            lr_new = torch.where(upd & ~halve, torch.maximum(0.5 * lra, torch.full_like(lra, LR_INFEASIBLE_FLOOR * lr)),
                                 lr_new)
            lr_b[idx] = lr_new
            ref[idx] = torch.where(event, torch.full_like(r_, math.inf), ref_new)
            stall[idx] = torch.where(event, torch.zeros_like(st), st)
            lr_small = lr_b[idx] <= lr_min
            give_up = lr_small & infeas & (w[idx] >= PENALTY_MAX)
            entering = lr_small & ~give_up & ~polish[idx]
            polish[idx] = polish[idx] | entering
            lr_b[idx] = torch.where(entering, torch.full_like(lra, POLISH_LR * lr), lr_b[idx])
            finished = polish[idx] & ((pol_steps[idx] >= POLISH_STEPS) | (lr_b[idx] <= POLISH_LR_END * lr))
            converged[idx] = finished & ~infeas
            done[idx] = finished | give_up | empty[idx]
            history.append(history_fn(cur_obj) if history_fn is not None else cur_obj.mean())
            if bar is not None:
                bar.update(1)
            if k % CHECK_EVERY == 0 or k == steps:
                keep = ~done[idx]
                if not bool(keep.all()):
                    idx = idx[keep]
                if bar is not None:
                    bar.set_postfix(active=int(idx.numel()))
                if idx.numel() == 0:
                    break
    if bar is not None:
        bar.close()
    hist = [float(h) for h in torch.stack(history).tolist()] if history else []
    return OptimiseOutput(u=best.u, objective=best.objective, violation=best.violation, empty=empty, converged=converged,
                          steps=k, request_steps=req_steps, history=hist)
