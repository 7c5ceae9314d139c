"""Exceptions raised by torchmove for bad input.

Every error says what was wrong and what is expected. Subclasses that describe a bad value are also
``ValueError`` so that generic handlers keep working.
"""
from __future__ import annotations

import torch


class TorchmoveError(Exception):
    """Base class of every error torchmove raises on purpose."""


class ShapeError(TorchmoveError, ValueError):
    """A tensor has the wrong number of dimensions or the wrong size."""


class NonFiniteError(TorchmoveError, ValueError):
    """A tensor holds NaN or infinity where finite numbers are required."""


class ParameterError(TorchmoveError, ValueError):
    """A parameter value is outside its allowed range (probabilities, covariances, thresholds...)."""


class ModelFormatError(TorchmoveError, ValueError):
    """A model description (URDF, topology mask, ...) is malformed or unsupported."""


class IncompatibleError(TorchmoveError, ValueError):
    """Two objects do not fit together (joint names, devices, dtypes, feature dimensions)."""


class DataFormatError(TorchmoveError, ValueError):
    """A recording or a saved file is missing, truncated, malformed or from an unknown version."""


class TorchmoveWarning(UserWarning):
    """Base class of every warning torchmove issues (filter it with ``warnings.filterwarnings``)."""


class GenerationWarning(TorchmoveWarning):
    """Some requests of a :func:`torchmove.generate` call did not come back with status "ok"."""


def require_finite(x: torch.Tensor, name: str) -> None:
    """Raise :class:`NonFiniteError` naming ``name`` and the first bad index if ``x`` is not finite."""
    if x.is_floating_point() or x.is_complex():
        bad = ~torch.isfinite(x)
        if bool(bad.any()):
            idx = tuple(int(i) for i in bad.nonzero()[0].tolist())
            n_bad = int(bad.sum())
            raise NonFiniteError(
                f"{name} contains {n_bad} non-finite value(s) (NaN or inf), first at index {idx}; "
                f"expected finite numbers"
            )


def require_last_dim(x: torch.Tensor, size: int, name: str, what: str = "features") -> None:
    """Raise :class:`ShapeError` unless ``x.shape[-1] == size``."""
    if x.dim() == 0 or x.shape[-1] != size:
        raise ShapeError(
            f"{name} has shape {tuple(x.shape)}; expected its last dimension to be {size} ({what})"
        )


class NonFiniteDataError(NonFiniteError, DataFormatError):
    """NaN or inf values in a data file (both a :class:`NonFiniteError` and a :class:`DataFormatError`)."""
