"""Batched natural-movement generation (Kwon & Park 2008, Sec. III-B).

For every request b (start q_s, goal q_g, joint limits [low, high], a robot) find the basis weights whose
hand trajectory is most likely under the primitive's HMM:

    max_c  log P(O(q(.; c)) | HMM)   s.t.  q(0) = q_s, q(1) = q_g,  low <= q(t_k) <= high  (all k),
           |c_i| <= p_i,max (1 + delta),  |c_{p+1}| <= pi/2.

Formulation (per request, per joint j; ``mean``, ``b`` the basis at the M training instants t_k):

* The offset is eliminated by the start equality: ``o = q_s − mean(0) − c·b(0)``, so
  ``q(t) = q_s + mean(t) − mean(0) + c·(b(t) − b(0))`` and q(0) = q_s holds by construction.
* The goal equality is one hyperplane per joint: ``a·c = r`` with ``a = b(1) − b(0)``,
  ``r = q_g − q_s − mean(1) + mean(0)``.
* The weight box stays a box; the offset bound ``o_lo <= o <= o_hi`` becomes the slab
  ``q_s − mean(0) − o_hi <= b(0)·c <= q_s − mean(0) − o_lo``.
* Both optimisers work in box-normalised weights ``u = c / h`` (h the half-width of the box, 1 for
  masked slots, whose bounds are [0, 0]), and keep every iterate exactly on box ∩ hyperplane ∩ slab
  (:mod:`torchmove.projection`): equalities, box and offset bound hold at every iterate to rounding.
* Joint limits (at the M instants; linear in u) enter through an augmented Lagrangian (PHR) term
  ``w_b/(2M) Σ [max(0, ν/w_b + g)² − (ν/w_b)²]`` with g = q − high and low − q: when a request's inner
  iteration has converged its multipliers ν are updated, and while its violation exceeds half the
  feasibility tolerance (1e-4 rad in float64) and did not shrink 4x since the last update, ``w_b`` grows 10x.
* The objective is ``−log P / M`` (the log-likelihood per instant: O(1) whatever M).

Optimisers (``method``):

* ``"quasi-newton"`` (default, :mod:`torchmove._newton`): a per-request projected quasi-Newton method.
  ε-active set for the box bounds (projected-Newton binding rule) in the tangent space of the goal
  hyperplanes; a dense BFGS model of the Hessian (n = J p, 16 for the bundled primitives) started from the
  Gauss-Newton / Fisher-scoring matrix of the HMM objective at the primitive's mean movement (posteriors
  fixed: a posterior-weighted Gaussian least squares in the task features, whose Jacobian is exact
  because q is linear in u), plus the penalty's exact Hessian; a KKT step by batched Cholesky per
  iteration, a per-request step radius; per-request Armijo backtracking on the projection arc (all trial
  points evaluated in one objective call, accepted per request). About 28 objective + gradient
  evaluations per request on the hand-raising requests (Adam: ~470), and tightly converged (on 200
  hand-raising requests its paired median log-likelihood difference to SLSQP is +3e-10). The paper's
  objective is evaluated by a fused batch-last kernel (:mod:`torchmove._batch_last`).
* ``"adam"``: projected Adam in an orthonormal basis of each joint's goal-hyperplane directions
  (``Problem.N``), ``lr`` (default 0.5 in normalised weights) halved per request after ``PATIENCE``
  steps without relative improvement ``tol``, then a polish with the momentum step normalised by one
  scalar (Adam's diagonal preconditioning followed by a Euclidean projection does not stop exactly at the
  constrained optimum when weight bounds are active) until that step is below ``1e-5 lr`` (or 300 steps).

Everything is per request: steps, line searches, Hessian models (or Adam's moments and step sizes), the
penalty weight and multipliers, the convergence test and the best feasible iterate (feasible first, then the
objective; otherwise the least violation). Finished requests are dropped from the computation, and all
contractions are broadcast-and-sum or per-matrix products (their reduction order does not depend on the
batch size), so a request's result does not depend on the other requests in the batch (measured with the
quasi-Newton method on the hand-raising requests: <= 4e-14 rad alone vs in a batch of 1,000, the same number
of evaluations; only the HMM's own kernels differ by rounding between batch sizes).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from numbers import Real
from typing import Any, Callable, Optional

import torch

from .errors import IncompatibleError, NonFiniteError, ParameterError, ShapeError, require_finite
from .projection import project_box_hyperplane_slab
from ._batch_last import batch_last_objective
from ._newton import gauss_newton_curvature, optimise_qn

__all__ = ["generate", "GenerationResult", "Problem", "optimise", "log_likelihood_objective"]

METHODS = ("quasi-newton", "adam")
DEFAULT_METHOD = "quasi-newton"
DEFAULT_QN_STEPS = 150      # objective + gradient evaluations per request (mean ~28; the rest keep their best)
DEFAULT_QN_FIRST_STEP = 0.5  # max-norm length of the first quasi-Newton step (normalised weights)
# Defaults (tuned on the bundled hand-raising primitive and humanoid robots, float64 and float32)
DEFAULT_STEPS = 1500
DEFAULT_LR = 0.5            # in box-normalised weights (the box is [-1, 1]); large first steps find the
                            # better basins (matched SLSQP on the hand-raising requests), then halved on stalls
BETAS = (0.9, 0.99)
ADAM_EPS = 1e-12
PATIENCE = 15               # steps without relative improvement > tol before the lr is halved
LR_MIN_FACTOR = 1e-3        # converged once lr <= lr0 * LR_MIN_FACTOR (and the limits hold)
LR_INFEASIBLE_FLOOR = 0.02  # (x lr0) lower bound of the step size while the joint limits are violated
PENALTY_INIT = 100.0       # augmented-Lagrangian weight (objective per rad^2 per instant)
PENALTY_GROWTH = 10.0
PENALTY_MAX = 1e10
CHECK_EVERY = 10
POLISH_STEPS = 300          # at most this many isotropic (projected-gradient-like) steps end every request
POLISH_LR = 1e-2            # (x lr0) their initial step, halved on stalls like Adam's
POLISH_LR_END = 1e-5        # (x lr0) polish ends when the step is this small


def _feasibility_tol(dtype: torch.dtype) -> float:
    """Joint-limit violation tolerance (rad): 1e-4 for float64, 1e-3 for float32."""
    return 1e-4 if dtype == torch.float64 else 1e-3


def _boundary_tol(dtype: torch.dtype) -> float:
    return 1e-9 if dtype == torch.float64 else 1e-4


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
        converged: (B,) bool: the optimiser met its convergence test (lr decayed, limits hold).
        steps: number of optimiser iterations run (the most any request needed).
        history: per-iteration mean log-likelihood over the batch (frozen requests keep their last value)
            — or the mean objective for the baseline criteria.
        request_steps: (B,) iterations each request ran before it was frozen.
        objective: (B,) final objective value (−log_likelihood / M for :func:`generate`).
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

    def __len__(self) -> int:
        return int(self.q.shape[0])

    def to_numpy(self) -> dict:
        """A dict of numpy arrays (tensors) and plain Python values (steps, history)."""
        out = {}
        for k, v in self.__dict__.items():
            out[k] = v.detach().cpu().numpy() if torch.is_tensor(v) else v
        return out


# ---------------------------------------------------------------------------------------------- problem
@dataclass
class Problem:
    """The constrained problem of one group of requests (one robot), in box-normalised weights u.

    Shapes: B requests, M instants, J joints, p components.
    """

    q_start: torch.Tensor      # (B, J)
    q_goal: torch.Tensor       # (B, J)
    low: torch.Tensor          # (B, J) limits used by the penalty (relaxed to contain the boundary values)
    high: torch.Tensor         # (B, J)
    base: torch.Tensor         # (M, J) mean(t) − mean(0)
    D: torch.Tensor            # (M, J, p) (b(t) − b(0)) * h
    scale: torch.Tensor        # (J, p) h
    lo_u: torch.Tensor         # (J, p)
    hi_u: torch.Tensor         # (J, p)
    a_u: torch.Tensor          # (J, p)
    g_u: torch.Tensor          # (J, p)
    r: torch.Tensor            # (B, J)
    s_lo: torch.Tensor         # (B, J)
    s_hi: torch.Tensor         # (B, J)
    mean0: torch.Tensor        # (J,)
    comp0: torch.Tensor        # (J, p)
    N: torch.Tensor            # (J, p, p) orthonormal basis of the goal hyperplane's directions (zero-padded)

    def q(self, u: torch.Tensor, idx: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Trajectories (A, M, J) of normalised weights u (A, J, p) for requests idx (A,) (None = all)."""
        qs = self.q_start if idx is None else self.q_start[idx]
        # per joint a (A, p) @ (p, M) product (a row's result is bitwise the same alone or in a batch)
        return qs[:, None, :] + self.base + torch.bmm(u.transpose(0, 1), self._D_jpm).permute(1, 2, 0)

    def grad_u(self, grad_q: torch.Tensor) -> torch.Tensor:
        """Gradient (A, J, p) w.r.t. u of a function of q = :meth:`q` (u), from its gradient grad_q (A, M, J)
        w.r.t. q (q is linear in u: d q_tj / d u_ji = D_tji)."""
        return torch.bmm(grad_q.permute(2, 0, 1), self._D_jmp).permute(1, 0, 2)

    def __post_init__(self):
        self._D_jpm = self.D.permute(1, 2, 0).contiguous()   # (J, p, M)
        self._D_jmp = self.D.permute(1, 0, 2).contiguous()   # (J, M, p)
        self._base_T = self.base.t().unsqueeze(-1).contiguous()   # (J, M, 1)

    # batch-last layout (J, M, A) of the fused objective (:mod:`torchmove._batch_last`)
    def q_T(self, u: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """:meth:`q` in the layout (J, M, A)."""
        return self.q_start[idx].t().unsqueeze(1) + self._base_T + torch.bmm(self._D_jmp, u.permute(1, 2, 0))

    def grad_u_T(self, grad_qT: torch.Tensor) -> torch.Tensor:
        """:meth:`grad_u` of a gradient in the layout (J, M, A); returns (A, J, p)."""
        return torch.bmm(grad_qT.transpose(1, 2), self._D_jmp).permute(1, 0, 2)

    def violation_T(self, qT: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """:meth:`violation` (A,) of trajectories in the layout (J, M, A)."""
        lo = self.low[idx].t()
        hi = self.high[idx].t()
        # the extremes over time first (two reductions over the (J, M, A) array), then the bounds
        return torch.maximum((qT.amax(1) - hi).clamp(min=0), (lo - qT.amin(1)).clamp(min=0)).amax(0)

    def project(self, u: torch.Tensor, idx: Optional[torch.Tensor] = None):
        sel = (lambda t: t) if idx is None else (lambda t: t[idx])  # noqa: E731
        return project_box_hyperplane_slab(u, self.a_u, sel(self.r), self.g_u, sel(self.s_lo), sel(self.s_hi),
                                           self.lo_u, self.hi_u)

    def violation(self, q: torch.Tensor, idx: Optional[torch.Tensor] = None) -> torch.Tensor:
        lo = self.low if idx is None else self.low[idx]
        hi = self.high if idx is None else self.high[idx]
        return torch.maximum((q - hi[:, None]).clamp(min=0), (lo[:, None] - q).clamp(min=0)).amax((-2, -1))

    def penalty(self, q: torch.Tensor, idx: Optional[torch.Tensor], w: torch.Tensor,
                nu: torch.Tensor) -> torch.Tensor:
        """Augmented-Lagrangian (PHR) joint-limit term (A,): ``w/(2M) Σ [max(0, ν/w + g)² − (ν/w)²]``
        over instants, joints and both sides, with g = q − high and low − q, multipliers nu (A, M, J, 2)."""
        lo = self.low if idx is None else self.low[idx]
        hi = self.high if idx is None else self.high[idx]
        g = torch.stack([q - hi[:, None], lo[:, None] - q], -1)
        ww = w[:, None, None, None]
        s = nu / ww
        return (ww / 2 * ((s + g).clamp(min=0) ** 2 - s ** 2)).sum((-3, -2, -1)) / q.shape[-2]

    def penalty_and_grad(self, q: torch.Tensor, idx: Optional[torch.Tensor], w: torch.Tensor,
                         nu: torch.Tensor):
        """:meth:`penalty` (A,) and its gradient (A, M, J) w.r.t. q, in closed form."""
        lo = self.low if idx is None else self.low[idx]
        hi = self.high if idx is None else self.high[idx]
        M = q.shape[-2]
        ww = w[:, None, None]
        s = nu / ww[..., None]
        up = (s[..., 0] + q - hi[:, None]).clamp(min=0)
        dn = (s[..., 1] + lo[:, None] - q).clamp(min=0)
        val = (ww / 2 * (up ** 2 + dn ** 2 - (s ** 2).sum(-1))).sum((-2, -1)) / M
        return val, ww * (up - dn) / M

    def constraint(self, q: torch.Tensor, idx: Optional[torch.Tensor] = None) -> torch.Tensor:
        """g (A, M, J, 2) = (q − high, low − q); feasible where <= 0."""
        lo = self.low if idx is None else self.low[idx]
        hi = self.high if idx is None else self.high[idx]
        return torch.stack([q - hi[:, None], lo[:, None] - q], -1)

    def weights(self, u: torch.Tensor) -> torch.Tensor:
        """Full weights (B, J, p + 1): components c = u h and the offset from the start equality."""
        c = u * self.scale
        off = self.q_start - self.mean0 - (c * self.comp0).sum(-1)
        return torch.cat([c, off[..., None]], -1)


def build_problem(basis, q_start, q_goal, low, high, delta) -> Problem:
    mean_t, comp_t = basis.evaluate(None)                     # (M, J), (M, J, p) at the training instants
    lo_w, hi_w = basis.bounds(delta)
    p = comp_t.shape[-1]
    dtype = q_start.dtype
    mean_t, comp_t, lo_w, hi_w = (x.to(dtype) for x in (mean_t, comp_t, lo_w, hi_w))
    lo_c, hi_c = lo_w[:, :p], hi_w[:, :p]
    o_lo, o_hi = lo_w[:, p], hi_w[:, p]
    h = torch.maximum(lo_c.abs(), hi_c.abs())
    masked = h <= 0
    scale = torch.where(masked, torch.ones_like(h), h)
    lo_u = torch.where(masked, torch.zeros_like(h), lo_c / scale)
    hi_u = torch.where(masked, torch.zeros_like(h), hi_c / scale)
    mean0, comp0 = mean_t[0], comp_t[0]
    a = comp_t[-1] - comp0
    base = mean_t - mean0
    D = (comp_t - comp0) * scale
    r = q_goal - q_start - (mean_t[-1] - mean0)
    s_lo = q_start - mean0 - o_hi
    s_hi = q_start - mean0 - o_lo
    # the penalty's limits contain the boundary values (an infeasible boundary value is reported, and the
    # rest of the movement still respects the limits as well as it can)
    low_p = torch.minimum(low, torch.minimum(q_start, q_goal))
    high_p = torch.maximum(high, torch.maximum(q_start, q_goal))
    a_u = a * scale
    return Problem(q_start=q_start, q_goal=q_goal, low=low_p, high=high_p, base=base, D=D, scale=scale,
                   lo_u=lo_u, hi_u=hi_u, a_u=a_u, g_u=comp0 * scale, r=r, s_lo=s_lo, s_hi=s_hi,
                   mean0=mean0, comp0=comp0, N=_tangent_basis(a_u, ~masked))


def _tangent_basis(a: torch.Tensor, free: torch.Tensor) -> torch.Tensor:
    """(J, p, p): per joint an orthonormal basis (columns, zero-padded) of {v : a·v = 0, v_masked = 0}.

    Adam runs in these coordinates: a per-coordinate (sign-like) Adam step taken directly in the weights
    would mostly point across the goal hyperplane and be undone by the projection."""
    J, p = a.shape
    out = torch.zeros(J, p, p, dtype=a.dtype, device=a.device)
    eps = torch.finfo(a.dtype).eps
    for j in range(J):  # J is small (joints); done once per call
        f = free[j].nonzero().flatten()
        k = f.numel()
        if k == 0:
            continue
        af = a[j, f]
        nrm = af.norm()
        eye = torch.eye(k, dtype=a.dtype, device=a.device)
        if nrm <= eps * 10:
            basis = eye
        else:
            n = af / nrm
            P = eye - n[:, None] * n[None, :]
            U, S, _ = torch.linalg.svd(P)
            basis = U[:, : k - 1]
        out[j, f, : basis.shape[1]] = basis
    return out


# -------------------------------------------------------------------------------------------- optimiser
@dataclass
class OptimiseOutput:
    u: torch.Tensor            # (B, J, p) best iterate
    objective: torch.Tensor    # (B,) objective at u (without penalty)
    violation: torch.Tensor    # (B,) at u
    empty: torch.Tensor        # (B,) constraint set empty (some joint)
    converged: torch.Tensor    # (B,)
    steps: int
    request_steps: torch.Tensor
    history: list


class BestIterate:
    """Per request the best iterate seen so far: feasible ones (violation <= ``feas_tol``, finite
    objective) first, among them the lowest objective; while none is feasible, the least violation.

    Shared by both optimisers; ``u`` (B, J, p), ``objective`` and ``violation`` (B,) hold the result."""

    def __init__(self, u0: torch.Tensor, feas_tol: float):
        B = u0.shape[0]
        self.u = u0.clone()
        self.objective = torch.full((B,), math.inf, dtype=u0.dtype, device=u0.device)
        self.violation = torch.full((B,), math.inf, dtype=u0.dtype, device=u0.device)
        self.feasible = torch.zeros(B, dtype=torch.bool, device=u0.device)
        self.feas_tol = feas_tol

    def update(self, idx: torch.Tensor, u: torch.Tensor, obj: torch.Tensor, viol: torch.Tensor) -> None:
        """Offer the iterates u (A, J, p) with objective and violation (A,) of requests idx (A,)."""
        feas_now = (viol <= self.feas_tol) & torch.isfinite(obj)
        hf = self.feasible[idx]
        better = (feas_now & (~hf | (obj < self.objective[idx]))) | (~feas_now & ~hf & (viol < self.violation[idx]))
        bi = idx[better]
        self.u[bi] = u[better]
        self.objective[bi] = obj[better]
        self.violation[bi] = viol[better]
        self.feasible[bi] = hf[better] | feas_now[better]


def optimise(problem: Problem, objective: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
             u0: torch.Tensor, steps: int = DEFAULT_STEPS, lr: float = DEFAULT_LR, tol: float = 1e-6,
             feas_tol: Optional[float] = None, progress: bool = False, history_fn=None) -> OptimiseOutput:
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
    """
    B = u0.shape[0]
    dtype, device = u0.dtype, u0.device
    M, J = problem.base.shape
    feas_tol = _feasibility_tol(dtype) if feas_tol is None else feas_tol
    target = 0.5 * feas_tol
    b1, b2 = BETAS
    proj = problem.project(u0)
    u = proj.x.clone()
    empty = proj.empty.any(-1)
    m = torch.zeros_like(u)
    v = torch.zeros_like(u)
    lr_b = torch.full((B,), float(lr), dtype=dtype, device=device)
    w = torch.full((B,), PENALTY_INIT, dtype=dtype, device=device)
    nu = torch.zeros(B, M, J, 2, dtype=dtype, device=device)
    last_viol = torch.full((B,), math.inf, dtype=dtype, device=device)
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
        total = obj + problem.penalty(q, idx, wa, nua)
        (grad,) = torch.autograd.grad(total.sum(), ua)
        with torch.no_grad():
            obj = obj.detach()
            total = total.detach()
            gcon = problem.constraint(q.detach(), idx)
            viol = gcon.clamp(min=0).amax((-3, -2, -1))
            grad_u = torch.nan_to_num(grad, nan=0.0, posinf=0.0, neginf=0.0)
            grad = (problem.N * grad_u[..., None]).sum(-2)                # tangent coordinates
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
            step_u = (problem.N * step[..., None, :]).sum(-1)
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
                step_u = torch.where(pol[:, None, None], (problem.N * step_iso[..., None, :]).sum(-1), step_u)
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
            nu[idx] = torch.where(event[:, None, None, None], (nua + wa[:, None, None, None] * gcon).clamp(min=0),
                                  nua)
            grow = upd & (viol > 0.25 * last_viol[idx]) & (wa < PENALTY_MAX)
            w[idx] = torch.where(grow, (wa * PENALTY_GROWTH).clamp(max=PENALTY_MAX), wa)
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


# --------------------------------------------------------------------------------------------- inputs
def _robot_key(robot) -> Any:
    try:
        d = robot.to_dict()
        return ("dict", json.dumps(d, sort_keys=True, default=lambda o: o.tolist() if torch.is_tensor(o) else str(o)))
    except Exception:  # noqa: BLE001 - no/odd to_dict: identity only
        return ("id", id(robot))


def _as_tensor(x: Any, name: str, dtype, device) -> torch.Tensor:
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
                                f"expected)")
    pd, pdev = primitive.dtype, torch.device(primitive.device)
    rd, rdev = robot.dtype, torch.device(robot.device)
    if rd != pd or rdev != pdev:
        raise IncompatibleError(f"{what} is {rd} on {rdev} but the primitive is {pd} on {pdev}; move one of "
                                f"them, e.g. robot = robot.to(dtype={pd}, device='{pdev}') or "
                                f"primitive = primitive.to(dtype={rd}, device='{rdev}')")


def log_likelihood_objective(primitive, robot) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """The paper's objective: −log P(O(q) | HMM) / M for trajectories q (A, M, J) on ``robot``."""
    duration = float(getattr(primitive, "duration", 1.0))
    hmm = primitive.hmm

    def objective(q, idx):
        return -hmm.log_prob(robot.task_features(q, duration)) / q.shape[-2]

    return objective


def _log_likelihood(primitive, robot, q):
    return primitive.hmm.log_prob(robot.task_features(q, float(getattr(primitive, "duration", 1.0))))


def _prepare(primitive, robot, q_start, q_goal, joint_limits, delta):
    """Validate inputs; returns (robots list or single, qs (B,J), qg (B,J), limits (B,J,2), robot groups)."""
    if isinstance(delta, bool) or not isinstance(delta, Real) or not math.isfinite(float(delta)) or delta < 0:
        raise ParameterError(f"delta is {delta!r}; expected a finite number >= 0 (the paper uses 0.3)")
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
    robots_seq = None
    if isinstance(robot, (list, tuple)):
        robots_seq = list(robot)
        if len(robots_seq) == 0:
            raise ShapeError("robot is an empty sequence; expected a Robot or one Robot per request")
    B = max(qs.shape[0] if qs.dim() == 2 else 1, qg.shape[0] if qg.dim() == 2 else 1)
    if robots_seq is not None:
        if B == 1 and len(robots_seq) > 1:
            B = len(robots_seq)
        if len(robots_seq) != B:
            raise ShapeError(f"robot is a sequence of {len(robots_seq)} robots for {B} requests; expected one "
                             f"robot per request (or a single Robot)")
        for i, rb in enumerate(robots_seq):
            _check_compatible(primitive, rb, i)
    else:
        _check_compatible(primitive, robot)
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


def _initial(problem: Problem, basis, init, generator, B):
    J, p = problem.scale.shape
    dtype, device = problem.scale.dtype, problem.scale.device
    if init == "interpolate":
        w = basis.interpolate(problem.q_start, problem.q_goal).to(dtype)
        u0 = w[..., :p] / problem.scale
    elif init == "mean":
        u0 = torch.zeros(B, J, p, dtype=dtype, device=device)
    elif init == "random":
        if generator is not None and torch.device(generator.device).type != torch.device(device).type:
            raw = torch.rand(B, J, p, generator=generator, dtype=dtype, device=generator.device).to(device)
        else:
            raw = torch.rand(B, J, p, generator=generator, dtype=dtype, device=device)
        u0 = problem.lo_u + raw * (problem.hi_u - problem.lo_u)
    elif torch.is_tensor(init):
        if tuple(init.shape) != (B, J, p + 1):
            raise ShapeError(f"init weights have shape {tuple(init.shape)}; expected ({B}, {J}, {p + 1})")
        u0 = init.to(dtype=dtype, device=device)[..., :p] / problem.scale
    else:
        raise ParameterError(f"init is {init!r}; expected 'interpolate', 'mean', 'random' or a (B, J, p+1) "
                             f"weight tensor")
    u0 = torch.where(problem.hi_u > problem.lo_u, u0, torch.zeros_like(u0))
    return torch.nan_to_num(u0, nan=0.0, posinf=0.0, neginf=0.0)


def solve(primitive, robot, q_start, q_goal, joint_limits=None, delta=0.3, steps=None, lr=None,
          init="interpolate", tol=1e-6, generator=None, progress=False, objective_factory=None,
          history="log_likelihood", method=None) -> GenerationResult:
    """:func:`generate` with a pluggable objective.

    ``objective_factory(primitive, robot) -> objective(q (A, M, J), idx (A,)) -> (A,)`` (minimised);
    None = the paper's −log-likelihood / M. Used by :mod:`torchmove.baselines` for MV, MA, MAV, MAA.
    ``history``: "log_likelihood" (the objective is −LL/M) or "objective" (log the mean objective).
    ``method``: "quasi-newton" (default; its Hessian model starts from the Gauss-Newton matrix of the HMM
    objective when ``objective_factory`` is None, else from a multiple of the identity) or "adam".
    """
    if method is None:
        method = DEFAULT_METHOD
    if method not in METHODS:
        raise ParameterError(f"method is {method!r}; expected one of {METHODS}")
    if steps is None:
        steps = DEFAULT_STEPS if method == "adam" else DEFAULT_QN_STEPS
    if lr is None:
        lr = DEFAULT_LR if method == "adam" else DEFAULT_QN_FIRST_STEP
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ParameterError(f"steps is {steps!r}; expected a positive integer")
    if isinstance(lr, bool) or not isinstance(lr, Real) or not (float(lr) > 0) or not math.isfinite(float(lr)):
        raise ParameterError(f"lr is {lr!r}; expected a finite number > 0")
    if isinstance(tol, bool) or not isinstance(tol, Real) or not (float(tol) >= 0):
        raise ParameterError(f"tol is {tol!r}; expected a number >= 0")
    if isinstance(init, str) and init not in ("interpolate", "mean", "random"):
        raise ParameterError(f"init is {init!r}; expected 'interpolate', 'mean', 'random' or a weight tensor")
    if generator is not None and not isinstance(generator, torch.Generator):
        raise ParameterError(f"generator is {type(generator).__name__}; expected a torch.Generator or None")
    qs, qg, lim, groups = _prepare(primitive, robot, q_start, q_goal, joint_limits, delta)
    basis = primitive.basis
    B, J = qs.shape
    dtype, device = qs.dtype, qs.device
    M = int(primitive.M)
    p = int(basis.n_components)
    factory = objective_factory or log_likelihood_objective
    out = dict(q=torch.zeros(B, M, J, dtype=dtype, device=device),
               weights=torch.zeros(B, J, p + 1, dtype=dtype, device=device),
               log_likelihood=torch.zeros(B, dtype=dtype, device=device),
               boundary_error=torch.zeros(B, dtype=dtype, device=device),
               limit_violation=torch.zeros(B, dtype=dtype, device=device),
               feasible=torch.zeros(B, dtype=torch.bool, device=device),
               converged=torch.zeros(B, dtype=torch.bool, device=device),
               request_steps=torch.zeros(B, dtype=torch.long, device=device),
               objective=torch.zeros(B, dtype=dtype, device=device))
    histories, n_steps = [], 0
    for rb, gi in groups:
        prob = build_problem(basis, qs[gi], qg[gi], lim[gi, :, 0], lim[gi, :, 1], delta)
        init_g = init[gi] if torch.is_tensor(init) else init
        u0 = _initial(prob, basis, init_g, generator, gi.numel())
        objective = factory(primitive, rb)
        hist_fn = (lambda o: -o.mean() * M) if history == "log_likelihood" else None
        if method == "adam":
            res = optimise(prob, objective, u0, steps=steps, lr=float(lr), tol=float(tol), progress=progress,
                           history_fn=hist_fn)
        else:
            curv = gauss_newton_curvature(primitive, rb, prob) if objective_factory is None else None
            fast = batch_last_objective(primitive, rb) if objective_factory is None else None
            res = optimise_qn(prob, objective, u0, steps=steps, lr=float(lr), tol=float(tol), progress=progress,
                              history_fn=hist_fn, curvature=curv, fast=fast)
        with torch.no_grad():
            wts = prob.weights(res.u)
            q = basis.trajectory(wts).to(dtype)
            ll = _log_likelihood(primitive, rb, q)
            berr = torch.maximum((q[:, 0] - prob.q_start).abs().amax(-1), (q[:, -1] - prob.q_goal).abs().amax(-1))
            low, high = lim[gi, :, 0], lim[gi, :, 1]
            viol = torch.maximum((q - high[:, None]).clamp(min=0), (low[:, None] - q).clamp(min=0)).amax((-2, -1))
            inside = ((prob.q_start >= low) & (prob.q_start <= high) & (prob.q_goal >= low)
                      & (prob.q_goal <= high)).all(-1)
            feas = (inside & ~res.empty & (berr <= _boundary_tol(dtype)) & (viol <= _feasibility_tol(dtype))
                    & torch.isfinite(ll))
            obj = res.objective.detach()
        out["q"][gi] = q
        out["weights"][gi] = wts
        out["log_likelihood"][gi] = torch.nan_to_num(ll, nan=-math.inf)
        out["boundary_error"][gi] = berr
        out["limit_violation"][gi] = viol
        out["feasible"][gi] = feas
        out["converged"][gi] = res.converged & feas
        out["request_steps"][gi] = res.request_steps
        out["objective"][gi] = obj
        histories.append((gi.numel(), res.history))
        n_steps = max(n_steps, res.steps)
    if len(histories) == 1:
        hist = histories[0][1]
    else:  # weighted mean per step over the groups (a finished group keeps its last value)
        hist = []
        total = sum(n for n, _ in histories)
        for s in range(n_steps):
            hist.append(sum(n * (h[min(s, len(h) - 1)] if h else 0.0) for n, h in histories) / total)
    return GenerationResult(steps=n_steps, history=hist, **out)


def generate(primitive, robot, q_start, q_goal, joint_limits=None, delta=0.3, steps=None, lr=None,
             init="interpolate", tol=1e-6, generator=None, progress=False, method=None) -> GenerationResult:
    """Natural movements for B requests: the most likely basis combination under the constraints.

    Args:
        primitive: a :class:`~torchmove.primitive.MovementPrimitive` (basis + HMM).
        robot: a :class:`~torchmove.kinematics.Robot` with the primitive's joints (same names and order),
            or a sequence of B robots (requests are grouped by robot and each group solved in one batch).
        q_start, q_goal: (B, J) or (J,) joint values (rad) at the first and last instant. A (J,) input
            gives B = 1 (results keep the batch dimension).
        joint_limits: None (each robot's limits), (J, 2) or (B, J, 2) [low, high] in rad (inf allowed).
        delta: weight box margin: |c_i| <= p_i,max (1 + delta); >= 0.
        steps: maximum objective evaluations per request (default 150 for "quasi-newton", 1500 for "adam";
            most requests stop much earlier). lr: "adam": initial step in box-normalised weights (default
            0.5); "quasi-newton": first step length when no curvature model is available (default 0.5).
            tol: relative improvement counted as progress (scales the stopping tests).
        init: "interpolate" (paper eq. 4, projected onto the constraints), "mean" (zero component weights),
            "random" (uniform in the box, from ``generator``) or a (B, J, p + 1) weight tensor.
        generator: torch.Generator for init="random" (the result is deterministic for a given seed).
        progress: show a tqdm progress bar.
        method: "quasi-newton" (default: projected BFGS from the Gauss-Newton matrix, ~28 evaluations per
            request) or "adam" (projected Adam, the previous default, ~470 steps per request).

    Returns:
        :class:`GenerationResult` with q (B, M, J), weights (B, J, p + 1), log_likelihood (B,),
        boundary_error (B,), limit_violation (B,), feasible (B,), converged (B,), steps, history.

    Infeasible requests (a boundary value outside the limits, a goal the weight box cannot reach, limits
    no weights in the box can meet) come back with ``feasible=False`` and a best-effort trajectory; they
    do not affect the other requests.
    """
    return solve(primitive, robot, q_start, q_goal, joint_limits=joint_limits, delta=delta, steps=steps, lr=lr,
                 init=init, tol=tol, generator=generator, progress=progress, method=method)
