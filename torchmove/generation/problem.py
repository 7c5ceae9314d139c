"""The constrained problem of one group of requests (one robot), as data, in box-normalised weights u.

For every request b (start q_s, goal q_g, joint limits [low, high]) and joint j, with ``mean``, ``b`` the
basis at the M training instants t_k (Kwon & Park 2008, Sec. III-B):

* The offset is eliminated by the start equality: ``o = q_s − mean(0) − c·b(0)``, so
  ``q(t) = q_s + mean(t) − mean(0) + c·(b(t) − b(0))`` and q(0) = q_s holds by construction.
* The goal equality is one hyperplane per joint: ``a·c = r`` with ``a = b(1) − b(0)``,
  ``r = q_g − q_s − mean(1) + mean(0)``.
* The weight box stays a box; the offset bound ``o_lo <= o <= o_hi`` becomes the slab
  ``q_s − mean(0) − o_hi <= b(0)·c <= q_s − mean(0) − o_lo``.
* The variables are the box-normalised weights ``u = c / h`` (h the half-width of the box, 1 for masked
  slots, whose bounds are [0, 0]); both optimisers keep every iterate exactly on box ∩ hyperplanes ∩ slab
  (:mod:`torchmove.generation.projection`).
* The joint limits at the M instants (linear in u) are inequalities handled by the optimisers' penalty
  (:mod:`torchmove.generation.optim.penalty`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from .projection import project_box_hyperplane_slab

__all__ = ["Problem", "build_problem", "feasibility_tol", "boundary_tol"]


def feasibility_tol(dtype: torch.dtype) -> float:
    """Joint-limit violation tolerance (rad): 1e-4 for float64, 1e-3 for float32."""
    return 1e-4 if dtype == torch.float64 else 1e-3


def boundary_tol(dtype: torch.dtype) -> float:
    """Boundary-value tolerance (rad): 1e-9 for float64, 1e-4 for float32."""
    return 1e-9 if dtype == torch.float64 else 1e-4


@dataclass
class Problem:
    """The constrained problem of one group of requests (one robot), in box-normalised weights u.

    Shapes: B requests, M instants, J joints, p components.
    """

    q_start: torch.Tensor      # (B, J)
    q_goal: torch.Tensor       # (B, J)
    low: torch.Tensor          # (B, J) limits used by the penalty (relaxed to contain the boundary values)
    high: torch.Tensor         # (B, J)
    base: torch.Tensor         # (M, J) mean(t) − mean(0)
    D: torch.Tensor            # (M, J, p) (b(t) − b(0)) * h
    scale: torch.Tensor        # (J, p) h
    lo_u: torch.Tensor         # (J, p)
    hi_u: torch.Tensor         # (J, p)
    a_u: torch.Tensor          # (J, p)
    g_u: torch.Tensor          # (J, p)
    r: torch.Tensor            # (B, J)
    s_lo: torch.Tensor         # (B, J)
    s_hi: torch.Tensor         # (B, J)
    mean0: torch.Tensor        # (J,)
    comp0: torch.Tensor        # (J, p)
    N: torch.Tensor            # (J, p, p) orthonormal basis of the goal hyperplane's directions (zero-padded)

    def q(self, u: torch.Tensor, idx: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Trajectories (A, M, J) of normalised weights u (A, J, p) for requests idx (A,) (None = all)."""
        qs = self.q_start if idx is None else self.q_start[idx]
        # per joint a (A, p) @ (p, M) product (a row's result is bitwise the same alone or in a batch)
        return qs[:, None, :] + self.base + torch.bmm(u.transpose(0, 1), self._D_jpm).permute(1, 2, 0)

    def grad_u(self, grad_q: torch.Tensor) -> torch.Tensor:
        """Gradient (A, J, p) w.r.t. u of a function of q = :meth:`q` (u), from its gradient grad_q (A, M, J)
        w.r.t. q (q is linear in u: d q_tj / d u_ji = D_tji)."""
        return torch.bmm(grad_q.permute(2, 0, 1), self._D_jmp).permute(1, 0, 2)

    def __post_init__(self):
        self._D_jpm = self.D.permute(1, 2, 0).contiguous()   # (J, p, M)
        self._D_jmp = self.D.permute(1, 0, 2).contiguous()   # (J, M, p)
        self._base_T = self.base.t().unsqueeze(-1).contiguous()   # (J, M, 1)

    # batch-last layout (J, M, A) of the fused objective (:mod:`torchmove._batch_last`)
    def q_T(self, u: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """:meth:`q` in the layout (J, M, A)."""
        return self.q_start[idx].t().unsqueeze(1) + self._base_T + torch.bmm(self._D_jmp, u.permute(1, 2, 0))

    def grad_u_T(self, grad_qT: torch.Tensor) -> torch.Tensor:
        """:meth:`grad_u` of a gradient in the layout (J, M, A); returns (A, J, p)."""
        return torch.bmm(grad_qT.transpose(1, 2), self._D_jmp).permute(1, 0, 2)

    def violation_T(self, qT: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """:meth:`violation` (A,) of trajectories in the layout (J, M, A)."""
        lo = self.low[idx].t()
        hi = self.high[idx].t()
        # the extremes over time first (two reductions over the (J, M, A) array), then the bounds
        return torch.maximum((qT.amax(1) - hi).clamp(min=0), (lo - qT.amin(1)).clamp(min=0)).amax(0)

    def project(self, u: torch.Tensor, idx: Optional[torch.Tensor] = None):
        sel = (lambda t: t) if idx is None else (lambda t: t[idx])  # noqa: E731
        return project_box_hyperplane_slab(u, self.a_u, sel(self.r), self.g_u, sel(self.s_lo), sel(self.s_hi),
                                           self.lo_u, self.hi_u)

    def violation(self, q: torch.Tensor, idx: Optional[torch.Tensor] = None) -> torch.Tensor:
        lo = self.low if idx is None else self.low[idx]
        hi = self.high if idx is None else self.high[idx]
        return torch.maximum((q - hi[:, None]).clamp(min=0), (lo[:, None] - q).clamp(min=0)).amax((-2, -1))

    def constraint(self, q: torch.Tensor, idx: Optional[torch.Tensor] = None) -> torch.Tensor:
        """g (A, M, J, 2) = (q − high, low − q); feasible where <= 0."""
        lo = self.low if idx is None else self.low[idx]
        hi = self.high if idx is None else self.high[idx]
        return torch.stack([q - hi[:, None], lo[:, None] - q], -1)

    def weights(self, u: torch.Tensor) -> torch.Tensor:
        """Full weights (B, J, p + 1): components c = u h and the offset from the start equality."""
        c = u * self.scale
        off = self.q_start - self.mean0 - (c * self.comp0).sum(-1)
        return torch.cat([c, off[..., None]], -1)


def build_problem(basis, q_start, q_goal, low, high, delta) -> Problem:
    mean_t, comp_t = basis.evaluate(None)                     # (M, J), (M, J, p) at the training instants
    lo_w, hi_w = basis.bounds(delta)
    p = comp_t.shape[-1]
    dtype = q_start.dtype
    mean_t, comp_t, lo_w, hi_w = (x.to(dtype) for x in (mean_t, comp_t, lo_w, hi_w))
    lo_c, hi_c = lo_w[:, :p], hi_w[:, :p]
    o_lo, o_hi = lo_w[:, p], hi_w[:, p]
    h = torch.maximum(lo_c.abs(), hi_c.abs())
    masked = h <= 0
    scale = torch.where(masked, torch.ones_like(h), h)
    lo_u = torch.where(masked, torch.zeros_like(h), lo_c / scale)
    hi_u = torch.where(masked, torch.zeros_like(h), hi_c / scale)
    mean0, comp0 = mean_t[0], comp_t[0]
    a = comp_t[-1] - comp0
    base = mean_t - mean0
    D = (comp_t - comp0) * scale
    r = q_goal - q_start - (mean_t[-1] - mean0)
    s_lo = q_start - mean0 - o_hi
    s_hi = q_start - mean0 - o_lo
    # the penalty's limits contain the boundary values (an infeasible boundary value is reported, and the
    # rest of the movement still respects the limits as well as it can)
    low_p = torch.minimum(low, torch.minimum(q_start, q_goal))
    high_p = torch.maximum(high, torch.maximum(q_start, q_goal))
    a_u = a * scale
    return Problem(q_start=q_start, q_goal=q_goal, low=low_p, high=high_p, base=base, D=D, scale=scale,
                   lo_u=lo_u, hi_u=hi_u, a_u=a_u, g_u=comp0 * scale, r=r, s_lo=s_lo, s_hi=s_hi,
                   mean0=mean0, comp0=comp0, N=_tangent_basis(a_u, ~masked))


def _tangent_basis(a: torch.Tensor, free: torch.Tensor) -> torch.Tensor:
    """(J, p, p): per joint an orthonormal basis (columns, zero-padded) of {v : a·v = 0, v_masked = 0}.

    Adam runs in these coordinates: a per-coordinate (sign-like) Adam step taken directly in the weights
    would mostly point across the goal hyperplane and be undone by the projection."""
    J, p = a.shape
    out = torch.zeros(J, p, p, dtype=a.dtype, device=a.device)
    eps = torch.finfo(a.dtype).eps
    for j in range(J):  # J is small (joints); done once per call
        f = free[j].nonzero().flatten()
        k = f.numel()
        if k == 0:
            continue
        af = a[j, f]
        nrm = af.norm()
        eye = torch.eye(k, dtype=a.dtype, device=a.device)
        if nrm <= eps * 10:
            basis = eye
        else:
            n = af / nrm
            P = eye - n[:, None] * n[None, :]
            U, S, _ = torch.linalg.svd(P)
            basis = U[:, : k - 1]
        out[j, f, : basis.shape[1]] = basis
    return out


def build_problem(basis, q_start, q_goal, low, high, delta) -> Problem:
    mean_t, comp_t = basis.evaluate(None)                     # (M, J), (M, J, p) at the training instants
    lo_w, hi_w = basis.bounds(delta)
    p = comp_t.shape[-1]
    dtype = q_start.dtype
    mean_t, comp_t, lo_w, hi_w = (x.to(dtype) for x in (mean_t, comp_t, lo_w, hi_w))
    lo_c, hi_c = lo_w[:, :p], hi_w[:, :p]
    o_lo, o_hi = lo_w[:, p], hi_w[:, p]
    h = torch.maximum(lo_c.abs(), hi_c.abs())
    masked = h <= 0
    scale = torch.where(masked, torch.ones_like(h), h)
    lo_u = torch.where(masked, torch.zeros_like(h), lo_c / scale)
    hi_u = torch.where(masked, torch.zeros_like(h), hi_c / scale)
    mean0, comp0 = mean_t[0], comp_t[0]
    a = comp_t[-1] - comp0
    base = mean_t - mean0
    D = (comp_t - comp0) * scale
    r = q_goal - q_start - (mean_t[-1] - mean0)
    s_lo = q_start - mean0 - o_hi
    s_hi = q_start - mean0 - o_lo
    # the penalty's limits contain the boundary values (an infeasible boundary value is reported, and the
    # rest of the movement still respects the limits as well as it can)
    low_p = torch.minimum(low, torch.minimum(q_start, q_goal))
    high_p = torch.maximum(high, torch.maximum(q_start, q_goal))
    a_u = a * scale
    return Problem(q_start=q_start, q_goal=q_goal, low=low_p, high=high_p, base=base, D=D, scale=scale,
                   lo_u=lo_u, hi_u=hi_u, a_u=a_u, g_u=comp0 * scale, r=r, s_lo=s_lo, s_hi=s_hi,
                   mean0=mean0, comp0=comp0, N=_tangent_basis(a_u, ~masked))


def _tangent_basis(a: torch.Tensor, free: torch.Tensor) -> torch.Tensor:
    """(J, p, p): per joint an orthonormal basis (columns, zero-padded) of {v : a·v = 0, v_masked = 0}.

    Adam runs in these coordinates: a per-coordinate (sign-like) Adam step taken directly in the weights
    would mostly point across the goal hyperplane and be undone by the projection."""
    J, p = a.shape
    out = torch.zeros(J, p, p, dtype=a.dtype, device=a.device)
    eps = torch.finfo(a.dtype).eps
    for j in range(J):  # J is small (joints); done once per call
        f = free[j].nonzero().flatten()
        k = f.numel()
        if k == 0:
            continue
        af = a[j, f]
        nrm = af.norm()
        eye = torch.eye(k, dtype=a.dtype, device=a.device)
        if nrm <= eps * 10:
            basis = eye
        else:
            n = af / nrm
            P = eye - n[:, None] * n[None, :]
            U, S, _ = torch.linalg.svd(P)
            basis = U[:, : k - 1]
        out[j, f, : basis.shape[1]] = basis
    return out
