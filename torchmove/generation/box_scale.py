"""The smallest widening of a weight box that meets equality rows and a slab: an exact, batched LP.

Per problem (one request and joint; ``...`` batch dimensions), with k rows E (k, p), e (k), the slab
vector g (p) and bounds s_lo <= s_hi, and the box lo <= 0 <= hi (p):

    s* = min s   s.t.   E u = e,   s_lo <= g·u <= s_hi,   s lo <= u <= s hi.

Its dual is ``max ψ(y)  s.t.  ρ(y) <= 1`` over y = (λ, μ) ∈ R^(k+1), with ``ψ(y) = λ·e − φ(μ)``
(``φ(μ) = μ s_hi`` for μ > 0, ``μ s_lo`` for μ < 0) and the gauge ``ρ(y) = Σ_i hi_i max(z_i, 0) −
lo_i max(−z_i, 0)``, ``z = Eᵀλ − μ g``. Both are positively homogeneous, so ``s* = max(0, sup_y ψ(y) /
ρ(y))``, and ``s* = inf`` (no box meets the rows) where some y has ρ(y) = 0 < ψ(y). Both functions are
linear on every cell of the hyperplane arrangement {z_i = 0} ∪ {μ = 0}; after the rows are reduced to
an independent set (rank r, by an SVD; inconsistent rows: inf) these normals span R^(r+1), every cell is
a pointed cone and the ratio, linear-fractional on it, peaks on an extreme ray: a ray where r of the
normals vanish. So the candidates are the null vectors ±y of every r of the p + 1 normals (generalised
cross products, C(p + 1, r) of them: 10 for p = 4 and a goal plus a via-point row), each a dual feasible
point after scaling (a lower bound on s* by weak duality); the largest is s*. Exact up to rounding;
batched over problems (a loop only over the distinct ranks and chunks of candidates).
"""
from __future__ import annotations

import math
from itertools import combinations

import torch

__all__ = ["min_box_scale"]

_CHUNK = 4096   # candidate rays per problem evaluated at once (memory bound)


def min_box_scale(E: torch.Tensor, e: torch.Tensor, g: torch.Tensor, s_lo: torch.Tensor, s_hi: torch.Tensor,
                  lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """s* (...,) of the module docstring for E (..., k, p), e (..., k), g (..., p), s_lo / s_hi (...,)
    (±inf allowed; s_lo > s_hi: an empty slab, inf), lo <= 0 <= hi (..., p); ``inf`` where no scaled box meets the rows and the slab, 0 where
    u = 0 does."""
    batch = torch.broadcast_shapes(E.shape[:-2], e.shape[:-1], g.shape[:-1], s_lo.shape, s_hi.shape,
                                   lo.shape[:-1], hi.shape[:-1])
    k, p = E.shape[-2:]
    E = E.expand(*batch, k, p).reshape(-1, k, p)
    e = e.expand(*batch, k).reshape(-1, k)
    g = g.expand(*batch, p).reshape(-1, p)
    s_lo, s_hi = s_lo.expand(batch).reshape(-1), s_hi.expand(batch).reshape(-1)
    lo, hi = lo.expand(*batch, p).reshape(-1, p), hi.expand(*batch, p).reshape(-1, p)
    n = E.shape[0]
    dtype = E.dtype
    out = torch.zeros(n, dtype=dtype, device=E.device)
    if n == 0:
        return out.reshape(batch)
    # independent rows: E = U S Vᵀ -> rows S_r V_rᵀ, right-hand sides U_rᵀ e (rank r per problem)
    U, S, Vh = torch.linalg.svd(E, full_matrices=False)                  # (n, k, m), (n, m), (n, m, p)
    eps = torch.finfo(dtype).eps
    rank_tol = max(k, p) * 16 * eps * S[:, :1]
    keep = S > rank_tol                                                   # leading singular values first
    rank = keep.sum(-1)
    Ut_e = (U * e[:, :, None]).sum(-2)                                    # (n, m)
    resid = e - (U * (Ut_e * keep)[:, None, :]).sum(-1)                   # e outside the rows' range
    consistent = resid.abs().amax(-1) <= 1e-10 * (e.abs().amax(-1) + 1.0)
    rows = S[:, :, None] * Vh                                             # (n, m, p)
    for r in rank.unique().tolist():
        sel = (rank == r).nonzero().flatten()
        out[sel] = _scale_rank(rows[sel, :r], Ut_e[sel, :r], g[sel], s_lo[sel], s_hi[sel], lo[sel], hi[sel])
    out = torch.where(consistent & (s_lo <= s_hi), out, torch.full_like(out, math.inf))
    return out.reshape(batch)


def _scale_rank(E, e, g, s_lo, s_hi, lo, hi):
    """:func:`min_box_scale` of n problems with r independent rows E (n, r, p), e (n, r)."""
    n, r, p = E.shape
    dtype = E.dtype
    eps = torch.finfo(dtype).eps
    # the p + 1 normals in R^(r+1): a_i = (E_:i, −g_i) (z_i = a_i·y), and the μ axis
    a = torch.cat([E, -g[:, None, :]], 1).transpose(1, 2)                 # (n, p, r + 1)
    mu_axis = torch.zeros(n, 1, r + 1, dtype=dtype, device=E.device)
    mu_axis[..., r] = 1
    pool = torch.cat([a, mu_axis], 1)                                     # (n, p + 1, r + 1)
    w = torch.maximum(hi, -lo)                                            # (n, p)
    rho_scale = (a.abs().sum(-1) * w).sum(-1)                             # ρ of a unit-max-norm y is <= this
    psi_scale = e.abs().sum(-1) + torch.where(torch.isfinite(s_lo), s_lo.abs(), torch.zeros_like(s_lo)) \
        + torch.where(torch.isfinite(s_hi), s_hi.abs(), torch.zeros_like(s_hi))
    best = torch.zeros(n, dtype=dtype, device=E.device)
    combos = list(combinations(range(p + 1), r))
    for c0 in range(0, len(combos), _CHUNK):
        chunk = combos[c0:c0 + _CHUNK]
        idx = torch.tensor(chunk, dtype=torch.long, device=E.device).reshape(len(chunk), r)
        y = _null_vectors(pool[:, idx])                                   # (n, C, r + 1)
        ymax = y.abs().amax(-1, keepdim=True)
        y = y / torch.where(ymax > 0, ymax, torch.ones_like(ymax))        # zero rows stay 0 (skipped)
        nz = ymax[..., 0] > 0
        z = (y[:, :, None, :] * a[:, None]).sum(-1)                       # (n, C, p)
        lam_e = (y[..., :r] * e[:, None, :]).sum(-1)                      # (n, C)
        mu = y[..., r]
        for sgn in (1.0, -1.0):
            zz, le, m = sgn * z, sgn * lam_e, sgn * mu
            rho = (hi[:, None] * zz.clamp(min=0) - lo[:, None] * (-zz).clamp(min=0)).sum(-1)
            phi = torch.where(m > 0, m * s_hi[:, None], torch.where(m < 0, m * s_lo[:, None], torch.zeros_like(m)))
            psi = le - phi
            flat = rho <= 1e-12 * rho_scale[:, None]
            ratio = torch.where(flat, torch.where(psi > 1e-10 * psi_scale[:, None] + 64 * eps,
                                                  torch.full_like(psi, math.inf), torch.full_like(psi, -math.inf)),
                                psi / torch.where(flat, torch.ones_like(rho), rho))
            ratio = torch.where(nz, ratio, torch.full_like(ratio, -math.inf))
            best = torch.maximum(best, torch.nan_to_num(ratio, nan=-math.inf, posinf=math.inf).amax(-1))
    return best


def _null_vectors(N: torch.Tensor) -> torch.Tensor:
    """(..., r + 1): a null vector of each r x (r + 1) matrix N (..., r, r + 1) by the generalised cross
    product (signed r x r minors); 0 where N has rank < r."""
    r = N.shape[-2]
    if r == 0:
        return torch.ones(*N.shape[:-2], 1, dtype=N.dtype, device=N.device)
    if r == 1:
        return torch.stack([N[..., 0, 1], -N[..., 0, 0]], -1)
    if r == 2:
        return torch.linalg.cross(N[..., 0, :], N[..., 1, :])
    cols = [torch.linalg.det(torch.cat([N[..., :j], N[..., j + 1:]], -1)) * (-1) ** j for j in range(r + 1)]
    return torch.stack(cols, -1)
