"""The linear algebra of one projected quasi-Newton step: binding set, reduced gradient, KKT step.

Per request (rows independent; u (A, J, p) box-normalised weights, n = J p):

* :func:`active_set` — the ε-active binding set (Bertsekas): masked slots, and weights within ε of a bound
  whose Lagrangian gradient ``g + λ a`` (λ the goal-hyperplane multiplier estimated on the free weights)
  points out of the box; an offset slab at its bound binds when the reduced descent direction leaves it.
* :func:`kkt_step` — the Newton step of the model ``gᵀd + ½ dᵀHd`` with the binding weights fixed and the
  goal hyperplane (and binding slab) of every joint held: one Cholesky of H on the free weights and a
  (2J × 2J) Schur complement for the equality multipliers.
* :func:`newton_step` — projected-Newton rule: a weight at a bound that the step pushes out of the box,
  or a slab at its bound that it leaves, binds too and the step is recomputed (twice at most).
"""
from __future__ import annotations

from typing import NamedTuple

import torch

__all__ = ["ActiveSet", "active_set", "kkt_step", "newton_step", "reduce"]


class ActiveSet(NamedTuple):
    free: torch.Tensor      # (A, J, p) bool: weights the step may change
    bind_s: torch.Tensor    # (A, J) bool: offset slab held at its bound
    pg: torch.Tensor        # (A, J, p) reduced gradient (projected on the feasible directions)
    at_lo: torch.Tensor     # (A, J, p) bool
    at_hi: torch.Tensor     # (A, J, p) bool
    s_lo: torch.Tensor      # (A, J) slab bounds and value at u
    s_hi: torch.Tensor
    su: torch.Tensor
    sc: torch.Tensor        # (A, J) slab activity tolerance


def active_set(problem, u, g, idx, eps, ext=None):
    """Binding set at u (A, J, p) for the gradient g (A, J, p): masked slots and weights at a bound whose
    Lagrangian gradient ``g + λ a`` (λ the goal-hyperplane multiplier on the free weights) points out of
    the box; an offset slab at its bound binds when the reduced descent direction leaves it. Without
    via-points, on CPU, one call of the C++ kernel when it is available (``ext`` as in :func:`newton_step`)."""
    lo, hi = problem.box(idx)
    mod = _ext_module(ext, u, g, name="active_set") if _kernel_applies(problem) else None
    if mod is not None:
        return ActiveSet(*mod.qn_active_set(u, g, lo, hi, problem.a_u, problem.g_u, problem.s_lo[idx],
                                            problem.s_hi[idx], eps))
    a = problem.a_u
    tiny = torch.finfo(u.dtype).tiny
    slot = hi > lo
    e = eps[:, None, None]
    at_lo = (u <= lo + e) & slot
    at_hi = (u >= hi - e) & slot
    free0 = slot & ~at_lo & ~at_hi
    if problem.n_via == 0:
        af = torch.where(free0, a, torch.zeros_like(u))
        n2 = (af * af).sum(-1)
        lam = torch.where(n2 > tiny, -(af * g).sum(-1) / torch.where(n2 > tiny, n2, torch.ones_like(n2)),
                          torch.zeros_like(n2))
        gl = g + lam[..., None] * a                   # Lagrangian gradient (hyperplane multiplier)
    else:   # every equality row of the joint: least-squares multipliers on the free weights
        a = problem.rows(idx)[0]                      # (A, J, k, p)
        Ef = a * free0[..., None, :].to(u.dtype)
        lam = (torch.linalg.pinv(Ef @ Ef.transpose(-1, -2), hermitian=True)
               @ -(Ef * g[..., None, :]).sum(-1)[..., None])[..., 0]
        gl = g + (a * lam[..., None]).sum(-2)
    free = free0 | (at_lo & (gl < 0)) | (at_hi & (gl > 0))
    gs = problem.g_u
    s_lo, s_hi = problem.s_lo[idx], problem.s_hi[idx]
    su = (gs * u).sum(-1)
    sc = 64 * torch.finfo(u.dtype).eps * (gs.abs().sum(-1) + torch.nan_to_num(s_hi.abs(), posinf=0.0) + 1.0) + 1e-12
    none = torch.zeros_like(su, dtype=torch.bool)
    pg0, _, _ = reduce(g, free, a, gs, none)
    ds = -(gs * pg0).sum(-1)                          # slab change along the reduced descent direction
    bind_s = ((su >= s_hi - sc) & (ds > 0)) | ((su <= s_lo + sc) & (ds < 0))
    pg = torch.where(bind_s[..., None], reduce(g, free, a, gs, bind_s)[0], pg0)
    return ActiveSet(free, bind_s, pg, at_lo, at_hi, s_lo, s_hi, su, sc)


def kkt_step(H, g, free, bind_s, a, gs):
    """Newton step d (A, n) minimising gᵀd + ½ dᵀHd with d = 0 off ``free`` (A, J, p), a_j·d_j = 0 for every
    joint and g_s,j·d_j = 0 where ``bind_s`` (A, J): one Cholesky of H restricted to the free weights and
    a (2J × 2J) Schur complement for the equality multipliers. Falls back to the reduced gradient step
    where H restricted is not positive definite. ``a``: the goal row (J, p), or every equality row of
    each request (A, J, k, p) (then the Schur complement is ((k + 1) J)²)."""
    if a.dim() == 4:
        return _kkt_step_rows(H, g, free, bind_s, a, gs)
    A, J, p = free.shape
    n = J * p
    dt = g.dtype
    pg, v, w = reduce(g.reshape(A, J, p), free, a, gs, bind_s)
    f = free.reshape(A, n)
    eye = torch.eye(n, dtype=dt, device=g.device)
    Hr = torch.where(f[:, :, None] & f[:, None, :], H, eye)   # identity rows / columns for fixed weights
    L, info = torch.linalg.cholesky_ex(Hr)
    bad = info != 0   # those rows take -pg at the end (their factor is not used: rows are independent)
    # right-hand sides (B, n, 1 + ns J): the gradient on the free weights, then joint j's hyperplane (and
    # slab) normal on its block as columns 1 + j (and 1 + J + j). The slab columns only for the requests
    # that hold a slab (ns = 2), solved as their own sub-batch: a request's system then has the same
    # columns alone as in any batch (1 + J columns alone but 1 + 2J in a batch where another request held a
    # slab would round differently), and the common case, no slab anywhere, skips them
    gf = torch.where(free, g.reshape(A, J, p), 0.0)
    pgf = pg.reshape(A, n)

    def step(rows, ns):
        B = A if rows is None else rows.numel()
        sel = (lambda t: t) if rows is None else (lambda t: t[rows])
        vv, ww = sel(v), sel(w)
        R = torch.zeros(B, J, p, 1 + ns * J, dtype=dt, device=g.device)
        R[..., 0] = sel(gf)
        R[..., 1:1 + J].diagonal(dim1=1, dim2=3).copy_(vv.transpose(1, 2))   # (B, p, J) view: column 1 + j
        unused = (vv * vv).sum(-1) == 0
        if ns == 2:
            R[..., 1 + J:].diagonal(dim1=1, dim2=3).copy_(ww.transpose(1, 2))
            unused = torch.cat([unused, (ww * ww).sum(-1) == 0], -1)
        return _schur_step(R.view(B, n, 1 + ns * J), sel(L), unused, sel(bad), sel(pgf))

    has = bind_s.any(-1)
    if not bool(has.any()):
        return step(None, 1)
    d = torch.empty(A, n, dtype=dt, device=g.device)
    for rows, ns in (((~has).nonzero().flatten(), 1), (has.nonzero().flatten(), 2)):
        if rows.numel():
            d[rows] = step(rows, ns)
    return d


def newton_step(problem, u, g, H, act, idx, ext=None, rad=None):
    """Projected-Newton step (A, n) at u (A, J, p): the KKT step on the active set ``act``; a weight at a
    bound that the (non-diagonal) step pushes out of the box, or a slab at its bound that it leaves, then
    binds too and the step is recomputed (twice at most).

    Without via-points, on CPU, the whole step (every round) is one call of the C++ kernel
    (:mod:`~torchmove.generation.optim._qn_ext`; per request in a fixed order, so row-independent) when it
    is available; ``ext=False`` forces the PyTorch code below (the reference), ``ext=True`` requires the
    kernel. ``rad`` (A,): the step is then shortened to that max-norm radius (:func:`cap`)."""
    mod = _ext_module(ext, H, g, name="newton_step") if _kernel_applies(problem) else None
    if mod is not None:
        return mod.qn_newton_step(H, g, act.free, act.bind_s, act.at_lo, act.at_hi, act.su, act.s_lo,
                                  act.s_hi, act.sc, problem.a_u, problem.g_u, 2, rad)
    A, J, p = u.shape
    a, gs = (problem.a_u if problem.n_via == 0 else problem.rows(idx)[0]), problem.g_u
    free, bind_s = act.free, act.bind_s
    d = kkt_step(H, g, free, bind_s, a, gs)
    for _ in range(2):
        dj = d.reshape(A, J, p)
        out = free & ((act.at_lo & (dj < 0)) | (act.at_hi & (dj > 0)))
        ds = (gs * dj).sum(-1)
        s_out = ~bind_s & (((act.su >= act.s_hi - act.sc) & (ds > 0)) | ((act.su <= act.s_lo + act.sc) & (ds < 0)))
        r = (out.flatten(1).any(-1) | s_out.any(-1)).nonzero().flatten()   # one synchronisation per round:
        if r.numel() == 0:                                                   # recomputing every row costs more
            break
        free = free & ~out
        bind_s = bind_s | s_out
        d = d.clone()
        d[r] = kkt_step(H[r], g[r], free[r], bind_s[r], a if a.dim() == 2 else a[r], gs)
    return d if rad is None else cap(d, rad)


def cap(d, rad):
    """Steps d (A, n) shortened to the per-request radius rad (A,) in the max norm."""
    dmax = d.abs().amax(-1)
    return d * torch.where(dmax > rad, rad / torch.where(dmax > rad, dmax, torch.ones_like(dmax)),
                           torch.ones_like(dmax))[:, None]


KERNEL_MAX_JOINTS = 64   # the C++ step's per-joint flags are fixed arrays; larger arms take the PyTorch code


def _kernel_applies(problem) -> bool:
    """Whether the C++ step covers the problem: no joint-space via rows, at most KERNEL_MAX_JOINTS joints."""
    return problem.n_via == 0 and int(problem.D.shape[1]) <= KERNEL_MAX_JOINTS


def _ext_module(ext, *tensors, name="this step"):
    """The quasi-Newton C++ kernel if it is to be used: ``ext`` None = where usable (CPU, float32/64, built),
    False = never (the PyTorch code, the reference), True = required (RuntimeError if it is not built)."""
    if ext is False:
        return None
    from . import _qn_ext
    if ext is None:
        return _qn_ext.get() if _qn_ext.usable(*tensors) else None
    mod = _qn_ext.get()
    if mod is None:
        raise RuntimeError(f"{name}(ext=True): the quasi-Newton C++ kernel is not available ({_qn_ext.status()})")
    return mod


def reduce(x, fr, a, gs, bind_s):
    """Per joint: x (A, J, p) projected on {v : v_i = 0 off ``fr``, a·v = 0, and g_s·v = 0 where ``bind_s``}
    (Gram-Schmidt on the two constraint normals restricted to the free weights). Returns the projection
    and the two (orthogonalised) normals; with rows a (A, J, k, p), the projection and the orthonormal
    normals (A, J, k + 1, p) of :func:`_reduce_rows`."""
    if a.dim() == 4:
        return _reduce_rows(x, fr, a, gs, bind_s)
    tiny = torch.finfo(x.dtype).tiny
    frd = fr.to(x.dtype)
    v = a * frd
    vv = (v * v).sum(-1, keepdim=True)
    vinv = torch.where(vv > tiny, 1.0 / torch.where(vv > tiny, vv, torch.ones_like(vv)), torch.zeros_like(vv))
    xf = x * frd
    x1 = xf - (xf * v).sum(-1, keepdim=True) * vinv * v
    w = gs * frd
    w0 = (w * w).sum(-1, keepdim=True)
    w = w - (w * v).sum(-1, keepdim=True) * vinv * v
    ww = (w * w).sum(-1, keepdim=True)
    # a slab normal that lies in the span of the hyperplane's on the free weights leaves rounding noise after
    # Gram-Schmidt (ww ~ 1e-32 against w0 ~ 1): that is no constraint, as in _reduce_rows' relative test
    dep = (ww > tiny) & (ww > 1e-20 * w0)
    winv = torch.where(dep & bind_s[..., None], 1.0 / torch.where(dep, ww, torch.ones_like(ww)),
                       torch.zeros_like(ww))
    return x1 - (x1 * w).sum(-1, keepdim=True) * winv * w, v, w * (winv > 0).to(x.dtype)


def _reduce_rows(x, fr, E, gs, bind_s):
    """:func:`reduce` for k equality rows E (A, J, k, p) per joint, and the slab normal where ``bind_s``:
    modified Gram-Schmidt on the rows restricted to the free weights (a row dependent on the earlier ones,
    to 1e-10 relative, is dropped). Returns (projection (A, J, p), orthonormal normals (A, J, k + 1, p), None)."""
    frd = fr.to(x.dtype)
    rows = torch.cat([E * frd[..., None, :], (gs * frd * bind_s[..., None].to(x.dtype))[..., None, :]], -2)
    Q = []
    for i in range(rows.shape[-2]):
        w = rows[..., i, :]
        n0 = (w * w).sum(-1, keepdim=True)
        for qj in Q:
            w = w - (w * qj).sum(-1, keepdim=True) * qj
        n2 = (w * w).sum(-1, keepdim=True)
        ok = (n2 > 1e-20 * n0) & (n2 > torch.finfo(x.dtype).tiny)
        Q.append(torch.where(ok, w / torch.where(ok, n2, torch.ones_like(n2)).sqrt(), torch.zeros_like(w)))
    xf = x * frd
    for q in Q:
        xf = xf - (xf * q).sum(-1, keepdim=True) * q
    return xf, torch.stack(Q, -2), None


def _kkt_step_rows(H, g, free, bind_s, E, gs):
    """:func:`kkt_step` with k equality rows E (A, J, k, p) per joint (goal and via-points)."""
    A, J, p = free.shape
    n = J * p
    k1 = E.shape[-2] + 1
    dt = g.dtype
    pg, Q, _ = _reduce_rows(g.reshape(A, J, p), free, E, gs, bind_s)
    f = free.reshape(A, n)
    eye = torch.eye(n, dtype=dt, device=g.device)
    Hr = torch.where(f[:, :, None] & f[:, None, :], H, eye)
    L, info = torch.linalg.cholesky_ex(Hr)
    bad = info != 0   # those rows take -pg at the end (their factor is not used: rows are independent)
    # columns: the gradient, then normal i of joint j on joint j's block as column 1 + i J + j
    jj = torch.arange(J, device=g.device)
    R = torch.zeros(A, J, p, 1 + k1 * J, dtype=dt, device=g.device)
    R[..., 0] = torch.where(free, g.reshape(A, J, p), 0.0)
    for i in range(k1):
        R[:, jj, :, 1 + i * J + jj] = Q[:, :, i, :].transpose(0, 1)
    unused = ((Q * Q).sum(-1) == 0).transpose(1, 2).reshape(A, k1 * J)
    return _schur_step(R.view(A, n, 1 + k1 * J), L, unused, bad, pg.reshape(A, n))


def _schur_step(R: torch.Tensor, L: torch.Tensor, unused: torch.Tensor, bad: torch.Tensor,
                pg: torch.Tensor) -> torch.Tensor:
    """The KKT step from the Cholesky factor L (A, n, n) of the free block and R = [g | C] (A, n, 1 + m)
    (gradient, constraint columns): with Y = L⁻¹ R = [y | Y_C], the Schur complement S = C^T H^-1 C =
    Y_Cᵀ Y_C (unused rows get a unit diagonal), the multipliers μ = −S⁻¹ Y_Cᵀ y and the step
    d = −L⁻ᵀ (y + Y_C μ); rows whose factorisations failed or whose step is not finite take -pg (A, n)."""
    A, n = R.shape[:2]
    # L⁻¹ by one lower-triangular solve (then every product below is a sum over a contiguous last
    # dimension): batched products with a transposed operand, and batched upper-triangular solves, round
    # differently for a batch of one than in a larger batch, so the same request would take different
    # steps alone and in a batch; these operations do not
    eye = torch.eye(n, dtype=R.dtype, device=R.device).expand(A, n, n)
    Li = torch.linalg.solve_triangular(L, eye, upper=False)           # (A, n, n) L⁻¹
    Y = torch.linalg.solve_triangular(L, R.contiguous(), upper=False)
    y, YC = Y[..., :1], Y[..., 1:]
    YCt = YC.transpose(1, 2).contiguous()             # (A, m, n)
    S = (YCt[:, :, None, :] * YCt[:, None, :, :]).sum(-1)   # (A, m, m)
    S.diagonal(dim1=-2, dim2=-1).add_(unused.to(S.dtype))
    LS, info_s = torch.linalg.cholesky_ex(S)
    bad = bad | (info_s != 0)
    m = S.shape[-1]
    LSi = torch.linalg.solve_triangular(LS, torch.eye(m, dtype=S.dtype, device=S.device).expand(A, m, m),
                                        upper=False)                     # (A, m, m) LS⁻¹
    w = (LSi * (YCt * y.transpose(1, 2)).sum(-1)[:, None, :]).sum(-1)    # LS⁻¹ Y_Cᵀ y
    mu = -(LSi.transpose(1, 2).contiguous() * w[:, None, :]).sum(-1, keepdim=True)   # −S⁻¹ Y_Cᵀ y
    z = y + (YC * mu.transpose(1, 2)).sum(-1, keepdim=True)
    d = -(Li.transpose(1, 2).contiguous() * z.transpose(1, 2)).sum(-1)   # −L⁻ᵀ z
    ok = ~bad & torch.isfinite(d).all(-1)
    return torch.where(ok[:, None], d, -pg)
