"""The position-only forward-kinematics kernel (product of exponentials) with its analytic backward.

Every joint that moves with ``q`` (the active joints, and mimic joints that follow an active master) is a
:class:`Stage` ``k`` with, in the base frame at the zero configuration, its origin ``o_k``, its unit axis
``w_k`` and the constant vector ``c_k = o_{k+1} - o_k`` to the next stage (the last one to the end link).
Fixed joints and held movable joints are folded into those constants in float64 (:mod:`.chain`). Then ::

    fk(q) = R_1 (c_1 + R_2 (c_2 + ... + R_K c_K))          R_k = exp(phi_k [w_k]x),  phi_k = m_k q_src(k) + b_k

evaluated from the end link inwards on the position vector only (no 4x4 matrices), with one tensor per
coordinate and the Python-float constants pruned where they are zero (an axis-aligned joint costs a plane
rotation). The backward pass is analytic: with ``v_k`` the inward vector after stage ``k`` and
``g_k = (R_1 ... R_{k-1})^T g``, ``dL/dphi_k = g_k . (w_k x v_k)`` (revolute) or ``g_k . w_k`` (prismatic).
All batch dimensions are flattened; there is no Python loop over the batch.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import torch

__all__ = ["Stage", "PositionKernel", "FKFunction", "stack3"]


@dataclass(frozen=True)
class Stage:
    """One joint that moves with q: constants in the base frame at the zero configuration (float64)."""

    joint: str
    revolute: bool
    w: tuple  # unit axis
    origin: tuple  # o_k, base frame, relative to the first moving joint (the shoulder)
    c: tuple  # o_{k+1} - o_k (last stage: end link - o_K)
    src: int  # index of the active joint (column of q) driving it
    m: float = 1.0  # phi = m * q[src] + b
    b: float = 0.0
    aligned: Optional[tuple] = None  # (k, sign, i, j) when w = sign * e_k

    @property
    def direct(self) -> bool:
        return self.m == 1.0 and self.b == 0.0


class PositionKernel:
    """Position-only FK over stages on transposed joint values ``qT`` of shape (dof, N); no input checks."""

    def __init__(self, stages: Sequence[Stage], dof: int):
        self.stages = tuple(stages)
        self.dof = dof

    def forward(self, qT: torch.Tensor, save: bool = False):
        """The 3 coordinates (each an (N,) tensor or a float) and, if ``save``, what :meth:`backward` needs."""
        C = torch.cos(qT)
        S = torch.sin(qT)
        v = [0.0, 0.0, 0.0]
        saved = []
        for st in reversed(self.stages):
            v = [_lin([(1.0, v[a])], st.c[a]) for a in range(3)]
            ph, c, s = _angles(qT, C, S, st)
            if st.revolute:
                v = _rotate(v, st, c, s)
            else:
                v = [_lin([(1.0, v[a]), (st.w[a], ph)]) for a in range(3)]
            if save:
                saved.append((c, s, v))
        saved.reverse()
        return v, saved

    def backward(self, saved, g):
        """``g``: list of 3 (N,) tensors (dL/dp). Returns dL/dq as a (dof, N) tensor."""
        N = g[0].shape[0]
        contrib: list = [None] * self.dof
        K = len(self.stages)
        for k, st in enumerate(self.stages):
            c, s, v = saved[k]
            if st.revolute:
                if st.aligned is not None:
                    _, sig, i, j = st.aligned
                    t = _mac(_mac(None, g[j], v[i], sig), g[i], v[j], -sig)
                else:
                    w = st.w
                    cr = [_lin([(w[1], v[2]), (-w[2], v[1])]),
                          _lin([(w[2], v[0]), (-w[0], v[2])]),
                          _lin([(w[0], v[1]), (-w[1], v[0])])]
                    t = None
                    for a in range(3):
                        t = _mac(t, g[a], cr[a])
            else:
                t = _lin([(st.w[a], g[a]) for a in range(3)])
                t = None if not isinstance(t, torch.Tensor) else t
            if t is not None:
                if st.m != 1.0:
                    t = t * st.m
                contrib[st.src] = t if contrib[st.src] is None else contrib[st.src] + t
            if st.revolute and k < K - 1:
                g = _rotate(g, st, c, s, sgn=-1.0)
                g = [x if isinstance(x, torch.Tensor) else torch.full((N,), x, dtype=g[0].dtype,
                                                                       device=g[0].device) for x in g]
        ref = g[0]
        rows = [r if r is not None else torch.zeros_like(ref) for r in contrib]
        return torch.stack(rows, 0)


class FKFunction(torch.autograd.Function):
    """FK (N, dof) -> (N, 3) through a kernel's forward and backward (for :class:`PositionKernel` the
    geometric Jacobian applied to the incoming gradient). Second derivatives (``create_graph=True``)
    differentiate the kernel's forward with plain autograd instead."""

    @staticmethod
    def forward(ctx, q2: torch.Tensor, kernel):  # q2 (N, dof)
        qT = q2.t().contiguous()
        v, saved = kernel.forward(qT, save=True)
        ctx.kernel = kernel
        ctx.fk_saved = saved
        ctx.save_for_backward(q2)
        return stack3(v, qT)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        kernel = ctx.kernel
        (q2,) = ctx.saved_tensors
        if torch.is_grad_enabled():  # create_graph=True: differentiate the plain kernel instead
            with torch.enable_grad():
                v, _ = kernel.forward(q2.t())
                p = stack3(v, q2.t())
                (gq,) = torch.autograd.grad(p, q2, grad_out, create_graph=True)
            return gq, None
        gT = grad_out.t().contiguous()
        dq = kernel.backward(ctx.fk_saved, [gT[0], gT[1], gT[2]])
        return dq.t(), None


def stack3(v, like: torch.Tensor) -> torch.Tensor:
    """(N, 3) from 3 coordinates (tensors or floats), dtype/device of ``like`` ((dof, N))."""
    N = like.shape[-1]
    cols = [x if isinstance(x, torch.Tensor) else torch.full((N,), float(x), dtype=like.dtype, device=like.device)
            for x in v]
    return torch.stack(cols, dim=-1)


# ------------------------------------------------------------------------------------------ private helpers
def _angles(qT, C, S, st: Stage):
    if st.direct:
        return qT[st.src], C[st.src], S[st.src]
    ph = qT[st.src] * st.m
    if st.b != 0.0:
        ph = ph + st.b
    return ph, torch.cos(ph), torch.sin(ph)


def _rotate(v, st: Stage, c, s, sgn=1.0):
    """Rotate the 3-vector ``v`` (tensors or floats) by the angle with cosine ``c`` and sine ``sgn * s``."""
    if st.aligned is not None:
        _, sig, i, j = st.aligned
        sig = sig * sgn
        vi, vj = v[i], v[j]
        out = list(v)
        out[i] = _fin(_mac(_mac(None, c, vi), s, vj, -sig))
        out[j] = _fin(_mac(_mac(None, s, vi, sig), c, vj))
        return out
    w = st.w
    d = _lin([(w[a], v[a]) for a in range(3)])
    cr = [_lin([(w[1], v[2]), (-w[2], v[1])]),
          _lin([(w[2], v[0]), (-w[0], v[2])]),
          _lin([(w[0], v[1]), (-w[1], v[0])])]
    out = []
    for a in range(3):
        u = _lin([(1.0, v[a]), (-w[a], d)])
        r = _fin(_mac(_mac(None, c, u), s, cr[a], sgn))
        out.append(_lin([(1.0, r), (w[a], d)]))
    return out


def _mac(acc, x, y, coeff=1.0):
    """``acc + coeff * x * y`` for a tensor ``x`` and a tensor-or-float ``y``; ``acc`` may be None (= 0)."""
    if not isinstance(y, torch.Tensor):
        k = coeff * y
        if k == 0.0:
            return acc
        if acc is None:
            return x * k
        return torch.add(acc, x, alpha=k)
    if acc is None:
        return x * y if coeff == 1.0 else torch.mul(x, y).mul_(coeff)
    return torch.addcmul(acc, x, y, value=coeff)


def _fin(acc):
    return 0.0 if acc is None else acc


def _lin(terms, const=0.0):
    """``const + sum(coef * t)`` over (coef, tensor-or-float) pairs, skipping zero coefficients."""
    acc = None
    for coef, t in terms:
        if coef == 0.0:
            continue
        if not isinstance(t, torch.Tensor):
            const += coef * t
        elif acc is None:
            acc = t if coef == 1.0 else t * coef
        else:
            acc = torch.add(acc, t, alpha=coef)
    if acc is None:
        return const
    if const != 0.0:
        acc = acc + const
    return acc
