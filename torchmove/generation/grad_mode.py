"""Optimisers that need autograd whatever the caller's grad mode (an evaluation loop's ``torch.no_grad()``,
Lightning's predict under ``torch.inference_mode()``)."""
from __future__ import annotations

import dataclasses
import functools
from typing import Callable

import torch


def ordinary(x):
    """x with every inference tensor in it copied to an ordinary tensor: tensors, and those inside lists, tuples
    (named ones too), dict values and dataclass fields (e.g. a :class:`~torchmove.prior.WeightPrior`); x itself
    where it holds none (modules, robots and other objects are left as they are)."""
    if isinstance(x, torch.Tensor):
        return x.clone() if x.is_inference() else x
    if isinstance(x, (list, tuple)):
        items = [ordinary(v) for v in x]
        if all(a is b for a, b in zip(items, x)):
            return x
        return type(x)(*items) if hasattr(x, "_fields") else type(x)(items)
    if isinstance(x, dict):
        items = {k: ordinary(v) for k, v in x.items()}
        return x if all(items[k] is x[k] for k in x) else type(x)(items)
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        fields = {f.name: getattr(x, f.name) for f in dataclasses.fields(x) if f.init}
        new = {k: ordinary(v) for k, v in fields.items()}
        return x if all(new[k] is fields[k] for k in fields) else dataclasses.replace(x, **new)
    return x


def with_autograd(fn: Callable) -> Callable:
    """``fn`` run with autograd on, under ``inference_mode(False)`` and ``enable_grad()`` whatever the caller's
    mode (``no_grad``, ``inference_mode``), inference-tensor arguments copied to ordinary ones (see
    :func:`ordinary`). The results are ordinary tensors; the optimisers return them without a graph."""
    @functools.wraps(fn)
    def run(*args, **kwargs):
        # inference tensors are copied in every mode (one made earlier under inference_mode, a prior or a
        # request, cannot be saved for backward even with autograd on), and outside inference mode (a copy
        # made inside it would be an inference tensor again)
        with torch.inference_mode(False), torch.enable_grad():
            return fn(*ordinary(args), **ordinary(kwargs))

    return run
