"""HMM inference as pure functions over (log_startprob, log_transmat, log_likelihoods, lengths).

Shapes (K states, T time steps, ``...`` any batch shape):

- ``log_startprob`` (K,): log initial-state probabilities (``-inf`` for forbidden states).
- ``log_transmat`` (K, K): ``log_transmat[i, j] = log P(z_{t+1} = j | z_t = i)`` (``-inf`` = forbidden).
- ``log_likelihoods`` (..., T, K): per-step emission log-densities ``log p(x_t | z_t = k)``.
- ``lengths`` (...,) integer tensor (or ``None``: every sequence has length T): the true length of each
  padded sequence; steps ``t >= lengths`` are ignored (their log-likelihoods may be anything finite).

The recursions are independent of the emission model. The forward pass is the per-step *scaled*
recursion in probability space (one small matmul with the transition matrix per step, emissions shifted
by their per-step maximum before ``exp``, log of the scale accumulated); any sequence whose scale
underflows (observations that no reachable state explains, e.g. far outside every state) is redone by an
exact log-space (logsumexp) recursion, so results are always finite and exact.

:func:`forward` is differentiable: its backward is the beta recursion (gradient w.r.t. the per-step
log-likelihoods = state posteriors, w.r.t. ``log_transmat`` = expected transition counts, w.r.t.
``log_startprob`` = initial posteriors). Entries at ``-inf`` never produce NaN gradients.
"""
from __future__ import annotations

import math

from dataclasses import dataclass
from typing import Optional

import torch

from ..errors import ShapeError
from ._fp import no_denormals

__all__ = ["forward", "backward", "posteriors", "viterbi", "Posteriors"]


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------

_BLOCK = 512
_WHOLE_ELEMS = 1 << 18


def blocked_transpose(x: torch.Tensor) -> torch.Tensor:
    """Contiguous transpose of a 2-D tensor (R, C) -> (C, R), copied in blocks of rows (several times
    faster than ``.T.contiguous()`` / ``permute`` for tall inputs). Not differentiable (see
    :func:`transpose_to_internal`)."""
    R, C = x.shape
    out = torch.empty(C, R, dtype=x.dtype, device=x.device)
    if x.device.type != "cpu" or R <= _BLOCK:
        out.copy_(x.T)
        return out
    for s in range(0, R, _BLOCK):
        out[:, s:s + _BLOCK].copy_(x[s:s + _BLOCK].T)
    return out


class _BlockedTranspose(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        return blocked_transpose(x)

    @staticmethod
    def backward(ctx, g):
        return blocked_transpose(g.contiguous())


def transpose_to_internal(x: torch.Tensor) -> torch.Tensor:
    """(N, T, F) -> (T, F, N) contiguous, differentiable."""
    N, T, F = x.shape
    return _BlockedTranspose.apply(x.reshape(N, T * F)).view(T, F, N)


def transpose_from_internal(x: torch.Tensor) -> torch.Tensor:
    """(T, F, N) -> (N, T, F) contiguous, differentiable."""
    T, F, N = x.shape
    return _BlockedTranspose.apply(x.reshape(T * F, N)).view(N, T, F)


def _time_major(log_likelihoods: torch.Tensor, lengths: Optional[torch.Tensor]):
    """(..., T, K) -> internal layout (T, K, N) contiguous, lengths (N,), batch shape."""
    if log_likelihoods.dim() < 2:
        raise ShapeError(
            f"log_likelihoods has shape {tuple(log_likelihoods.shape)}; expected (..., T, K)")
    batch_shape = log_likelihoods.shape[:-2]
    T, K = log_likelihoods.shape[-2:]
    flat = log_likelihoods.reshape(-1, T, K)
    N = flat.shape[0]
    lengths = _check_lengths(lengths, batch_shape, T, flat.device)
    return transpose_to_internal(flat), lengths.reshape(N), batch_shape


def _from_internal(x: torch.Tensor, batch_shape) -> torch.Tensor:
    """(T, K, N) -> (..., T, K)."""
    T, K, N = x.shape
    return transpose_from_internal(x).reshape(*batch_shape, T, K)


def _check_lengths(lengths, batch_shape, T, device) -> torch.Tensor:
    if lengths is None:
        return torch.full(batch_shape, T, dtype=torch.long, device=device)
    lengths = torch.as_tensor(lengths, device=device)
    if lengths.is_floating_point():
        if bool((lengths != lengths.round()).any()):
            raise ShapeError(f"lengths must be integers; got {lengths}")
    lengths = lengths.long()
    if tuple(lengths.shape) != tuple(batch_shape):
        raise ShapeError(
            f"lengths has shape {tuple(lengths.shape)}; expected the batch shape {tuple(batch_shape)} "
            f"of the sequences")
    if lengths.numel() and (bool((lengths < 1).any()) or bool((lengths > T).any())):
        raise ShapeError(
            f"lengths must lie in [1, T={T}]; got min {int(lengths.min())}, max {int(lengths.max())}")
    return lengths


def _valid_mask(lengths: torch.Tensor, T: int) -> torch.Tensor:
    """(T, N) bool: step t is inside sequence n."""
    return torch.arange(T, device=lengths.device)[:, None] < lengths[None, :]


def _logsumexp(x: torch.Tensor, dim: int) -> torch.Tensor:
    """logsumexp that returns -inf (not NaN) for all -inf slices (no autograd needed here)."""
    m = x.amax(dim, keepdim=True)
    m = torch.where(torch.isfinite(m), m, torch.zeros_like(m))
    return (x - m).exp().sum(dim).log() + m.squeeze(dim)


def _underflow_threshold(dtype) -> float:
    """Scales c_t below this send a sequence to the exact log-space recursion.

    A small c_t means the step's best-explaining states got little of the predicted forward mass: the
    mass of a path that the scaled recursion has flushed to zero (more than ~700 nats below the others)
    may then be what the exact answer consists of. 1e-60 (float64) sends every such step of the cases
    we found to the exact path (at 1e-150, 2 of 1,000 sequences far from the model came out up to 692
    nats low); sequences near the model have c_t ~ 1e-2..1 (the hand-raising demonstrations: >= 0.057),
    so it costs nothing there. Not a proof: a flushed path regaining ~700 nats spread over many steps,
    none below the threshold, would still be missed."""
    return 1e-15 if dtype in (torch.float32, torch.float16, torch.bfloat16) else 1e-60


def _exp_floor(dtype) -> float:
    """Shifted log-likelihoods are clamped here before exp (an exp whose result underflows takes a slow
    path: 5-7x slower) and the clamped entries are then set to exactly 0 (:func:`_exp_shifted`), so an
    emission more than 700 (float64) / 85 (float32) nats below the step's best state contributes nothing.
    An earlier version kept exp(floor) (floor -500 / -80) as the emission: that spurious forward mass could
    be amplified by later steps, and on a sequence far from the model the log normaliser came out 135
    nats too high without the scales ever reaching the underflow threshold."""
    return -85.0 if dtype in (torch.float32, torch.float16, torch.bfloat16) else -700.0


def _exp_shifted(x: torch.Tensor, floor: float) -> torch.Tensor:
    """In place: ``x <- exp(x)``, 0 where x < floor (x: shifted log-likelihoods, <= 0). exp(floor) is
    subtracted from every entry, which is exact at 0 and 1 and changes entries within a few nats of the
    floor (weights ~e^-700 of the step's best) negligibly."""
    return x.clamp_min_(floor).exp_().sub_(math.exp(floor)).clamp_min_(0.0)


# ----------------------------------------------------------------------------------------------
# scaled (probability-space) kernels. Internal layout: (T, K, N) = time, state, sequence, so that
# every per-step operation works on a contiguous (K, N) block.
# ----------------------------------------------------------------------------------------------

def _scaled_forward_stepped(startprob, transmat, step, T, K, N, dtype, device):
    """No-grad scaled forward that pulls each step's log-likelihoods (K, N) from
    ``step(t, out)`` (fused with the emission model: nothing of size T x K x N is stored).
    Returns (c (T, N), m (T, N))."""
    c = torch.empty(T, N, dtype=dtype, device=device)
    m = torch.empty(T, N, dtype=dtype, device=device)
    lb = torch.empty(K, N, dtype=dtype, device=device)
    a = [torch.empty(K, N, dtype=dtype, device=device) for _ in range(2)]
    tmp = torch.empty(K, N, dtype=dtype, device=device)
    r = torch.empty(N, dtype=dtype, device=device)
    At = transmat.T.contiguous()
    sp = startprob.unsqueeze(-1)
    floor = _exp_floor(dtype)
    cs, ms = c.unbind(0), m.unbind(0)
    for t in range(T):
        step(t, lb)
        torch.amax(lb, 0, out=ms[t])
        _exp_shifted(lb.sub_(ms[t]), floor)
        if t == 0:
            torch.mul(lb, sp, out=tmp)
        else:
            torch.mm(At, a[(t - 1) & 1], out=tmp)
            tmp.mul_(lb)
        torch.sum(tmp, 0, out=cs[t])
        torch.reciprocal(cs[t], out=r)
        torch.mul(tmp, r, out=a[t & 1])
    return c, m


@no_denormals
def log_normalizer_stepped(log_startprob, log_transmat, step, T, K, lengths, full_loglik):
    """log P(x) (N,) without gradients, with the emission model fused into the recursion.

    ``step(t, out)`` writes the (K, N) log-likelihoods of step t; ``full_loglik(idx)`` returns
    the (T, K, len(idx)) log-likelihoods of a subset of sequences (used only for the exact
    log-space redo of sequences whose scale underflowed)."""
    N = lengths.shape[0]
    dt, dev = log_transmat.dtype, log_transmat.device
    valid = _valid_mask(lengths, T)
    ragged = bool((lengths < T).any())
    if ragged:
        inner = step

        def step(t, out):  # noqa: F811  (padding: log-likelihood 0)
            inner(t, out)
            return out.masked_fill_(~valid[t], 0.0)
    c, m = _scaled_forward_stepped(log_startprob.exp(), log_transmat.exp(), step, T, K, N, dt,
                                   dev)
    if ragged:
        c.masked_fill_(~valid, 1.0)
    # NaN scales propagate into log_norm; a scale below the threshold marks underflow
    log_norm = c.log().add_(m).sum(0)
    bad = (c.amin(0) < _underflow_threshold(dt)) | ~torch.isfinite(log_norm)
    if bool(bad.any()):
        idx = bad.nonzero().squeeze(-1)
        f64 = torch.float64
        lB = full_loglik(idx).to(f64)
        lB = lB.masked_fill(~valid[:, idx].unsqueeze(1), 0.0)
        la = _log_forward(log_startprob.to(f64), log_transmat.to(f64), lB)
        last = la[lengths[idx] - 1, :, torch.arange(idx.numel(), device=la.device)]
        log_norm = log_norm.index_copy(0, idx, _logsumexp(last, -1).to(log_norm.dtype))
    return log_norm


def _scaled_forward(startprob, transmat, logB, store: bool = True):
    """Scaled forward recursion on log-likelihoods logB (T, K, N).

    Per step: m_t = max_k logB_t, E_t = exp(logB_t - m_t), a = (A^T alpha_{t-1}) * E_t,
    c_t = sum_k a, alpha_t = a / c_t; log P = sum_t (m_t + log c_t). Returns
    (alpha (T, K, N) or None, E (T, K, N) or None, c (T, N), m (T, N)); with ``store=False`` only
    two (K, N) work buffers are used (inference without gradients).
    """
    T, K, N = logB.shape
    dev, dt = logB.device, logB.dtype
    c = torch.empty(T, N, dtype=dt, device=dev)
    m = torch.empty(T, N, dtype=dt, device=dev)
    if store:
        alpha = torch.empty_like(logB)
        E = torch.empty_like(logB)
    else:
        alpha = torch.empty(2, K, N, dtype=dt, device=dev)
        E = torch.empty(1, K, N, dtype=dt, device=dev)
    r = torch.empty(N, dtype=dt, device=dev)
    tmp = torch.empty(K, N, dtype=dt, device=dev)
    At = transmat.T.contiguous()
    sp = startprob.unsqueeze(-1)
    floor = _exp_floor(dt)
    # small problems: shift + exp for all steps at once (fewer, larger ops); large ones: per step,
    # while the step's block is in cache
    whole = store and T * K * N <= _WHOLE_ELEMS
    if whole:
        torch.amax(logB, 1, out=m)
        torch.sub(logB, m.unsqueeze(1), out=E)
        _exp_shifted(E, floor)
    Es = E.unbind(0) if store else [E[0]] * T
    als = alpha.unbind(0) if store else [alpha[t & 1] for t in range(2)] * ((T + 1) // 2)
    cs, ms, lbs = c.unbind(0), m.unbind(0), logB.unbind(0)
    for t in range(T):
        e = Es[t]
        if not whole:
            lb = lbs[t]
            torch.amax(lb, 0, out=ms[t])
            torch.sub(lb, ms[t], out=e)
            _exp_shifted(e, floor)
        if t == 0:
            torch.mul(e, sp, out=tmp)
        else:
            torch.mm(At, als[t - 1], out=tmp)
            tmp.mul_(e)
        torch.sum(tmp, 0, out=cs[t])
        torch.reciprocal(cs[t], out=r)
        torch.mul(tmp, r, out=als[t])
    return (alpha if store else None), (E if store else None), c, m


def _scaled_backward(transmat, E, c, valid_next):
    """Scaled beta (T, K, N) and W_t = E_{t+1} beta_{t+1} / c_{t+1} (T-1, K, N), 0 past the end.

    valid_next (T-1, N): step t+1 is inside the sequence.
    """
    T, K, N = E.shape
    beta = torch.empty_like(E)
    beta[T - 1] = 1.0
    W = torch.empty(max(T - 1, 0), K, N, dtype=E.dtype, device=E.device)
    if T > 1:
        inv_c = torch.where(valid_next, c[1:], torch.ones_like(c[1:])).reciprocal_()
        inv_c.masked_fill_(~valid_next, 0.0)        # W = 0 past the end
        ragged = not bool(valid_next.all())
        ended = (~valid_next).unbind(0)
        Ws, Es, bs, ics = W.unbind(0), E.unbind(0), beta.unbind(0), inv_c.unbind(0)
        for t in range(T - 2, -1, -1):
            w = Ws[t]
            torch.mul(Es[t + 1], bs[t + 1], out=w)
            w.mul_(ics[t])
            torch.mm(transmat, w, out=bs[t])
            if ragged:
                # past the end (t >= len - 1): beta = 1
                bs[t].masked_fill_(ended[t], 1.0)
    return beta, W


# ----------------------------------------------------------------------------------------------
# log-space kernels (exact fallback), layout (T, K, n)
# ----------------------------------------------------------------------------------------------

def _log_forward(log_startprob, log_transmat, logB):
    T, K, N = logB.shape
    la = torch.empty_like(logB)
    la[0] = log_startprob.unsqueeze(-1) + logB[0]
    lA = log_transmat.unsqueeze(-1)
    for t in range(1, T):
        la[t] = _logsumexp(la[t - 1].unsqueeze(1) + lA, 0) + logB[t]
    return la


def _log_backward(log_transmat, logB, valid_next):
    T, K, N = logB.shape
    lb = torch.zeros_like(logB)
    lA = log_transmat.unsqueeze(-1)
    for t in range(T - 2, -1, -1):
        nb = _logsumexp(lA + (logB[t + 1] + lb[t + 1]).unsqueeze(0), 1)
        lb[t] = torch.where(valid_next[t], nb, torch.zeros_like(nb))
    return lb


# ----------------------------------------------------------------------------------------------
# the full forward-backward on internal-layout data
# ----------------------------------------------------------------------------------------------

@dataclass
class _Lattice:
    """Saved forward quantities (layout (T, K, N)) for the backward pass."""
    log_norm: torch.Tensor      # (N,)
    alpha: torch.Tensor         # (T, K, N) scaled alpha (rows of good sequences)
    E: torch.Tensor             # (T, K, N) shifted emissions
    c: torch.Tensor             # (T, N) scales
    bad: torch.Tensor           # (N,) bool: done in log space
    valid: torch.Tensor         # (T, N) bool
    ragged: bool


def _mask_padding(logB, valid, ragged):
    return logB.masked_fill(~valid.unsqueeze(1), 0.0) if ragged else logB


@no_denormals
def _forward_tm(log_startprob, log_transmat, logB, lengths, store: bool = True) -> _Lattice:
    """Forward pass on logB (T, K, N); returns a lattice with log normalisers (N,)."""
    T, K, N = logB.shape
    valid = _valid_mask(lengths, T)
    ragged = bool((lengths < T).any())
    logB = _mask_padding(logB, valid, ragged)
    startprob = log_startprob.exp()
    transmat = log_transmat.exp()
    alpha, E, c, m = _scaled_forward(startprob, transmat, logB, store)
    if ragged:
        c.masked_fill_(~valid, 1.0)       # padding: logB = 0 there, so m = 0 and log c = 0
    cmin = c.amin(0)
    log_norm = (c.log() if store else c.log_()).add_(m).sum(0)
    bad = (cmin < _underflow_threshold(c.dtype)) | ~torch.isfinite(log_norm)
    if bool(bad.any()):
        idx = bad.nonzero().squeeze(-1)
        f64 = torch.float64
        la = _log_forward(log_startprob.to(f64), log_transmat.to(f64), logB[:, :, idx].to(f64))
        last = la[lengths[idx] - 1, :, torch.arange(idx.numel(), device=la.device)]  # (n, K)
        log_norm = log_norm.index_copy(0, idx, _logsumexp(last, -1).to(log_norm.dtype))
    return _Lattice(log_norm, alpha, E, c, bad, valid, ragged)


@no_denormals
def _backward_tm(log_startprob, log_transmat, logB, lengths, lat: _Lattice, weights=None,
                 need_xi=True, need_xi_per_seq=False):
    """Posteriors from a lattice.

    Returns gamma (T, K, N) (0 past each end) and xi (K, K) = sum_n weights_n xi_n (or (N, K, K)
    per sequence when ``need_xi_per_seq``; None when not ``need_xi``). ``weights`` (N,) default 1.
    """
    T, K, N = logB.shape
    valid = lat.valid
    valid_next = valid[1:]
    transmat = log_transmat.exp()
    beta, W = _scaled_backward(transmat, lat.E, lat.c, valid_next)
    # the scaled betas of a state with a tiny forward mass can overflow although the forward scales did
    # not underflow (seen with observations far from every state: c ~ 1e-145, beta -> inf, inf * 0 = NaN
    # in the posteriors); such sequences are redone exactly in log space like the underflowed ones
    overflow = ~torch.isfinite(beta.sum((0, 1)))
    if T > 1:
        overflow |= ~torch.isfinite(W.sum((0, 1)))
    bad = lat.bad | overflow
    any_bad = bool(bad.any())
    if any_bad:
        idx = bad.nonzero().squeeze(-1)
        lat.alpha[:, :, idx] = 0.0
        W[:, :, idx] = 0.0
        beta[:, :, idx] = 0.0
    gamma = lat.alpha * beta
    if lat.ragged:
        gamma.masked_fill_(~valid.unsqueeze(1), 0.0)
    xi = None
    if need_xi or need_xi_per_seq:
        if T > 1:
            if need_xi_per_seq:
                xi = torch.einsum("tin,tjn->nij", lat.alpha[:-1], W) * transmat
            else:
                Wt = W if weights is None else W * weights
                xi = torch.bmm(lat.alpha[:-1], Wt.transpose(1, 2)).sum(0) * transmat
        else:
            xi = torch.zeros((N, K, K) if need_xi_per_seq else (K, K), dtype=logB.dtype,
                             device=logB.device)
    if any_bad:
        # exact log-space recursion in float64, normalised per step (in exact arithmetic every
        # step's normaliser is log Z; per-step normalisation keeps rounding of huge |log Z| out)
        vb = valid[:, idx]
        f64 = torch.float64
        lA64 = log_transmat.to(f64)
        lB = logB[:, :, idx].to(f64).masked_fill(~vb.unsqueeze(1), 0.0)
        la = _log_forward(log_startprob.to(f64), lA64, lB)
        lb = _log_backward(lA64, lB, valid_next[:, idx])
        lg = la + lb
        g = (lg - _logsumexp(lg, 1).unsqueeze(1)).exp().masked_fill(~vb.unsqueeze(1), 0.0)
        gamma[:, :, idx] = g.to(gamma.dtype)
        if xi is not None and T > 1:
            # (T-1, i, j, n)
            lx = (la[:-1].unsqueeze(2) + lA64.unsqueeze(-1) + (lB[1:] + lb[1:]).unsqueeze(1))
            lx = lx - _logsumexp(lx.flatten(1, 2), 1)[:, None, None, :]
            x = lx.exp().masked_fill(~valid_next[:, idx][:, None, None, :], 0.0).sum(0)  # (K,K,n)
            x = x.to(xi.dtype)
            if need_xi_per_seq:
                xi[idx] = x.permute(2, 0, 1)
            else:
                if weights is not None:
                    x = x * weights[idx]
                xi = xi + x.sum(-1)
    return gamma, xi


class _LogNormalizer(torch.autograd.Function):
    """log P(x_{1:T}) from time-major log-likelihoods, with the beta recursion as its backward."""

    @staticmethod
    def forward(ctx, log_startprob, log_transmat, logB, lengths):
        store = any(ctx.needs_input_grad)
        lat = _forward_tm(log_startprob, log_transmat, logB, lengths, store=store)
        ctx.save_for_backward(log_startprob, log_transmat, logB, lengths)
        ctx.lat = lat
        return lat.log_norm

    @staticmethod
    @no_denormals
    def backward(ctx, grad):
        log_startprob, log_transmat, logB, lengths = ctx.saved_tensors
        lat = ctx.lat
        need_pi, need_A, need_B, _ = ctx.needs_input_grad
        gamma, xi = _backward_tm(log_startprob, log_transmat, logB, lengths, lat,
                                 weights=grad if need_A else None, need_xi=need_A)
        g_pi = (gamma[0] * grad).sum(-1) if need_pi else None
        g_A = xi if need_A else None
        g_B = gamma.mul_(grad) if need_B else None
        return g_pi, g_A, g_B, None


def forward_time_major(log_startprob, log_transmat, logB_tm, lengths):
    """Differentiable log normaliser (N,) of emission log-likelihoods ``logB_tm`` in the internal layout
    (T, K, N) (time, states, sequences), ``lengths`` (N,) long. Its backward is the beta recursion."""
    return _LogNormalizer.apply(log_startprob, log_transmat, logB_tm, lengths)


# ----------------------------------------------------------------------------------------------
# public functions
# ----------------------------------------------------------------------------------------------

def _check_params(log_startprob, log_transmat, log_likelihoods):
    K = log_likelihoods.shape[-1]
    if log_startprob.shape != (K,):
        raise ShapeError(f"log_startprob has shape {tuple(log_startprob.shape)}; expected ({K},)")
    if log_transmat.shape != (K, K):
        raise ShapeError(f"log_transmat has shape {tuple(log_transmat.shape)}; expected ({K}, {K})")
    dt = log_likelihoods.dtype
    return log_startprob.to(dt), log_transmat.to(dt)


def forward(log_startprob, log_transmat, log_likelihoods, lengths=None) -> torch.Tensor:
    """Log normaliser log P(x_{1:T_n}) (...,) by the forward algorithm. Differentiable w.r.t. all
    three tensor arguments (the backward pass is the beta recursion)."""
    log_startprob, log_transmat = _check_params(log_startprob, log_transmat, log_likelihoods)
    logB, lengths, batch_shape = _time_major(log_likelihoods, lengths)
    return forward_time_major(log_startprob, log_transmat, logB, lengths).reshape(batch_shape)


def backward(log_startprob, log_transmat, log_likelihoods, lengths=None) -> torch.Tensor:
    """Log backward messages log beta_t(k) = log P(x_{t+1:T_n} | z_t = k) (..., T, K)
    (0 for t >= T_n - 1). Not differentiable (use :func:`forward`)."""
    log_startprob, log_transmat = _check_params(log_startprob, log_transmat, log_likelihoods)
    with torch.no_grad():
        logB, lengths, batch_shape = _time_major(log_likelihoods, lengths)
        T = logB.shape[0]
        valid = _valid_mask(lengths, T)
        lB = logB.masked_fill(~valid.unsqueeze(1), 0.0)
        lb = _log_backward(log_transmat, lB, valid[1:])
        return _from_internal(lb, batch_shape)


@dataclass
class Posteriors:
    """State posteriors of a batch of sequences.

    gamma: (..., T, K) P(z_t = k | x), 0 past each sequence's end.
    xi_sum: (..., K, K) expected transition counts sum_t P(z_t = i, z_{t+1} = j | x)
        ((K, K) summed over the batch when ``per_sequence_xi=False``).
    log_norm: (...,) log P(x).
    """
    gamma: torch.Tensor
    xi_sum: torch.Tensor
    log_norm: torch.Tensor


def posteriors(log_startprob, log_transmat, log_likelihoods, lengths=None,
               per_sequence_xi: bool = True) -> Posteriors:
    """Forward-backward posteriors. ``per_sequence_xi=False`` returns xi_sum (K, K) summed over the
    batch (cheaper; what EM needs). Not differentiable."""
    log_startprob, log_transmat = _check_params(log_startprob, log_transmat, log_likelihoods)
    with torch.no_grad():
        logB, lengths, batch_shape = _time_major(log_likelihoods, lengths)
        lat = _forward_tm(log_startprob, log_transmat, logB, lengths)
        gamma, xi = _backward_tm(log_startprob, log_transmat, logB, lengths, lat,
                                 need_xi_per_seq=per_sequence_xi)
        T, K, N = logB.shape
        if per_sequence_xi:
            xi = xi.reshape(*batch_shape, K, K)
        return Posteriors(_from_internal(gamma, batch_shape), xi,
                          lat.log_norm.reshape(batch_shape))


def viterbi(log_startprob, log_transmat, log_likelihoods, lengths=None):
    """Most probable state paths.

    Returns ``(paths, log_prob)``: paths (..., T) long (``-1`` past each sequence's end) and the joint
    log-probability log P(x, z*) (...,) of each path. Ties break towards the lower state index.
    """
    log_startprob, log_transmat = _check_params(log_startprob, log_transmat, log_likelihoods)
    with torch.no_grad():
        logB, lengths, batch_shape = _time_major(log_likelihoods, lengths)
        paths, logp = _viterbi_tm(log_startprob, log_transmat, logB, lengths)
        T = logB.shape[0]
        return paths.T.reshape(*batch_shape, T), logp.reshape(batch_shape)


def _viterbi_tm(log_startprob, log_transmat, logB, lengths):
    """Viterbi on logB (T, K, N): paths (T, N) (-1 past the end), log P(x, path) (N,)."""
    T, K, N = logB.shape
    valid = _valid_mask(lengths, T)
    logB = logB.masked_fill(~valid.unsqueeze(1), 0.0)
    ptr = torch.empty(T, K, N, dtype=torch.long, device=logB.device)
    ident = torch.arange(K, device=logB.device)[:, None].expand(K, N)
    ptr[0] = ident
    delta = log_startprob.unsqueeze(-1) + logB[0]
    lA = log_transmat.unsqueeze(-1)
    for t in range(1, T):
        best, arg = (delta.unsqueeze(1) + lA).max(0)    # over the previous state i
        v = valid[t]
        delta = torch.where(v, best + logB[t], delta)
        ptr[t] = torch.where(v, arg, ident)
    logp, state = delta.max(0)
    paths = torch.empty(T, N, dtype=torch.long, device=logB.device)
    for t in range(T - 1, -1, -1):
        paths[t] = state
        state = ptr[t].gather(0, state.unsqueeze(0)).squeeze(0)
    return paths.masked_fill(~valid, -1), logp
