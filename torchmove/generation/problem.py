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
* A joint-space via-point ``q_j(t_v) = q_v`` is one more equality row per joint:
  ``(b(t_v) − b(0))·c = q_v − q_s − mean(t_v) + mean(0)`` (a joint left free at t_v, NaN in the request,
  has an all-zero row). Without via-points the goal row alone has the closed-form projection.
* An end velocity (paper eq. 4: dq/dt given at t = 0 and t = 1, with respect to normalised time) is one
  more row per joint and end: ``b'(t)·c = dq_t − mean'(t)`` (the offset does not enter; NaN: free, an
  all-zero row). The rows after the goal row are the via-point rows, then the start and goal velocity rows
  (``via_E`` / ``via_e`` hold them all; :attr:`Problem.n_via` counts them).
* The joint limits at the M instants (linear in u) are inequalities handled by the optimisers' penalty
  (:mod:`torchmove.generation.optim.penalty`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from ..kinematics import traj as _traj
from .box_scale import min_box_scale
from .projection import hyperplane_range, project_box_hyperplane_slab, project_box_rows_slab

__all__ = ["Problem", "build_problem", "minimal_box_scale", "feasibility_tol", "boundary_tol"]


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
    N: torch.Tensor            # (J, p, p) orthonormal basis of the goal hyperplane's directions (zero-padded);
                               # (B, J, p, p) projectors onto the directions that keep every row with via-points
    via_t: Optional[torch.Tensor] = None   # (V,) normalised times of the via-points
    via_q: Optional[torch.Tensor] = None   # (B, V, J) their joint values (NaN: joint free at that time)
    via_E: Optional[torch.Tensor] = None   # (B, J, V, p) their equality rows in u (zero where free)
    via_e: Optional[torch.Tensor] = None   # (B, J, V) right-hand sides
    # (via_E / via_e: the via-point rows, then the end-velocity rows when dq_start / dq_goal are given)
    dq_start: Optional[torch.Tensor] = None   # (B, J) dq/dt at t = 0 (rad per unit normalised time; NaN: free)
    dq_goal: Optional[torch.Tensor] = None    # (B, J) dq/dt at t = 1
    box_scale: Optional[torch.Tensor] = None   # (B,) factor widening each request's weight box (None: 1)

    def rows_of(self, idx: torch.Tensor) -> "Problem":
        """The problem of the requests idx (A,) alone (every per-request field sliced; shared ones kept)."""
        B = self.r.shape[0]
        kw = {}
        for f in self.__dataclass_fields__:
            v = getattr(self, f)
            per_request = torch.is_tensor(v) and v.dim() > 0 and v.shape[0] == B and f not in _SHARED
            if f == "N":
                per_request = v.dim() == 4
            kw[f] = v[idx] if per_request else v
        return Problem(**kw)

    def box(self, idx: Optional[torch.Tensor] = None):
        """The weight box (lo, hi) in u of the requests idx: (J, p) each, or (A, J, p) once widened."""
        if self.box_scale is None:
            return self.lo_u, self.hi_u
        s = (self.box_scale if idx is None else self.box_scale[idx])[:, None, None]
        return self.lo_u * s, self.hi_u * s

    @property
    def n_via(self) -> int:
        """The number of equality rows after the goal row (via-points and end velocities)."""
        return 0 if self.via_E is None else int(self.via_E.shape[-2])

    def rows(self, idx: Optional[torch.Tensor] = None):
        """Every equality row of the requests idx: E (A, J, k, p) and e (A, J, k), the goal row first."""
        r = self.r if idx is None else self.r[idx]
        E = self.a_u[None, :, None, :].expand(r.shape[0], -1, 1, -1)
        if self.n_via == 0:
            return E, r[..., None]
        vE = self.via_E if idx is None else self.via_E[idx]
        ve = self.via_e if idx is None else self.via_e[idx]
        return torch.cat([E, vE], -2), torch.cat([r[..., None], ve], -1)

    def tangent(self, idx: torch.Tensor) -> torch.Tensor:
        """:attr:`N` for the requests idx (shared without via-points)."""
        return self.N if self.N.dim() == 3 else self.N[idx]

    def q(self, u: torch.Tensor, idx: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Trajectories (A, M, J) of normalised weights u (A, J, p) for requests idx (A,) (None = all)."""
        qs = self.q_start if idx is None else self.q_start[idx]
        # the sum over the p components written out (element-wise operations only: a row's result is bitwise
        # the same alone or in a batch, which a matrix product whose size is the batch does not guarantee)
        D = self.D
        acc = u[:, None, :, 0] * D[:, :, 0]
        for i in range(1, D.shape[-1]):
            acc = acc + u[:, None, :, i] * D[:, :, i]
        return (qs[:, None, :] + self.base) + acc

    def grad_u(self, grad_q: torch.Tensor) -> torch.Tensor:
        """Gradient (A, J, p) w.r.t. u of a function of q = :meth:`q` (u), from its gradient grad_q (A, M, J)
        w.r.t. q (q is linear in u: d q_tj / d u_ji = D_tji)."""
        # a sum over the contiguous last dimension (the M instants), the same for every row
        return (_standard(grad_q.transpose(1, 2))[:, :, None, :] * self._D_jpm).sum(-1)

    def __post_init__(self):
        self._D_jpm = self.D.permute(1, 2, 0).contiguous()   # (J, p, M)
        self._D_jmp = self.D.permute(1, 0, 2).contiguous()   # (J, M, p)
        self._base_T = self.base.t().unsqueeze(-1).contiguous()   # (J, M, 1)
        self._base_jm = self._base_T[..., 0]                      # (J, M)

    def _fast(self, t: torch.Tensor) -> bool:
        """Whether q_T / grad_u_T of t take the C++ passes (kinematics.traj)."""
        return t.dtype == self.D.dtype == self.q_start.dtype and t.device == self.D.device and _traj.available(t) \
            and not self.D.requires_grad

    # batch-last layout (J, M, A) of the fused objective (:class:`torchmove.generation.objective.FusedObjective`)
    def q_T(self, u: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """:meth:`q` in the layout (J, M, A) (one C++ pass where :mod:`torchmove.kinematics.traj` applies; the
        same sum per element, row-independent either way)."""
        if self._fast(u):
            return _traj.q_T(u, self._D_jmp, self._base_jm, self.q_start[idx])
        uT = u.permute(1, 2, 0)                                   # (J, p, A)
        D = self._D_jmp                                           # (J, M, p)
        acc = D[:, :, 0, None] * uT[:, None, 0, :]
        for i in range(1, D.shape[-1]):                           # element-wise (row-independent, see q)
            acc = acc + D[:, :, i, None] * uT[:, None, i, :]
        return (self.q_start[idx].t().unsqueeze(1) + self._base_T) + acc

    def grad_u_T(self, grad_qT: torch.Tensor) -> torch.Tensor:
        """:meth:`grad_u` of a gradient in the layout (J, M, A); returns (A, J, p)."""
        if self._fast(grad_qT):
            return _traj.grad_u_T(grad_qT, self._D_jmp)
        # the sum over the M instants as a reduction over the contiguous last dimension (row-independent)
        return (_standard(grad_qT.permute(2, 0, 1))[:, :, None, :] * self._D_jpm).sum(-1)

    def violation_T(self, qT: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """:meth:`violation` (A,) of trajectories in the layout (J, M, A)."""
        lo = self.low[idx].t()
        hi = self.high[idx].t()
        # the extremes over time first (two reductions over the (J, M, A) array), then the bounds
        return torch.maximum((qT.amax(1) - hi).clamp(min=0), (lo - qT.amin(1)).clamp(min=0)).amax(0)

    def project(self, u: torch.Tensor, idx: Optional[torch.Tensor] = None):
        """Euclidean projection of u (A, J, p) onto box ∩ equality rows ∩ offset slab, per (request, joint).
        Where a joint's via rows cannot be met (``empty``), its point is the projection with the goal row
        alone (best effort: the boundary values still hold)."""
        sel = (lambda t: t) if idx is None else (lambda t: t[idx])  # noqa: E731
        lo, hi = self.box(idx)
        if self.n_via == 0:
            return project_box_hyperplane_slab(u, self.a_u, sel(self.r), self.g_u, sel(self.s_lo),
                                               sel(self.s_hi), lo, hi)
        E, e = self.rows(idx)
        out = project_box_rows_slab(u, E, e, self.g_u, sel(self.s_lo), sel(self.s_hi), lo, hi)
        if bool(out.empty.any()):
            goal = project_box_hyperplane_slab(u, self.a_u, sel(self.r), self.g_u, sel(self.s_lo),
                                               sel(self.s_hi), lo, hi)
            out = out._replace(x=torch.where(out.empty[..., None], goal.x, out.x))
        return out

    def unreachable_vias(self) -> torch.Tensor:
        """(B, J) bool: joints whose via-point and end-velocity rows the weight box cannot meet together with
        the goal and the offset bound, where the goal alone can be met (the set is empty, not the goal's)."""
        if self.n_via == 0:
            return torch.zeros_like(self.r, dtype=torch.bool)
        u = torch.zeros_like(self.D[0]).expand(self.r.shape[0], -1, -1)
        E, e = self.rows()
        lo, hi = self.box()
        both = project_box_rows_slab(u, E, e, self.g_u, self.s_lo, self.s_hi, lo, hi).empty
        goal = project_box_hyperplane_slab(u, self.a_u, self.r, self.g_u, self.s_lo, self.s_hi, lo, hi).empty
        return both & ~goal

    def via_error(self, u: torch.Tensor, idx: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Max |row residual| (A,) of the rows after the goal row at u (A, J, p) (via-points: rad; end
        velocities: rad per unit normalised time; 0 without such rows)."""
        if self.n_via == 0:
            return torch.zeros(u.shape[0], dtype=u.dtype, device=u.device)
        E, e = self.rows(idx)
        return ((E[..., 1:, :] * u[..., None, :]).sum(-1) - e[..., 1:]).abs().flatten(1).amax(-1)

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


def _standard(x: torch.Tensor) -> torch.Tensor:
    """x copied into the standard row-major strides (``contiguous()`` keeps the strides of a size-1 dimension
    as they are, and with a batch of one those odd strides change the order of a later reduction: the same
    request would round differently alone than in a batch)."""
    return torch.empty(x.shape, dtype=x.dtype, device=x.device).copy_(x)


_SHARED = ("base", "D", "scale", "lo_u", "hi_u", "a_u", "g_u", "mean0", "comp0", "via_t")


def build_problem(basis, q_start, q_goal, low, high, delta, via_t: Optional[torch.Tensor] = None,
                  via_q: Optional[torch.Tensor] = None, dq_start: Optional[torch.Tensor] = None,
                  dq_goal: Optional[torch.Tensor] = None) -> Problem:
    """The :class:`Problem` of requests q_start, q_goal, low, high (B, J) (rad) with the weight box margin
    ``delta``, and optionally via-points at normalised times via_t (V,) with values via_q (B, V, J) (NaN:
    that joint is free at that time) and end velocities dq_start, dq_goal (B, J) (rad per unit normalised
    time; NaN: free)."""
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
    N = _tangent_basis(a_u, ~masked)
    Es, es = [], []
    if via_t is not None and via_t.numel() > 0:
        mean_v, comp_v = basis.evaluate(via_t)                # (V, J), (V, J, p)
        mean_v, comp_v = mean_v.to(dtype), comp_v.to(dtype)
        rhs = via_q - q_start[:, None, :] - (mean_v - mean0)  # (B, V, J)
        Es.append(((comp_v - comp0) * scale).transpose(0, 1))  # (J, V, p)
        es.append((via_q, rhs))                             # (B, V, J) each: values, right-hand sides
    for t_end, dq in ((0.0, dq_start), (1.0, dq_goal)):
        if dq is not None:
            mean_d, comp_d = basis.evaluate(torch.tensor([t_end], dtype=basis.dtype, device=basis.device),
                                            derivative=1)     # (1, J), (1, J, p)
            Es.append((comp_d.to(dtype) * scale).transpose(0, 1))            # (J, 1, p)
            es.append((dq[:, None, :], dq[:, None, :] - mean_d.to(dtype)))    # (B, 1, J) each
    vE = ve = None
    if Es:
        rows = torch.cat(Es, 1)                               # (J, k - 1, p)
        val = torch.cat([v for v, _ in es], 1)                # (B, k - 1, J): the requested values
        rhs = torch.cat([r_ for _, r_ in es], 1)
        on = torch.isfinite(val).transpose(1, 2)              # (B, J, k - 1)
        vE = torch.where(on[..., None], rows, torch.zeros_like(rows))
        ve = torch.where(on, rhs.transpose(1, 2), torch.zeros_like(on, dtype=dtype))
        N = _row_projector(torch.cat([a_u[None, :, None, :].expand(vE.shape[0], -1, 1, -1), vE], -2), ~masked)
    return Problem(q_start=q_start, q_goal=q_goal, low=low_p, high=high_p, base=base, D=D, scale=scale,
                   lo_u=lo_u, hi_u=hi_u, a_u=a_u, g_u=comp0 * scale, r=r, s_lo=s_lo, s_hi=s_hi,
                   mean0=mean0, comp0=comp0, N=N, via_t=via_t, via_q=via_q, via_E=vE, via_e=ve,
                   dq_start=dq_start, dq_goal=dq_goal)


def minimal_box_scale(problem: Problem) -> torch.Tensor:
    """(B, J): per request and joint the smallest factor s >= 1 such that the weight box scaled by s (about
    0) meets the joint's equality rows (goal, via-points) and offset bound; 1 where the box already does,
    inf where no box does (a factor above 1 carries a 1e-9 relative margin). One goal row has the closed
    form ``s = r / max_box(a·u)`` (or ``r / min_box`` for r < 0); where the offset bound makes that factor
    too small, and wherever there are more rows (via-points, end velocities), the small linear program
    ``min s  s.t.  E u = e, s_lo <= g·u <= s_hi, s lo <= u <= s hi`` is solved exactly, batched over the
    (request, joint) pairs (:func:`~torchmove.generation.box_scale.min_box_scale`)."""
    lo, hi = problem.lo_u, problem.hi_u
    B, J = problem.r.shape
    dtype = problem.r.dtype
    ones = torch.ones(B, J, dtype=dtype, device=lo.device)
    E, e = problem.rows()
    if problem.n_via > 0:   # more rows than the goal's: the LP for every (request, joint) at once
        s = min_box_scale(E, e, problem.g_u, problem.s_lo, problem.s_hi, lo, hi)
        return torch.where(s > 1, s * (1 + 1e-9), ones)
    u0 = torch.zeros(B, J, lo.shape[-1], dtype=dtype, device=lo.device)

    def empty_at(scale):
        sc = scale[..., None]
        return project_box_hyperplane_slab(u0, problem.a_u, problem.r, problem.g_u, problem.s_lo,
                                           problem.s_hi, lo * sc, hi * sc).empty

    empty = empty_at(ones)
    if not bool(empty.any()):
        return ones
    smin, smax = hyperplane_range(problem.a_u, lo, hi)                   # (J,) a·u over the unit box
    r = problem.r
    tiny = torch.finfo(dtype).tiny
    s1 = torch.where(r > 0, r / torch.where(smax > tiny, smax, torch.full_like(smax, tiny)),
                     torch.where(r < 0, r / torch.where(smin < -tiny, smin, torch.full_like(smin, -tiny)),
                                 torch.ones_like(r)))
    s1 = torch.where(empty, s1.clamp(min=1.0) * (1 + 1e-9), ones)
    still = empty_at(torch.where(torch.isfinite(s1), s1, ones)) & empty
    if bool(still.any()):
        s1 = s1.clone()
        b, j = still.nonzero().unbind(-1)
        lp = min_box_scale(E[b, j], e[b, j], problem.g_u[j], problem.s_lo[b, j], problem.s_hi[b, j], lo[j], hi[j])
        s1[b, j] = lp.clamp(min=1.0) * (1 + 1e-9)
    return torch.where(empty, s1, ones)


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


def _row_projector(E: torch.Tensor, free: torch.Tensor) -> torch.Tensor:
    """(B, J, p, p): per request and joint the orthogonal projector onto {v : E v = 0, v_masked = 0} for
    rows E (B, J, k, p) (Adam's coordinates with via-points)."""
    f = free.to(E.dtype)
    Ef = E * f[..., None, :]
    P = torch.diag_embed(f).expand(E.shape[0], -1, -1, -1)
    G = torch.linalg.pinv(Ef @ Ef.transpose(-1, -2), hermitian=True)
    return P - Ef.transpose(-1, -2) @ G @ Ef
