"""Primitive and robot specifications as strings (what a YAML config can hold), loaded once per process."""
from __future__ import annotations

import functools
import os

import torch

from ..errors import ParameterError

__all__ = ["load_primitive", "load_robot"]

_DTYPES = {"float64": torch.float64, "float32": torch.float32}


def as_dtype(name) -> torch.dtype:
    if isinstance(name, torch.dtype):
        return name
    if name not in _DTYPES:
        raise ParameterError(f"dtype is {name!r}; expected 'float64' or 'float32'")
    return _DTYPES[name]


@functools.lru_cache(maxsize=8)
def _primitive(spec: str, dtype: str):
    import torchmove as tm
    from torchmove import defaults

    if spec.startswith("synthetic:"):
        parts = spec.split(":")
        kind = parts[1]
        n = int(parts[2]) if len(parts) > 2 else 200
        demos = tm.data.synthetic(kind, n=n, seed=0)
        prim = tm.MovementPrimitive.learn(demos, tm.robots.load("human_arm"),
                                          n_states=defaults.N_STATES_BY_MOVEMENT.get(kind, defaults.N_STATES),
                                          n_components=defaults.N_COMPONENTS)
    elif os.path.isfile(spec):
        prim = tm.MovementPrimitive.load(spec)
    else:
        raise ParameterError(f"primitive is {spec!r}; expected a saved primitive file (.pt) or "
                             f"'synthetic:hand_raise' / 'synthetic:figure3[:n_demonstrations]'")
    return prim.to(as_dtype(dtype))


def load_primitive(spec, dtype: str = "float64"):
    """A MovementPrimitive from a file path or ``"synthetic:KIND[:N]"`` (learned from N=200 synthetic
    demonstrations, seed 0); an existing primitive object is returned as is (cast to ``dtype``)."""
    if isinstance(spec, torch.nn.Module):
        return spec.to(as_dtype(dtype))
    return _primitive(os.fspath(spec), dtype)


@functools.lru_cache(maxsize=16)
def _robot(name: str, dtype: str):
    import torchmove as tm

    return tm.robots.load(name).to(dtype=as_dtype(dtype))


def load_robot(spec, dtype: str = "float64"):
    """A Robot from a bundled name (``torchmove.robots.names()``); a Robot object is returned as is."""
    if not isinstance(spec, str):
        return spec
    import torchmove as tm

    if spec not in tm.robots.names():
        raise ParameterError(f"robot is {spec!r}; expected one of {tm.robots.names()}")
    return _robot(spec, dtype)
