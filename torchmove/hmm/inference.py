"""HMM inference as pure functions over (log_startprob, log_transmat, log_likelihoods, lengths).

Shapes (K states, T time steps, ``...`` any batch shape):

- ``log_startprob`` (K,): log initial-state probabilities (``-inf`` for forbidden states).
- ``log_transmat`` (K, K): ``log_transmat[i, j] = log P(z_{t+1} = j | z_t = i)`` (``-inf`` = forbidden).
- ``log_likelihoods`` (..., T, K): per-step emission log-densities ``log p(x_t | z_t = k)``.
- ``lengths`` (...,) integer tensor (or ``None``: every sequence has length T): the true length of each
  padded sequence; steps ``t >= lengths`` are ignored (their log-likelihoods may be anything finite).

The recursions are independent of the emission model. The forward pass is the per-step *scaled*
recursion in probability space (one small matmul with the transition matrix per step, emissions shifted
by their per-step maximum and the previous scale before ``exp``, log of the scale accumulated; see
:func:`_scaled_forward`); any sequence whose scale
underflows (observations that no reachable state explains, e.g. far outside every state) is redone by an
exact log-space (logsumexp) recursion, so results are always finite and exact.

:func:`forward` is differentiable: its backward is the beta recursion (gradient w.r.t. the per-step
log-likelihoods = state posteriors, w.r.t. ``log_transmat`` = expected transition counts, w.r.t.
``log_startprob`` = initial posteriors). Entries at ``-inf`` never produce NaN gradients.

Internal layout entry points (used by :class:`~torchmove.hmm.GaussianHMM` and the generation objective;
log-likelihoods (T, K, N) = time, state, sequence, lengths (N,) long): :func:`forward_time_major`
(differentiable), :func:`log_normalizer_stepped` (no grad, emissions computed step by step),
:func:`posteriors_time_major`, :func:`viterbi_time_major`; :func:`transpose_to_internal` /
:func:`transpose_from_internal` convert (N, T, F) <-> (T, F, N); :func:`check_lengths`,
:func:`valid_mask`.
"""
from __future__ import annotations

import math

from dataclasses import dataclass
from typing import Optional

import torch

from ..errors import ShapeError
from ._fp import no_denormals

__all__ = ["forward", "backward", "posteriors", "viterbi", "Posteriors", "forward_time_major",
           "log_normalizer_stepped", "posteriors_time_major", "viterbi_time_major",
           "transpose_to_internal", "transpose_from_internal", "check_lengths", "valid_mask"]


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------

_BLOCK = 512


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
    lengths = check_lengths(lengths, batch_shape, T, flat.device)
    return transpose_to_internal(flat), lengths.reshape(N), batch_shape


def _from_internal(x: torch.Tensor, batch_shape) -> torch.Tensor:
    """(T, K, N) -> (..., T, K)."""
    T, K, N = x.shape
    return transpose_from_internal(x).reshape(*batch_shape, T, K)


def check_lengths(lengths, batch_shape, T, device) -> torch.Tensor:
    """Validated lengths (batch_shape) long on ``device`` (all T when ``lengths`` is None)."""
    if lengths is None:
        return torch.full(batch_shape, T, dtype=torch.long, device=device)
    try:
        lengths = torch.as_tensor(lengths, device=device)
    except (TypeError, ValueError, RuntimeError):
        raise ShapeError(f"lengths must be integers (a tensor, array or list); got "
                         f"{type(lengths).__name__}") from None
    if lengths.dtype == torch.bool or lengths.is_complex():
        raise ShapeError(f"lengths must be integers; got dtype {lengths.dtype}")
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


def valid_mask(lengths: torch.Tensor, T: int) -> torch.Tensor:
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
    path, even with subnormals flushed) and exp(floor) is then subtracted, so that the clamped entries
    are exactly 0: an emission more than 700 (float64) / 85 (float32) nats below the step's shift
    contributes nothing. Keeping exp(floor) as the emission instead adds spurious forward mass that later
    steps can amplify (on a sequence far from the model the log normaliser once came out 135 nats too
    high without the scales reaching the underflow threshold)."""
    return -85.0 if dtype in (torch.float32, torch.float16, torch.bfloat16) else -700.0


# ----------------------------------------------------------------------------------------------
# scaled (probability-space) kernels. Internal layout: (T, K, N) = time, state, sequence, so that
# every per-step operation works on a contiguous (K, N) block.
#
# The forward pass keeps the *unnormalised* a_t = (A^T a_{t-1} / c_{t-1}) * exp(logB_t - m_t) with
# c_t = sum_k a_t and m_t = max_k logB_t; the division by c_{t-1} is folded into the emission shift
# (exp(logB_t - m_t - log c_{t-1})), so a step is one shift, one exp, one small matmul, one product and
# one sum. log P = sum_t (m_t + log c_t). The backward pass uses b_t = beta_t / c_t (beta_t the usual
# scaled beta), which obeys b_t = A (E_{t+1} * b_{t+1}) with the stored shifted emissions E and needs
# no per-step rescaling; gamma_t = a_t * b_t and xi_t = a_t (E_{t+1} b_{t+1})^T * A.
# ----------------------------------------------------------------------------------------------

def _scaled_forward(startprob, transmat, logB, T, K, N, store: bool, valid=None):
    """Scaled forward recursion.

    ``logB`` is either the (T, K, N) log-likelihoods or a function ``step(t, out)`` that writes the
    (K, N) log-likelihoods of step t into ``out`` (the emission model fused into the recursion: nothing
    of size T x K x N is stored unless ``store``). ``valid`` (T, N) bool or None: steps outside a
    sequence are treated as log-likelihood 0. Returns (a (T, K, N) or None, E (T, K, N) or None,
    c (T, N), m (T, N)); without ``store`` only (K, N) work buffers are used.
    """
    dt, dev = transmat.dtype, transmat.device
    c = torch.empty(T, N, dtype=dt, device=dev)
    m = torch.empty(T, N, dtype=dt, device=dev)
    if store:
        alpha = torch.empty(T, K, N, dtype=dt, device=dev)
        E = torch.empty(T, K, N, dtype=dt, device=dev)
        als, Es = alpha.unbind(0), E.unbind(0)
    else:
        buf = torch.empty(3, K, N, dtype=dt, device=dev)
        als, Es = (buf[0], buf[1]) * ((T + 1) // 2), (buf[2],) * T
    s = torch.empty(N, dtype=dt, device=dev)
    At = transmat.T.contiguous()
    sp = startprob.unsqueeze(-1)
    floor = _exp_floor(dt)
    efloor = math.exp(floor)
    stepped = callable(logB)
    lbs = None if stepped else logB.unbind(0)
    pad = None if valid is None else (~valid).unbind(0)
    cs, ms = c.unbind(0), m.unbind(0)
    for t in range(T):
        e = Es[t]
        if stepped:
            logB(t, e)
            if pad is not None:
                e.masked_fill_(pad[t], 0.0)
            torch.amax(e, 0, out=ms[t])
        else:
            torch.amax(lbs[t], 0, out=ms[t])
        if t == 0:
            s.copy_(ms[0])
        else:
            torch.log(cs[t - 1], out=s).add_(ms[t])
        if stepped:
            e.sub_(s)
        else:
            torch.sub(lbs[t], s, out=e)
        # clamp before exp (an exp whose result underflows takes a slow path); the clamped entries
        # become exactly 0 (see _exp_floor)
        e.clamp_min_(floor).exp_().sub_(efloor)
        a = als[t]
        if t == 0:
            torch.mul(e, sp, out=a)
        else:
            torch.mm(At, als[t - 1], out=a)
            a.mul_(e)
        torch.sum(a, 0, out=cs[t])
    return (alpha if store else None), (E if store else None), c, m


def _scaled_backward(transmat, E, c, lengths, valid, alpha, scale=None, keep_W=True):
    """The beta recursion b_t = beta_t / c_t, turned into gamma_t = alpha_t * b_t (times ``scale``
    (N,) if given) step by step while b_t is still in cache.

    Returns gamma (T, K, N) (not yet masked past the ends) and W_t = E_{t+1} * b_{t+1} (T-1, K, N)
    (0 past each end, where b = 1 / c_{len-1}), or None without ``keep_W`` (only xi needs W)."""
    T, K, N = E.shape
    beta = torch.empty_like(E)
    W = torch.empty(max(T - 1, 0) if keep_W else min(T - 1, 1), K, N, dtype=E.dtype,
                    device=E.device)
    ragged = valid is not None
    c_end = c.gather(0, (lengths - 1).unsqueeze(0))[0] if ragged else c[T - 1]
    b_end = c_end.reciprocal()
    beta[T - 1] = b_end
    bs, als = beta.unbind(0), alpha.unbind(0)

    def to_gamma(t):
        bs[t].mul_(als[t])
        if scale is not None:
            bs[t].mul_(scale)
    if T > 1:
        ended = (~valid[1:]).unbind(0) if ragged else None
        Ws, Es = W.unbind(0), E.unbind(0)
        for t in range(T - 2, -1, -1):
            w = Ws[t] if keep_W else Ws[0]
            torch.mul(Es[t + 1], bs[t + 1], out=w)
            if ragged:
                w.masked_fill_(ended[t], 0.0)
            to_gamma(t + 1)
            torch.mm(transmat, w, out=bs[t])
            if ragged:
                torch.where(ended[t], b_end, bs[t], out=bs[t])
    to_gamma(0)
    return beta, (W if keep_W else None)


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


def _log_space_log_norm(log_startprob, log_transmat, logB, lengths):
    """Exact log P (n,) in float64 for log-likelihoods logB (T, K, n) already masked past the ends."""
    f64 = torch.float64
    la = _log_forward(log_startprob.to(f64), log_transmat.to(f64), logB.to(f64))
    last = la[lengths - 1, :, torch.arange(lengths.numel(), device=la.device)]      # (n, K)
    return _logsumexp(last, -1)


def _log_space_posteriors(log_startprob, log_transmat, logB, valid, need_xi):
    """Exact gamma (T, K, n) and xi (K, K, n) (or None) in float64 for masked logB (T, K, n).

    In exact arithmetic every step's normaliser is log Z; normalising per step keeps the rounding of a
    huge |log Z| out of the posteriors."""
    f64 = torch.float64
    lA = log_transmat.to(f64)
    lB = logB.to(f64)
    valid_next = valid[1:]
    la = _log_forward(log_startprob.to(f64), lA, lB)
    lb = _log_backward(lA, lB, valid_next)
    lg = la + lb
    gamma = (lg - _logsumexp(lg, 1).unsqueeze(1)).exp().masked_fill(~valid.unsqueeze(1), 0.0)
    xi = None
    if need_xi and logB.shape[0] > 1:
        lx = la[:-1].unsqueeze(2) + lA.unsqueeze(-1) + (lB[1:] + lb[1:]).unsqueeze(1)  # (T-1,i,j,n)
        lx = lx - _logsumexp(lx.flatten(1, 2), 1)[:, None, None, :]
        xi = lx.exp().masked_fill(~valid_next[:, None, None, :], 0.0).sum(0)          # (K, K, n)
    return gamma, xi


# ----------------------------------------------------------------------------------------------
# the lattice: forward quantities shared by the log normaliser and the posteriors
# ----------------------------------------------------------------------------------------------

@dataclass
class _Lattice:
    """Forward quantities (layout (T, K, N)) for the backward pass."""
    log_norm: torch.Tensor              # (N,)
    alpha: Optional[torch.Tensor]       # (T, K, N) unnormalised scaled alpha (None without store)
    E: Optional[torch.Tensor]           # (T, K, N) shifted emissions
    c: torch.Tensor                     # (T, N) scales (1 past each end)
    bad: torch.Tensor                   # (N,) bool: done exactly in log space
    valid: torch.Tensor                 # (T, N) bool
    ragged: bool


def _mask_padding(logB, valid, ragged):
    return logB.masked_fill(~valid.unsqueeze(1), 0.0) if ragged else logB


@no_denormals
def _forward_lattice(log_startprob, log_transmat, logB, T, K, lengths, loglik_of, store):
    """The scaled forward pass and the exact log-space redo of the sequences whose scales underflowed.

    ``logB``: (T, K, N) log-likelihoods, or ``step(t, out)`` (see :func:`_scaled_forward`);
    ``loglik_of(idx)``: the (T, K, len(idx)) log-likelihoods of a subset of sequences (for the redo).
    """
    N = lengths.shape[0]
    valid = valid_mask(lengths, T)
    ragged = bool((lengths < T).any())
    stepped = callable(logB)
    if not stepped:
        logB = _mask_padding(logB, valid, ragged)
    alpha, E, c, m = _scaled_forward(log_startprob.exp(), log_transmat.exp(), logB, T, K, N, store,
                                     valid if (ragged and stepped) else None)
    if ragged:
        c.masked_fill_(~valid, 1.0)
        m.masked_fill_(~valid, 0.0)
    cmin = c.amin(0)
    # NaN scales propagate into log_norm; a scale below the threshold marks underflow
    log_norm = (c.log() if store else c.log_()).add_(m).sum(0)
    bad = (cmin < _underflow_threshold(c.dtype)) | ~torch.isfinite(log_norm)
    if bool(bad.any()):
        idx = bad.nonzero().squeeze(-1)
        lB = loglik_of(idx) if stepped else logB[:, :, idx]
        lB = _mask_padding(lB, valid[:, idx], ragged)
        exact = _log_space_log_norm(log_startprob, log_transmat, lB, lengths[idx])
        log_norm = log_norm.index_copy(0, idx, exact.to(log_norm.dtype))
    return _Lattice(log_norm, alpha, E, c, bad, valid, ragged)


@no_denormals
def _posteriors_from_lattice(log_startprob, log_transmat, logB, lengths, lat: _Lattice,
                             xi: Optional[str] = "sum", weights=None, consume: bool = False,
                             gamma_weights=None):
    """gamma (T, K, N) (0 past each end) and xi: (K, K) = sum_n weights_n xi_n (``xi="sum"``,
    weights default 1), (N, K, K) per sequence (``"per_sequence"``) or None. ``gamma_weights`` (N,):
    gamma comes back multiplied by them per sequence. ``consume``: the lattice's alpha is released
    (a lattice can then not be used again)."""
    T, K, N = logB.shape
    valid = lat.valid
    transmat = log_transmat.exp()
    alpha = lat.alpha
    gamma, W = _scaled_backward(transmat, lat.E, lat.c, lengths, valid if lat.ragged else None,
                                alpha, gamma_weights, keep_W=xi is not None)
    # the scaled betas of a state with a tiny forward mass can overflow although the forward scales did
    # not underflow (seen with observations far from every state); such sequences are redone exactly.
    # alpha is finite where the forward scales are, so gamma = alpha * b is finite iff b is, and then
    # so is W = E * b (E <= 1)
    overflow = ~torch.isfinite(gamma.sum((0, 1)))
    bad = lat.bad | overflow
    any_bad = bool(bad.any())
    if any_bad:
        idx = bad.nonzero().squeeze(-1)
        if W is not None:
            alpha[:, :, idx] = 0.0
            W[:, :, idx] = 0.0
    out_xi = None
    if xi is not None:
        per_seq = xi == "per_sequence"
        if T > 1:
            if per_seq:
                out_xi = torch.einsum("tin,tjn->nij", alpha[:-1], W) * transmat
            else:
                Wt = W if weights is None else W.mul_(weights)
                out_xi = torch.bmm(alpha[:-1], Wt.transpose(1, 2)).sum(0) * transmat
        else:
            out_xi = torch.zeros((N, K, K) if per_seq else (K, K), dtype=logB.dtype,
                                 device=logB.device)
    if consume:
        lat.alpha = None
    if lat.ragged:
        gamma.masked_fill_(~valid.unsqueeze(1), 0.0)
    if any_bad:
        lB = _mask_padding(logB[:, :, idx], valid[:, idx], lat.ragged)
        g, x = _log_space_posteriors(log_startprob, log_transmat, lB, valid[:, idx],
                                     need_xi=out_xi is not None)
        g = g.to(gamma.dtype)
        if gamma_weights is not None:
            g = g * gamma_weights[idx]
        gamma[:, :, idx] = g
        if x is not None:
            x = x.to(out_xi.dtype)
            if xi == "per_sequence":
                out_xi[idx] = x.permute(2, 0, 1)
            else:
                if weights is not None:
                    x = x * weights[idx]
                out_xi = out_xi + x.sum(-1)
    return gamma, out_xi


# ----------------------------------------------------------------------------------------------
# documented internal entry points (internal layout (T, K, N), lengths (N,) long)
# ----------------------------------------------------------------------------------------------

class _LogNormalizer(torch.autograd.Function):
    """log P(x_{1:T}) from time-major log-likelihoods, with the beta recursion as its backward."""

    @staticmethod
    def forward(ctx, log_startprob, log_transmat, logB, lengths):
        store = any(ctx.needs_input_grad)
        T, K, N = logB.shape
        lat = _forward_lattice(log_startprob, log_transmat, logB, T, K, lengths, None, store)
        ctx.save_for_backward(log_startprob, log_transmat, logB, lengths)
        ctx.lat = lat
        return lat.log_norm

    @staticmethod
    def backward(ctx, grad):
        log_startprob, log_transmat, logB, lengths = ctx.saved_tensors
        need_pi, need_A, need_B, _ = ctx.needs_input_grad
        gamma, xi = _posteriors_from_lattice(log_startprob, log_transmat, logB, lengths, ctx.lat,
                                             xi="sum" if need_A else None,
                                             weights=grad if need_A else None,
                                             gamma_weights=grad)
        g_pi = gamma[0].sum(-1) if need_pi else None
        g_B = gamma if need_B else None
        return g_pi, xi, g_B, None


def forward_time_major(log_startprob, log_transmat, logB_tm, lengths):
    """Differentiable log normaliser (N,) of emission log-likelihoods ``logB_tm`` in the internal layout
    (T, K, N) (time, states, sequences), ``lengths`` (N,) long. Its backward is the beta recursion
    (gradient w.r.t. logB_tm = state posteriors, w.r.t. log_transmat = expected transition counts)."""
    return _LogNormalizer.apply(log_startprob, log_transmat, logB_tm, lengths)


def log_normalizer_stepped(log_startprob, log_transmat, step, T, K, lengths, full_loglik):
    """log P(x) (N,) without gradients, with the emission model fused into the recursion.

    ``step(t, out)`` writes the (K, N) log-likelihoods of step t; ``full_loglik(idx)`` returns the
    (T, K, len(idx)) log-likelihoods of a subset of sequences (used only for the exact log-space redo
    of sequences whose scale underflowed)."""
    with torch.no_grad():
        return _forward_lattice(log_startprob, log_transmat, step, T, K, lengths, full_loglik,
                                store=False).log_norm


def posteriors_time_major(log_startprob, log_transmat, logB_tm, lengths, xi: Optional[str] = "sum",
                          weights=None):
    """Forward-backward on the internal layout, no gradients.

    Returns ``(gamma (T, K, N), xi, log_norm (N,))``: gamma 0 past each end; xi (K, K) summed over
    the sequences (``xi="sum"``, each weighted by ``weights`` (N,) if given), (N, K, K) per sequence
    (``"per_sequence"``) or None."""
    if xi not in ("sum", "per_sequence", None):
        raise ValueError(f"xi must be 'sum', 'per_sequence' or None; got {xi!r}")
    with torch.no_grad():
        T, K, N = logB_tm.shape
        lat = _forward_lattice(log_startprob, log_transmat, logB_tm, T, K, lengths, None, True)
        log_norm = lat.log_norm
        gamma, x = _posteriors_from_lattice(log_startprob, log_transmat, logB_tm, lengths, lat, xi,
                                            weights, consume=True)
        return gamma, x, log_norm


def viterbi_time_major(log_startprob, log_transmat, logB_tm, lengths):
    """Viterbi on the internal layout: paths (T, N) long (-1 past each end) and log P(x, path) (N,).
    Ties break towards the lower state index."""
    with torch.no_grad():
        T, K, N = logB_tm.shape
        valid = valid_mask(lengths, T)
        logB = logB_tm.masked_fill(~valid.unsqueeze(1), 0.0)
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


# ----------------------------------------------------------------------------------------------
# public functions (user layout (..., T, K))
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
        valid = valid_mask(lengths, T)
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
        gamma, xi, log_norm = posteriors_time_major(
            log_startprob, log_transmat, logB, lengths,
            xi="per_sequence" if per_sequence_xi else "sum")
        T, K, N = logB.shape
        if per_sequence_xi:
            xi = xi.reshape(*batch_shape, K, K)
        return Posteriors(_from_internal(gamma, batch_shape), xi, log_norm.reshape(batch_shape))


def viterbi(log_startprob, log_transmat, log_likelihoods, lengths=None):
    """Most probable state paths.

    Returns ``(paths, log_prob)``: paths (..., T) long (``-1`` past each sequence's end) and the joint
    log-probability log P(x, z*) (...,) of each path. Ties break towards the lower state index.
    """
    log_startprob, log_transmat = _check_params(log_startprob, log_transmat, log_likelihoods)
    with torch.no_grad():
        logB, lengths, batch_shape = _time_major(log_likelihoods, lengths)
        paths, logp = viterbi_time_major(log_startprob, log_transmat, logB, lengths)
        T = logB.shape[0]
        return paths.T.reshape(*batch_shape, T), logp.reshape(batch_shape)
