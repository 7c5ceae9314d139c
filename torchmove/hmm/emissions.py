"""Gaussian emission models: log-densities by one matrix product and EM (M-step) statistics.

C Gaussian components in D dimensions (C = n_states * n_mix). Each component is described by its mean
(C, D) and its *precision Cholesky factor* U_c (upper triangular, Sigma_c^-1 = U_c U_c^T), so that the
Mahalanobis term is ||(x - mu_c) U_c||^2. All components for all frames are evaluated by one product
``x @ [U_1 ... U_C]`` (M, D) x (D, C*D) minus the constant ``mu_c U_c``; "diag" covariances use the
diagonal factor ``U_c = diag(sigma_c^-1)`` through the same path.

The evaluation is a custom autograd function that works in cache-sized chunks of frames and recomputes
``(x - mu) U`` in its backward instead of storing it: the gradient w.r.t. ``x`` is
``-sum_c g_c U_c U_c^T (x - mu_c)`` and the gradients w.r.t. the factor, the offsets and the log
normalising constants flow on to the means and covariances through ordinary autograd.
"""
from __future__ import annotations

import math

import torch

from ..errors import ParameterError
from ._fp import no_denormals

__all__ = [
    "precision_cholesky",
    "gaussian_log_density",
    "gaussian_log_density_rows",
    "gaussian_log_density_stepper_natural",
    "gaussian_statistics",
    "gaussian_mstep",
    "floor_covariance",
]

_CHUNK_ELEMS = 1 << 17  # elements of the (rows, C*D) working block per chunk


def precision_cholesky(covars: torch.Tensor, covariance_type: str):
    """Precision Cholesky factors and log-normalising constants.

    covars: (C, D, D) ("full") or (C, D) ("diag") covariance matrices / variances.
    Returns ``(U, log_const)``: U (C, D, D) upper triangular with Sigma^-1 = U U^T, and
    log_const (C,) = -D/2 log(2 pi) - 1/2 log det Sigma. Differentiable. Raises ParameterError if a
    covariance is not positive definite.
    """
    if covariance_type == "full":
        C, D, _ = covars.shape
        L, info = torch.linalg.cholesky_ex(covars)
        if bool((info != 0).any()):
            bad = int((info != 0).nonzero()[0, 0])
            raise ParameterError(
                f"covariance of component {bad} is not positive definite; expected symmetric positive "
                f"definite matrices")
        eye = torch.eye(D, dtype=covars.dtype, device=covars.device).expand(C, D, D)
        Linv = torch.linalg.solve_triangular(L, eye, upper=False)
        U = Linv.transpose(-1, -2)
        half_logdet = -torch.diagonal(L, dim1=-2, dim2=-1).log().sum(-1)
    elif covariance_type == "diag":
        C, D = covars.shape
        if bool((covars <= 0).any()):
            raise ParameterError("diagonal variances must be positive; got a value <= 0")
        inv_std = covars.rsqrt()
        U = torch.diag_embed(inv_std)
        half_logdet = -0.5 * covars.log().sum(-1)
    else:
        raise ParameterError(f"covariance_type {covariance_type!r}; expected 'full' or 'diag'")
    return U, half_logdet - 0.5 * D * math.log(2 * math.pi)


def _blocks(B, n, CD):
    """Work blocks over (B, n): yields (s0, s1, c0, c1) so that each (s1-s0, CD, c1-c0) working
    block has about _CHUNK_ELEMS elements (columns split when one step is already large)."""
    cols = max(256, _CHUNK_ELEMS // max(CD, 1))
    if n >= cols:
        for s in range(B):
            for c0 in range(0, n, cols):
                yield s, s + 1, c0, min(n, c0 + cols)
    else:
        step = max(1, _CHUNK_ELEMS // max(CD * n, 1))
        for s in range(0, B, step):
            yield s, min(B, s + step), 0, n


class _GaussLogDensity(torch.autograd.Function):
    """out[c] = const_c - sum_e (Wt x - b)[e * C + c]^2 for x laid out (B, D, n): output (B, C, n).

    Rows of Wt / b are ordered (feature e, component c), so the sum over e adds D contiguous
    (C, n) slabs. Computed in cache-sized blocks; the backward recomputes the blocks.
    """

    @staticmethod
    @no_denormals
    def forward(ctx, x, Wt, b, const):
        B, D, n = x.shape
        CD = Wt.shape[0]
        C = CD // D
        out = torch.empty(B, C, n, dtype=x.dtype, device=x.device)
        bcol = b.unsqueeze(-1)
        cc = const.unsqueeze(-1)
        ybuf = None
        for s0, s1, c0, c1 in _blocks(B, n, CD):
            if s1 - s0 == 1:
                if ybuf is None:
                    ybuf = torch.empty(CD, c1 - c0, dtype=x.dtype, device=x.device)
                y = ybuf[:, : c1 - c0]
                torch.mm(Wt, x[s0, :, c0:c1], out=y)                 # (CD, m)
                y.sub_(bcol).square_()
                o = out[s0, :, c0:c1]
                torch.sum(y.view(D, C, -1), 0, out=o)
                torch.sub(cc, o, out=o)
            else:
                y = torch.matmul(Wt, x[s0:s1]).sub_(bcol)           # (b, CD, n)
                y.square_()
                o = out[s0:s1]
                torch.sum(y.view(-1, D, C, n), 1, out=o)
                torch.sub(cc, o, out=o)
        ctx.save_for_backward(x, Wt, b)
        return out

    @staticmethod
    @no_denormals
    def backward(ctx, g):
        x, Wt, b = ctx.saved_tensors
        B, D, n = x.shape
        CD = Wt.shape[0]
        C = CD // D
        need_x, need_W, need_b, need_c = ctx.needs_input_grad
        gx = torch.empty_like(x) if need_x else None
        gW = torch.zeros_like(Wt) if need_W else None
        gb = torch.zeros_like(b) if need_b else None
        g = g.contiguous()
        bcol = b.unsqueeze(-1)
        W2 = (2.0 * Wt).T.contiguous()
        ybuf = None
        # with gy = g * y: d out / d x = -2 W^T gy, d / d Wt = -2 gy x^T, d / d b = 2 sum gy
        for s0, s1, c0, c1 in _blocks(B, n, CD):
            if s1 - s0 == 1:
                xc = x[s0, :, c0:c1]
                if ybuf is None:
                    ybuf = torch.empty(CD, c1 - c0, dtype=x.dtype, device=x.device)
                y = ybuf[:, : c1 - c0]
                torch.mm(Wt, xc, out=y)
                y.sub_(bcol)                                         # (CD, m)
                gy = y.view(D, C, -1).mul_(g[s0, :, c0:c1]).view(CD, -1)
                if need_x:
                    torch.mm(W2, gy, out=gx[s0, :, c0:c1])
                if need_W:
                    gW.addmm_(gy, xc.T, alpha=-2.0)
                if need_b:
                    gb.add_(gy.sum(1), alpha=2.0)
            else:
                xc = x[s0:s1]
                y = torch.matmul(Wt, xc).sub_(bcol)                  # (b, CD, n)
                gy = y.view(-1, D, C, n).mul_(g[s0:s1].unsqueeze(1)).view(-1, CD, n)
                if need_x:
                    torch.matmul(W2, gy, out=gx[s0:s1])
                if need_W:
                    gW.sub_(torch.matmul(gy, xc.transpose(1, 2)).sum(0), alpha=2.0)
                if need_b:
                    gb.add_(gy.sum((0, 2)), alpha=2.0)
        if need_x:
            gx.neg_()
        gc = g.sum((0, 2)) if need_c else None
        return gx, gW, gb, gc


def gaussian_log_density(x: torch.Tensor, means: torch.Tensor, U: torch.Tensor,
                         log_const: torch.Tensor) -> torch.Tensor:
    """Log-densities of every frame under every component, "feature-major" layout.

    x: (B, D, n) frames (e.g. B time steps of n sequences); means: (C, D); U: (C, D, D) precision
    Cholesky factors; log_const: (C,). Returns (B, C, n). Differentiable w.r.t. all inputs.
    """
    C, D = means.shape
    h = math.sqrt(0.5)
    # row e*C + c of Wt = column e of U_c (scaled by sqrt(1/2): out = const - sum_e y_e^2)
    Wt = (h * U).permute(2, 0, 1).reshape(D * C, D)
    b = (h * torch.einsum("cd,cde->ec", means, U)).reshape(D * C)
    return _GaussLogDensity.apply(x.contiguous(), Wt.contiguous(), b.contiguous(), log_const)


_TIME_BLOCK = 10             # steps transposed at once by the natural-layout stepper
_STEP_CHUNK_BYTES = 1 << 19  # bytes of its (C*D + 1, columns) working block
_COPY_ROWS = 512             # sequences per transposing copy


def gaussian_log_density_stepper_natural(x: torch.Tensor, means: torch.Tensor, U: torch.Tensor,
                                         log_const: torch.Tensor):
    """No-grad, per-step evaluation straight from the user layout x (N, T, D) (contiguous): returns
    ``step(t, out)`` that writes the (C, N) log-densities of the frames x[:, t] into ``out``; same
    numbers as :func:`gaussian_log_density` to rounding.

    Steps are transposed a block at a time into a reused (block, D + 1, N) buffer whose last row is 1,
    so that one product with [U^T | -U^T mu] gives (x - mu) U for all components, and a second product
    with a fixed 0/1 matrix (the constants in its last column) sums the squares: three operations per
    column chunk and no (N, T, D)-sized copy of the data."""
    N, T, D = x.shape
    C = means.shape[0]
    CD = C * D
    dt, dev = x.dtype, x.device
    h = math.sqrt(0.5)
    Wa = torch.zeros(CD + 1, D + 1, dtype=dt, device=dev)
    Wa[:CD, :D] = (h * U).permute(2, 0, 1).reshape(CD, D)
    Wa[:CD, D] = -(h * torch.einsum("cd,cde->ec", means, U)).reshape(CD)
    Wa[CD, D] = 1.0                                  # a row of ones survives the squaring
    S = torch.zeros(C, CD + 1, dtype=dt, device=dev)
    S[:, :CD] = -torch.eye(C, dtype=dt, device=dev).repeat(1, D)     # row e*C + c -> state c
    S[:, CD] = log_const
    tb = max(1, min(T, _TIME_BLOCK))
    buf = torch.empty(tb, D + 1, N, dtype=dt, device=dev)
    buf[:, D] = 1.0
    xf = x.reshape(N, T * D)
    cols = max(16, _STEP_CHUNK_BYTES // (x.element_size() * (CD + 1)))
    ybuf = torch.empty(CD + 1, min(N, cols), dtype=dt, device=dev)
    state = {"t0": -tb}
    rb = _COPY_ROWS

    def step(t, out):
        t0 = state["t0"]
        if not (t0 <= t < t0 + tb):
            t0 = state["t0"] = t
            n = min(tb, T - t)
            dst = buf[:n, :D]
            for s in range(0, N, rb):
                dst[:, :, s:s + rb].copy_(xf[s:s + rb, t * D:(t + n) * D].T.view(n, D, -1))
        xa = buf[t - t0]
        for c0 in range(0, N, cols):
            c1 = min(N, c0 + cols)
            y = ybuf[:, : c1 - c0]
            torch.mm(Wa, xa[:, c0:c1], out=y)
            y.square_()
            torch.mm(S, y, out=out[:, c0:c1])
        return out
    return step


def gaussian_log_density_rows(x: torch.Tensor, means, U, log_const) -> torch.Tensor:
    """Row layout convenience: x (M, D) -> (M, C)."""
    return gaussian_log_density(x.T.unsqueeze(0), means, U, log_const)[0].T


# ----------------------------------------------------------------------------------------------
# M-step
# ----------------------------------------------------------------------------------------------

def gaussian_statistics(x: torch.Tensor, resp: torch.Tensor, covariance_type: str) -> dict:
    """Sufficient statistics in the feature-major layout: x (B, D, n), resp (B, C, n) (zero for
    padding). Returns post (C,), obs (C, D) = sum resp x, and obs*obs.T (C, D, D) ("full") or
    obs**2 (C, D) ("diag")."""
    B, D, n = x.shape
    C = resp.shape[1]
    xr = x.transpose(1, 2).reshape(B * n, D)            # frames as rows
    rr = resp.transpose(1, 2).reshape(B * n, C)
    stats = {"post": rr.sum(0), "obs": rr.T @ xr}
    if covariance_type == "full":
        rx = (rr.unsqueeze(-1) * xr.unsqueeze(1)).reshape(B * n, C * D)
        stats["obs*obs.T"] = (rx.T @ xr).reshape(C, D, D)
    else:
        stats["obs**2"] = rr.T @ (xr * xr)
    return stats


def floor_covariance(covars: torch.Tensor, min_covar, covariance_type: str) -> torch.Tensor:
    """Raise every eigenvalue (full) / variance (diag) below ``min_covar`` to ``min_covar``.
    Components already above the floor are returned bit-for-bit unchanged.

    ``min_covar`` is a number (an absolute floor, the same in every direction) or a (D,) tensor f of
    per-feature floors: then the floor is applied in the whitened space, Sigma_w = F^-1/2 Sigma F^-1/2
    with F = diag(f), whose eigenvalues are raised to 1 before mapping back (Sigma = F^1/2 Sigma_w F^1/2).
    For "diag" that is ``max(sigma_d^2, f_d)``; for a constant f it is the scalar floor (to rounding)."""
    if torch.is_tensor(min_covar) and min_covar.dim() == 1:
        return _floor_covariance_scaled(covars, min_covar, covariance_type)
    if torch.is_tensor(min_covar):
        min_covar = float(min_covar)
    if covariance_type == "diag":
        return covars.clamp_min(min_covar)
    covars = 0.5 * (covars + covars.transpose(-1, -2))
    evals, evecs = torch.linalg.eigh(covars)
    low = evals.amin(-1) < min_covar
    if bool(low.any()):
        fixed = (evecs * evals.clamp_min(min_covar).unsqueeze(-2)) @ evecs.transpose(-1, -2)
        fixed = 0.5 * (fixed + fixed.transpose(-1, -2))
        covars = torch.where(low[:, None, None], fixed, covars)
    return covars


def _floor_covariance_scaled(covars: torch.Tensor, floor: torch.Tensor, covariance_type: str) -> torch.Tensor:
    """:func:`floor_covariance` with per-feature floors ``floor`` (D,): the eigenvalue floor in the space
    whitened by diag(floor)."""
    f = floor.to(dtype=covars.dtype, device=covars.device)
    if covariance_type == "diag":
        return torch.maximum(covars, f)
    covars = 0.5 * (covars + covars.transpose(-1, -2))
    r = f.sqrt()
    outer = r[:, None] * r[None, :]                       # F^1/2 . F^1/2 elementwise
    white = covars / outer                                # F^-1/2 Sigma F^-1/2
    white = 0.5 * (white + white.transpose(-1, -2))
    evals, evecs = torch.linalg.eigh(white)
    low = evals.amin(-1) < 1.0
    if bool(low.any()):
        fixed = (evecs * evals.clamp_min(1.0).unsqueeze(-2)) @ evecs.transpose(-1, -2)
        fixed = fixed * outer
        fixed = 0.5 * (fixed + fixed.transpose(-1, -2))
        covars = torch.where(low[:, None, None], fixed, covars)
    return covars


def gaussian_mstep(stats: dict, covariance_type: str, min_covar):
    """Maximum-likelihood means and covariances from :func:`gaussian_statistics` (hmmlearn's
    formulas with means_weight = 0, covars_prior = 0, covars_weight = 1), then the ``min_covar``
    floor (a number or per-feature floors (D,): :func:`floor_covariance`). Components with zero mass give non-finite values: the caller re-seeds them."""
    post = stats["post"]
    means = stats["obs"] / post[:, None]
    if covariance_type == "full":
        om = stats["obs"].unsqueeze(-1) * means.unsqueeze(-2)      # outer(obs, mean)
        c_n = (stats["obs*obs.T"] - om - om.transpose(-1, -2)
               + means.unsqueeze(-1) * means.unsqueeze(-2) * post[:, None, None])
        covars = c_n / post[:, None, None]
    else:
        c_n = stats["obs**2"] - 2 * means * stats["obs"] + means ** 2 * post[:, None]
        covars = c_n / post.clamp_min(1e-5)[:, None]
    ok = torch.isfinite(means).all(-1) & torch.isfinite(covars).flatten(1).all(-1)
    if bool(ok.all()):
        covars = floor_covariance(covars, min_covar, covariance_type)
    else:
        safe = torch.where(ok.view(-1, *[1] * (covars.dim() - 1)), covars,
                           torch.ones_like(covars) if covariance_type == "diag"
                           else torch.eye(covars.shape[-1], dtype=covars.dtype,
                                          device=covars.device).expand_as(covars))
        covars = floor_covariance(safe, min_covar, covariance_type)
    return means, covars, ok
