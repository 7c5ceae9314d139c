"""Lazy loader of the optional fused C++ HMM kernel (``_fused.cpp`` + ``_fused_core.h``), built together with
the generation objective's trajectory passes (``_traj.cpp``, used through :mod:`torchmove.kinematics.traj`).

The kernel is compiled with ``torch.utils.cpp_extension.load`` on first use (never at import), once per
process under a lock; the build is cached by torch (``TORCH_EXTENSIONS_DIR``, by default
``~/.cache/torch_extensions``) under a name that includes a hash of the source, the flags and the
source folder, so an edited source, another instruction set or another install gets its own build. The vector code targets AVX2 + FMA when
the running CPU has them (the name records it) and SSE2 otherwise; no ``-march=native``.

If the extension is disabled (environment ``TORCHMOVE_NO_EXT=1``) or cannot be built (no compiler, no
ninja, a build error), :func:`get` returns None and callers use the eager PyTorch path; a build that
fails is reported once per process by a :class:`~torchmove.errors.TorchmoveWarning` naming why (the
explicit opt-out is not). A first, uncached build prints a one-line notice to stderr.
"""
from __future__ import annotations

import hashlib
import os
import sys
import threading
import warnings

from ..errors import TorchmoveWarning

__all__ = ["get", "status", "reset"]

_HERE = os.path.dirname(os.path.abspath(__file__))
_SRC = os.path.join(_HERE, "_fused.cpp")
_CORE = os.path.join(_HERE, "_fused_core.h")
_TRAJ = os.path.join(_HERE, "_traj.cpp")      # the generation objective's trajectory passes (kinematics.traj)


def _flags():
    import torch
    try:
        cap = torch.backends.cpu.get_cpu_capability()
    except Exception:                       # noqa: BLE001 - an old torch: stay with the baseline ISA
        cap = "DEFAULT"
    flags = ["-O3", "-std=c++17", "-fno-math-errno"]
    if cap in ("AVX2", "AVX512"):
        flags += ["-mavx2", "-mfma"]
    return flags


def _disabled() -> bool:
    return os.environ.get("TORCHMOVE_NO_EXT", "") not in ("", "0")


def compile_sources(prefix: str, sources, hashed, what: str):
    """Compile (or load torch's cached build of) an extension named ``prefix_<hash>`` from ``sources`` with
    this module's flags. The hash covers the files ``hashed``, the flags, the torch version and the source
    folder: two installs of the same source (two checkouts, two virtual environments) each keep their own
    build instead of rebuilding over each other's ninja files. Raises RuntimeError when disabled by
    ``TORCHMOVE_NO_EXT`` or when ninja / the compiler fails."""
    if _disabled():
        raise RuntimeError("disabled by TORCHMOVE_NO_EXT")
    import torch
    from torch.utils import cpp_extension
    cpp_extension.verify_ninja_availability()          # raises RuntimeError naming ninja
    src = b""
    for path in hashed:
        with open(path, "rb") as f:
            src += f.read()
    flags = _flags()
    folder = os.path.dirname(os.path.abspath(sources[0]))
    tag = hashlib.sha1(src + " ".join(flags).encode() + torch.__version__.encode()
                       + folder.encode()).hexdigest()[:12]
    name = f"{prefix}_{tag}"
    if not _cached(cpp_extension, name):
        print(f"torchmove: compiling {what} (once per machine and torch version, about a minute; "
              f"TORCHMOVE_NO_EXT=1 skips it)", file=sys.stderr, flush=True)
    return cpp_extension.load(name=name, sources=list(sources), extra_cflags=flags, verbose=False)


def _build():
    return compile_sources("torchmove_hmm", [_SRC, _TRAJ], [_SRC, _CORE, _TRAJ], "the fused C++ HMM kernel")


class LazyExtension:
    """An extension built on first :meth:`get` (once per process, under a lock); a failed build is
    remembered, reported once by a TorchmoveWarning (not for the ``TORCHMOVE_NO_EXT`` opt-out) and then
    answered with None, so that callers use their PyTorch code."""

    def __init__(self, what: str, fallback: str):
        self.what, self.fallback = what, fallback
        self.lock = threading.Lock()
        self.state = {"tried": False, "module": None, "why": None}

    def get(self, build):
        st = self.state
        if st["tried"]:
            return st["module"]
        with self.lock:
            if not st["tried"]:
                try:
                    st["module"] = build()
                except Exception as e:      # noqa: BLE001 - any build failure means: use the PyTorch code
                    why = str(e).strip().splitlines()
                    st["why"] = why[-1] if why else type(e).__name__
                    if not _disabled():     # asked for by the user: nothing to warn about
                        warnings.warn(f"torchmove: {self.what} is not available ({st['why']}); using "
                                      f"{self.fallback}; TORCHMOVE_NO_EXT=1 silences this)", TorchmoveWarning,
                                      stacklevel=4)
                st["tried"] = True
        return st["module"]

    def status(self) -> str:
        """'loaded', 'not tried' or the reason it is unavailable."""
        if not self.state["tried"]:
            return "not tried"
        return "loaded" if self.state["module"] is not None else self.state["why"]

    def reset(self):
        """Forget the outcome so that the next :meth:`get` tries again (tests)."""
        with self.lock:
            self.state.update(tried=False, module=None, why=None)


def _cached(cpp_extension, name: str) -> bool:
    """Whether torch's extension cache already holds a build of ``name`` (best effort: False if unknown)."""
    try:
        root = cpp_extension._get_build_directory(name, verbose=False)
        return any(f.endswith((".so", ".pyd")) for f in os.listdir(root))
    except Exception:                       # noqa: BLE001 - a private helper of torch; a notice is all it guards
        return False


_LAZY = LazyExtension("the fused C++ HMM kernel", "the eager PyTorch path (same results, slower")
_STATE = _LAZY.state


def get():
    """The compiled extension module, or None (eager path) with a one-time warning naming why."""
    return _LAZY.get(lambda: _build())      # looked up at call time (tests replace _build)


def status() -> str:
    """'loaded', 'not tried' or the reason it is unavailable."""
    return _LAZY.status()


def reset():
    """Forget the outcome so that the next :func:`get` tries again (tests)."""
    _LAZY.reset()
