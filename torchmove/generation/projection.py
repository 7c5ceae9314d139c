"""Exact Euclidean projections used by generation: box ∩ equality rows (∩ slab), batched.

Every function here is pure and vectorised over arbitrary leading batch dimensions (in generation:
one problem per (request, joint)). The last dimension is the vector being projected (the p component
weights of one joint).

Box ∩ hyperplane
    ``min ½‖x − y‖²  s.t.  a·x = r,  lo ≤ x ≤ hi``.  The KKT conditions give
    ``x(λ) = clip(y − λ a, lo, hi)`` for the scalar multiplier λ, and ``S(λ) = a·x(λ)`` is continuous,
    piecewise linear and non-increasing in λ, with at most 2p breakpoints ``(y_i − hi_i)/a_i`` and
    ``(y_i − lo_i)/a_i``.  Instead of bisecting λ to a tolerance we locate the root among the sorted
    breakpoints (a bisection on the breakpoint list, done at once with a comparison count) and then
    solve the linear piece exactly; a final correction on the free coordinates removes the last
    rounding error.  The set is empty iff ``r`` lies outside ``[min_box a·x, max_box a·x]``; then the
    box point that comes closest to the hyperplane is returned and ``empty`` is True.

Box ∩ hyperplane ∩ slab
    ``… and s_lo ≤ g·x ≤ s_hi``.  If the box ∩ hyperplane projection violates the slab, the slab is
    active at the violated side (strict convexity) and becomes a second equality row: the two-row case
    of the semismooth Newton iteration below. The result is checked at the end (``residual``).

Box ∩ k equality rows ∩ slab (:func:`project_box_rows_slab`; the goal and via-points of one joint)
    ``min ½‖x − y‖²  s.t.  E x = e (k rows),  s_lo ≤ g·x ≤ s_hi,  lo ≤ x ≤ hi``. With the slab left
    out, ``x(λ) = clip(y − Eᵀλ, lo, hi)`` and λ ∈ R^k maximises the concave, piecewise-quadratic dual
    ``θ(λ) = ½‖x(λ) − y‖² + λᵀ(E x(λ) − e)`` whose gradient is ``E x(λ) − e``: a semismooth Newton
    iteration (generalised Hessian ``−E_F E_Fᵀ`` on the free coordinates F, Armijo steps on θ) finds it
    in a few iterations, then the equalities are polished on the free coordinates. If that point
    violates the slab, the slab is active at the violated side (strict convexity) and is added as a
    (k + 1)-th equality row. An empty set shows as a dual that does not converge (θ is unbounded):
    ``empty`` is True and ``x`` is the last primal iterate (in the box). One row and the slab is the
    closed form above (:func:`project_box_hyperplane_slab`), which generation uses when there are no
    via-points.
"""
from __future__ import annotations

from typing import NamedTuple

import torch

from torchmove.errors import NonFiniteError, ParameterError, ShapeError

__all__ = [
    "BoxHyperplaneProjection",
    "BoxHyperplaneSlabProjection",
    "project_box_hyperplane",
    "project_box_hyperplane_slab",
    "hyperplane_range",
    "BoxRowsSlabProjection",
    "project_box_rows_slab",
]


class BoxHyperplaneProjection(NamedTuple):
    x: torch.Tensor        # (..., p) the projection (or best effort when empty)
    lam: torch.Tensor      # (...,) multiplier of the hyperplane
    empty: torch.Tensor    # (...,) bool: box ∩ hyperplane is empty (to tolerance)


class BoxHyperplaneSlabProjection(NamedTuple):
    x: torch.Tensor         # (..., p)
    lam: torch.Tensor       # (...,) hyperplane multiplier
    mu: torch.Tensor        # (...,) slab multiplier (0 where the slab is inactive)
    empty: torch.Tensor     # (...,) bool: box ∩ hyperplane ∩ slab is empty (to tolerance)
    residual: torch.Tensor  # (...,) max constraint violation of x (hyperplane, slab, box), same units


def _tolerance(dtype: torch.dtype) -> float:
    return 64.0 * torch.finfo(dtype).eps


def hyperplane_range(a: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor):
    """``(min, max)`` of ``a·x`` over the box ``lo ≤ x ≤ hi``; shapes (..., p) -> (...,)."""
    lo_val = torch.minimum(a * lo, a * hi)
    hi_val = torch.maximum(a * lo, a * hi)
    return lo_val.sum(-1), hi_val.sum(-1)


def _check(y, a, lo, hi, name="y"):
    for t, n in ((y, name), (a, "a"), (lo, "lo"), (hi, "hi")):
        if not torch.is_tensor(t):
            raise ShapeError(f"{n} must be a torch.Tensor, got {type(t).__name__}")
        if t.dim() == 0:
            raise ShapeError(f"{n} has shape (); expected (..., p) with the vector in the last dimension")
    p = y.shape[-1]
    for t, n in ((a, "a"), (lo, "lo"), (hi, "hi")):
        if t.shape[-1] != p:
            raise ShapeError(f"{n} has last dimension {t.shape[-1]}; expected {p} (the size of {name})")
    if bool((lo > hi).any()):
        raise ParameterError("box bounds have lo > hi somewhere; expected lo <= hi elementwise")
    if bool(torch.isnan(y).any()):
        raise NonFiniteError(f"{name} contains NaN; expected finite numbers")


def _clip(v, lo, hi):
    return torch.minimum(torch.maximum(v, lo), hi)


def _project_box_hyperplane(y, a, r, lo, hi):
    """Core without input checks. All tensors already broadcast to the same (..., p) / (...)."""
    dtype = y.dtype
    tiny = torch.finfo(dtype).tiny
    nz = a != 0
    safe_a = torch.where(nz, a, torch.ones_like(a))
    b1 = torch.where(nz, (y - hi) / safe_a, torch.zeros_like(y))
    b2 = torch.where(nz, (y - lo) / safe_a, torch.zeros_like(y))
    bps = torch.cat([b1, b2], dim=-1)
    bps, _ = torch.sort(bps, dim=-1)                                   # (..., K)
    # S at every breakpoint: (..., K, p) -> (..., K)
    xs = _clip(y.unsqueeze(-2) - bps.unsqueeze(-1) * a.unsqueeze(-2), lo.unsqueeze(-2), hi.unsqueeze(-2))
    S = (xs * a.unsqueeze(-2)).sum(-1)
    smin, smax = hyperplane_range(a, lo, hi)
    scale = (a.abs() * torch.maximum(lo.abs(), hi.abs())).sum(-1) + r.abs() + 1.0
    tol = _tolerance(dtype) * scale
    empty = (r > smax + tol) | (r < smin - tol)
    K = bps.shape[-1]
    count = (S >= r.unsqueeze(-1)).sum(-1)                             # S non-increasing
    k = (count - 1).clamp(0, K - 2) if K >= 2 else torch.zeros_like(count)
    if K >= 2:
        lam_k = bps.gather(-1, k.unsqueeze(-1)).squeeze(-1)
        lam_k1 = bps.gather(-1, (k + 1).unsqueeze(-1)).squeeze(-1)
        S_k = S.gather(-1, k.unsqueeze(-1)).squeeze(-1)
        S_k1 = S.gather(-1, (k + 1).unsqueeze(-1)).squeeze(-1)
        denom = S_k - S_k1
        frac = torch.where(denom > tiny, (S_k - r) / torch.where(denom > tiny, denom, torch.ones_like(denom)),
                           torch.zeros_like(denom)).clamp(0.0, 1.0)
        lam = lam_k + frac * (lam_k1 - lam_k)
        lam = torch.where(count == 0, bps[..., 0], lam)                # r above every S: the a·x-maximal end
        lam = torch.where(count == K, bps[..., -1], lam)               # r at/below every S: the minimal end
    else:  # p == 0 cannot happen (K = 2p); kept for completeness
        lam = bps[..., 0]
    x = _clip(y - lam.unsqueeze(-1) * a, lo, hi)
    # Polish: distribute the remaining residual over the free coordinates (exact to rounding).
    for _ in range(2):
        e = r - (a * x).sum(-1)
        free = nz & (x > lo) & (x < hi)
        af = torch.where(free, a, torch.zeros_like(a))
        n2 = (af * af).sum(-1)
        ok = (n2 > tiny) & ~empty
        step = torch.where(ok, e / torch.where(ok, n2, torch.ones_like(n2)), torch.zeros_like(e))
        x = _clip(x + step.unsqueeze(-1) * af, lo, hi)
        lam = lam - step
    return x, lam, empty


def _broadcast(y, a, r, lo, hi):
    y, a, lo, hi = torch.broadcast_tensors(y, a, lo, hi)
    r = torch.as_tensor(r, dtype=y.dtype, device=y.device).expand(y.shape[:-1])
    return y, a, r, lo, hi


def project_box_hyperplane(y: torch.Tensor, a: torch.Tensor, r: torch.Tensor, lo: torch.Tensor,
                           hi: torch.Tensor) -> BoxHyperplaneProjection:
    """Euclidean projection of ``y`` onto ``{x : a·x = r, lo ≤ x ≤ hi}``, batched.

    Args:
        y: (..., p) points to project. a: (..., p) hyperplane normals (broadcastable; zeros allowed).
        r: (...,) right-hand sides. lo, hi: (..., p) box bounds (broadcastable, lo <= hi, may be equal).
    Returns:
        ``BoxHyperplaneProjection(x (..., p), lam (...,), empty (...,) bool)``. Where the set is empty,
        ``x`` is the point of the box closest to the hyperplane (best effort) and ``empty`` is True.
    """
    _check(y, a, lo, hi)
    y, a, r, lo, hi = _broadcast(y, a, r, lo, hi)
    x, lam, empty = _project_box_hyperplane(y, a, r, lo, hi)
    return BoxHyperplaneProjection(x, lam, empty)


def project_box_hyperplane_slab(y: torch.Tensor, a: torch.Tensor, r: torch.Tensor, g: torch.Tensor,
                                s_lo: torch.Tensor, s_hi: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor,
                                max_iter: int = 100) -> BoxHyperplaneSlabProjection:
    """Euclidean projection of ``y`` onto ``{x : a·x = r, s_lo ≤ g·x ≤ s_hi, lo ≤ x ≤ hi}``, batched.

    Args:
        y, a, g, lo, hi: (..., p) (broadcastable). r, s_lo, s_hi: (...,). ``s_lo <= s_hi`` required.
        max_iter: cap on the semismooth Newton iterations of the slab case (a handful suffice).
    Returns:
        ``BoxHyperplaneSlabProjection(x, lam, mu, empty, residual)``; ``residual`` is the final check
        (max of |a·x − r|, slab and box violations) so callers can verify the projection.
    """
    _check(y, a, lo, hi)
    if not torch.is_tensor(g) or g.shape[-1] != y.shape[-1]:
        raise ShapeError(f"g must be a tensor with last dimension {y.shape[-1]}")
    y, a, g, lo, hi = torch.broadcast_tensors(y, a, g, lo, hi)
    shp = y.shape[:-1]
    as_t = lambda v: torch.as_tensor(v, dtype=y.dtype, device=y.device).expand(shp)  # noqa: E731
    r, s_lo, s_hi = as_t(r), as_t(s_lo), as_t(s_hi)
    if bool((s_lo > s_hi).any()):
        raise ParameterError("slab bounds have s_lo > s_hi somewhere; expected s_lo <= s_hi")
    p = y.shape[-1]
    flat = lambda v: v.reshape(-1, p)  # noqa: E731
    y, a, g, lo, hi = flat(y), flat(a), flat(g), flat(lo), flat(hi)
    r, s_lo, s_hi = r.reshape(-1), s_lo.reshape(-1), s_hi.reshape(-1)

    x, lam, empty = _project_box_hyperplane(y, a, r, lo, hi)
    mu = torch.zeros_like(lam)
    gx = (g * x).sum(-1)
    scale_g = (g.abs() * torch.maximum(lo.abs(), hi.abs())).sum(-1) + torch.nan_to_num(torch.maximum(s_lo.abs(), s_hi.abs()), posinf=0.0) + 1.0
    tol_g = _tolerance(y.dtype) * scale_g
    above = (gx > s_hi + tol_g) & ~empty
    below = (gx < s_lo - tol_g) & ~empty
    need = above | below
    if bool(need.any()):
        idx = need.nonzero(as_tuple=True)
        ys, as_, rs, gs, los, his = y[idx], a[idx], r[idx], g[idx], lo[idx], hi[idx]
        sgn = torch.where(above[idx], torch.ones_like(rs), -torch.ones_like(rs))  # work with sgn*μ >= 0
        target = torch.where(above[idx], s_hi[idx], s_lo[idx])
        xs_new, lam_new, mu_new, empty_new = _slab_solve(ys, as_, rs, gs, target, sgn, los, his, max_iter)
        x = x.clone(); lam = lam.clone(); mu = mu.clone(); empty = empty.clone()
        x[idx] = xs_new
        lam[idx] = lam_new
        mu[idx] = mu_new
        empty[idx] = empty_new
    gx = (g * x).sum(-1)
    scale_a = (a.abs() * torch.maximum(lo.abs(), hi.abs())).sum(-1) + r.abs() + 1.0
    res = torch.stack([
        ((a * x).sum(-1) - r).abs() / scale_a,
        (gx - s_hi).clamp(min=0) / scale_g,
        (s_lo - gx).clamp(min=0) / scale_g,
        (x - hi).clamp(min=0).amax(-1),
        (lo - x).clamp(min=0).amax(-1),
    ], -1).amax(-1)
    empty = empty | (res > 1e3 * _tolerance(y.dtype))
    return BoxHyperplaneSlabProjection(x.reshape(*shp, p), lam.reshape(shp), mu.reshape(shp),
                                       empty.reshape(shp), res.reshape(shp))


def _slab_solve(y, a, r, g, s, sgn, lo, hi, max_iter):
    """Projection onto box ∩ {a·x = r} ∩ {g·x = s}; rows are independent. 1-D batch of rows.

    The two equalities as the rows of :func:`_project_box_rows` (semismooth Newton on the 2-multiplier
    dual with an exact line search: a handful of iterations, where a scalar root search on the slab
    multiplier needs dozens of nested box ∩ hyperplane projections). ``sgn`` (the violated side) is not
    needed: the multiplier's sign comes out of the dual. Returns (x, λ, μ, empty)."""
    E = torch.stack([a, g], -2)
    e = torch.stack([r, s], -1)
    x, lam, empty = _project_box_rows(y, E, e, lo, hi, max(int(max_iter), 1))
    mu = lam[:, 1]
    lam = lam[:, 0]
    big = 1e100   # data near the float range: the Newton system's products overflow or lose the solution
    huge = ((y.abs().amax(-1) > big) | (r.abs() > big) | (s.abs() > big)
            | (torch.maximum(lo.abs(), hi.abs()).amax(-1) > big))
    bad = (huge | ~(torch.isfinite(x).all(-1) & torch.isfinite(lam) & torch.isfinite(mu))).nonzero().flatten()
    if bad.numel() > 0:   # overflow (boxes near the float range): the scalar search on those rows
        xb, lb, mb, eb = _slab_solve_scalar(y[bad], a[bad], r[bad], g[bad], s[bad], sgn[bad], lo[bad], hi[bad],
                                            max_iter)
        x, lam, mu, empty = x.clone(), lam.clone(), mu.clone(), empty.clone()
        x[bad], lam[bad], mu[bad], empty[bad] = xb, lb, mb, eb
    return x, lam, mu, empty


def _slab_solve_scalar(y, a, r, g, s, sgn, lo, hi, max_iter):
    """:func:`_slab_solve` by a scalar root search on the slab multiplier (bracketing, Illinois false
    position, nested box ∩ hyperplane projections): slower, but safe where the two-row Newton iteration
    overflows (boxes near the float range)."""
    dtype = y.dtype
    tiny = torch.finfo(dtype).tiny
    tol = _tolerance(dtype) * ((g.abs() * torch.maximum(lo.abs(), hi.abs())).sum(-1) + s.abs() + 1.0)

    def h(m):  # m = sgn * μ >= 0; returns sgn*(g·x(μ) − s), non-increasing in m
        xm, lm, _ = _project_box_hyperplane(y - (sgn * m).unsqueeze(-1) * g, a, r, lo, hi)
        return sgn * ((g * xm).sum(-1) - s), xm, lm

    m_lo = torch.zeros_like(s)
    h_lo, _, _ = h(m_lo)                                      # > 0 by construction
    gg = (g * g).sum(-1).clamp(min=tiny)
    m_hi = (h_lo.abs() / gg).clamp(min=tiny)
    h_hi, _, _ = h(m_hi)
    for _ in range(200):                                      # bracket by doubling
        grow = h_hi > 0
        if not bool(grow.any()):
            break
        m_lo = torch.where(grow, m_hi, m_lo)
        h_lo = torch.where(grow, h_hi, h_lo)
        m_hi = torch.where(grow, 2 * m_hi, m_hi)
        h_hi_new, _, _ = h(m_hi)
        h_hi = torch.where(grow, h_hi_new, h_hi)
        if bool((m_hi > 1e200).all()):
            break
    empty = h_hi > tol                                        # slab unreachable on box ∩ hyperplane
    # Illinois false position on [m_lo, m_hi] with h_lo > 0 >= h_hi
    side = torch.zeros_like(s)
    m = m_hi.clone()
    hm = h_hi.clone()
    for _ in range(max_iter):
        done = (hm.abs() <= tol) | empty
        if bool(done.all()):
            break
        den = h_lo - h_hi
        mid = 0.5 * (m_lo + m_hi)
        fp = torch.where(den > tiny, m_hi - h_hi * (m_hi - m_lo) / torch.where(den > tiny, den, torch.ones_like(den)), mid)
        bad = ~torch.isfinite(fp) | (fp <= torch.minimum(m_lo, m_hi)) | (fp >= torch.maximum(m_lo, m_hi))
        m_new = torch.where(bad, mid, fp)
        h_new, _, _ = h(m_new)
        upd = ~done
        pos = h_new > 0
        # replace the endpoint of the same sign; Illinois: halve the other's h if the same side repeats
        m_lo = torch.where(upd & pos, m_new, m_lo)
        h_lo_new = torch.where(upd & pos, h_new, h_lo)
        h_hi_new = torch.where(upd & ~pos, h_new, h_hi)
        m_hi = torch.where(upd & ~pos, m_new, m_hi)
        h_hi_new = torch.where(upd & pos & (side > 0), 0.5 * h_hi_new, h_hi_new)
        h_lo_new = torch.where(upd & ~pos & (side < 0), 0.5 * h_lo_new, h_lo_new)
        side = torch.where(upd, torch.where(pos, torch.ones_like(side), -torch.ones_like(side)), side)
        h_lo, h_hi = h_lo_new, h_hi_new
        m = torch.where(upd, m_new, m)
        hm = torch.where(upd, h_new, hm)
    _, x, lam = h(m)
    mu = sgn * m
    # Polish both equalities on the free coordinates: x_F -= α a_F + β g_F (2x2 normal equations).
    for _ in range(2):
        free = (x > lo) & (x < hi)
        af = torch.where(free, a, torch.zeros_like(a))
        gf = torch.where(free, g, torch.zeros_like(g))
        e1 = r - (a * x).sum(-1)
        e2 = s - (g * x).sum(-1)
        A11 = (af * af).sum(-1); A12 = (af * gf).sum(-1); A22 = (gf * gf).sum(-1)
        det = A11 * A22 - A12 * A12
        okd = (det.abs() > 1e-12 * (A11 * A22).clamp(min=tiny)) & ~empty
        dsafe = torch.where(okd, det, torch.ones_like(det))
        al = torch.where(okd, (A22 * e1 - A12 * e2) / dsafe, torch.zeros_like(e1))
        be = torch.where(okd, (A11 * e2 - A12 * e1) / dsafe, torch.zeros_like(e2))
        x = _clip(x + al.unsqueeze(-1) * af + be.unsqueeze(-1) * gf, lo, hi)
    return x, lam, mu, empty




class BoxRowsSlabProjection(NamedTuple):
    x: torch.Tensor         # (..., p)
    lam: torch.Tensor       # (..., k) equality-row multipliers
    mu: torch.Tensor        # (...,) slab multiplier (0 where the slab is inactive)
    empty: torch.Tensor     # (...,) bool: the set is empty (to tolerance)
    residual: torch.Tensor  # (...,) max constraint violation of x (rows, slab, box), relative units


def project_box_rows_slab(y: torch.Tensor, E: torch.Tensor, e: torch.Tensor, g: torch.Tensor,
                          s_lo: torch.Tensor, s_hi: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor,
                          max_iter: int = 50) -> BoxRowsSlabProjection:
    """Euclidean projection of ``y`` onto ``{x : E x = e, s_lo ≤ g·x ≤ s_hi, lo ≤ x ≤ hi}``, batched.

    Args:
        y, g, lo, hi: (..., p) (broadcastable). E: (..., k, p) equality rows (an all-zero row with
            e = 0 is unused). e: (..., k). s_lo, s_hi: (...,), ``s_lo <= s_hi`` (±inf allowed).
        max_iter: cap on the semismooth Newton iterations (a handful suffice where the set is not empty).
    Returns:
        ``BoxRowsSlabProjection(x, lam, mu, empty, residual)``.
    """
    _check(y, g, lo, hi)
    if not torch.is_tensor(E) or E.dim() < 2 or E.shape[-1] != y.shape[-1]:
        raise ShapeError(f"E must be a tensor (..., k, {y.shape[-1]}) of equality rows")
    p, k = y.shape[-1], E.shape[-2]
    shp = torch.broadcast_shapes(y.shape[:-1], E.shape[:-2], g.shape[:-1], lo.shape[:-1], hi.shape[:-1],
                                 torch.as_tensor(e).shape[:-1] if torch.as_tensor(e).dim() else ())
    as_v = lambda v: torch.as_tensor(v, dtype=y.dtype, device=y.device).expand(*shp, p).reshape(-1, p)  # noqa: E731
    as_s = lambda v: torch.as_tensor(v, dtype=y.dtype, device=y.device).expand(shp).reshape(-1)  # noqa: E731
    y, g, lo, hi = as_v(y), as_v(g), as_v(lo), as_v(hi)
    E = E.to(y.dtype).expand(*shp, k, p).reshape(-1, k, p)
    e = torch.as_tensor(e, dtype=y.dtype, device=y.device).expand(*shp, k).reshape(-1, k)
    s_lo, s_hi = as_s(s_lo), as_s(s_hi)
    if bool((s_lo > s_hi).any()):
        raise ParameterError("slab bounds have s_lo > s_hi somewhere; expected s_lo <= s_hi")
    x, lam, empty = _project_box_rows(y, E, e, lo, hi, max_iter)
    mu = torch.zeros_like(s_lo)
    gx = (g * x).sum(-1)
    scale_g = ((g.abs() * torch.maximum(lo.abs(), hi.abs())).sum(-1)
               + torch.nan_to_num(torch.maximum(s_lo.abs(), s_hi.abs()), posinf=0.0) + 1.0)
    tol_g = _tolerance(y.dtype) * scale_g
    above = (gx > s_hi + tol_g) & ~empty
    below = (gx < s_lo - tol_g) & ~empty
    need = (above | below).nonzero().flatten()
    if need.numel() > 0:
        target = torch.where(above[need], s_hi[need], s_lo[need])
        E2 = torch.cat([E[need], g[need, None, :]], -2)
        e2 = torch.cat([e[need], target[:, None]], -1)
        x2, lam2, empty2 = _project_box_rows(y[need], E2, e2, lo[need], hi[need], max_iter)
        x, lam, mu, empty = x.clone(), lam.clone(), mu.clone(), empty.clone()
        x[need], lam[need], mu[need], empty[need] = x2, lam2[:, :k], lam2[:, k], empty2
    gx = (g * x).sum(-1)
    scale_e = (E.abs() * torch.maximum(lo.abs(), hi.abs())[:, None, :]).sum(-1) + e.abs() + 1.0
    res = torch.stack([
        (((E * x[:, None, :]).sum(-1) - e).abs() / scale_e).amax(-1) if k else torch.zeros_like(gx),
        (gx - s_hi).clamp(min=0) / scale_g,
        (s_lo - gx).clamp(min=0) / scale_g,
        (x - hi).clamp(min=0).amax(-1),
        (lo - x).clamp(min=0).amax(-1),
    ], -1).amax(-1)
    empty = empty | (res > 1e3 * _tolerance(y.dtype))
    return BoxRowsSlabProjection(x.reshape(*shp, p), lam.reshape(*shp, k), mu.reshape(shp), empty.reshape(shp),
                                 res.reshape(shp))


def _project_box_rows(y, E, e, lo, hi, max_iter):
    """Projection onto box ∩ {E x = e} for rows y (R, p), E (R, k, p), e (R, k) by semismooth Newton on the
    dual, rows independent. Each Newton direction s is followed by an exact line search: along λ + t s the
    dual's slope ``(Eᵀs)·clip(v − t Eᵀs, lo, hi) − s·e`` is the (non-increasing, piecewise-linear) function
    whose root the box ∩ hyperplane projection finds; where it has none the dual is unbounded along s,
    which certifies that the set is empty. Returns (x (R, p), λ (R, k), empty (R,))."""
    R, k, p = E.shape
    dtype = y.dtype
    tol = _tolerance(dtype) * ((E.abs() * torch.maximum(lo.abs(), hi.abs())[:, None, :]).sum(-1) + e.abs() + 1.0)
    used = (E != 0).any(-1)
    nrm = (E * E).sum(-1).amax(-1).clamp(min=torch.finfo(dtype).tiny)   # (R,) scale of the dual Hessian
    unused = torch.diag_embed((~used).to(dtype))
    EEt = E @ E.transpose(1, 2)
    # a relative ridge that is above the dtype's rounding (1e-13 is ~450 eps in float64 but below float32's
    # eps, where two rows made parallel by the free set left a singular system)
    ridge = torch.diag_embed(torch.full_like(e, max(1e-13, 100.0 * torch.finfo(dtype).eps))) * nrm[:, None, None]
    # start: the multipliers of the projection onto the equalities alone (box left out)
    lam = torch.linalg.solve(EEt + ridge + unused, ((E * y[:, None, :]).sum(-1) - e)[..., None])[..., 0]
    empty = torch.zeros(R, dtype=torch.bool, device=y.device)
    for _ in range(max_iter):
        v = y - (E * lam[..., None]).sum(-2)
        x = _clip(v, lo, hi)
        F = (E * x[:, None, :]).sum(-1) - e
        conv = (F.abs() <= tol).all(-1) | empty
        if bool(conv.all()):
            break
        free = ((v > lo) & (v < hi)).to(dtype)
        Ef = E * free[:, None, :]
        step = torch.linalg.solve(Ef @ Ef.transpose(1, 2) + ridge + unused, F[..., None])[..., 0]
        w = (E * step[..., None]).sum(-2)                           # Eᵀs
        _, t_root, unbounded = _project_box_hyperplane(v, w, (step * e).sum(-1), lo, hi)
        stop = conv | (w.abs().amax(-1) == 0)
        empty = empty | (unbounded & ~stop)
        t = torch.where(stop | unbounded, torch.zeros_like(t_root), t_root.clamp(min=0))
        lam = lam + t[:, None] * step
    x = _clip(y - (E * lam[..., None]).sum(-2), lo, hi)
    # polish the equalities on the free coordinates (exact to rounding)
    for _ in range(2):
        free = (x > lo) & (x < hi)
        Ef = E * free[:, None, :].to(dtype)
        F = e - (E * x[:, None, :]).sum(-1)
        corr = (torch.linalg.pinv(Ef @ Ef.transpose(1, 2)) @ F[..., None])[..., 0]
        x = _clip(x + (Ef * corr[..., None]).sum(-2), lo, hi)
    F = (E * x[:, None, :]).sum(-1) - e
    empty = empty | ~(F.abs() <= 1e3 * tol).all(-1)
    return x, lam, empty
