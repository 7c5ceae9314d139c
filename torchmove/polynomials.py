"""Legendre polynomials on normalised time, for the continuous-time basis of :mod:`torchmove.basis`.

Normalised time ``t`` in [0, 1] is mapped to ``x = 2 t - 1`` in [-1, 1], where the Legendre polynomials
``P_0, P_1, ...`` are orthogonal; their Vandermonde matrix on a uniform grid is far better conditioned than
the monomial one, and least squares through a QR factorisation keeps the fits accurate up to degree ~30 on
100 samples. Derivatives are returned with respect to ``t`` (not ``x``): ``d^k/dt^k = 2^k d^k/dx^k``.

All functions are pure, differentiable where it makes sense, and follow the dtype/device of their inputs.
"""
from __future__ import annotations

import torch

from .errors import ParameterError, ShapeError

__all__ = ["legendre_vander", "legendre_fit", "legendre_eval"]


def legendre_vander(t: torch.Tensor, degree: int, derivative: int = 0) -> torch.Tensor:
    """Legendre Vandermonde matrix on normalised time.

    Args:
        t: (T,) normalised times in [0, 1] (not checked here).
        degree: highest polynomial degree d >= 0.
        derivative: 0, 1 or 2: the derivative order with respect to ``t``.

    Returns:
        (T, d + 1) tensor, column ``k`` = ``d^derivative/dt^derivative P_k(2 t - 1)``.

    Uses the three-term recurrence ``(n+1) P_{n+1} = (2n+1) x P_n - n P_{n-1}`` and, for derivatives,
    ``P'_{n+1} = P'_{n-1} + (2n+1) P_n`` (applied once per derivative order), all numerically stable.
    """
    if degree < 0:
        raise ParameterError(f"degree is {degree}; expected an integer >= 0")
    if derivative not in (0, 1, 2):
        raise ParameterError(f"derivative is {derivative!r}; expected 0, 1 or 2")
    x = 2.0 * t - 1.0
    cols = [torch.ones_like(x)]
    if degree >= 1:
        cols.append(x)
    for n in range(1, degree):
        cols.append(((2 * n + 1) * x * cols[n] - n * cols[n - 1]) / (n + 1))
    for _ in range(derivative):
        d = [torch.zeros_like(x)]
        if degree >= 1:
            d.append(cols[0])  # P'_1 = P_0 (and P''_1 = P'_0 = 0)
        for n in range(1, degree):
            d.append(d[n - 1] + (2 * n + 1) * cols[n])
        cols = d
    v = torch.stack(cols, dim=-1)
    if derivative:
        v = v * (2.0 ** derivative)
    return v


def legendre_fit(t: torch.Tensor, y: torch.Tensor, degree: int) -> torch.Tensor:
    """Least-squares Legendre coefficients of samples ``y`` at times ``t`` (QR, no normal equations).

    Args:
        t: (T,) normalised times in [0, 1], T >= degree + 1.
        y: (T, K) samples of K curves.
        degree: polynomial degree d.

    Returns:
        (d + 1, K) coefficients ``a`` with ``y ~ legendre_vander(t, d) @ a``.
    """
    if y.dim() != 2 or y.shape[0] != t.shape[0]:
        raise ShapeError(f"y has shape {tuple(y.shape)}; expected ({t.shape[0]}, K) samples at the {t.shape[0]} times")
    if t.shape[0] < degree + 1:
        raise ParameterError(
            f"degree {degree} needs at least {degree + 1} samples; got {t.shape[0]}")
    v = legendre_vander(t, degree)
    q, r = torch.linalg.qr(v, mode="reduced")
    return torch.linalg.solve_triangular(r, q.transpose(-1, -2) @ y, upper=True)


def legendre_eval(t: torch.Tensor, coef: torch.Tensor, derivative: int = 0) -> torch.Tensor:
    """Evaluate Legendre series ``coef`` (d + 1, ...) at times ``t`` (T,) -> (T, ...)."""
    v = legendre_vander(t, coef.shape[0] - 1, derivative)
    return torch.tensordot(v, coef, dims=([1], [0]))
