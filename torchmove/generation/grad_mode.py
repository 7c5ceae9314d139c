"""Optimisers that need autograd whatever the caller's grad mode (an evaluation loop's ``torch.no_grad()``,
Lightning's predict under ``torch.inference_mode()``)."""
from __future__ import annotations

import functools
from typing import Callable

import torch


def ordinary(x):
    """x with every inference tensor in it (nested lists / tuples / dict values too) copied to an ordinary tensor."""
    if isinstance(x, torch.Tensor):
        return x.clone() if x.is_inference() else x
    if isinstance(x, (list, tuple)):
        return type(x)(ordinary(v) for v in x)
    if isinstance(x, dict):
        return {k: ordinary(v) for k, v in x.items()}
    return x


def with_autograd(fn: Callable) -> Callable:
    """``fn`` run with autograd on: inside ``no_grad`` / ``inference_mode`` it is re-entered under
    ``inference_mode(False)`` and ``enable_grad()``, inference-tensor arguments copied to ordinary ones (the
    results are then ordinary tensors; the optimisers return them without a graph)."""
    @functools.wraps(fn)
    def run(*args, **kwargs):
        if torch.is_inference_mode_enabled() or not torch.is_grad_enabled():
            with torch.inference_mode(False), torch.enable_grad():
                return fn(*ordinary(args), **ordinary(kwargs))
        return fn(*args, **kwargs)

    return run
