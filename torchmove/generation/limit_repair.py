"""Exact joint limits: the closest point of the whole constraint set, per (request, joint), batched.

The joint limits at the M instants are linear in a joint's own normalised weights (``q_j(t_m) =
q_s,j + base_mj + D_mj · u_j``), like its box, equality rows (goal, via-points, end velocities) and offset
slab. So where a request ends past a limit, every violating joint's weights can be moved to the nearest
point that meets all of them at once: the small convex QP ::

    min ½‖x − u_j‖²   s.t.  E x = e,  lo <= x <= hi,  s_lo <= g·x <= s_hi,
                            low_j − q_s,j − base_mj <= D_mj · x <= high_j − q_s,j − base_mj   (all m)

in p variables (p <= ~10) with 2M + 2p + 2 inequality rows, solved for all violating (request, joint) pairs
at once by a primal-dual interior-point method (Mehrotra predictor-corrector; one (p × p) Cholesky and a
(k × k) Schur complement per pair and iteration; a pair stops moving once converged, so its result does
not depend on the other pairs). The result is then put back exactly on box ∩ rows ∩ slab by
:meth:`Problem.project` (a move of rounding size). A pair whose QP has no solution (the limits cannot be
met inside the weight box: the LP oracle of :mod:`.feasible` says so too) does not converge and keeps
its weights.
"""
from __future__ import annotations

import torch

__all__ = ["repair_limits", "qp_box_rows_ineq"]

MAX_ITER = 30          # Mehrotra converges in ~15 here; a row still short of the test at the cap is judged by its violation
FRACTION = 0.995    # fraction-to-the-boundary of the interior-point step
TOL = 1e-12         # residuals (rad / normalised weights) and mean complementarity at convergence


def repair_limits(problem, u: torch.Tensor, idx: torch.Tensor, margin: float = 0.0):
    """Weights (A, J, p) of the requests idx (A,) moved, joint by joint, to the nearest point meeting the
    joint limits (``problem.low`` / ``high`` tightened by ``margin`` rad) together with the box, the equality
    rows and the offset slab. Joints within their limits keep their weights bitwise. Returns (u_new,
    repaired (A, J) bool: joints moved; a violating joint whose result still violates a limit by more than
    1e-9 rad (no point of the set meets them) keeps its weights)."""
    A, J, p = u.shape
    dtype, device = u.dtype, u.device
    q = problem.q(u, idx)                                            # (A, M, J)
    lo_l = problem.low[idx][:, None, :]
    hi_l = problem.high[idx][:, None, :]
    viol = torch.maximum(q - hi_l, lo_l - q).amax(1)                 # (A, J)
    pairs = (viol > 0).nonzero()
    repaired = torch.zeros(A, J, dtype=torch.bool, device=device)
    if pairs.shape[0] == 0:
        return u, repaired
    a_, j_ = pairs.unbind(-1)
    x0 = u[a_, j_]                                                   # (R, p)
    lo_b, hi_b = problem.box(idx)
    lo_b = lo_b[j_] if lo_b.dim() == 2 else lo_b[a_, j_]
    hi_b = hi_b[j_] if hi_b.dim() == 2 else hi_b[a_, j_]
    E, e = problem.rows(idx)
    E, e = E[a_, j_], e[a_, j_]                                      # (R, k, p), (R, k)
    # masked slots (lo = hi) are equality rows of the QP, not a zero-width pair of inequalities
    fixed = lo_b >= hi_b
    eye = torch.eye(p, dtype=dtype, device=device)
    E = torch.cat([E, eye * fixed[..., None].to(dtype)], -2)
    e = torch.cat([e, torch.where(fixed, lo_b, torch.zeros_like(lo_b))], -1)
    # inequality rows G x <= h: box (both sides, free slots), slab, limits at every instant
    D = problem.D[:, j_, :].transpose(0, 1)                          # (R, M, p)
    shift = problem.q_start[idx][a_, j_, None] + problem.base[:, j_].t()   # (R, M)
    g = problem.g_u[j_]
    G = torch.cat([eye.expand(x0.shape[0], p, p), -eye.expand(x0.shape[0], p, p), g[:, None, :], -g[:, None, :],
                   D, -D], -2)
    big = torch.ones_like(x0[:, :1])
    h = torch.cat([hi_b, -lo_b, problem.s_hi[idx][a_, j_, None], -problem.s_lo[idx][a_, j_, None],
                   problem.high[idx][a_, j_, None] - margin - shift, shift - problem.low[idx][a_, j_, None] - margin],
                  -1)
    on = torch.isfinite(h) & torch.cat([~fixed, ~fixed, big.bool(), big.bool(),
                                        torch.ones_like(shift, dtype=torch.bool),
                                        torch.ones_like(shift, dtype=torch.bool)], -1)
    G = G * on[..., None].to(dtype)
    h = torch.where(on, h, torch.ones_like(h))                       # an unused row reads 0 <= 1
    x, ok = qp_box_rows_ineq(x0, E, e, G, h)
    x = torch.where(torch.isfinite(x).all(-1, keepdim=True), x, x0)   # overflowing data (huge boxes): keep
    # back exactly onto box ∩ rows ∩ slab (a rounding-size move), then keep only what meets the limits
    u_new = u.clone()
    u_new[a_, j_] = x
    ri = a_.unique()
    u_new[ri] = problem.project(u_new[ri], idx[ri]).x
    q_new = problem.q(u_new, idx)
    v_new = torch.maximum(q_new - hi_l, lo_l - q_new).amax(1)        # (A, J)
    # any point of the set is a valid repair (the QP only makes it the nearest): judged by its violation
    good = (v_new <= 1e-9) & (viol > 0)
    out = torch.where(good[..., None], u_new, u)
    return out, good


def qp_box_rows_ineq(x0: torch.Tensor, E: torch.Tensor, e: torch.Tensor, G: torch.Tensor, h: torch.Tensor,
                     max_iter: int = MAX_ITER, tol: float | None = None, ext=None):
    """``min ½‖x − x0‖²  s.t.  E x = e,  G x <= h`` for R independent problems: x0 (R, p), E (R, k, p) (an
    all-zero row with e = 0 is unused), e (R, k), G (R, m, p), h (R, m). Primal-dual interior point with
    Mehrotra's predictor-corrector, infeasible start at x0. Returns (x (R, p), converged (R,) bool).
    On CPU one call of the quasi-Newton C++ kernel (the same iteration per problem, each to its own
    convergence) when it is available; ``ext=False`` forces the PyTorch code below (the reference).
    ``tol``: the convergence test's relative tolerance, by default ``TOL`` or 64 ulps of the dtype if that is
    larger (float32 never reaches 1e-12: every problem ran to the iteration cap)."""
    from .optim.kkt import _ext_module
    if tol is None:
        tol = max(TOL, 64.0 * torch.finfo(x0.dtype).eps)
    mod = _ext_module(ext, x0, E, e, G, h, name="qp_box_rows_ineq")
    if mod is not None:
        x, conv = mod.qn_qp_box_rows_ineq(x0, E, e, G, h, int(max_iter), float(tol), float(FRACTION))
        return x, conv
    R, p = x0.shape
    dtype = x0.dtype
    used = (E != 0).any(-1)                                          # (R, k)
    unused = torch.diag_embed((~used).to(dtype))
    x = x0.clone()
    s = (h - _mv(G, x)).clamp(min=1.0)
    z = torch.ones_like(s)
    y = torch.zeros_like(e)
    m = h.shape[-1]
    conv = torch.zeros(R, dtype=torch.bool, device=x0.device)
    Et = E.transpose(1, 2)
    for _ in range(max_iter):
        rd = (x - x0) + _mv(Et, y) + _mv(G.transpose(1, 2), z)
        re = _mv(E, x) - e
        rp = _mv(G, x) + s - h
        mu = (s * z).sum(-1) / m
        scale = 1.0 + h.abs().amax(-1)
        dscale = 1.0 + (x - x0).abs().amax(-1) + z.abs().amax(-1) * G.abs().amax((-2, -1))
        conv = conv | ((rd.abs().amax(-1) <= tol * dscale) & (re.abs().amax(-1) <= tol * scale)
                       & (rp.abs().amax(-1) <= tol * scale) & (mu <= tol * dscale))
        if bool(conv.all()):
            break
        W = z / s
        H = torch.eye(p, dtype=dtype, device=x0.device) + G.transpose(1, 2) @ (W[..., None] * G)
        L, info = torch.linalg.cholesky_ex(H)
        HiEt = torch.cholesky_solve(Et, L)                           # (R, p, k)
        S = E @ HiEt + unused
        LS, info_s = torch.linalg.cholesky_ex(S)

        def solve(rc):   # the Newton step for the complementarity target rc (s∘z = rc after the step)
            rhs = -rd - _mv(G.transpose(1, 2), (rc - s * z + z * rp) / s)
            Hr = torch.cholesky_solve(rhs[..., None], L)[..., 0]
            dy = torch.cholesky_solve((_mv(E, Hr) + re)[..., None], LS)[..., 0]
            dx = Hr - _mv(HiEt, dy)
            ds = -rp - _mv(G, dx)
            dz = (rc - s * z - z * ds) / s
            return dx, dy, ds, dz

        zero = torch.zeros_like(s)
        dx, dy, ds, dz = solve(zero)
        a_aff = torch.minimum(_max_step(s, ds), _max_step(z, dz))
        mu_aff = ((s + a_aff[:, None] * ds) * (z + a_aff[:, None] * dz)).sum(-1) / m
        sigma = (mu_aff / mu.clamp(min=torch.finfo(dtype).tiny)).clamp(0, 1) ** 3
        dx, dy, ds, dz = solve(sigma[:, None] * mu[:, None] - ds * dz)
        alpha = (FRACTION * torch.minimum(_max_step(s, ds), _max_step(z, dz))).clamp(max=1.0)
        go = (~conv & (info == 0) & (info_s == 0) & torch.isfinite(dx).all(-1) & torch.isfinite(dz).all(-1)
              & torch.isfinite(ds).all(-1) & torch.isfinite(dy).all(-1) & (alpha > 0))
        a = alpha[:, None]
        gm = go[:, None]
        x = torch.where(gm, x + a * dx, x)
        y = torch.where(gm, y + a * dy, y)
        s = torch.where(gm, s + a * ds, s)
        z = torch.where(gm, z + a * dz, z)
    return x, conv


def _max_step(v: torch.Tensor, dv: torch.Tensor) -> torch.Tensor:
    """Largest a (R,) with v + a dv >= 0 (v > 0), capped at 1."""
    neg = dv < 0
    r = torch.where(neg, -v / torch.where(neg, dv, -torch.ones_like(dv)), torch.full_like(v, float("inf")))
    return r.amin(-1).clamp(max=1.0)


def _mv(A: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return torch.matmul(A, x[..., None])[..., 0]
