"""The demonstrations' weight distribution: a Gaussian prior over basis weights, its ProMP-style
conditioning on boundary values, and the maximum-a-posteriori generation objective.

Weights are flattened per request to ``w = weights.reshape(K)``, ``K = J (p + 1)`` (joint-major, the constant
offset last in each joint). The training demonstrations' weights ``W_n = basis.project(q_n)`` give

* ``mean = (1/N) sum_n W_n`` and the shrunk covariance
  ``cov = (1 - s) S + s diag(S) + eps I``, ``S = (1/N) sum_n (W_n - mean)(W_n - mean)^T``: with N ~ 10
  demonstrations and K ~ 20 weights ``S`` is singular; shrinkage ``s`` towards its diagonal plus
  ``eps`` (relative to the mean diagonal) makes it positive definite.

ProMP conditioning (:func:`conditioned_weights`): the Gaussian conditioned on the linear boundary rows
``A w = b`` (q(0) = q_start, q(1) = q_goal per joint): ``mean + cov A^T (A cov A^T)^-1 (b - A mean)``.

MAP objective (:func:`map_objective`), minimised per request by
``torchmove.generation.solve(..., objective_factory=map_objective(prior, weight))``::

    f(q) = -log p_HMM(features(q)) / M + weight * 0.5 (w(q) - mean)^T cov^-1 (w(q) - mean) / M

with ``w(q) = trajectory_weights(basis, q)`` (linear in q): the exact weights of eq. (3) of the
trajectory, i.e. the optimiser's own weights (``basis.project`` would re-project them with an error:
``project(trajectory(w)) != w``). The prior term's Hessian in the weights is the constant
``weight * cov^-1 / M``.

The fast path: ``torchmove.generate(primitive, robot, q_s, q_g, prior=primitive.weight_prior(),
prior_weight=weight)`` minimises the same objective with the fused HMM kernel
(:class:`PriorFusedObjective`: the prior's value and gradient in the batch-last layout, two small batched
products) and the quasi-Newton model started from the Gauss-Newton matrix plus the prior's constant Hessian
in the normalised weights (:func:`prior_hessian_u`). :func:`select_prior_weight` chooses ``weight`` by
leave-one-out prediction inside the training set; this is the library's recommended way to *predict* a
person's movement (``benchmarks/predict_humans.py``, "ours"). Without ``prior`` generation is the paper's
objective, unchanged.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any, Callable, Optional

import numpy as np
import torch

from .errors import GenerationWarning, ParameterError, ShapeError, require_finite

__all__ = ["WeightPrior", "weight_prior", "conditioned_weights", "map_objective", "PriorFusedObjective",
           "prior_hessian_u", "trajectory_weights", "with_prior", "with_prior_curvature", "check_prior", "select_prior_weight",
           "smoothness_quadratic", "trajectory_prior", "TRAJECTORY_PRIOR_CANDIDATES", "select_trajectory_prior",
           "leave_one_out_hmms", "leave_one_out_primitives", "cross_validated_log_likelihood",
           "prediction_box_margin", "HMM_MIN_COVAR_CANDIDATES", "select_hmm_min_covar", "retime_to_demonstrations"]


@dataclass
class WeightPrior:
    """Gaussian over flattened basis weights: ``mean`` (K,), ``cov`` (K, K), ``precision`` = cov^-1,
    ``shape`` = (J, p + 1) of one request's weights.

    A trajectory prior (:func:`trajectory_prior`) also carries ``smooth`` (M, M), a quadratic form on each
    joint's trajectory at the M instants (the term ``(1/M) sum_j q_j^T smooth q_j``, added to the
    Mahalanobis term), and ``curvature`` (K, K), the whole prior's Hessian in the weights (for the
    quasi-Newton model; None: ``precision``)."""

    mean: torch.Tensor
    cov: torch.Tensor
    precision: torch.Tensor
    shape: tuple
    smooth: Optional[torch.Tensor] = None
    curvature: Optional[torch.Tensor] = None

    def smooth_value(self, q: torch.Tensor) -> torch.Tensor:
        """(...,) the smoothness term ``(1/M) sum_j q_j^T smooth q_j`` of trajectories q (..., M, J) (0 without one)."""
        if self.smooth is None:
            return q.new_zeros(q.shape[:-2])
        S = self.smooth.to(dtype=q.dtype, device=q.device)
        return torch.einsum("...mj,mn,...nj->...", q, S, q) / q.shape[-2]

    def mahalanobis2(self, weights: torch.Tensor) -> torch.Tensor:
        """(...,) squared Mahalanobis distance of weights (..., J, p + 1) to the mean."""
        d = weights.reshape(*weights.shape[:-2], -1) - self.mean.to(weights.dtype)
        return torch.einsum("...k,kl,...l->...", d, self.precision.to(weights.dtype), d)


def weight_prior(basis: Any, q: Any, shrinkage: float = 0.2, eps: float = 1e-4) -> WeightPrior:
    """The demonstrations' weight distribution (see the module docstring).

    Args:
        basis: a :class:`torchmove.PCABasis`.
        q: (N, M, J) training trajectories at the basis's M instants (or Demonstrations), N >= 2.
        shrinkage: s in [0, 1], the weight of the diagonal in the shrunk covariance.
        eps: ridge added to the diagonal, relative to the mean diagonal of S (> 0).
    """
    if hasattr(q, "to_tensor") and not isinstance(q, torch.Tensor):
        q = q.to_tensor()
    q = torch.as_tensor(q, dtype=torch.float64)
    if q.dim() != 3 or q.shape[0] < 2:
        raise ShapeError(f"q has shape {tuple(q.shape)}; expected (N >= 2, M, J) training trajectories")
    if not 0.0 <= float(shrinkage) <= 1.0:
        raise ParameterError(f"shrinkage = {shrinkage}; expected a number in [0, 1]")
    if not float(eps) > 0:
        raise ParameterError(f"eps = {eps}; expected a positive ridge")
    w = basis.project(q.to(basis.dtype)).to(torch.float64)
    shape = tuple(w.shape[-2:])
    W = w.reshape(w.shape[0], -1)
    mean = W.mean(0)
    D = W - mean
    S = D.T @ D / W.shape[0]
    diag = torch.diag(torch.diag(S))
    scale = float(torch.diag(S).mean().clamp_min(1e-12))
    cov = (1 - shrinkage) * S + shrinkage * diag + eps * scale * torch.eye(S.shape[0], dtype=S.dtype)
    cov = 0.5 * (cov + cov.T)
    return WeightPrior(mean, cov, torch.linalg.inv(cov), shape)


def _boundary_rows(basis: Any) -> torch.Tensor:
    """(2, J, p + 1): the value of each weight's contribution to q_j(0) and q_j(1)."""
    ends = torch.tensor([0.0, 1.0], dtype=basis.dtype, device=basis.device)
    _, comp = basis.evaluate(ends)                                        # (2, J, p)
    one = torch.ones(2, basis.n_joints, 1, dtype=comp.dtype, device=comp.device)
    return torch.cat([comp, one], -1).to(torch.float64)


def _boundary_values(v: Any, name: str, J: int) -> torch.Tensor:
    """(B, J) float64 joint values from (B, J) or (J,) input, refused with ``name`` when malformed."""
    from .basis import _as_tensor

    t = _as_tensor(v, name, torch.float64, None)
    if t.dim() not in (1, 2) or t.shape[-1] != J:
        raise ShapeError(f"{name} has shape {tuple(t.shape)}; expected (B, {J}) or ({J},) joint values (rad)")
    require_finite(t, name)
    return t.reshape(-1, J)


def conditioned_weights(basis: Any, prior: WeightPrior, q_start: Any, q_goal: Any) -> torch.Tensor:
    """ProMP-style conditioned mean: weights (B, J, p + 1) of the prior conditioned on q(0) = q_start and
    q(1) = q_goal exactly (q_start, q_goal (B, J) or (J,), rad)."""
    qs, qg = (_boundary_values(v, n, basis.n_joints) for v, n in ((q_start, "q_start"), (q_goal, "q_goal")))
    if qs.shape[0] != qg.shape[0] and 1 not in (qs.shape[0], qg.shape[0]):
        raise ShapeError(f"q_start has {qs.shape[0]} requests but q_goal has {qg.shape[0]}; expected the same B")
    J, P = prior.shape
    rows = _boundary_rows(basis)                                          # (2, J, P)
    A = torch.zeros(2 * J, J * P, dtype=torch.float64)
    for e in range(2):
        for j in range(J):
            A[e * J + j, j * P:(j + 1) * P] = rows[e, j]
    mu, _ = basis.evaluate(torch.tensor([0.0, 1.0], dtype=basis.dtype, device=basis.device))
    mu = mu.to(torch.float64)                                             # (2, J)
    b = torch.cat([qs - mu[0], qg - mu[1]], -1)                           # (B, 2J)
    S = A @ prior.cov @ A.T
    gain = prior.cov @ A.T @ torch.linalg.pinv(S)                         # (K, 2J)
    w = prior.mean + (b - prior.mean @ A.T) @ gain.T
    return w.reshape(-1, J, P).to(basis.dtype)


def map_objective(prior: WeightPrior, weight: float = 1.0) -> Callable:
    """``objective_factory`` for ``torchmove.generation.solve``: the MAP objective of the module docstring,
    ``-LL(q) / M + weight * 0.5 * mahalanobis2(trajectory_weights(q)) / M`` per request (minimised)."""
    if not float(weight) >= 0:
        raise ParameterError(f"weight = {weight}; expected a number >= 0")

    def factory(primitive: Any, robot: Any) -> Callable:
        M = int(primitive.M)
        basis = primitive.basis
        rows = _rows_cache(basis)

        def objective(q: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
            ll = primitive.log_likelihood(q, robot).to(q.dtype)
            w = trajectory_weights(basis, q, rows(q))
            return (-ll + float(weight) * 0.5 * prior.mahalanobis2(w)) / M + float(weight) * prior.smooth_value(q)

        return objective

    return factory


# ------------------------------------------------------------------------------ MAP in the fast path
def _projection_rows(basis: Any, dtype: torch.dtype, device: Any) -> tuple[torch.Tensor, torch.Tensor]:
    """The exact inverse of eq. (3) at the M instants, per joint: L (J, p + 1, M) and the mean m (J, M) with
    ``w_j = L_j (q_j - m_j)`` for every trajectory ``q = basis.trajectory(w)`` (unmasked slots; masked slots
    get 0, as their weights are 0): ``L_j = pinv([B_j, 1])``, the joint least-squares left inverse of the
    trajectory map (components and offset together), computed in float64 with a cut-off far below any
    basis's conditioning.

    ``basis.project`` is *not* this map: it fits the components first and the offset from the residual, so
    ``project(trajectory(w)) != w`` wherever a component has a nonzero time average (~0.02 rad on the pbdlib
    letters). The prior is a distribution over weights, and generation optimises weights, so the prior is
    evaluated on the optimiser's own weights (:func:`trajectory_weights`); the demonstrations' weights (the
    prior's mean and covariance) stay ``basis.project`` of the recorded trajectories (they are not in the
    range of eq. 3)."""
    mean_t, comp_t = basis.evaluate(None)
    f64 = torch.float64
    C = comp_t.to(f64).permute(1, 0, 2)                                   # (J, M, p)
    J, M, p = C.shape
    T = torch.cat([C, torch.ones(J, M, 1, dtype=f64, device=C.device)], -1)   # (J, M, p + 1)
    keep = torch.cat([basis.component_mask.to(C.device), torch.ones(J, 1, dtype=torch.bool, device=C.device)], -1)
    L = torch.linalg.pinv(T, rtol=1e-12) * keep[..., None]               # (J, p + 1, M)
    return L.to(dtype=dtype, device=device), mean_t.t().contiguous().to(dtype=dtype, device=device)


def _rows_cache(basis: Any) -> Callable:
    """``rows(q)``: :func:`_projection_rows` of ``basis`` for q's dtype and device, computed once per pair."""
    cache: dict = {}

    def rows(q: torch.Tensor) -> tuple:
        key = (q.dtype, q.device)
        if key not in cache:
            cache[key] = _projection_rows(basis, q.dtype, q.device)
        return cache[key]

    return rows


def trajectory_weights(basis: Any, q: torch.Tensor, rows: Optional[tuple] = None) -> torch.Tensor:
    """Weights (..., J, p + 1) of trajectories q (..., M, J) by the exact inverse of eq. (3)
    (:func:`_projection_rows`): ``trajectory_weights(basis, basis.trajectory(w)) == w`` (masked slots 0),
    unlike ``basis.project``. Linear and differentiable in q; the prior's terms are evaluated on these.
    ``rows``: :func:`_projection_rows`'s result for q's dtype and device, if already computed."""
    if not isinstance(q, torch.Tensor) or not q.is_floating_point():
        raise ParameterError(f"q is {type(q).__name__}{'' if not isinstance(q, torch.Tensor) else ' of ' + str(q.dtype)}; "
                             f"expected a floating-point tensor (..., M, J) of joint trajectories")
    if q.dim() < 2 or tuple(q.shape[-2:]) != (int(basis.M), int(basis.n_joints)):
        raise ShapeError(f"q has shape {tuple(q.shape)}; expected (..., {int(basis.M)}, {int(basis.n_joints)}) = "
                         f"(..., the basis's M instants, joints)")
    L, m = _projection_rows(basis, q.dtype, q.device) if rows is None else rows
    return torch.einsum("jkm,...mj->...jk", L, q - m.t())


class PriorFusedObjective:
    """``value_and_grad(qT (J, M, A)) -> (f (A,), df/dqT (J, M, A))`` of
    ``base(qT) + weight * 0.5 * mahalanobis2(trajectory_weights(q)) / M``: a
    :class:`~torchmove.generation.objective.FusedObjective` (or None: the prior alone) plus the weight
    prior, in the same batch-last layout. The prior term is a quadratic in q (the weights are linear in q), so
    its value and gradient are two small batched products per call."""

    def __init__(self, base: Any, prior: WeightPrior, weight: float, basis: Any, dtype: torch.dtype, device: Any):
        self.base = base
        J, P = prior.shape
        self.M = int(basis.M)
        self.L, self.m = _projection_rows(basis, dtype, device)          # (J, P, M), (J, M)
        self.mean = prior.mean.to(dtype=dtype, device=device).reshape(J, P, 1)
        self.prec = (prior.precision.to(dtype=dtype, device=device) * (float(weight) / self.M)).reshape(J, P, J, P)
        self.smooth = None if prior.smooth is None else \
            prior.smooth.to(dtype=dtype, device=device) * (float(weight) / self.M)   # (M, M)

    def prior_value_and_grad(self, qT: torch.Tensor):
        """The prior term alone: value (A,), gradient (J, M, A)."""
        d = torch.bmm(self.L, qT - self.m[..., None]) - self.mean          # (J, P, A)
        Pd = torch.einsum("jpkq,kqa->jpa", self.prec, d)
        f = 0.5 * (d * Pd).sum((0, 1))
        g = torch.bmm(self.L.transpose(1, 2), Pd)
        if self.smooth is not None:   # (1/M) q_j^T S q_j per joint, on the trajectory itself
            Sq = torch.einsum("mn,jna->jma", self.smooth, qT)
            f = f + (qT * Sq).sum((0, 1))
            g = g + 2.0 * Sq
        return f, g

    def value_and_grad(self, qT: torch.Tensor):
        fp, gp = self.prior_value_and_grad(qT)
        if self.base is None:
            return fp, gp
        f, g = self.base.value_and_grad(qT)
        return f + fp, g + gp


def prior_hessian_u(prior: WeightPrior, weight: float, problem: Any, M: int) -> torch.Tensor:
    """The prior term's constant Hessian (n, n), n = J p, in a generation problem's normalised weights u
    (``w = problem.weights(u)`` is affine in u: components ``u h``, offset ``q_s - mean(0) - (u h) . b(0)``)."""
    scale, comp0 = problem.scale, problem.comp0                          # (J, p)
    J, p = scale.shape
    P = p + 1
    dtype, device = scale.dtype, scale.device
    G = torch.zeros(J, P, J, p, dtype=dtype, device=device)
    jj = torch.arange(J, device=device)
    kk = torch.arange(p, device=device)
    G[jj[:, None], kk[None, :], jj[:, None], kk[None, :]] = scale
    G[jj[:, None], torch.full_like(kk, p)[None, :], jj[:, None], kk[None, :]] = -scale * comp0
    fixed = (problem.hi_u <= problem.lo_u).reshape(J * p)                # masked slots stay at 0
    G = G.reshape(J * P, J * p)
    G[:, fixed] = 0
    prec = prior.precision if prior.curvature is None else prior.curvature
    H = G.T @ (prec.to(dtype=dtype, device=device) * (float(weight) / int(M))) @ G
    return 0.5 * (H + H.T)


def with_prior(objective: Callable, basis: Any, prior: WeightPrior, weight: float) -> Callable:
    """A generation objective ``(q (A, M, J), idx) -> (A,)`` plus the weight prior term
    ``weight * 0.5 * mahalanobis2(trajectory_weights(q)) / M`` (the generic autograd path of the MAP objective)."""
    M = int(basis.M)
    rows = _rows_cache(basis)

    def objective_map(q: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        return objective(q, idx) + float(weight) * (0.5 * prior.mahalanobis2(trajectory_weights(basis, q, rows(q))) / M
                                                    + prior.smooth_value(q))

    return objective_map


def with_prior_curvature(curvature: Optional[Callable], prior: WeightPrior, weight: float, problem: Any,
                         M: int) -> Callable:
    """``curvature(u, idx) -> (A, n, n)`` plus the prior's constant Hessian (:func:`prior_hessian_u`);
    ``curvature`` None: the prior's Hessian plus the identity scaled to its mean diagonal (a model for
    the rest of the objective)."""
    H = prior_hessian_u(prior, weight, problem, M)
    if curvature is None:
        n = H.shape[0]
        H = H + torch.eye(n, dtype=H.dtype, device=H.device) * H.diagonal().mean().clamp_min(1e-12)

    def curv(u: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        base = H.expand(u.shape[0], *H.shape) if curvature is None else curvature(u, idx) + H
        return base.clone()

    return curv


def check_prior(prior: Any, weight: Any, basis: Any) -> float:
    """Validate ``generate(prior=..., prior_weight=...)``: a :class:`WeightPrior` of this basis's weight
    shape and a finite weight >= 0; returns the weight as a float."""
    if not isinstance(prior, WeightPrior):
        hint = " (call it: prim.weight_prior())" if callable(prior) else ""
        raise ParameterError(f"prior is {type(prior).__name__}{hint}; expected a torchmove.prior.WeightPrior "
                             f"(prim.weight_prior() or torchmove.prior.weight_prior(basis, demonstrations)) or None")
    want = (int(basis.n_joints), int(basis.n_components) + 1)
    if tuple(prior.shape) != want:
        raise ShapeError(f"prior has weight shape {tuple(prior.shape)}; the primitive's basis has {want} "
                         f"(joints, components + 1): build the prior from this primitive's basis")
    if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not math.isfinite(float(weight)) \
            or float(weight) < 0:
        raise ParameterError(f"prior_weight is {weight!r}; expected a finite number >= 0")
    M = int(basis.M)
    if prior.smooth is not None and tuple(prior.smooth.shape) != (M, M):
        raise ShapeError(f"prior has a smoothness form of shape {tuple(prior.smooth.shape)}; the primitive has "
                         f"M = {M} instants: build the prior from this primitive's basis")
    return float(weight)


def _leave_one_out_priors(basis: Any, q: torch.Tensor, shrinkage: float, eps: float):
    """Means (N, K) and precisions (N, K, K) of the weight prior of each demonstration's N - 1 others."""
    N = q.shape[0]
    means, precs = [], []
    for n in range(N):
        keep = [k for k in range(N) if k != n]
        pr = weight_prior(basis, q[keep], shrinkage=shrinkage, eps=eps)
        means.append(pr.mean)
        precs.append(pr.precision)
    return torch.stack(means), torch.stack(precs)


def _loo_hand_errors(primitive: Any, robot: Any, q: torch.Tensor, demo: torch.Tensor, factory: Callable,
                     joint_limits: Any, delta: float = 0.3) -> torch.Tensor:
    """Normalised hand-path errors (R,) of the movements generated, in one batch under the objectives of
    ``factory``, for the requests r = the start/goal of demonstration ``demo[r]`` of q (N, M, J), against
    that demonstration (mean over the M instants of |hand - hand_n| / reach)."""
    from .evaluation import hand_path_error
    from .generation import solve

    res = solve(primitive, robot, q[demo, 0], q[demo, -1], joint_limits=joint_limits, objective_factory=factory,
                history="objective", delta=delta)
    return hand_path_error(robot, res.q, q[demo])


def select_prior_weight(primitive: Any, robot: Any = None, weights=(0.0, 1.0, 10.0, 100.0), joint_limits: Any = None,
                        shrinkage: float = 0.2, eps: float = 1e-4) -> tuple[float, dict]:
    """Choose ``prior_weight`` by leave-one-out prediction inside the training set.

    For every stored training demonstration n and every candidate weight, generate a movement with n's own
    start and goal under the MAP objective whose prior is built from the *other* demonstrations, and
    measure its hand-path error against n (mean over the M instants of |hand - hand_n| / reach, same
    normalised time). The weight with the lowest median error is returned (ties: the smaller weight). The
    HMM is the primitive's (trained on all demonstrations, n included: refitting it N times would cost N
    EM runs), which favours small weights slightly; the prior never sees n. All N x len(weights) requests
    are solved in one batch (the generic autograd objective: each request has its own prior).

    Args:
        primitive: a :class:`~torchmove.primitive.MovementPrimitive` that stores its demonstrations (N >= 3).
        robot: the robot the demonstrations were performed on (default: the primitive's demonstrator).
        weights: candidate prior weights (>= 0; 0 is the paper's objective).
        joint_limits: passed to :func:`torchmove.generate` ((J, 2) or None).
        shrinkage, eps: the prior's covariance regularisation (:func:`weight_prior`).

    Returns:
        (best weight, {weight: median error}).
    """
    from .generation.objective import log_likelihood_objective

    robot = primitive.demonstrator if robot is None else robot
    q = getattr(primitive, "demonstrations", None)
    if q is None or q.shape[0] < 3:
        raise ParameterError("select_prior_weight needs a primitive that stores >= 3 training demonstrations")
    cands = [float(w) for w in weights]
    if not cands or any(not (math.isfinite(w) and w >= 0) for w in cands):
        raise ParameterError(f"weights = {weights!r}; expected a non-empty sequence of finite numbers >= 0")
    basis = primitive.basis
    q = q.to(robot.dtype)
    N, G = q.shape[0], len(cands)
    means, precs = _leave_one_out_priors(basis, q, shrinkage, eps)
    lam = torch.tensor(cands, dtype=q.dtype).repeat_interleave(N)        # (G N,) request r: weight r // N
    demo = torch.arange(N).repeat(G)                                      # demonstration r % N
    M = int(primitive.M)
    rows = _rows_cache(basis)

    def factory(prim, rb):
        base = log_likelihood_objective(prim, rb)

        def objective(qq, idx):
            n = demo[idx.cpu()]
            d = trajectory_weights(basis, qq, rows(qq)).reshape(qq.shape[0], -1) - means[n].to(qq.dtype)
            m2 = torch.einsum("ak,akl,al->a", d, precs[n].to(qq.dtype), d)
            return base(qq, idx) + lam[idx.cpu()].to(qq.dtype) * 0.5 * m2 / M
        return objective

    err = _loo_hand_errors(primitive, robot, q, demo, factory, joint_limits)
    scores = {w: float(err[g * N:(g + 1) * N].median()) for g, w in enumerate(cands)}
    best = min(cands, key=lambda w: (scores[w], w))
    return best, scores


# ------------------------------------------------------------------ trajectory prior (weights + smoothness)
def _derivative_matrix(M: int, dt: float, order: int, dtype: torch.dtype, device: Any) -> torch.Tensor:
    """(M, M) D with ``D x`` the ``order``-th time derivative of x (M,) by second-order finite differences
    (``torch.gradient(edge_order=2)`` applied ``order`` times, as :mod:`torchmove.baselines` does)."""
    eye = torch.eye(M, dtype=dtype, device=device)
    D = torch.gradient(eye, spacing=dt, dim=0, edge_order=2)[0]
    out = eye
    for _ in range(order):
        out = D @ out
    return out


def smoothness_quadratic(basis: Any, order: int, duration: float = 1.0) -> tuple[torch.Tensor, torch.Tensor, float]:
    """The mean squared joint velocity (order 1, rad²/s²) or acceleration (order 2, rad²/s⁴) over the M
    instants, ``E(w) = (1/M) sum_j |a_j + B_j c_j|²`` (c_j the component weights; the offset does not move
    it), as a quadratic in the flattened weights (K,): returns ``(H (K, K), g (K,), e0)`` with
    ``E(w) = w^T H w + 2 g^T w + e0`` (``H`` is zero in the offset rows and columns)."""
    if order not in (1, 2):
        raise ParameterError(f"order = {order!r}; expected 1 (velocity) or 2 (acceleration)")
    M, J, p = int(basis.M), int(basis.n_joints), int(basis.n_components)
    mean_t, comp_t = basis.evaluate(None)
    mean_t, comp_t = mean_t.to(torch.float64), comp_t.to(torch.float64)       # (M, J), (M, J, p)
    D = _derivative_matrix(M, float(duration) / (M - 1), order, torch.float64, mean_t.device)
    a = D @ mean_t                                                            # (M, J)
    B = torch.einsum("mn,njp->mjp", D, comp_t)                                # (M, J, p)
    P = p + 1
    H = torch.zeros(J, P, J, P, dtype=torch.float64, device=mean_t.device)
    g = torch.zeros(J, P, dtype=torch.float64, device=mean_t.device)
    jj = torch.arange(J, device=mean_t.device)
    H[jj, :p, jj, :p] = torch.einsum("mjp,mjq->jpq", B, B) / M
    g[:, :p] = torch.einsum("mjp,mj->jp", B, a) / M
    return H.reshape(J * P, J * P), g.reshape(-1), float((a * a).sum() / M)


def _smoothness_energy(H: torch.Tensor, g: torch.Tensor, e0: float, W: torch.Tensor) -> torch.Tensor:
    """E(w) (N,) of flattened weights W (N, K)."""
    return torch.einsum("nk,kl,nl->n", W, H, W) + 2 * W @ g + e0


def _smoothness_terms(basis: Any, q: torch.Tensor, velocity: float, acceleration: float, duration: float):
    """The smoothness part of :func:`trajectory_prior` for training trajectories q (N, M, J): the q-space form
    S (M, M) (or None) and its Hessian in the weights (K, K) (zeros without one)."""
    M = int(basis.M)
    W = basis.project(q.to(basis.dtype)).to(torch.float64).reshape(q.shape[0], -1)
    K = W.shape[1]
    S, Hw = None, torch.zeros(K, K, dtype=torch.float64, device=W.device)
    for order, mu in ((1, float(velocity)), (2, float(acceleration))):
        if mu > 0:
            H, g, e0 = smoothness_quadratic(basis, order, duration)
            ref = float(_smoothness_energy(H, g, e0, W).median().clamp_min(1e-12))
            D = _derivative_matrix(M, float(duration) / (M - 1), order, torch.float64, W.device)
            term = (mu / ref) * (D.T @ D)                 # mu E / ref = (1/M) sum_j q_j^T term q_j
            S = term if S is None else S + term
            Hw = Hw + (2.0 * M * mu / ref) * H            # the same term's Hessian (x M) in the weights
    return S, Hw


def trajectory_prior(basis: Any, q: Any, weight: float = 1.0, velocity: float = 0.0, acceleration: float = 0.0,
                     duration: float = 1.0, shrinkage: float = 0.2, eps: float = 1e-4) -> WeightPrior:
    """A trajectory prior: the demonstrations' weight distribution (weight ``weight``, :func:`weight_prior`)
    plus the minimum joint velocity / acceleration energies (weights ``velocity``, ``acceleration``), for
    ``generate(..., prior=..., prior_weight=1)``. The generation objective becomes::

        -log P / M + weight * 0.5 * mahalanobis2(w(q)) / M + velocity * E_1(q) / E_1ref
                   + acceleration * E_2(q) / E_2ref

    ``E_o`` the mean squared joint velocity (o = 1, rad²/s²) or acceleration (o = 2, rad²/s⁴) of the
    trajectory over the M instants (what MAV / MAA minimise, :mod:`torchmove.baselines`), ``E_oref`` its
    median over the basis reconstructions of the demonstrations ``q`` (so the weights are unit-free). All
    terms are quadratic in q, so they run in generation's fused path; their Hessian in the weights goes to
    the quasi-Newton model. ``velocity`` large gives MAV's movement, ``acceleration`` large MAA's,
    ``weight`` large the ProMP conditioned mean, all zero the paper's objective: which mixture predicts a
    person best is a property of the movement, chosen by :func:`select_trajectory_prior`.

    Args:
        basis: a :class:`torchmove.PCABasis`; q: (N, M, J) training trajectories (or Demonstrations), N >= 2.
        weight, velocity, acceleration: finite numbers >= 0, not all 0.
        duration: seconds per movement (the primitive's ``duration``).
        shrinkage, eps: the weight distribution's covariance regularisation (:func:`weight_prior`).
    """
    terms = {"weight": weight, "velocity": velocity, "acceleration": acceleration}
    for k, v in terms.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)) or float(v) < 0:
            raise ParameterError(f"{k} = {v!r}; expected a finite number >= 0")
    if not any(float(v) > 0 for v in terms.values()):
        raise ParameterError("weight, velocity and acceleration are all 0; expected at least one > 0 "
                             "(all 0 is the paper's objective: generate without a prior)")
    if not (isinstance(duration, (int, float)) and math.isfinite(float(duration)) and float(duration) > 0):
        raise ParameterError(f"duration = {duration!r}; expected a positive number of seconds")
    demo = weight_prior(basis, q, shrinkage=shrinkage, eps=eps)
    if hasattr(q, "to_tensor") and not isinstance(q, torch.Tensor):
        q = q.to_tensor()
    S, Hw = _smoothness_terms(basis, torch.as_tensor(q), velocity, acceleration, duration)
    lam = float(weight)
    prec = lam * demo.precision
    cov = demo.cov / lam if lam > 0 else demo.cov
    return WeightPrior(demo.mean, cov, prec, demo.shape, smooth=S, curvature=prec + Hw if S is not None else None)


#: the candidates of :func:`select_trajectory_prior`: (weight, velocity, acceleration); (0, 0, 0) is the
#: paper's objective, (10, 0, 0) the MAP objective, and the others are dominated by one term: the
#: demonstrations' mean (the ProMP conditioned mean), minimum joint velocity (MAV) or acceleration (MAA),
#: with the HMM breaking near-ties. (Intermediate mixtures were chosen often by the inner loop and
#: generalised worse: more candidates, more selection noise with ~10 demonstrations; adding (0, 100, 0), the
#: best fixed option on the DHP19 raises, raised the nested selection's raise error from 0.0409 to 0.0423;
#: both measured with the earlier re-projected weight term.) With the exact weight term (1000, 0, 0) is
#: the conditioned mean wherever the weight box does not bind (letter S: to < 1e-5 rad on 6 of 10 folds).
TRAJECTORY_PRIOR_CANDIDATES = ((0.0, 0.0, 0.0), (10.0, 0.0, 0.0), (1000.0, 0.0, 0.0), (0.0, 1000.0, 0.0),
                               (0.0, 0.0, 1000.0))


def leave_one_out_hmms(primitive: Any, robot: Any = None) -> list:
    """The primitive's HMM refitted N times, each on the task features of all stored training
    demonstrations but one (same configuration and EM settings; the primitive's basis is not refitted):
    a list of N :class:`~torchmove.hmm.GaussianHMM`, entry n without demonstration n."""
    from .hmm import GaussianHMM
    from .primitive import _split_hmm_kwargs

    robot = primitive.demonstrator if robot is None else robot
    q = getattr(primitive, "demonstrations", None)
    if q is None or q.shape[0] < 3:
        raise ParameterError("leave-one-out refits need a primitive that stores >= 3 training demonstrations")
    N = q.shape[0]
    feats = robot.task_features(q.to(torch.float64), float(getattr(primitive, "duration", 1.0))).to(torch.float64)
    cfg = primitive.hmm.config()
    _, fitkw = _split_hmm_kwargs(GaussianHMM, (getattr(primitive, "info", None) or {}).get("hmm_kwargs"))
    return [GaussianHMM(**cfg, dtype=torch.float64, device=q.device).fit(feats[[k for k in range(N) if k != n]], **fitkw)
            for n in range(N)]


def _learn_settings(primitive: Any) -> dict:
    """The keyword arguments of ``MovementPrimitive.learn`` that rebuild ``primitive``'s configuration on
    other demonstrations (states, topology, components / variance, degree, fit tolerance, HMM options)."""
    info = getattr(primitive, "info", None) or {}
    if "n_states" not in info:
        raise ParameterError("the primitive does not record its learn() settings (info['n_states'] missing); "
                             "expected a primitive made by MovementPrimitive.learn")
    topo = (getattr(primitive, "hmm_config", None) or {}).get("topology", "left-right")
    if isinstance(topo, dict):   # a tensor topology: the stored copy
        topo = getattr(primitive, "_topology_tensor", None)
        if topo is None:
            raise ParameterError("the primitive's HMM topology tensor is not stored; cannot refit it")
    kw = {"n_states": int(info["n_states"]), "topology": topo, "M": int(primitive.M),
          "hmm_kwargs": dict(info.get("hmm_kwargs") or {}), "degree": info.get("degree", "auto"),
          "fit_tol": float(info.get("fit_tol", 1e-3))}
    hcfg = getattr(primitive, "hmm_config", None) or {}
    for k in ("min_covar", "min_covar_scale"):   # per-feature floors (lists) are not in info's scalar record
        if k not in kw["hmm_kwargs"] and hcfg.get(k) is not None:
            kw["hmm_kwargs"][k] = hcfg[k]
    if info.get("n_components") is not None:
        kw["n_components"] = int(info["n_components"])
        if info.get("variance") is not None:
            kw["variance"] = info["variance"]
    else:
        kw["variance"] = info.get("variance")
        if info.get("min_components") is not None:
            kw["min_components"] = int(info["min_components"])
    return kw


def leave_one_out_primitives(primitive: Any, robot: Any = None) -> list:
    """The primitive relearned N times, each from all stored training demonstrations but one, with the
    primitive's own ``learn`` settings: the PCA basis *and* the HMM refitted (a fully nested refit; the
    inner held-out demonstration influences neither). A list of N primitives, entry n without
    demonstration n; their ``.hmm`` are :func:`leave_one_out_hmms`'s models (same features, same EM)."""
    from .data import Demonstrations
    from .primitive import MovementPrimitive

    robot = primitive.demonstrator if robot is None else robot
    q = getattr(primitive, "demonstrations", None)
    if q is None or q.shape[0] < 3:
        raise ParameterError("leave-one-out refits need a primitive that stores >= 3 training demonstrations")
    kw = _learn_settings(primitive)
    names = list(primitive.joint_names)
    dur = float(getattr(primitive, "duration", 1.0))
    N = q.shape[0]
    if "n_components" in kw and N - 1 < kw["n_components"] + 1:
        raise ParameterError(f"the primitive has {kw['n_components']} components per joint and {N} stored "
                             f"demonstrations: a refit without one has {N - 1} < {kw['n_components'] + 1}; expected "
                             f">= {kw['n_components'] + 2} demonstrations for leave-one-out refits")
    out = []
    for n in range(N):
        keep = [k for k in range(N) if k != n]
        out.append(MovementPrimitive.learn(Demonstrations(q[keep].to(torch.float64), names, duration=dur), robot, **kw))
    return out


def cross_validated_log_likelihood(primitive: Any, robot: Any = None, hmms: Optional[list] = None) -> torch.Tensor:
    """(N,) each stored training demonstration's log-likelihood under the HMM fitted without it
    (:func:`leave_one_out_hmms`, or ``hmms`` from it). The in-sample ``primitive.training_log_likelihood``
    is optimistic (EM fitted each demonstration); these are the scores a new demonstration of the same
    movement is comparable with, so their range is the reference for "is this movement typical?"."""
    robot = primitive.demonstrator if robot is None else robot
    hmms = leave_one_out_hmms(primitive, robot) if hmms is None else hmms
    q = primitive.demonstrations
    feats = robot.task_features(q.to(torch.float64), float(getattr(primitive, "duration", 1.0))).to(torch.float64)
    if len(hmms) != q.shape[0]:
        raise ShapeError(f"hmms has {len(hmms)} models; expected one per stored demonstration ({q.shape[0]})")
    with torch.no_grad():
        return torch.stack([h.log_prob(feats[n]) for n, h in enumerate(hmms)])


def _nested_hand_errors(robot: Any, q: torch.Tensor, cands: list, joint_limits: Any,
                        shrinkage: float, eps: float, primitives: list, delta: float = 0.3) -> torch.Tensor:
    """(G, N) hand-path errors of the fully nested selection: demonstration n predicted by ``primitives[n]``
    (basis and HMM learned without n) through ``torchmove.generate``'s own path, with the trajectory prior of
    candidate g built from that primitive's basis and demonstrations ((0, 0, 0): no prior, the paper's
    objective), exactly as the prediction is made outside the selection."""
    from .generation import generate

    N, G = q.shape[0], len(cands)
    err = torch.empty(G, N, dtype=torch.float64)
    reach = robot.reach
    with torch.no_grad():
        hand_true = robot.fk(q) / reach                                       # (N, M, 3)
    for n in range(N):   # one primitive per inner fold; the candidates of a fold are one request each
        sub = primitives[n]
        qs, qg = q[n, 0][None], q[n, -1][None]
        for g, (w, v, a) in enumerate(cands):
            with warnings.catch_warnings():   # statuses of inner predictions (e.g. box_widened) are not the user's
                warnings.simplefilter("ignore", GenerationWarning)
                if w > 0 or v > 0 or a > 0:
                    tp = trajectory_prior(sub.basis, sub.demonstrations, w, v, a, duration=float(sub.duration),
                                          shrinkage=shrinkage, eps=eps)
                    res = generate(sub, robot, qs, qg, joint_limits=joint_limits, prior=tp, prior_weight=1.0,
                                   delta=delta)
                else:
                    res = generate(sub, robot, qs, qg, joint_limits=joint_limits, delta=delta)
            with torch.no_grad():
                hp = robot.fk(res.q.detach().to(q.dtype)) / reach
                err[g, n] = (hp[0] - hand_true[n]).norm(dim=-1).mean().to(torch.float64)
    return err


def select_trajectory_prior(primitive: Any, robot: Any = None, candidates=TRAJECTORY_PRIOR_CANDIDATES,
                            joint_limits: Any = None, refit_hmm: bool = True, shrinkage: float = 0.2,
                            eps: float = 1e-4, hmms: Optional[list] = None, nested: bool = False,
                            primitives: Optional[list] = None, delta: float = 0.3) -> tuple[tuple, dict]:
    """Choose the trajectory prior (:func:`trajectory_prior`'s ``(weight, velocity, acceleration)``) that
    predicts held-out demonstrations best, by leave-one-out inside the training set.

    For every stored training demonstration n and every candidate, generate a movement with n's own start
    and goal and measure its hand-path error against n (mean over the M instants of |hand - hand_n| /
    reach, same normalised time). Returns the candidate with the lowest median error (ties: the earlier
    candidate) and ``{candidate: median error}``.

    ``nested=False`` (default): the primitive's basis (fitted with n) is kept, the prior is built from the
    other demonstrations and (``refit_hmm``) the HMM refitted without n (``hmms``: from
    :func:`leave_one_out_hmms`); all N x len(candidates) requests are solved in one batch (the generic
    autograd objective).

    ``nested=True``: a fully nested refit. Inner fold n relearns the primitive from the other
    demonstrations with the primitive's own ``learn`` settings (:func:`leave_one_out_primitives`: PCA
    basis *and* HMM), builds the candidate's prior from them and generates with ``torchmove.generate``
    (the fused path) exactly as the prediction outside the selection is made, so n influences nothing of
    its own prediction. Cost: N ``learn`` runs on N - 1 demonstrations plus N x len(candidates)
    single-request generations (one primitive per inner fold, so not one batch). ``primitives``: the
    relearned primitives if already computed (``refit_hmm`` and ``hmms`` do not apply: every inner fold
    relearns its HMM). Measured (``benchmarks/predict_humans.py --nested``, 60
    outer folds, with the earlier re-projected weight term, before :func:`trajectory_weights`): it does not predict better than the default on these sets (better on the DHP19 raises,
    0.0409 vs 0.0494; equal on curls and hand_raise; worse on letters S, Z and figure3): with 9 inner
    folds the choice is dominated by selection noise, not by the leak of the shared basis.
    """
    robot = primitive.demonstrator if robot is None else robot
    q = getattr(primitive, "demonstrations", None)
    if q is None or q.shape[0] < 3:
        raise ParameterError("select_trajectory_prior needs a primitive that stores >= 3 training demonstrations")
    if isinstance(delta, bool) or not isinstance(delta, (int, float)) or not math.isfinite(float(delta)) \
            or float(delta) < 0:
        raise ParameterError(f"delta = {delta!r}; expected a finite weight-box margin >= 0")
    delta = float(delta)
    cands = [tuple(float(x) for x in c) for c in candidates]
    if not cands or any(len(c) != 3 or not all(math.isfinite(x) and x >= 0 for x in c) for c in cands):
        raise ParameterError(f"candidates = {candidates!r}; expected (weight, velocity, acceleration) triples of "
                             f"finite numbers >= 0")
    basis = primitive.basis
    q = q.to(robot.dtype)
    N, G = q.shape[0], len(cands)
    if nested:
        if hmms is not None:
            raise ParameterError("select_trajectory_prior(nested=True) relearns basis and HMM per inner fold: "
                                 "pass primitives= (leave_one_out_primitives) instead of hmms=")
        if primitives is None:
            primitives = leave_one_out_primitives(primitive, robot)
        elif len(primitives) != N:
            raise ShapeError(f"primitives has {len(primitives)} entries; expected one per stored demonstration ({N})")
        err = _nested_hand_errors(robot, q, cands, joint_limits, shrinkage, eps, primitives, delta)
        scores = {c: float(err[g].median()) for g, c in enumerate(cands)}
        best = min(range(G), key=lambda g: (scores[cands[g]], g))
        return cands[best], scores
    M = int(primitive.M)
    dur = float(getattr(primitive, "duration", 1.0))
    K = basis.n_joints * (basis.n_components + 1)
    loo_means, loo_precs = _leave_one_out_priors(basis, q, shrinkage, eps)
    means = loo_means.to(torch.float64).expand(G, N, K)
    precs = torch.stack([w * loo_precs for w, _, _ in cands]).to(torch.float64)
    smooth = torch.zeros(G, N, M, M, dtype=torch.float64)
    for n in range(N):
        keep = [k for k in range(N) if k != n]
        for gi, (w, v, a) in enumerate(cands):
            if v > 0 or a > 0:
                smooth[gi, n] = _smoothness_terms(basis, q[keep], v, a, dur)[0]
    means, precs, smooth = means.reshape(G * N, K), precs.reshape(G * N, K, K), smooth.reshape(G * N, M, M)
    demo_of = torch.arange(N).repeat(G)                                   # request r: demonstration r % N
    if not refit_hmm:
        hmms = [primitive.hmm] * N
    elif hmms is None:
        hmms = leave_one_out_hmms(primitive, robot)
    elif len(hmms) != N:
        raise ShapeError(f"hmms has {len(hmms)} models; expected one per stored demonstration ({N})")
    rows = _rows_cache(basis)

    def factory(prim, rb):
        def objective(qq, idx):
            i = idx.cpu()
            n = demo_of[i]
            f = rb.task_features(qq, dur)
            ll = torch.zeros(qq.shape[0], dtype=qq.dtype, device=qq.device)
            for k in torch.unique(n).tolist():
                sel = (n == k).nonzero().squeeze(-1).to(qq.device)
                ll = ll.index_add(0, sel, hmms[k].log_prob(f[sel].to(torch.float64)).to(qq.dtype))
            d = trajectory_weights(basis, qq, rows(qq)).reshape(qq.shape[0], -1).to(torch.float64) - means[i]
            m2 = torch.einsum("ak,akl,al->a", d, precs[i], d).to(qq.dtype)
            sm = torch.einsum("amj,amn,anj->a", qq, smooth[i].to(qq.dtype), qq) / M
            return (-ll + 0.5 * m2) / M + sm
        return objective

    err = _loo_hand_errors(primitive, robot, q, demo_of, factory, joint_limits, delta)
    scores = {c: float(err[g * N:(g + 1) * N].median()) for g, c in enumerate(cands)}
    best = min(range(G), key=lambda g: (scores[cands[g]], g))
    return cands[best], scores


def prediction_box_margin(primitive: Any, floor: float = 0.3) -> float:
    """The weight-box margin ``delta`` (``generate(..., delta=)``) that holds the weights people's movements
    occupy, measured by leave-one-out inside the training set.

    The generator's box is ``|c_i| <= p_i,max (1 + delta)``, ``p_i,max`` the largest training weight of
    component i. A new demonstration was not in the PCA fit, so its weights on the components exceed the
    training maxima often (with ~10 demonstrations, in most leave-one-out folds on the benchmark's sets for
    ``delta`` = 0.3): the generator then cannot produce the person's movement, nor the ProMP conditioned mean.
    This refits the basis without each stored demonstration k (the primitive's component count and degree),
    projects k onto it, and returns the margin that holds every such held-out demonstration:
    ``max(floor, max_k max_i |c_k,i| / p_i,max^(-k) - 1)`` over the unmasked components.

    Args:
        primitive: a :class:`~torchmove.primitive.MovementPrimitive` that stores >= 4 demonstrations.
        floor: the smallest margin returned (default ``generate``'s 0.3), finite >= 0.
    """
    from .basis import PCABasis

    if isinstance(floor, bool) or not isinstance(floor, (int, float)) or not math.isfinite(float(floor)) \
            or float(floor) < 0:
        raise ParameterError(f"floor = {floor!r}; expected a finite margin >= 0")
    q = getattr(primitive, "demonstrations", None)
    p = int(primitive.basis.n_components)
    if q is None or q.shape[0] < p + 2:
        n = None if q is None else q.shape[0]
        raise ParameterError(f"prediction_box_margin refits the basis without each stored demonstration: it needs a "
                             f"primitive that stores >= {p + 2} demonstrations ({p} components); it stores {n}")
    q = q.to(torch.float64)
    N = q.shape[0]
    worst = 0.0
    for k in range(N):
        keep = [i for i in range(N) if i != k]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            b = PCABasis.fit(q[keep], n_components=p, degree=int(primitive.basis.degree))
        c = b.project(q[k])[..., :p].abs()
        pm = b.projection_max_
        ok = b.component_mask & (pm > 0)
        if bool(ok.any()):
            worst = max(worst, float((c[ok] / pm[ok]).max()))
    return max(float(floor), worst - 1.0)


#: the HMM covariance floors (``min_covar``, an absolute floor on every state covariance's eigenvalues, in the
#: task features' units: hand position / reach and its velocity in 1/s) that :func:`select_hmm_min_covar`
#: compares. The benchmark's fixed 0.05 (std 0.22 reach) is wider than the hand's spread across takes at a
#: given instant on every set we have (position std 0.01-0.03 reach), so with it most states' position
#: covariances sit at the floor and the HMM says little about where the hand is.
HMM_MIN_COVAR_CANDIDATES = (0.002, 0.005, 0.01, 0.02, 0.05)


def _floor_candidates(candidates) -> list:
    """Normalise select_hmm_min_covar's candidates to (key, hmm_kwargs update) pairs, or raise."""
    expect = ("expected a non-empty sequence of finite numbers > 0 (absolute floors min_covar) and/or dicts with "
              "'min_covar' (a number > 0) and / or 'min_covar_scale' (a number > 0: the floor relative to each "
              "feature's variance)")

    def num(v):
        return not isinstance(v, bool) and isinstance(v, (int, float, np.integer, np.floating)) \
            and math.isfinite(float(v)) and float(v) > 0

    if isinstance(candidates, (str, bytes, dict)) or not hasattr(candidates, "__iter__"):
        raise ParameterError(f"candidates = {candidates!r}; {expect}")
    out = []
    for c in candidates:
        if isinstance(c, dict):
            if not c or set(c) - {"min_covar", "min_covar_scale"} or not all(num(v) for v in c.values()):
                raise ParameterError(f"candidates: {c!r}; {expect}")
            upd = {k: float(v) for k, v in c.items()}
            out.append(((upd.get("min_covar"), upd.get("min_covar_scale")), upd))
        elif num(c):
            out.append((float(c), {"min_covar": float(c), "min_covar_scale": None}))
        else:
            raise ParameterError(f"candidates: {c!r}; {expect}")
    if not out:
        raise ParameterError(f"candidates = {candidates!r}; {expect}")
    return out


def select_hmm_min_covar(primitive: Any, robot: Any = None, candidates=HMM_MIN_COVAR_CANDIDATES) -> tuple:
    """Choose the HMM's covariance floor by cross-validated log-likelihood of the training demonstrations.

    For every candidate floor the primitive is relearned from its stored demonstrations with its own
    ``learn`` settings and that floor (the PCA basis does not depend on it; the HMM is refitted), and each
    demonstration is scored by the HMM fitted without it (:func:`cross_validated_log_likelihood`). The
    candidate with the highest mean score wins (ties: the larger absolute floor; among dict candidates, the
    earlier one). A principled model selection (held-out likelihood of the training takes only, no
    prediction error, nothing of a test take).

    candidates: numbers (absolute floors ``min_covar``; ``min_covar_scale`` off) and / or dicts of
    :class:`~torchmove.hmm.GaussianHMM` floor arguments, e.g. ``{"min_covar": 1e-4, "min_covar_scale": 0.05}``
    (a floor of 5 % of each feature's variance over the training frames, never below 1e-4; a missing
    ``min_covar`` keeps the primitive's). Each inner leave-one-out HMM recomputes a relative floor from its
    own training takes.

    Returns ``(primitive, scores, hmms)``: the relearned primitive with the chosen floor, ``{key: mean
    cross-validated log-likelihood}`` (key: the number for a number candidate, ``(min_covar,
    min_covar_scale)`` for a dict, None where the dict leaves it out), and that primitive's leave-one-out
    HMMs (:func:`leave_one_out_hmms`, reusable by :func:`select_trajectory_prior` and
    :func:`cross_validated_log_likelihood`).

    Cost: ``len(candidates)`` learns and ``len(candidates) x N`` HMM fits on N - 1 demonstrations.
    """
    from .data import Demonstrations
    from .primitive import MovementPrimitive

    robot = primitive.demonstrator if robot is None else robot
    q = getattr(primitive, "demonstrations", None)
    if q is None or q.shape[0] < 3:
        raise ParameterError("select_hmm_min_covar needs a primitive that stores >= 3 training demonstrations")
    cands = _floor_candidates(candidates)
    numbers = sorted({k for k, _ in cands if isinstance(k, float)}, reverse=True)   # larger first: ties keep it
    dicts, seen = [], set()
    for k, u in cands:
        if not isinstance(k, float) and k not in seen:
            seen.add(k)
            dicts.append((k, u))
    order = [(c, {"min_covar": c, "min_covar_scale": None}) for c in numbers] + dicts
    kw = _learn_settings(primitive)
    names = list(primitive.joint_names)
    dur = float(getattr(primitive, "duration", 1.0))
    demos = Demonstrations(q.to(torch.float64), names, duration=dur)
    scores, best = {}, None
    for key, upd in order:
        k = dict(kw)
        hk = {**kw["hmm_kwargs"], **upd}
        if hk.get("min_covar_scale") is None:
            hk.pop("min_covar_scale", None)
        k["hmm_kwargs"] = hk
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            prim = MovementPrimitive.learn(demos, robot, **k)
        hmms = leave_one_out_hmms(prim, robot)
        score = float(cross_validated_log_likelihood(prim, robot, hmms).mean())
        if not math.isfinite(score):
            raise ParameterError(f"floor {key}: the cross-validated log-likelihood is {score}; expected finite "
                                 f"scores (a demonstration the other ones give zero probability)")
        scores[key] = score
        if best is None or score > best[0]:
            best = (score, prim, hmms)
    return best[1], scores, best[2]


# ------------------------------------------------------------------ timing: the demonstrations' average pace
def _dtw_index_map(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """For paths a (R, T, D) and b (R, U, D): the dynamic-time-warping alignment of each pair (monotone,
    continuous, end to end; the path of least summed point distance) as the mean index of b matched to each
    index of a, (R, T). Batched over R: the cost is filled one anti-diagonal at a time and the path traced
    back in at most T + U - 1 steps, both vectorised over the pairs."""
    R, T, _ = a.shape
    U = b.shape[1]
    d = torch.cdist(a, b)                                                 # (R, T, U)
    inf = torch.tensor(float("inf"), dtype=d.dtype, device=d.device)
    cost = torch.full((R, T + 1, U + 1), float("inf"), dtype=d.dtype, device=d.device)
    cost[:, 0, 0] = 0.0
    for s in range(2, T + U + 1):   # anti-diagonal i + j = s (1-based cells)
        i = torch.arange(max(1, s - U), min(T, s - 1) + 1, device=d.device)
        j = s - i
        best = torch.minimum(torch.minimum(cost[:, i - 1, j - 1], cost[:, i - 1, j]), cost[:, i, j - 1])
        cost[:, i, j] = d[:, i - 1, j - 1] + best
    rows = torch.arange(R, device=d.device)
    i = torch.full((R,), T, dtype=torch.long, device=d.device)
    j = torch.full((R,), U, dtype=torch.long, device=d.device)
    total = torch.zeros(R, T, dtype=d.dtype, device=d.device)
    count = torch.zeros(R, T, dtype=d.dtype, device=d.device)
    for _ in range(T + U - 1):
        live = (i >= 1) & (j >= 1)
        if not bool(live.any()):
            break
        ii, jj = i.clamp_min(1), j.clamp_min(1)
        total[rows, ii - 1] += torch.where(live, (jj - 1).to(d.dtype), torch.zeros((), dtype=d.dtype, device=d.device))
        count[rows, ii - 1] += live.to(d.dtype)
        diag = cost[rows, ii - 1, jj - 1]
        up = cost[rows, ii - 1, jj]
        left = cost[rows, ii, jj - 1]
        start = (ii == 1) & (jj == 1)
        step_diag = (diag <= up) & (diag <= left)
        step_up = ~step_diag & (up <= left)
        ni = torch.where(step_diag | step_up, ii - 1, ii)
        nj = torch.where(step_diag | ~step_up, jj - 1, jj)
        i = torch.where(live & ~start, ni, torch.zeros_like(i))
        j = torch.where(live & ~start, nj, torch.zeros_like(j))
    del inf
    return total / count.clamp_min(1)


def retime_to_demonstrations(robot: Any, q: torch.Tensor, demonstrations: Any) -> torch.Tensor:
    """Trajectories q (B, M, J) re-timed to the demonstrations' average pace, keeping their path.

    Each movement's hand path (``robot.fk / reach``) is aligned by dynamic time warping to every training
    demonstration's; demonstration n's alignment maps its instant t to the instant s_n(t) of the movement
    where the movement is at the demonstrator's place. ``s(t) = mean_n s_n(t)`` (made monotone, s(0) = 0 and
    s(M - 1) = M - 1) is the movement's progress at a typical demonstrator's pace, and the result is
    ``q(s(t))`` by linear interpolation between the M instants: the same path (boundary values kept exactly,
    per-joint limits kept since every instant is a convex mix of two of q's), traversed with the
    demonstrations' average timing instead of the optimiser's. Uses only the training demonstrations.
    Batched over requests and demonstrations (one alignment of all B x N pairs)."""
    if not isinstance(q, torch.Tensor) or not q.is_floating_point() or q.dim() != 3:
        raise ShapeError(f"q has {'shape ' + str(tuple(q.shape)) if isinstance(q, torch.Tensor) else type(q).__name__}; "
                         f"expected a floating-point tensor (B, M, J) of joint trajectories")
    if hasattr(demonstrations, "to_tensor") and not isinstance(demonstrations, torch.Tensor):
        demonstrations = demonstrations.to_tensor()
    demos = torch.as_tensor(demonstrations).to(dtype=q.dtype, device=q.device)
    if demos.dim() != 3 or demos.shape[0] < 1 or tuple(demos.shape[1:]) != tuple(q.shape[1:]):
        raise ShapeError(f"demonstrations have shape {tuple(demos.shape)}; expected (N >= 1, {q.shape[1]}, {q.shape[2]}) "
                         f"(the movements' M instants and joints)")
    require_finite(q, "q")
    require_finite(demos, "demonstrations")
    B, M, J = q.shape
    N = demos.shape[0]
    with torch.no_grad():
        hq = robot.fk(q.detach()) / robot.reach                            # (B, M, 3)
        hd = robot.fk(demos) / robot.reach                                 # (N, M, 3)
        a = hd[None].expand(B, N, M, hd.shape[-1]).reshape(B * N, M, -1)
        b = hq[:, None].expand(B, N, M, hq.shape[-1]).reshape(B * N, M, -1)
        s = _dtw_index_map(a, b).reshape(B, N, M).mean(1)                   # (B, M) instants of q
        s = torch.cummax(s, dim=-1).values.clamp(0, M - 1)
        s[:, 0], s[:, -1] = 0.0, float(M - 1)
    lo = s.floor().long().clamp(0, M - 2)
    frac = (s - lo.to(s.dtype))[..., None]
    idx = lo[..., None].expand(B, M, J)
    q0 = torch.gather(q, 1, idx)
    q1 = torch.gather(q, 1, idx + 1)
    return q0 + frac * (q1 - q0)
