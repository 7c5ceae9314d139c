"""torchmove: natural, humanlike robot movements from human demonstrations.

A PyTorch implementation of Kwon & Park, "Natural Movement Generation Using Hidden Markov Models and
Principal Components" (IEEE Trans. SMC-B 38(5), 2008): a per-joint PCA basis of the demonstrations, a
left-right Gaussian HMM of the normalized hand path, and batched constrained optimisation of the basis
weights for any robot arm given as a URDF.

The public names are imported lazily so that ``import torchmove`` stays fast and optional extras
(Lightning, hmmlearn) are only needed when used.
"""
from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_LAZY = {
    "GaussianHMM": ("torchmove.hmm", "GaussianHMM"),
    "Robot": ("torchmove.kinematics", "Robot"),
    "PCABasis": ("torchmove.basis", "PCABasis"),
    "MovementPrimitive": ("torchmove.primitive", "MovementPrimitive"),
    "generate": ("torchmove.generation", "generate"),
    "GenerationResult": ("torchmove.generation", "GenerationResult"),
    "match_boundary": ("torchmove.retarget", "match_boundary"),
}
_SUBMODULES = {"hmm", "robots", "data", "baselines", "lightning", "errors", "kinematics", "basis",
               "primitive", "generation", "plotting", "cli", "retarget"}

__all__ = sorted(list(_LAZY) + list(_SUBMODULES))


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        module, attr = _LAZY[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        value = importlib.import_module(f"torchmove.{name}")
        globals()[name] = value
        return value
    raise AttributeError(f"module 'torchmove' has no attribute {name!r}")


def __dir__() -> list[str]:
    return __all__
