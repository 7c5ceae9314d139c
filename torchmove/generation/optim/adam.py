"""Projected Adam for generation (``method="adam"``), per request.

Coordinates. Adam runs in tangent coordinates z: a step dz moves the normalised weights by ``du = T dz``,
T (n, n) with columns spanning each joint's goal-hyperplane directions (``Problem.N``; a per-coordinate
Adam step taken directly in the weights would mostly point across the hyperplane and be undone by the
projection). With a ``curvature`` C shared by all requests (``generate`` passes the Gauss-Newton / Fisher
matrix of the HMM objective at the primitive's mean movement,
:func:`~torchmove.generation.objective.gauss_newton_curvature`), the first phase runs in C's eigenbasis on
the tangent space, scaled by ``λ^(−power)`` (eigenvalues floored at ``EIG_FLOOR`` times the largest;
``power`` 0 = a rotation, 0.5 = whitening, ``Tᵀ C T = I``; default ``CURVATURE_POWER`` = 0.25). Adam's
per-coordinate normalisation is a diagonal preconditioner, and in the eigenbasis that diagonal is aligned
with the objective's principal curvatures: on the hand-raising requests the mean number of steps drops
from ~160 to ~110 (README). A preconditioned step followed by the Euclidean projection has fixed points off
the constrained optimum where box bounds are active, so once that phase is solved (to the looser
``FIRST_PHASE_STOP`` x the tolerance) a request goes on in the orthonormal basis (T = N) with fresh
moments; a request whose joint-limit multipliers are updated moves to it too (the penalty's curvature is
not in C, and in C's eigenbasis Adam crawls along the limit: 58 % instead of 89 % within 0.5 nats on a
tight-elbow batch with full whitening). Without a curvature the whole run is in the orthonormal basis.

Iteration (per request): every evaluation is at a trial point. Where it does not increase the penalised
objective it is accepted: Adam's first and second moments take its z-gradient (per coordinate, bias
corrected) and the step size grows ``LR_GROW``-fold (at most lr0); otherwise the step is halved and the
next trial is along the accepted iterate's gradient (no momentum). The trial point is
``P(u − lr · T m̂ / (√v̂ + ε))``, P the Euclidean projection onto box ∩ hyperplanes ∩ slab, so the iterates
meet the equality constraints and the box exactly. A (sub)problem is solved when the penalised objective
decreased by less than ``STOP_FACTOR · tol`` (relative) over the last ``WINDOW`` evaluations
(``STOP_FACTOR_LIMITS · tol`` once joint-limit multipliers are active) or the step fell below
``LR_END · lr0``. The joint limits enter through the shared augmented Lagrangian
(:class:`~torchmove.generation.optim.penalty.LimitPenalty`): a solved but infeasible request updates its
multipliers, grows its weight when the violation did not shrink 4x, and goes on; a solved feasible one
finishes.

Batch independence. Everything is per request: moments, step size, plateau counter, penalty weight and
multipliers, step control and stopping; a request is dropped the step it finishes. Every contraction is an
element-wise product followed by a sum over the contiguous last dimension (trajectories: an explicit sum
over the p components; gradients: over the M instants; the whitening: over n), whose reduction order
does not depend on how many rows there are (BLAS products such as ``bmm`` choose kernels, and so the
rounding of a row, by the batch size, and Adam's normalised steps amplify such rounding differences).
The penalty's gradient is its closed form. So a request's iterates are the same alone or in any batch,
exactly, wherever the objective's own value and gradient are row-independent.
"""
from __future__ import annotations

import math
from typing import Callable, Optional

import torch

from ..problem import feasibility_tol
from .best import BestIterate, OptimiseOutput
from .penalty import PENALTY_MAX, LimitPenalty

__all__ = ["optimise", "whitening", "DEFAULT_STEPS", "DEFAULT_LR", "CURVATURE_POWER"]

DEFAULT_STEPS = 1500
DEFAULT_LR = 0.5            # in box-normalised weights (the box is [-1, 1]): large first steps find the
                            # better basins; the step control shortens them where they stop decreasing
BETAS = (0.9, 0.99)
ADAM_EPS = 1e-12
EIG_FLOOR = 0.2             # (x the largest) floor of the curvature's eigenvalues in the whitening
CURVATURE_POWER = 0.25      # first-phase coordinates: C's eigenbasis scaled by λ^(-power) (0.5 = whitening:
                            # fewer steps but more requests stopped off the optimum by the box; 0: a rotation)
FIRST_PHASE_STOP = 3.0      # (x the stop tolerance) when the curvature phase counts as solved
LR_GROW = 1.2               # step growth after an accepted step (at most lr0)
LR_SHRINK = 0.5             # step factor after a rejected one
MOMENTUM_RESET = True       # after a rejection, the trial direction is the gradient's (no momentum)
WINDOW = 10                 # evaluations over which the relative decrease is measured
STOP_FACTOR = 3.0           # (x tol) relative decrease over WINDOW below which a (sub)problem is solved
STOP_FACTOR_LIMITS = 1.0    # (x tol) the same for a request whose joint-limit multipliers are active: the
                            # penalised subproblem converges more slowly, so its decrease must be smaller
LR_END = 1e-4               # (x lr0) a step this short that still does not decrease: solved
LR_RESTART = 0.05           # (x lr0) smallest step after a penalty update


def whitening(problem, curvature, u0: torch.Tensor, power: float = 0.5) -> torch.Tensor:
    """T (1 or B, n, n): ``du = T dz`` maps (scaled) tangent coordinates to normalised weights.

    Columns span the tangent space of each request's equality rows (``problem.N``, block-diagonal over
    joints); with ``curvature`` (``(u, idx) -> (B, n, n)``) they are the reduced matrix's eigenvectors
    scaled by ``λ^(−power)`` (eigenvalues floored at ``EIG_FLOOR`` of the largest; ``power=0.5``: ``Tᵀ C T``
    is the identity on that space), else T = N. Every product is a per-request contraction whose
    reduction order does not depend on the batch size; with per-request tangent bases the batched
    eigendecomposition is not (LAPACK's rounding depends on a matrix's place in the batch), which is why
    :func:`optimise` does not use a curvature for them."""
    B, J, p = u0.shape
    n = J * p
    N = problem.N if problem.N.dim() == 4 else problem.N[None]          # (1 or B, J, p, p)
    Nf = torch.zeros(N.shape[0], J, p, J, p, dtype=u0.dtype, device=u0.device)
    jj = torch.arange(J, device=u0.device)
    Nf[:, jj, :, jj, :] = N.transpose(0, 1)
    Nf = Nf.reshape(-1, n, n)
    C = None if curvature is None else curvature(u0, torch.arange(B, device=u0.device)).to(u0.dtype)
    if C is None or not bool(torch.isfinite(C).all()):   # no (usable) curvature: the orthonormal basis
        return Nf
    if Nf.shape[0] == 1 and bool((C == C[:1]).all()):   # one matrix for every request (the usual case)
        C = C[:1]
    Nf = Nf.expand(max(C.shape[0], Nf.shape[0]), n, n)
    C = C.expand(Nf.shape[0], n, n)
    Hr = _mm(Nf.transpose(1, 2), _mm(C, Nf))
    Hr = 0.5 * (Hr + Hr.transpose(1, 2))
    # the directions outside the tangent space (zero columns of N, or N's null space with via rows) get
    # eigenvalue 1 and map to du = 0
    out = torch.eye(n, dtype=u0.dtype, device=u0.device) - _mm(Nf.transpose(1, 2), Nf)
    lam, V = torch.linalg.eigh(Hr + out)
    lam = torch.maximum(lam, EIG_FLOOR * lam.amax(-1, keepdim=True))
    return _mm(Nf, V / lam.pow(power)[:, None, :])


def _mm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Batched a @ b (A, n, n) as an explicit sum over the inner index (row-independent rounding)."""
    acc = a[:, :, :1] * b[:, None, 0, :]
    for i in range(1, a.shape[-1]):
        acc = acc + a[:, :, i:i + 1] * b[:, None, i, :]
    return acc


def _rows(T: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    return T if T.shape[0] == 1 else T[idx]


def _apply(T: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """(A, n): rows T x (T (1 or A, n, n), x (A, n)) as a sum over the contiguous last dimension."""
    return (T * x[:, None, :]).sum(-1)


def optimise(problem, objective: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
             u0: torch.Tensor, steps: int = DEFAULT_STEPS, lr: float = DEFAULT_LR, tol: float = 1e-6,
             feas_tol: Optional[float] = None, progress: bool = False, history_fn=None,
             hand=None, curvature=None, fused=None, curvature_power: float = CURVATURE_POWER) -> OptimiseOutput:
    """Projected Adam (tangent coordinates) with per-request step control and an augmented-Lagrangian
    joint-limit term.

    Args:
        problem: the constraint description (:class:`Problem`).
        objective: ``objective(q, idx) -> (A,)`` cost to minimise for trajectories q (A, M, J) of the
            requests idx (A,) (indices into the batch); must be row-independent and differentiable.
        u0: (B, J, p) initial normalised weights (projected here).
        steps: maximum number of objective evaluations per request. lr: initial and largest step size
            (tangent coordinates).
        tol: a request's (sub)problem counts as solved when the relative decrease of its penalised
            objective over the last ``WINDOW`` evaluations is below ``STOP_FACTOR · tol``.
        feas_tol: joint-limit tolerance (rad); default 1e-4 (float64) / 1e-3 (float32).
        history_fn: maps the (B,) current objective to the value logged per step (default: its mean).
        hand: a :class:`~torchmove.generation.optim.hand.HandPenalty` (task-space via-points) or None: its
            term shares the limit penalty's weight and update points.
        curvature: ``(u (B, J, p), idx) -> (B, n, n)``, the matrix whose eigenbasis the first phase runs in
            (e.g. :func:`~torchmove.generation.objective.gauss_newton_curvature`), or None (orthonormal).
        curvature_power: the first phase's coordinates are the eigenvectors scaled by ``λ^(−power)``.
        fused: a :class:`~torchmove.generation.objective.FusedObjective` computing ``objective``'s value and
            gradient in the batch-last layout (then ``objective`` is not called), or None.
    """
    B, J, p = u0.shape
    n = J * p
    dtype, device = u0.dtype, u0.device
    feas_tol = feasibility_tol(dtype) if feas_tol is None else feas_tol
    target = 0.5 * feas_tol
    b1, b2 = BETAS
    lr0 = float(lr)
    proj = problem.project(u0)
    u = proj.x.clone()                                               # accepted iterate
    x = u.clone()                                                    # trial point, evaluated next
    empty = proj.empty.any(-1)
    if problem.N.dim() == 4:
        # per-request tangent bases (via rows): a batched eigendecomposition's rounding depends on where a
        # matrix lies in the batch, which would make a request's iterates depend on its batch; these
        # requests run in the orthonormal coordinates throughout
        curvature = None
    T = whitening(problem, curvature, u, curvature_power)
    To = T if curvature is None else whitening(problem, None, u)   # the orthonormal basis of the last phase
    last = torch.full((B,), curvature is None, dtype=torch.bool, device=device)   # in the last phase
    D_jpm = problem.D.permute(1, 2, 0).contiguous()                  # (J, p, M)
    t_b = torch.zeros(B, dtype=dtype, device=device)                 # accepted steps (bias correction)
    m = torch.zeros(B, n, dtype=dtype, device=device)
    v = torch.zeros(B, n, dtype=dtype, device=device)
    g_acc = torch.zeros(B, n, dtype=dtype, device=device)            # tangent gradient at the accepted iterate
    f_acc = torch.full((B,), math.inf, dtype=dtype, device=device)   # penalised objective there
    v_acc = torch.full((B,), math.inf, dtype=dtype, device=device)   # limit violation there
    f_win = torch.full((B, WINDOW), math.inf, dtype=dtype, device=device)   # f_acc after the last WINDOW evaluations
    lr_b = torch.full((B,), lr0, dtype=dtype, device=device)
    pen = LimitPenalty(problem, B)
    w, nu, last_viol = pen.w, pen.nu, pen.last_viol
    best = BestIterate(u, feas_tol)
    cur_obj = torch.zeros(B, dtype=dtype, device=device)
    converged = torch.zeros(B, dtype=torch.bool, device=device)
    req_steps = torch.zeros(B, dtype=torch.long, device=device)
    idx = torch.arange(B, device=device)
    history = []
    stop_tol = STOP_FACTOR * float(tol)
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=steps, desc="generate", unit="step")
    k = 0
    for k in range(1, steps + 1):
        if idx.numel() == 0:
            k -= 1
            break
        xa = x[idx]
        wa, nua = w[idx], nu[idx]
        obj, total, grad_u, _, viol = _evaluate(problem, objective, fused, pen, D_jpm, xa, idx, wa, nua)
        with torch.no_grad():
            if hand is not None:   # task-space via-points: closed-form term, same weight and update points
                hv, hg, hviol = hand.evaluate(xa, idx, wa)
                total = total + hv
                grad_u = grad_u + hg.reshape(grad_u.shape)
                viol = torch.maximum(viol, hviol)
            Ta = _rows(T, idx) if To is T else torch.where(last[idx, None, None], _rows(To, idx), _rows(T, idx))
            grad = _apply(Ta.transpose(1, 2), grad_u.reshape(-1, n))       # tangent coordinates
            best.update(idx, xa, obj, viol)
            cur_obj[idx] = obj
            req_steps[idx] += 1
            # --- accept the trial point where it does not increase the penalised objective (then Adam's
            # moments take its gradient and the step grows), else shorten the step along the same direction
            acc = total <= f_acc[idx]
            acc2 = acc[:, None]
            ua = torch.where(acc[:, None, None], xa, u[idx])
            fa = torch.where(acc, total, f_acc[idx])
            va_ = torch.where(acc, viol, v_acc[idx])
            ga = torch.where(acc2, grad, g_acc[idx])
            ta = t_b[idx] + acc.to(dtype)
            ma = torch.where(acc2, b1 * m[idx] + (1 - b1) * grad, m[idx])
            va = torch.where(acc2, b2 * v[idx] + (1 - b2) * grad * grad, v[idx])
            lra = torch.where(acc, (lr_b[idx] * LR_GROW).clamp(max=lr0), lr_b[idx] * LR_SHRINK)
            if MOMENTUM_RESET:   # after a rejected momentum step the next trial follows the gradient itself
                ma = torch.where(acc2, ma, ga * (1 - b1 ** ta)[:, None])
            # --- solved: the relative decrease over the last WINDOW evaluations is below stop_tol, or the
            # step along Adam's direction has shrunk below LR_END
            fw = torch.cat([f_win[idx][:, 1:], fa[:, None]], 1)
            dec = (fw[:, 0] - fa) / (1 + fa.abs())
            tol_a = torch.where(pen.nu_any[idx], stop_tol * STOP_FACTOR_LIMITS / STOP_FACTOR, stop_tol)
            tol_a = torch.where(last[idx], tol_a, tol_a * FIRST_PHASE_STOP)
            solved = (dec < tol_a) | (lra < LR_END * lr0)
            infeas = va_ > target
            switch = solved & ~infeas & ~last[idx]
            finished = solved & ~infeas & last[idx]
            give_up = solved & infeas & (wa >= PENALTY_MAX)
            # --- solved but infeasible: PHR multiplier update at the accepted iterate, weight growth when the
            # violation did not shrink 4x; the penalised objective changes, so the next trial is accepted
            upd = solved & infeas & ~give_up
            restart = torch.zeros_like(acc)
            if bool(upd.any()):
                ev = upd.nonzero().flatten()
                ie = idx[ev]
                gcon = problem.constraint(_trajectories(problem, ua[ev], ie), ie)
                nu_e = pen.updated_multipliers(gcon, wa[ev], nua[ev])
                nu[ie] = nu_e
                pen.nu_any[ie] = (nu_e > 0).flatten(1).any(-1)
                if hand is not None:
                    hand.update_multipliers(ua[ev], ie, wa[ev])
                grow = va_[ev] > 0.25 * last_viol[ie]
                w[ie] = pen.grown(wa[ev], grow)
                last_viol[ie] = va_[ev]
                fa[ev] = math.inf
                fw[ev] = math.inf
                lra[ev] = lra[ev].clamp(min=LR_RESTART * lr0)
                # the penalty's curvature is not in the first phase's coordinates: on in the orthonormal ones
                sw = upd & ~last[idx]
                if bool(sw.any()):
                    last[idx] = last[idx] | sw
                    ma = torch.where(sw[:, None], torch.zeros_like(ma), ma)
                    va = torch.where(sw[:, None], torch.zeros_like(va), va)
                    ta = torch.where(sw, torch.zeros_like(ta), ta)
                    restart = restart | sw
            if bool(switch.any()):   # curvature phase solved: on to the orthonormal coordinates, whose projected
                # fixed points are the constrained optimum's also where box bounds are active; the accepted
                # iterate is evaluated again there and Adam's moments start afresh
                last[idx] = last[idx] | switch
                restart = restart | switch
                fa = torch.where(switch, torch.full_like(fa, math.inf), fa)
                fw = torch.where(switch[:, None], torch.full_like(fw, math.inf), fw)
                ma = torch.where(switch[:, None], torch.zeros_like(ma), ma)
                va = torch.where(switch[:, None], torch.zeros_like(va), va)
                ta = torch.where(switch, torch.zeros_like(ta), ta)
                lra = torch.where(switch, lra.clamp(min=LR_RESTART * lr0), lra)
            u[idx] = ua
            f_acc[idx] = fa
            v_acc[idx] = va_
            g_acc[idx] = ga
            t_b[idx] = ta
            m[idx] = ma
            v[idx] = va
            f_win[idx] = fw
            lr_b[idx] = lra
            converged[idx] = finished
            history.append(history_fn(cur_obj) if history_fn is not None else cur_obj.mean())
            if bar is not None:
                bar.update(1)
            done = finished | give_up | empty[idx]
            if bool(done.any()):                  # a request leaves the computation the step it finishes
                keep = ~done
                idx, ua, ma, va, ta, lra = idx[keep], ua[keep], ma[keep], va[keep], ta[keep], lra[keep]
                restart = restart[keep]
                if bar is not None:
                    bar.set_postfix(active=int(idx.numel()))
            # --- the next trial point: Adam's step from the accepted iterate, projected
            mhat = ma / (1 - b1 ** ta)[:, None]
            vhat = va / (1 - b2 ** ta)[:, None]
            step = lra[:, None] * mhat / (vhat.sqrt() + ADAM_EPS)
            step = torch.where(restart[:, None], torch.zeros_like(step), torch.nan_to_num(step))
            Tn = _rows(T, idx) if To is T else torch.where(last[idx, None, None], _rows(To, idx), _rows(T, idx))
            x[idx] = problem.project(ua - _apply(Tn, step).reshape(ua.shape), idx).x
    if bar is not None:
        bar.close()
    hist = [float(h) for h in torch.stack(history).tolist()] if history else []
    return OptimiseOutput(u=best.u, objective=best.objective, violation=best.violation, empty=empty, converged=converged,
                          steps=k, request_steps=req_steps, history=hist)


def _trajectories(problem, u: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """q (A, M, J) of normalised weights u (A, J, p): :meth:`Problem.q`, whose sum over the components is
    written out element-wise (a row's value does not depend on the other rows)."""
    return problem.q(u, idx)


def _evaluate(problem, objective, fused, pen, D_jpm, u, idx, w, nu):
    """Objective (A,), penalised objective (A,), its gradient (A, J, p) in u, constraint values
    (A, M, J, 2) and limit violation (A,) at u (A, J, p)."""
    with torch.no_grad():
        q = _trajectories(problem, u, idx)
    if fused is not None:
        obj, gT = fused.value_and_grad(q.permute(2, 1, 0).contiguous())
        gq = gT.permute(2, 0, 1)                                         # (A, J, M)
    else:
        with torch.enable_grad():
            qq = q.requires_grad_(True)
            obj = objective(qq, idx)
            (g,) = torch.autograd.grad(obj.sum(), qq)
        gq = g.transpose(1, 2)
    with torch.no_grad():
        obj = obj.detach()
        pv, pg = pen.value_and_grad(q, idx, w, nu)
        if fused is not None:   # in the fused layout (J, M, A): Problem.grad_u_T (the C++ pass where built)
            gT = torch.nan_to_num(gT + pg.permute(2, 1, 0), nan=0.0, posinf=0.0, neginf=0.0)
            grad_u = problem.grad_u_T(gT.contiguous())
        else:
            gq = torch.nan_to_num(gq + pg.transpose(1, 2), nan=0.0, posinf=0.0, neginf=0.0).contiguous()
            grad_u = (gq[:, :, None, :] * D_jpm).sum(-1)                 # (A, J, p): sum over the M instants
        gcon = problem.constraint(q, idx)
        viol = gcon.clamp(min=0).amax((-3, -2, -1))
    return obj, obj + pv, grad_u, gcon, viol
