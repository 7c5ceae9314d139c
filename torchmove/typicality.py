"""Is a movement typical of the demonstrations? Calibrated answers from cross-validated scores.

A primitive's ``training_log_likelihood`` is in-sample: EM fitted every training demonstration, so a new
demonstration of the same movement scores lower than the training takes did, and a threshold taken from
that range rejects typical movements too often. The reference that a new take is comparable with is the
cross-validated score of each training take (:func:`torchmove.prior.cross_validated_log_likelihood`:
each take scored by the HMM fitted without it).

Against such a reference of N scores, these functions are distribution-free (they assume only that the
new take and the N training takes are exchangeable, e.g. recorded the same way from the same people):

- :func:`conformal_p_value`: ``p = (1 + #{reference <= score}) / (N + 1)``. For a typical take,
  ``P(p <= alpha) <= alpha`` for every ``alpha``: a small p says "atypical" with that error rate.
- :func:`typical_threshold`: the log-likelihood below which a take is atypical at level ``alpha``:
  the ``floor(alpha (N + 1))``-th smallest reference score (``-inf``, with a warning, when
  ``alpha < 1 / (N + 1)``: with N scores no finite threshold has a smaller error rate).

Why not "above the 5 % quantile of the training scores": with N = 9 the empirical 5 % quantile (linear
interpolation) lies between the two smallest scores, about the population's 14 % quantile, so a take
drawn from the very distribution of the reference lies below it 13 % of the time (simulated: 87.1 %
above for normal scores, 87.5 % for skewed ones), and in a leave-one-out over N + 1 takes the least
likely take is always below. A 90 % goal on that measure is above what a perfect model reaches on
average; :func:`conformal_p_value` at ``alpha = 0.1`` is the calibrated form of it.
"""
from __future__ import annotations

import math
import warnings
from typing import Any

import torch

from .errors import ParameterError, ShapeError, TorchmoveWarning, require_finite

__all__ = ["conformal_p_value", "typical_threshold"]


def _reference(reference: Any) -> torch.Tensor:
    ref = torch.as_tensor(reference)
    if ref.dim() != 1 or ref.numel() < 1:
        raise ShapeError(f"reference has shape {tuple(ref.shape)}; expected (N,) scores with N >= 1 "
                         "(e.g. torchmove.prior.cross_validated_log_likelihood of a primitive)")
    if not ref.is_floating_point():
        ref = ref.to(torch.float64)
    require_finite(ref, "reference scores")
    return ref


def conformal_p_value(score: Any, reference: Any) -> torch.Tensor:
    """Conformal p-values (...,) of scores (...,) against reference scores (N,): ``(1 + #{ref <= s}) / (N + 1)``.

    Higher scores are more typical (log-likelihoods). Values lie in ``[1 / (N + 1), 1]``; a score below
    every reference score gets ``1 / (N + 1)``. A NaN score raises (never a silent NaN); ``-inf`` is the
    least typical score there is. dtype/device follow ``score`` (floating) or float64.
    """
    ref = _reference(reference)
    s = torch.as_tensor(score, device=ref.device)
    if not s.is_floating_point():
        s = s.to(ref.dtype)
    if bool(torch.isnan(s).any()):
        raise ParameterError("score holds NaN; expected log-likelihoods (finite or -inf)")
    n_le = (ref.to(s.dtype)[(None,) * s.dim()] <= s[..., None]).sum(-1)
    return (1.0 + n_le.to(s.dtype)) / (ref.numel() + 1.0)


def typical_threshold(reference: Any, alpha: float = 0.1) -> float:
    """The score below which a take is atypical at level ``alpha``: a typical take falls below it with
    probability <= alpha. The ``floor(alpha (N + 1))``-th smallest reference score, or ``-inf`` with a
    TorchmoveWarning where ``alpha < 1 / (N + 1)`` (too few reference takes to reject anything at that level).

    ``score < typical_threshold(ref, alpha)`` is the same decision as ``conformal_p_value(score, ref) <= alpha``.
    """
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not (0.0 < float(alpha) < 1.0):
        raise ParameterError(f"alpha must be a number in (0, 1); got {alpha!r}")
    ref = _reference(reference)
    k = math.floor(float(alpha) * (ref.numel() + 1) + 1e-12)
    if k < 1:
        warnings.warn(f"typical_threshold: with {ref.numel()} reference scores no finite threshold has an error "
                      f"rate <= alpha = {float(alpha):g} (the smallest p-value is 1 / {ref.numel() + 1}); returning "
                      f"-inf, which flags nothing. Use alpha >= {1.0 / (ref.numel() + 1):.3g} or >= "
                      f"{math.ceil(1.0 / float(alpha)) - 1} reference takes", TorchmoveWarning, stacklevel=2)
        return float("-inf")
    return float(torch.sort(ref).values[k - 1])
