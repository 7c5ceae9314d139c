"""Floating-point environment helper: flush subnormal numbers to zero inside the HMM kernels.

Posteriors and scaled probabilities of far-away states routinely fall into the subnormal range
(below 1.2e-38 in float32, 2.2e-308 in float64), where CPU arithmetic is 10-100x slower. Their
contribution to any result is far below rounding, so the kernels run with flush-to-zero enabled
and restore the caller's setting afterwards (``torch.set_flush_denormal`` is per thread).
"""
from __future__ import annotations

import functools

import torch

_SMALLEST_NORMAL = torch.finfo(torch.float32).tiny


def _ftz_enabled() -> bool:
    t = torch.tensor([_SMALLEST_NORMAL], dtype=torch.float32)
    return bool((t * 0.5).item() == 0.0)


def no_denormals(fn):
    """Decorator: run ``fn`` with subnormals flushed to zero (CPU), restoring the previous mode."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        prev = _ftz_enabled()
        changed = (not prev) and torch.set_flush_denormal(True)
        try:
            return fn(*args, **kwargs)
        finally:
            if changed:
                torch.set_flush_denormal(False)
    return wrapper
