"""The C++ trajectory passes of the fused generation objective (``torchmove/hmm/_traj.cpp``, built into the
lazily compiled extension of :mod:`torchmove.hmm._ext`).

* :func:`features` — joint values qT (J, M, A) to the HMM features x (M, 6, A): hand position by the kernel's
  stages / reach and the finite-difference velocity of :func:`~torchmove.kinematics.features.fd_velocity_into`,
  plus what :func:`features_backward` needs (the stages' cosines and sines).
* :func:`features_backward` — dL/dx (M, 6, A) to dL/dqT (J, M, A) (non-finite entries of dL/dx count as 0,
  as the Python path's ``nan_to_num``).
* :func:`q_T` / :func:`grad_u_T` — :meth:`Problem.q_T` and :meth:`Problem.grad_u_T`.

Each request's arithmetic is the same whatever the batch (vectors across requests, the tail padded into a full
vector). :func:`available` says whether a tensor can take this path (CPU, float32/float64, extension built,
not inside :func:`python_only`); elsewhere the callers run the Python path unchanged.
"""
from __future__ import annotations

import contextlib
import threading

import torch

__all__ = ["available", "python_only", "stage_table", "features", "features_backward", "q_T", "grad_u_T"]

_OFF = threading.local()


@contextlib.contextmanager
def python_only():
    """Within this block (this thread) the Python path runs even where the C++ passes apply (benchmarks,
    comparisons)."""
    prev = getattr(_OFF, "on", False)
    _OFF.on = True
    try:
        yield
    finally:
        _OFF.on = prev


def _module():
    from ..hmm import _ext
    m = _ext.get()
    return m if m is not None and hasattr(m, "traj_features") else None


def available(t: torch.Tensor) -> bool:
    """True when the C++ passes can evaluate tensors of t's dtype and device (and the extension is built)."""
    if getattr(_OFF, "on", False):
        return False
    if t.device.type != "cpu" or t.dtype not in (torch.float32, torch.float64):
        return False
    if t.requires_grad and torch.is_grad_enabled():     # an autograd graph is wanted: the Python path
        return False
    return _module() is not None


def stage_table(kernel) -> torch.Tensor:
    """The (K, 14) float64 table of a :class:`~torchmove.kinematics.kernel.PositionKernel`'s stages:
    revolute, w (3), c (3), src, m, b, aligned, sign, i, j (cached on the kernel)."""
    tab = getattr(kernel, "_traj_table", None)
    if tab is None:
        rows = []
        for st in kernel.stages:
            al = st.aligned
            rows.append([1.0 if st.revolute else 0.0, *map(float, st.w), *map(float, st.c), float(st.src),
                         float(st.m), float(st.b), 0.0 if al is None else 1.0,
                         0.0 if al is None else float(al[1]), 0.0 if al is None else float(al[2]),
                         0.0 if al is None else float(al[3])])
        tab = torch.tensor(rows, dtype=torch.float64).reshape(len(rows), 14)
        kernel._traj_table = tab
    return tab


def features(kernel, qT: torch.Tensor, reach: float, h: float, save: bool = True):
    """(x (M, 6, A), saved) for joint values qT (J, M, A), M >= 3; ``h = 1 / (2 dt)``. ``save``: keep the
    stages' cosines and sines (2 float64 per stage and point) for the backward; False: the backward recomputes
    them from qT (bitwise the same; measured no faster at A = 1,000, M = 100, but less memory; saved is then qT
    itself, which must not change before the backward)."""
    x, saved = _module().traj_features(qT, stage_table(kernel), 1.0 / float(reach), float(h), save=bool(save))
    return x, (saved, int(qT.shape[-1]))


def features_backward(kernel, gx: torch.Tensor, saved, J: int, h: float, scale: float):
    """dL/dqT (J, M, A) from dL/dx (M, 6, A): the transposed velocity stencil added to the position rows,
    times ``scale`` (the objective's -1 / (reach M)), through the kernel's analytic backward."""
    saved, A = saved
    if gx.shape[-1] != A:   # the kept cosines and sines are padded to whole vectors: a size check there is not enough
        raise ValueError(f"gx has {gx.shape[-1]} requests; expected {A}, as in the features pass it differentiates")
    return _module().traj_backward(gx, saved, stage_table(kernel), int(J), float(h), float(scale))


def q_T(u: torch.Tensor, D_jmp: torch.Tensor, base_jm: torch.Tensor, qs: torch.Tensor) -> torch.Tensor:
    """qT (J, M, A) = (q_start + base) + sum_i D_i u_i for u (A, J, p), D (J, M, p), base (J, M), qs (A, J)."""
    return _module().traj_q(u, D_jmp, base_jm, qs)


def grad_u_T(g: torch.Tensor, D_jmp: torch.Tensor) -> torch.Tensor:
    """(A, J, p) = sum over m of g (J, M, A) * D (J, M, p)."""
    return _module().traj_grad_u(g, D_jmp)
