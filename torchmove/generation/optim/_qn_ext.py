"""Lazy loader of the optional C++ kernel of the quasi-Newton optimiser's own linear algebra (``_qn.cpp``).

Same rules as the HMM kernel's loader (:mod:`torchmove.hmm._ext`, whose flags and opt-out it shares):
compiled with ``torch.utils.cpp_extension.load`` on first use (never at import), once per process under
a lock, cached by torch under a name that includes a hash of the source, the flags and its path. With
``TORCHMOVE_NO_EXT=1``, or when it cannot be built, :func:`get` returns None and the callers use the
PyTorch code (:mod:`~torchmove.generation.optim.kkt`, :func:`~torchmove.generation.optim.quasi_newton._bfgs_update`),
which it computes per request in a fixed loop order (a request gets the same bits alone as in any batch;
the two paths agree to rounding, not bitwise). A build that fails is reported once by a
:class:`~torchmove.errors.TorchmoveWarning`.
"""
from __future__ import annotations

import os

from ...hmm import _ext as _hmm_ext

__all__ = ["get", "status", "reset"]

_SRC = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_qn.cpp")
_LAZY = _hmm_ext.LazyExtension("the quasi-Newton C++ kernel", "the PyTorch path (same method, slower")


def _build():
    return _hmm_ext.compile_sources("torchmove_qn", [_SRC], [_SRC], "the quasi-Newton C++ kernel")


def get():
    """The compiled module, or None (PyTorch path) with a one-time warning naming why."""
    return _LAZY.get(lambda: _build())      # looked up at call time (tests replace _build)


def status() -> str:
    """'loaded', 'not tried' or the reason it is unavailable."""
    return _LAZY.status()


def reset():
    """Forget the outcome so that the next :func:`get` tries again (tests)."""
    _LAZY.reset()


def usable(*tensors) -> bool:
    """Whether the kernel applies to these tensors (CPU, float32/float64, no autograd) and is built."""
    import torch
    for t in tensors:
        if t.device.type != "cpu" or t.dtype not in (torch.float32, torch.float64) or t.requires_grad:
            return False
    return get() is not None
