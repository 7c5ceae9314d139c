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
  (:mod:`torchmove.generation.projection`): equalities, box and offset bound hold at every iterate to rounding.
* Joint-space via-points (``via``) and end velocities (``dq_start`` / ``dq_goal``, eq. 4) are more linear
  equality rows per joint (:mod:`torchmove.generation.problem`), kept exactly like the goal row;
  task-space via-points (``via_hand``) are a penalty term (:mod:`torchmove.generation.optim.hand`).
* Joint limits (at the M instants; linear in u) enter through an augmented Lagrangian (PHR) term
  ``w_b/(2M) Σ [max(0, ν/w_b + g)² − (ν/w_b)²]`` with g = q − high and low − q: when a request's inner
  iteration has converged its multipliers ν are updated, and while its violation exceeds half the
  feasibility tolerance (1e-4 rad in float64) and did not shrink 4x since the last update, ``w_b`` grows 10x
  (:class:`torchmove.generation.optim.penalty.LimitPenalty`, shared by both optimisers).
* The objective is ``−log P / M`` (the log-likelihood per instant: O(1) whatever M).

Optimisers (``method``):

* ``"quasi-newton"`` (default, :mod:`torchmove.generation.optim.quasi_newton`): a per-request projected quasi-Newton method.
  ε-active set for the box bounds (projected-Newton binding rule) in the tangent space of the goal
  hyperplanes; a dense BFGS model of the Hessian (n = J p, 16 for the bundled primitives) started from the
  Gauss-Newton / Fisher-scoring matrix of the HMM objective at the primitive's mean movement (posteriors
  fixed: a posterior-weighted Gaussian least squares in the task features, whose Jacobian is exact
  because q is linear in u), plus the penalty's exact Hessian; a KKT step by batched Cholesky per
  iteration, a per-request step radius; per-request Armijo backtracking on the projection arc (all trial
  points evaluated in one objective call, accepted per request). About 28 objective + gradient
  evaluations per request on the hand-raising requests (Adam: ~110), and tightly converged (on 200
  hand-raising requests its paired median log-likelihood difference to SLSQP is +3e-10). The paper's
  objective is evaluated by a fused batch-last kernel (:class:`torchmove.generation.objective.FusedObjective`).
* ``"adam"`` (:mod:`torchmove.generation.optim.adam`): projected Adam in the goal hyperplanes' tangent
  directions — first in the eigenbasis of the same Gauss-Newton matrix (scaled by λ^-0.25), then in an
  orthonormal basis — ``lr`` (default 0.5 in normalised weights); a trial step is
  accepted per request where the penalised objective does not increase (the step then grows), else
  halved along the gradient; it stops on a relative-decrease test.

Everything is per request: steps, line searches, Hessian models (or Adam's moments and step sizes), the
penalty weight and multipliers, the convergence test and the best feasible iterate (feasible first, then the
objective; otherwise the least violation). Finished requests are dropped from the computation, and all
contractions are broadcast-and-sum or per-matrix products (their reduction order does not depend on the
batch size), so a request's result does not depend on the other requests in the batch (measured with the
quasi-Newton method on the hand-raising requests: <= 4e-14 rad alone vs in a batch of 1,000, the same number
of evaluations; only the HMM's own kernels differ by rounding between batch sizes).
"""
from __future__ import annotations

import math
import warnings
from typing import Optional

import torch

from ..errors import GenerationWarning, IncompatibleError, ParameterError, ShapeError
from .grad_mode import with_autograd
from .objective import fused_objective, gauss_newton_curvature, log_likelihood, log_likelihood_objective
from .optim.adam import DEFAULT_LR, DEFAULT_STEPS as DEFAULT_ADAM_STEPS, optimise
from .optim.quasi_newton import DEFAULT_STEPS as DEFAULT_QN_STEPS, FIRST_STEP, optimise_qn
from .optim.hand import HandPenalty
from .problem import boundary_tol, build_problem, feasibility_tol, minimal_box_scale
from .feasible import explain_limits
from .requests import check_options, parse_end_velocity, parse_via, parse_via_hand, prepare
from .result import GenerationResult, assess, explain, merge_histories

__all__ = ["generate", "solve", "METHODS", "DEFAULT_METHOD"]

METHODS = ("quasi-newton", "adam")
DEFAULT_METHOD = "quasi-newton"


def generate(primitive, robot, q_start, q_goal, joint_limits=None, delta=0.3, steps=None, lr=None,
             init="interpolate", tol=1e-6, generator=None, progress=False, method=None,
             fused: Optional[bool] = None, via=None, strict_box: bool = False,
             via_hand=None, dq_start=None, dq_goal=None, prior=None,
             prior_weight: float = 1.0) -> GenerationResult:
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
            an object with ``initial_weights(q_start, q_goal, robot) -> (B, J, p + 1)`` (e.g. a trained
            :class:`torchmove.lightning.AmortizedGenerator`: a warm start),
            "random" (uniform in the box, from ``generator``) or a (B, J, p + 1) weight tensor.
        generator: torch.Generator for init="random" (the result is deterministic for a given seed).
        progress: show a tqdm progress bar.
        method: "quasi-newton" (default: projected BFGS from the Gauss-Newton matrix, ~28 evaluations per
            request) or "adam" (projected Adam, ~110 steps per request).
        fused: None (default): the fused objective kernel where it applies; False: the generic autograd
            path (same results to rounding); True: require the fused kernel.
        via: joint-space via-points ``[(t, q_t), ...]``: t a normalised time in (0, 1), q_t (J,) or (B, J)
            joint values (rad) the movement passes through at t, NaN where that joint is free. Met exactly
            like the boundary values (<= 1e-9 rad in float64); a request whose via-points the weight box
            cannot meet comes back with ``feasible=False`` (``via_error`` says by how much).
        strict_box: False (default): where the weight box cannot meet a request's boundary values (or
            via-points), that request's box is widened by the smallest factor that can (``box_scale``,
            status "box_widened"); True: the box is never widened and such a request comes back infeasible
            ("goal_unreachable").
        via_hand: task-space via-points ``[(t, xyz, tol), ...]``: t a normalised time in (0, 1), xyz (3,) or
            (B, 3) the hand position (m) relative to the shoulder in the robot's base frame (as
            :meth:`Robot.fk` returns it), tol > 0 (m). An augmented-Lagrangian term
            (:class:`~torchmove.generation.optim.hand.HandPenalty`) drives the hand within tol of xyz at t;
            a request where it ends farther comes back ``feasible=False``, status "via_unreachable"
            (``via_hand_error``: the largest distance, m).
        dq_start, dq_goal: end velocities (paper eq. 4): None (default: free), a number (every joint),
            (J,) or (B, J) values of dq/dt at t = 0 / t = 1 with respect to normalised time (rad per unit
            normalised time: a velocity in rad/s times the primitive's ``duration`` in s), NaN where that
            joint's velocity is free. Equality rows met exactly like the boundary values (<= 1e-9 in
            float64; ``velocity_error``), the box widened like for via-points; a joint whose end
            velocities no weights meet is left free there and reported ("velocity_unreachable").
        prior, prior_weight: a :class:`torchmove.prior.WeightPrior` (the demonstrations' weight
            distribution, :meth:`MovementPrimitive.weight_prior`) or None (default: the paper's objective).
            Given, the objective is the maximum-a-posteriori one of :mod:`torchmove.prior`:
            ``−log P / M + prior_weight · ½ mahalanobis²(weights) / M``, in the fused path with the
            prior's constant Hessian added to the Gauss-Newton matrix.

    Returns:
        :class:`GenerationResult` with q (B, M, J), weights (B, J, p + 1), log_likelihood (B,),
        boundary_error (B,), limit_violation (B,), feasible (B,), converged (B,), steps, history,
        via_error (B,), via_hand_error (B,), velocity_error (B,), status and reason (lists of B strings;
        :data:`~torchmove.generation.result.STATUSES`), box_scale (B,). A :class:`~torchmove.errors.GenerationWarning` is issued once per call when some
        request's status is not "ok".

    Infeasible requests (a boundary value outside the limits, a goal the weight box cannot reach, limits
    no weights in the box can meet) come back with ``feasible=False`` and a best-effort trajectory; they
    do not affect the other requests.
    """
    return solve(primitive, robot, q_start, q_goal, joint_limits=joint_limits, delta=delta, steps=steps, lr=lr,
                 init=init, tol=tol, generator=generator, progress=progress, method=method, fused=fused, via=via,
                 strict_box=strict_box, via_hand=via_hand, dq_start=dq_start, dq_goal=dq_goal, prior=prior,
                 prior_weight=prior_weight)


@with_autograd
def solve(primitive, robot, q_start, q_goal, joint_limits=None, delta=0.3, steps=None, lr=None,
          init="interpolate", tol=1e-6, generator=None, progress=False, objective_factory=None,
          history="log_likelihood", method=None, fused: Optional[bool] = None, via=None,
          strict_box: bool = False, via_hand=None, dq_start=None, dq_goal=None, prior=None,
          prior_weight: float = 1.0) -> GenerationResult:
    """:func:`generate` with a pluggable objective.

    ``objective_factory(primitive, robot) -> objective(q (A, M, J), idx (A,)) -> (A,)`` (minimised);
    None = the paper's −log-likelihood / M. Used by :mod:`torchmove.baselines` for MV, MA, MAV, MAA.
    ``history``: "log_likelihood" (the objective is −LL/M) or "objective" (log the mean objective).
    ``method``: "quasi-newton" (default; its Hessian model starts from the Gauss-Newton matrix of the HMM
    objective when ``objective_factory`` is None, else from a multiple of the identity) or "adam".
    ``fused``: evaluate the paper's objective with the fused batch-last kernel
    (:class:`~torchmove.generation.objective.FusedObjective`, quasi-Newton only) — None: where it applies,
    True: required (:class:`~torchmove.errors.IncompatibleError` where it does not), False: the generic
    autograd path (``Robot.task_features`` + ``GaussianHMM.log_prob``).
    ``prior``, ``prior_weight``: the weight prior added to whichever objective (see :func:`generate`).

    The optimisers differentiate the objective, so the solve runs with autograd on whatever the caller's
    mode: inside ``torch.no_grad()`` and ``torch.inference_mode()`` too (inference tensors among the inputs
    are copied to ordinary ones first; the results are ordinary tensors without a graph).
    """
    if method is None:
        method = DEFAULT_METHOD
    if steps is None:
        steps = DEFAULT_ADAM_STEPS if method == "adam" else DEFAULT_QN_STEPS
    if lr is None:
        lr = DEFAULT_LR if method == "adam" else FIRST_STEP
    check_options(method, steps, lr, tol, init, generator, METHODS)
    if not isinstance(strict_box, bool):
        raise ParameterError(f"strict_box is {strict_box!r}; expected True or False")
    if fused not in (None, True, False):
        raise ParameterError(f"fused is {fused!r}; expected None (where it applies), True or False")
    qs, qg, lim, groups = prepare(primitive, robot, q_start, q_goal, joint_limits, delta)
    basis = primitive.basis
    B, J = qs.shape
    dtype, device = qs.dtype, qs.device
    via_t, via_q = parse_via(via, B, J, dtype, device)
    hand_t, hand_x, hand_tol = parse_via_hand(via_hand, B, dtype, device)
    dq_s = parse_end_velocity(dq_start, "dq_start", B, J, dtype, device)
    dq_g = parse_end_velocity(dq_goal, "dq_goal", B, J, dtype, device)
    sel = lambda t, gi: None if t is None else t[gi]  # noqa: E731
    M = int(primitive.M)
    p = int(basis.n_components)
    duration = float(getattr(primitive, "duration", 1.0))
    factory = objective_factory or log_likelihood_objective
    if prior is not None:   # --- weight prior (MAP objective, torchmove.prior)
        from .. import prior as _prior
        prior_weight = _prior.check_prior(prior, prior_weight, basis)
    out = dict(q=torch.zeros(B, M, J, dtype=dtype, device=device),
               weights=torch.zeros(B, J, p + 1, dtype=dtype, device=device),
               log_likelihood=torch.zeros(B, dtype=dtype, device=device),
               boundary_error=torch.zeros(B, dtype=dtype, device=device),
               limit_violation=torch.zeros(B, dtype=dtype, device=device),
               feasible=torch.zeros(B, dtype=torch.bool, device=device),
               converged=torch.zeros(B, dtype=torch.bool, device=device),
               request_steps=torch.zeros(B, dtype=torch.long, device=device),
               objective=torch.zeros(B, dtype=dtype, device=device),
               via_error=torch.zeros(B, dtype=dtype, device=device),
               via_hand_error=torch.zeros(B, dtype=dtype, device=device),
               velocity_error=torch.zeros(B, dtype=dtype, device=device),
               box_scale=torch.ones(B, dtype=dtype, device=device))
    status, reason = [""] * B, [""] * B
    histories, n_steps = [], 0
    for rb, gi in groups:
        prob = build_problem(basis, qs[gi], qg[gi], lim[gi, :, 0], lim[gi, :, 1], delta, via_t,
                             None if via_q is None else via_q[gi], sel(dq_s, gi), sel(dq_g, gi))
        if not strict_box:   # the smallest widening of each request's box that meets its equalities
            sj = minimal_box_scale(prob)
            sb = torch.where(torch.isfinite(sj), sj, torch.ones_like(sj)).amax(-1)
            if bool((sb > 1).any()):
                prob.box_scale = sb
        if prob.n_via:   # via-points / end velocities the box cannot meet: that joint is left free (reported)
            drop = prob.unreachable_vias()
            if bool(drop.any()):
                free_ = lambda v: None if v is None else torch.where(drop, torch.full_like(v, math.nan), v)  # noqa: E731
                vq = None if prob.via_q is None else torch.where(drop[:, None, :], torch.full_like(prob.via_q,
                                                                                                   math.nan), prob.via_q)
                scale_ = prob.box_scale
                prob = build_problem(basis, qs[gi], qg[gi], lim[gi, :, 0], lim[gi, :, 1], delta, via_t, vq,
                                     free_(prob.dq_start), free_(prob.dq_goal))
                prob.box_scale = scale_
        if callable(getattr(init, "initial_weights", None)):   # an amortized generator: its weights
            init_g = init.initial_weights(qs[gi], qg[gi], rb).detach().to(dtype=dtype, device=device)
        else:
            init_g = init[gi] if torch.is_tensor(init) else init
        u0 = _initial(prob, basis, init_g, generator, gi.numel(), sel(dq_s, gi), sel(dq_g, gi))
        objective = factory(primitive, rb)
        if prior is not None:   # --- weight prior: the generic objective
            objective = _prior.with_prior(objective, basis, prior, prior_weight)
        hist_fn = (lambda o: -o.mean() * M) if history == "log_likelihood" else None
        if hand_t is not None:
            _check_hand_targets(hand_x[gi], rb)
        hand = None if hand_t is None else HandPenalty(prob, basis, rb, hand_t, hand_x[gi], hand_tol,
                                                       feasibility_tol(dtype))
        paper = objective_factory is None
        fast = fused_objective(primitive, rb) if paper and fused is not False else None
        if fused is True and fast is None:
            raise IncompatibleError("fused=True but the fused objective does not apply to this primitive / "
                                    "robot (a torchmove GaussianHMM with 6 features and a torchmove Robot of "
                                    "the same dtype, M >= 3, and the paper's objective, are needed); pass "
                                    "fused=None or False")
        if prior is not None and fast is not None:   # --- weight prior: fused value/gradient
            fast = _prior.PriorFusedObjective(fast, prior, prior_weight, basis, dtype, device)
        gn = getattr(objective_factory, "curvature_posteriors", None)   # an objective of the HMM's form
        if paper:
            curv = gauss_newton_curvature(primitive, rb, prob)
        elif gn is not None and method != "adam":
            curv = gauss_newton_curvature(primitive, rb, prob, posteriors=gn(primitive),
                                          scale=getattr(objective_factory, "curvature_scale", 1.0))
        else:
            curv = None
        # --- weight prior: its constant Hessian added to the curvature (Adam uses a curvature only with the
        # paper's objective, the case it was measured on)
        if prior is not None and (paper or method != "adam"):
            curv = _prior.with_prior_curvature(curv, prior, prior_weight, prob, M)
        if method == "adam":
            res = optimise(prob, objective, u0, steps=steps, lr=float(lr), tol=float(tol), progress=progress,
                           history_fn=hist_fn, hand=hand, fused=fast, curvature=curv)
        else:
            res = optimise_qn(prob, objective, u0, steps=steps, lr=float(lr), tol=float(tol), progress=progress,
                              history_fn=hist_fn, curvature=curv, fused=fast, hand=hand)
        with torch.no_grad():
            wts = prob.weights(res.u)
            q = basis.trajectory(wts).to(dtype)
            q_via = None if via_t is None else basis.trajectory(wts, t=via_t).to(dtype)
            checks = assess(log_likelihood(primitive.hmm, rb, q, duration), q, prob.q_start, prob.q_goal,
                            lim[gi, :, 0], lim[gi, :, 1], res.empty, q_via,
                            None if via_q is None else via_q[gi])
            if hand_t is not None:   # the raw hand distances at the via-point times
                q_hand = basis.trajectory(wts, t=hand_t).to(dtype)
                dist = (rb.fk(q_hand) - hand_x[gi]).norm(dim=-1)                 # (A, V)
                checks["via_hand_error"] = dist.amax(-1)
                checks["feasible"] = checks["feasible"] & (dist <= hand_tol).all(-1)
            vel = None
            if dq_s is not None or dq_g is not None:   # the end velocities reached
                got = basis.trajectory(wts, t=torch.tensor([0.0, 1.0], dtype=dtype, device=device),
                                       derivative=1).to(dtype)                       # (A, 2, J)
                want = torch.stack([torch.full_like(got[:, 0], math.nan) if v is None else v[gi]
                                    for v in (dq_s, dq_g)], 1)
                checks["velocity_error"] = torch.nan_to_num((got - want).abs(), nan=0.0).flatten(1).amax(-1)
                checks["feasible"] = checks["feasible"] & (checks["velocity_error"] <= boundary_tol(dtype))
                vel = (want, got)
            bs = torch.ones_like(checks["boundary_error"]) if prob.box_scale is None else prob.box_scale
            st_g, re_g = explain(list(primitive.joint_names), q, prob.q_start, prob.q_goal, lim[gi, :, 0],
                                 lim[gi, :, 1], checks, bs, via_t, None if via_q is None else via_q[gi], q_via,
                                 hand_t, None if hand_t is None else dist, hand_tol, vel)
            # "limits_violated": does any movement in the box meet the limits (an LP per violated joint)?
            re_g = explain_limits(prob, list(primitive.joint_names), q, st_g, re_g, feasibility_tol(dtype))
        for i_, b_ in enumerate(gi.tolist()):
            status[b_], reason[b_] = st_g[i_], re_g[i_]
        out["box_scale"][gi] = bs
        out["q"][gi] = q
        out["weights"][gi] = wts
        for k_, v_ in checks.items():
            out[k_][gi] = v_
        out["converged"][gi] = res.converged & checks["feasible"]
        out["request_steps"][gi] = res.request_steps
        out["objective"][gi] = res.objective.detach()
        histories.append((gi.numel(), res.history))
        n_steps = max(n_steps, res.steps)
    bad = [i for i, st_ in enumerate(status) if st_ != "ok"]
    if bad:
        kinds = sorted({status[i] for i in bad})
        warnings.warn(f"{len(bad)} of {B} requests did not come back 'ok' ({', '.join(kinds)}); first: request "
                      f"{bad[0]}: {reason[bad[0]]} (see GenerationResult.status / .reason)", GenerationWarning,
                      stacklevel=3)
    return GenerationResult(steps=n_steps, history=merge_histories(histories, n_steps), status=status,
                            reason=reason, **out)


def _check_hand_targets(x: torch.Tensor, robot) -> None:
    """Refuse task-space via-points (A, V, 3) farther than 100 reaches from the shoulder: no arm gets there,
    so it is a unit mistake (millimetres for metres), not a request to report as unreachable."""
    reach = getattr(robot, "reach", None)
    if reach is None or x.numel() == 0:
        return
    far = float(x.norm(dim=-1).max())
    if far > 100 * float(reach):
        raise ParameterError(f"via_hand has a target {far:.4g} m from the shoulder, more than 100 times the reach "
                             f"{float(reach):.3g} m of robot {getattr(robot, 'name', '?')!r}; expected metres "
                             f"relative to the shoulder (millimetres?)")


def _initial(problem, basis, init, generator, B, dq_start=None, dq_goal=None):
    J, p = problem.scale.shape
    dtype, device = problem.scale.dtype, problem.scale.device
    if init == "interpolate":   # eq. (4) with the requested end velocities (0 where free or not given)
        vel = [0.0 if v is None else torch.nan_to_num(v, nan=0.0) for v in (dq_start, dq_goal)]
        w = basis.interpolate(problem.q_start, problem.q_goal, *vel).to(dtype)
        u0 = w[..., :p] / problem.scale
    elif init == "mean":
        u0 = torch.zeros(B, J, p, dtype=dtype, device=device)
    elif init == "random":
        if generator is not None and torch.device(generator.device).type != torch.device(device).type:
            raw = torch.rand(B, J, p, generator=generator, dtype=dtype, device=generator.device).to(device)
        else:
            raw = torch.rand(B, J, p, generator=generator, dtype=dtype, device=device)
        lo, hi = problem.box()
        u0 = lo + raw * (hi - lo)
    elif torch.is_tensor(init):
        if tuple(init.shape) != (B, J, p + 1):
            raise ShapeError(f"init weights have shape {tuple(init.shape)}; expected ({B}, {J}, {p + 1})")
        u0 = init.to(dtype=dtype, device=device)[..., :p] / problem.scale
    else:
        raise ParameterError(f"init is {init!r}; expected 'interpolate', 'mean', 'random' or a (B, J, p+1) "
                             f"weight tensor")
    u0 = torch.where(problem.hi_u > problem.lo_u, u0, torch.zeros_like(u0))
    # a far-away start (box-normalised weights of 1e300) would overflow the projection; any point this far
    # outside the box [-1, 1] projects like one on its bounds' side
    return torch.nan_to_num(u0, nan=0.0, posinf=0.0, neginf=0.0).clamp(-1e6, 1e6)
