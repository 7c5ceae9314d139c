"""Differentiable Gaussian-HMM log normaliser through the fused C++ kernel (see ``_fused.cpp``).

:func:`log_prob_fused` returns log P(x) (N,) of observations x (N, T, D) (any strides, e.g. a permuted
view of the internal (T, D, N) layout) for a single-Gaussian-per-state model given by its means (K, D),
precision Cholesky factors U (K, D, D), log-normalising constants (K,), start and transition
probabilities; its backward gives the gradient w.r.t. x only (the parameters are treated as constants).

Sequences the kernel flags (a scale below the underflow threshold, non-finite inputs, non-finite
posteriors) are, in float32, first evaluated again by the kernel in float64 (the range float32 lacks);
what is still flagged is recomputed by ``eager(idx)``, the eager PyTorch path on that subset (with its exact
log-space redo), values and gradients both, so the result is the eager one wherever the kernel
cannot vouch for its own.

A gradient of at least 4 MiB (N T D values) is written into memory the kernel keeps from the last
freed one (a single block; :func:`release_cache` frees it): a fresh 48 MB buffer, above glibc's
largest mmap threshold, is faulted in page by page on every call, which cost more than the backward
recursion itself. Autograd hands that buffer on as ``x.grad`` without a copy.

:func:`available` says whether the kernel applies to given tensors (CPU, float32/float64, K and D at
most 32) and is built (compiling it on first use, see :mod:`torchmove.hmm._ext`).
"""
from __future__ import annotations

import contextlib
import threading
from typing import Callable

import torch

from . import _ext
from .inference import _exp_floor, _underflow_threshold

__all__ = ["available", "log_prob_fused", "value_and_grad_fused", "kernel_params", "eager_only", "release_cache"]

_MAX_KD = 32
_FORCE_EAGER = threading.local()


@contextlib.contextmanager
def eager_only():
    """Within this block (this thread) the eager PyTorch path runs even where the kernel applies
    (benchmarks, comparisons)."""
    prev = getattr(_FORCE_EAGER, "on", False)
    _FORCE_EAGER.on = True
    try:
        yield
    finally:
        _FORCE_EAGER.on = prev


def available(x: torch.Tensor, K: int, D: int) -> bool:
    """True when the fused kernel can evaluate observations of x's dtype and device for K states and D
    features (and is built)."""
    if getattr(_FORCE_EAGER, "on", False):
        return False
    if x.device.type != "cpu" or x.dtype not in (torch.float32, torch.float64):
        return False
    if K > _MAX_KD or D > _MAX_KD:
        return False
    return _ext.get() is not None


class _FusedLogProb(torch.autograd.Function):
    """log P (N,); when x needs a gradient the kernel forms d log P_n / dx_n in the same pass (each
    sequence's log P depends on its own x only), and the backward scales it by the upstream gradient."""

    @staticmethod
    def forward(ctx, x, lengths, params, eager):
        ln, gx, idx = _kernel_pass(x, lengths, params, ctx.needs_input_grad[0])
        if idx is not None:
            with torch.no_grad():
                ln[idx] = eager(idx).to(x.dtype)
        ctx.idx, ctx.eager = idx, eager
        if gx is not None:
            # saved (not a ctx attribute) so that autograd drops it after the backward: the engine can
            # then hand the kernel's buffer itself on as x.grad instead of copying it
            ctx.save_for_backward(x, gx)
        return ln

    @staticmethod
    def backward(ctx, g):
        x, gx0 = ctx.saved_tensors
        gx = gx0
        shape = (-1,) + (1,) * (gx.dim() - 1)
        if not bool((g == 1).all()):
            gx = gx * g.reshape(shape)
        if ctx.idx is not None:
            idx = ctx.idx
            with torch.enable_grad():
                xs = x[idx].detach().requires_grad_(True)
                ll = ctx.eager(idx, xs)
                (gs,) = torch.autograd.grad(ll, xs, g[idx])
            gx = gx.clone() if gx is gx0 else gx
            gx[idx] = gs.to(gx.dtype)
        return gx, None, None, None


def _kernel_pass(x, lengths, params, grad: bool):
    """(log P (N,), its gradient (N, T, D) or None, the flagged sequences' indices or None) of x by the kernel
    in one pass (``grad``: with the gradient); in float32 the flagged sequences are first evaluated again by
    the float64 kernel (:func:`_retry_in_float64`), so the indices returned are those left for the eager path."""
    ext = _ext.get()
    dt = x.dtype
    consts = (_exp_floor(dt), _underflow_threshold(dt))
    if grad:
        ln, flag, gx = ext.hmm_forward_grad(x, lengths, *params, *consts)
    else:
        (ln, flag), gx = ext.hmm_forward(x, lengths, *params, *consts), None
    bad = flag.bool()
    idx = bad.nonzero().squeeze(-1) if bool(bad.any()) else None
    if idx is not None and dt == torch.float32:
        idx = _retry_in_float64(ext, x, lengths, params, idx, ln, gx)
    return ln, gx, idx


def _retry_in_float64(ext, x, lengths, params, idx, ln, gx):
    """The float32 sequences the kernel flagged (its scaled recursion left float32's range: sequences far
    from every state) evaluated again by the kernel in float64, which has the range; their values (and
    gradients) are written into ``ln`` (and ``gx``), rounded to float32. Returns the indices that the float64
    pass flags too (for the eager path), or None. Without this step each such sequence sent its whole batch's
    evaluation through the eager path's per-step Python loop (a float32 generation objective ran 4x slower
    than float64)."""
    f64 = torch.float64
    p64 = tuple(t.to(f64) for t in params)
    xs = x[idx].to(f64)
    li = lengths[idx]
    consts = (_exp_floor(f64), _underflow_threshold(f64))
    if gx is not None:
        l2, f2, g2 = ext.hmm_forward_grad(xs, li, *p64, *consts)
    else:
        (l2, f2), g2 = ext.hmm_forward(xs, li, *p64, *consts), None
    ok = ~f2.bool()
    done = idx[ok]
    ln[done] = l2[ok].to(ln.dtype)
    if gx is not None:
        gx[done] = g2[ok].to(gx.dtype)
    rest = idx[~ok]
    return rest if rest.numel() > 0 else None


def log_prob_fused(x: torch.Tensor, lengths: torch.Tensor, means, U, const, startprob, transmat,
                   eager: Callable) -> torch.Tensor:
    """log P (N,) of x (N, T, D) (padding past ``lengths`` (N,) long is ignored), differentiable
    w.r.t. x. ``eager(idx, xs=None)`` returns the eager log P (len(idx),) of the sequences ``idx``
    (of ``xs`` (len(idx), T, D) when given, differentiably). All parameters in x's dtype, detached."""
    params = kernel_params(means, U, const, startprob, transmat, x.dtype)
    return _FusedLogProb.apply(x, lengths.contiguous(), params, eager)


def kernel_params(means, U, const, startprob, transmat, dtype: torch.dtype) -> tuple:
    """The model as the kernel reads it: (means (K, D), U (K, D, D), const (K,), startprob (K,), transmat
    (K, K)) detached, contiguous, in ``dtype`` (what :func:`log_prob_fused` prepares on every call; a caller
    evaluating one fixed model many times prepares it once)."""
    return tuple(p.detach().to(dtype).contiguous() for p in (means, U, const, startprob, transmat))


def value_and_grad_fused(x: torch.Tensor, lengths: torch.Tensor, params: tuple, eager: Callable):
    """(log P (N,), d log P_n / d x_n (N, T, D), x's strides) of x (N, T, D) by the kernel in one pass,
    without autograd: the values and gradients of :func:`log_prob_fused` and its backward with upstream
    gradient 1, including the flagged sequences (float32: the float64 kernel first; then ``eager(idx, xs)``
    differentiated by autograd on that subset). ``params``: :func:`kernel_params` in x's dtype; ``lengths``
    (N,) long, contiguous. The gradient past a sequence's length is not written."""
    ln, gx, idx = _kernel_pass(x, lengths, params, True)
    if idx is not None:
        with torch.enable_grad():
            xs = x[idx].detach().requires_grad_(True)
            ll = eager(idx, xs)
            (gs,) = torch.autograd.grad(ll.sum(), xs)
        ln[idx] = ll.detach().to(x.dtype)
        gx[idx] = gs.to(x.dtype)
    return ln, gx


def release_cache() -> int:
    """Free the memory the compiled kernels keep for reuse: the HMM kernel's last freed gradient of a large
    batch (one block) and the trajectory passes' kept output blocks (at most 8 blocks, 256 MiB; see
    ``torchmove.kinematics.traj``). Returns the bytes freed (0 if none or no kernel)."""
    ext = _ext._STATE["module"]                 # never builds the kernel just to free nothing
    if ext is None:
        return 0
    return int(ext.release_cache()) + int(ext.traj_release_cache())
