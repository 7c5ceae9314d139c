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

import hashlib
import os
import sys
import threading
import warnings

from ...errors import TorchmoveWarning
from ...hmm import _ext as _hmm_ext

__all__ = ["get", "status", "reset"]

_SRC = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_qn.cpp")
_LOCK = threading.Lock()
_STATE = {"tried": False, "module": None, "why": None}


def _build():
    if _hmm_ext._disabled():
        raise RuntimeError("disabled by TORCHMOVE_NO_EXT")
    import torch
    from torch.utils import cpp_extension
    cpp_extension.verify_ninja_availability()
    with open(_SRC, "rb") as f:
        src = f.read()
    flags = _hmm_ext._flags()
    tag = hashlib.sha1(src + " ".join(flags).encode() + torch.__version__.encode()
                       + _SRC.encode()).hexdigest()[:12]   # the folder too: one build per install (see hmm/_ext.py)
    name = f"torchmove_qn_{tag}"
    if not _hmm_ext._cached(cpp_extension, name):
        print("torchmove: compiling the quasi-Newton C++ kernel (once per machine and torch version, about a "
              "minute; TORCHMOVE_NO_EXT=1 skips it)", file=sys.stderr, flush=True)
    return cpp_extension.load(name=name, sources=[_SRC], extra_cflags=flags, verbose=False)


def get():
    """The compiled module, or None (PyTorch path) with a one-time warning naming why."""
    if _STATE["tried"]:
        return _STATE["module"]
    with _LOCK:
        if not _STATE["tried"]:
            try:
                _STATE["module"] = _build()
            except Exception as e:          # noqa: BLE001 - any build failure means: use the PyTorch code
                why = str(e).strip().splitlines()
                _STATE["why"] = why[-1] if why else type(e).__name__
                if not _hmm_ext._disabled():
                    warnings.warn(f"torchmove: the quasi-Newton C++ kernel is not available ({_STATE['why']}); "
                                  f"using the PyTorch path (same method, slower; TORCHMOVE_NO_EXT=1 silences this)",
                                  TorchmoveWarning, stacklevel=3)
            _STATE["tried"] = True
    return _STATE["module"]


def status() -> str:
    """'loaded', 'not tried' or the reason it is unavailable."""
    if not _STATE["tried"]:
        return "not tried"
    return "loaded" if _STATE["module"] is not None else _STATE["why"]


def reset():
    """Forget the outcome so that the next :func:`get` tries again (tests)."""
    with _LOCK:
        _STATE.update(tried=False, module=None, why=None)


def usable(*tensors) -> bool:
    """Whether the kernel applies to these tensors (CPU, float32/float64, no autograd) and is built."""
    import torch
    for t in tensors:
        if t.device.type != "cpu" or t.dtype not in (torch.float32, torch.float64) or t.requires_grad:
            return False
    return get() is not None
