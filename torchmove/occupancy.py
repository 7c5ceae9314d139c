"""Duration-aware naturalness: the HMM's states at the demonstrations' pace (issue 13, item 4).

The paper's objective ``log P(O | HMM)`` sums over every state path, so the movement that maximises it may
spend as long in each state as it likes: its pace is the HMM's, not the demonstrators'. Measured on the
prediction benchmark (docs/predict_humans_S.md), that pace is where the generated movements depart from
what people do. This module fixes the pace instead. The demonstrations' *state occupancy*

    g[t, k] = (1/N) sum_n P(z_t = k | O_n, HMM)        (M, K), each row sums to 1

says which states the demonstrators are in at each of the M instants, and the duration-aware score of a
movement with task features x (M, D) is the log-likelihood of each frame under the states occupied then:

    log p_occ(x) = sum_t log sum_k g[t, k] p_k(x_t)

(p_k the HMM's emission density of state k: Gaussian or Gaussian mixture, any covariance type). Its
maximiser keeps the demonstrators' timing and, with covariances that resolve the path (e.g.
``GaussianHMM(min_covar_scale=0.02)``), their path. It ignores the HMM's transitions. The second form keeps
them and uses the occupancy as a per-instant prior on the state (``strength`` a > 0):

    log p_paced(x) = log sum_z P(z | HMM) prod_t g[t, z_t]^a p_{z_t}(x_t)

(the forward algorithm on the emissions ``p_k(x_t) g[t, k]^a``; a -> 0 is the paper's ``log P(O | HMM)``, a
larger a holds the state path closer to the demonstrators' timing).

* :func:`state_occupancy` — g from a primitive's stored demonstrations (or any demonstrations).
* :func:`occupancy_log_likelihood` — the score (..., ) of features (..., M, D); differentiable.
* :func:`occupancy_objective` — the score as a generation objective (``-weight log p_occ / M``) for
  :func:`torchmove.generation.solve`; it combines with ``prior=`` (the demonstrations' weight distribution).
* :func:`generate_with_occupancy` — :func:`torchmove.generate`'s requests and constraints, this objective
  (generic autograd path, quasi-Newton or Adam).

Measured (``benchmarks/predict_humans.py``, column "ours occ"): see README, "Real mocap".
"""
from __future__ import annotations

from typing import Any, Callable, Optional

import torch

from .errors import ParameterError, ShapeError, require_finite
from .generation.objective import _hmm_dtype

__all__ = ["state_occupancy", "occupancy_log_likelihood", "occupancy_posteriors", "occupancy_objective",
           "generate_with_occupancy"]


def state_occupancy(primitive, demonstrations: Any = None, robot: Any = None) -> torch.Tensor:
    """The demonstrations' mean state posteriors at each instant: (M, K), rows summing to 1.

    Args:
        primitive: a :class:`~torchmove.primitive.MovementPrimitive`.
        demonstrations: joint trajectories (N, M, J) (rad) at the primitive's M instants, or a
            :class:`~torchmove.data.Demonstrations` resampled to M; None (default): the primitive's stored
            training demonstrations.
        robot: the robot the demonstrations were made on (default: the primitive's demonstrator).

    Raises:
        ParameterError: no demonstrations given and the primitive stores none.
        ShapeError: demonstrations that are not (N, M, J) with the primitive's M and J.
    """
    if demonstrations is None:
        demonstrations = primitive.demonstrations
        if demonstrations is None:
            raise ParameterError("the primitive stores no training demonstrations (a format-1 file?); pass "
                                 "demonstrations=(N, M, J) joint trajectories")
    q = demonstrations.to_tensor() if hasattr(demonstrations, "to_tensor") else demonstrations
    q = torch.as_tensor(q, dtype=primitive.dtype, device=primitive.device)
    if q.dim() != 3:
        raise ShapeError(f"demonstrations have shape {tuple(q.shape)}; expected (N, {primitive.M}, "
                         f"{primitive.n_joints}) joint trajectories")
    with torch.no_grad():
        x = primitive.features(q, robot)
        hdt = _hmm_dtype(primitive.hmm, x.dtype)
        gamma = primitive.hmm.posteriors(x.to(hdt))          # (N, M, K)
    return gamma.mean(0).to(primitive.dtype)


def _check_occupancy(occupancy: torch.Tensor, T: int, K: int) -> torch.Tensor:
    if not isinstance(occupancy, torch.Tensor):
        occupancy = torch.as_tensor(occupancy)
    if occupancy.dim() != 2 or tuple(occupancy.shape) != (T, K):
        raise ShapeError(f"occupancy has shape {tuple(occupancy.shape)}; expected ({T}, {K}) = (time samples, "
                         f"HMM states), e.g. torchmove.occupancy.state_occupancy(primitive)")
    require_finite(occupancy, "occupancy")
    if bool((occupancy < 0).any()):
        raise ParameterError("occupancy has negative entries; expected probabilities (each row >= 0, summing to 1)")
    rows = occupancy.sum(-1)
    if bool(((rows - 1).abs() > 1e-6).any()):
        t = int(((rows - 1).abs() > 1e-6).nonzero()[0])
        raise ParameterError(f"occupancy row {t} sums to {float(rows[t]):.6g}; expected each instant's state "
                             f"probabilities to sum to 1")
    return occupancy


def _check_strength(strength):
    if strength is None:
        return None
    try:
        a = float(strength)
    except (TypeError, ValueError):
        a = float("nan")
    if isinstance(strength, bool) or not (a > 0 and a < float("inf")):
        raise ParameterError(f"strength is {strength!r}; expected None (the per-instant mixture) or a finite number > 0 "
                             f"(the occupancy's weight as a state prior in the HMM's forward algorithm)")
    return a


def _checked(hmm, features: torch.Tensor, occupancy) -> torch.Tensor:
    """The occupancy, validated against features (..., T, D) and the HMM."""
    D = hmm.n_features
    if features.dim() < 2 or features.shape[-1] != D:
        raise ShapeError(f"features have shape {tuple(features.shape)}; expected (..., T, {D})")
    return _check_occupancy(occupancy, features.shape[-2], hmm.n_states)


def _paced_emissions(hmm, features: torch.Tensor, g: torch.Tensor, a: Optional[float]) -> torch.Tensor:
    """log p_k(x_t) + w log g[t, k] (..., T, K) in the HMM's dtype for a validated occupancy g (T, K) (w = 1 for
    the mixture, a for the paced HMM; -inf where g = 0), differentiable in the features."""
    hdt = _hmm_dtype(hmm, features.dtype)
    g = g.to(device=features.device, dtype=hdt)
    x = features.to(hdt).reshape(-1, hmm.n_features)
    logB = hmm.emission_log_likelihood(x.unsqueeze(-1)).squeeze(-1)    # (N, K): per-frame state densities
    logB = logB.reshape(*features.shape[:-1], hmm.n_states)            # (..., T, K)
    lg = torch.where(g > 0, (1.0 if a is None else a) * torch.log(g), torch.full_like(g, float("-inf")))
    return logB + lg


def _score(hmm, features: torch.Tensor, g: torch.Tensor, a: Optional[float]) -> torch.Tensor:
    """:func:`occupancy_log_likelihood` for a validated occupancy and strength (what the objective evaluates)."""
    terms = _paced_emissions(hmm, features, g, a)   # log 0 = -inf: unoccupied states drop out
    if a is None:
        score = torch.logsumexp(terms, -1).sum(-1)
    else:
        from .hmm import inference

        lp, lA = hmm.log_params()
        score = inference.forward(lp, lA, terms)
    return score.to(features.dtype)


def occupancy_log_likelihood(hmm, features: torch.Tensor, occupancy: torch.Tensor,
                             strength: Optional[float] = None) -> torch.Tensor:
    """Duration-aware log-likelihood -> (...,).

    ``strength=None``: ``sum_t log sum_k g[t, k] p_k(x_t)`` (the per-instant mixture, no transitions);
    ``strength=a > 0``: ``log sum_z P(z | HMM) prod_t g[t, z_t]^a p_{z_t}(x_t)`` (the HMM's forward algorithm
    with the occupancy as a per-instant state prior).

    Args:
        hmm: a :class:`~torchmove.hmm.GaussianHMM` (any covariance type, Gaussian-mixture emissions too).
        features: (..., T, D) observations (task features), differentiable.
        occupancy: (T, K) state probabilities per instant (:func:`state_occupancy`).
        strength: None or a > 0 (see above).

    The features are cast to the HMM's dtype and the result back to theirs. A frame no occupied state
    can explain gives -inf (never NaN).
    """
    return _score(hmm, features, _checked(hmm, features, occupancy), _check_strength(strength))


def occupancy_posteriors(hmm, features: torch.Tensor, occupancy: torch.Tensor,
                         strength: Optional[float] = None) -> torch.Tensor:
    """The state weights (..., T, K) that the duration-aware score gives each frame: ``strength=None``: the
    per-instant responsibilities ``g[t, k] p_k(x_t) / sum_l g[t, l] p_l(x_t)``; ``strength=a``: the
    forward-backward posteriors of the paced HMM. Rows sum to 1 (no gradient). They make the score a
    weighted Gaussian least-squares locally, so the generation's Gauss-Newton start applies to it."""
    a = _check_strength(strength)
    g = _checked(hmm, features, occupancy)
    with torch.no_grad():
        terms = _paced_emissions(hmm, features, g, a)
        if a is None:
            gamma = torch.softmax(terms, -1)
        else:
            from .hmm import inference

            lp, lA = hmm.log_params()
            gamma = inference.posteriors(lp.detach(), lA.detach(), terms).gamma
        return torch.nan_to_num(gamma, nan=0.0).to(features.dtype)


def occupancy_objective(occupancy: torch.Tensor, weight: float = 1.0, strength: Optional[float] = None) -> Callable:
    """The duration-aware score (:func:`occupancy_log_likelihood`, ``strength`` as there) as a generation
    objective for :func:`torchmove.generation.solve`:
    ``objective_factory(primitive, robot) -> objective(q (A, M, J), idx) = -weight score / M``."""
    strength = _check_strength(strength)
    try:
        w = float(weight)
    except (TypeError, ValueError):
        w = float("nan")
    if isinstance(weight, bool) or not (w > 0 and w < float("inf")):
        raise ParameterError(f"weight is {weight!r}; expected a finite number > 0")
    weight = w

    def factory(primitive, robot):
        duration = float(getattr(primitive, "duration", 1.0))
        g = _check_occupancy(torch.as_tensor(occupancy), int(primitive.M), primitive.hmm.n_states)   # once

        def objective(q, idx):
            x = robot.task_features(q, duration)
            return -weight * _score(primitive.hmm, x, g, strength) / q.shape[-2]

        return objective

    def curvature_posteriors(primitive):   # the Gauss-Newton start of the quasi-Newton model (generation.solve)
        return lambda features: occupancy_posteriors(primitive.hmm, features, occupancy, strength)

    factory.curvature_posteriors = curvature_posteriors
    factory.curvature_scale = weight
    return factory


def generate_with_occupancy(primitive, robot, q_start, q_goal, occupancy: Optional[torch.Tensor] = None,
                            weight: float = 1.0, strength: Optional[float] = None, prior=None,
                            prior_weight: float = 1.0, **kwargs):
    """Movements for B requests that maximise the duration-aware score (plus, optionally, the weight prior).

    Args:
        primitive, robot, q_start, q_goal: as :func:`torchmove.generate`.
        occupancy: (M, K) state probabilities per instant; None (default):
            :func:`state_occupancy` of the primitive's stored demonstrations on its demonstrator.
        weight: the score's weight (> 0).
        strength: None (default): the per-instant mixture; a > 0: the HMM's forward algorithm with the
            occupancy as a state prior (:func:`occupancy_log_likelihood`).
        prior, prior_weight: the demonstrations' weight distribution (:meth:`MovementPrimitive.weight_prior`)
            added as in :func:`torchmove.generate` (recommended for prediction: ``prior=primitive.weight_prior()``).
        **kwargs: any other :func:`torchmove.generate` option (joint_limits, delta, method, via, ...).
            ``fused`` is not one: this objective runs on the generic autograd path.

    Returns:
        :class:`~torchmove.generation.GenerationResult` (``log_likelihood``: the paper's HMM score of the
        result; ``history``: the objective).
    """
    from .generation import solve

    if "fused" in kwargs or "objective_factory" in kwargs:
        raise ParameterError("generate_with_occupancy takes neither fused nor objective_factory: its objective "
                             "is the duration-aware score on the generic autograd path")
    if occupancy is None:
        occupancy = state_occupancy(primitive)
    return solve(primitive, robot, q_start, q_goal, objective_factory=occupancy_objective(occupancy, weight, strength),
                 history="objective", prior=prior, prior_weight=prior_weight, **kwargs)
