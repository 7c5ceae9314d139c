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
               "primitive", "generation", "plotting", "cli", "retarget", "prior", "defaults", "typicality", "occupancy"}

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


def _find_robots_in_source_checkout() -> None:
    """Installed, the bundled robots are the package ``torchmove.robots``; in a source checkout (or an old
    editable install) its files are the top-level ``robots/`` folder beside ``torchmove/``
    (pyproject.toml's ``[tool.setuptools.package-dir]``): let ``import torchmove.robots`` find them there."""
    import importlib.abc
    import importlib.util
    import pathlib
    import sys

    here = pathlib.Path(__file__).resolve().parent
    top = here.parent / "robots"
    if (here / "robots").is_dir() or not (top / "__init__.py").is_file() or not (here.parent / "pyproject.toml").is_file():
        return

    class _Finder(importlib.abc.MetaPathFinder):
        def find_spec(self, fullname, path=None, target=None):
            if fullname != "torchmove.robots":
                return None
            return importlib.util.spec_from_file_location(fullname, top / "__init__.py",
                                                          submodule_search_locations=[str(top)])

    if not any(type(f).__name__ == "_Finder" and getattr(f, "top", None) == top for f in sys.meta_path):
        finder = _Finder()
        finder.top = top
        sys.meta_path.insert(0, finder)  # before an editable install of another checkout


_find_robots_in_source_checkout()
