"""Tests of the joint-limit augmented Lagrangian (LimitPenalty): its closed-form gradient and exact Hessian
against autograd of its value, a row without a penalty term has an exactly zero Hessian, and a row's
Hessian does not depend on its batch mates."""
from __future__ import annotations

import torch
from hypothesis import HealthCheck, given, settings, strategies as st

from torchmove.generation.optim.penalty import LimitPenalty

F64 = torch.float64


class _Problem:
    """The part of a generation Problem that LimitPenalty reads: q = D u (per joint), limits per request."""

    def __init__(self, D, low, high):
        self.D, self.low, self.high = D, low, high
        self.base = torch.zeros(D.shape[:2], dtype=D.dtype)

    def constraint(self, q, idx):
        lo, hi = self.low[idx][:, None], self.high[idx][:, None]
        return torch.stack([q - hi, lo - q], -1)


def _q(D, u):
    return (D[None] * u[:, None]).sum(-1)          # (A, M, J) from u (A, J, p)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10**6), B=st.integers(1, 6), with_nu=st.booleans())
def test_hessian_and_gradient_match_autograd_and_are_per_row(seed, B, with_nu):
    g = torch.Generator().manual_seed(seed)
    M, J, p = 7, 3, 2
    D = torch.randn(M, J, p, generator=g, dtype=F64)
    u = torch.randn(B, J, p, generator=g, dtype=F64)
    q = _q(D, u)
    # every other request well inside its limits (no penalty term), the others cut by them
    inside = torch.arange(B) % 2 == 0
    span = q.abs().amax(1) + 1.0
    low = torch.where(inside[:, None], -span, -0.3 * span)
    high = torch.where(inside[:, None], span, 0.3 * span)
    prob = _Problem(D, low, high)
    pen = LimitPenalty(prob, B)
    idx = torch.arange(B)
    w = torch.rand(B, generator=g, dtype=F64) * 10 + 1
    nu = torch.zeros(B, M, J, 2, dtype=F64)
    if with_nu:
        nu = torch.where(~inside[:, None, None, None], torch.rand(B, M, J, 2, generator=g, dtype=F64), nu)
    H = pen.hessian(prob.constraint(q, idx), w, nu)
    val, gq = pen.value_and_grad(q, idx, w, nu)
    for b in range(B):
        def f(ub):
            return pen.value(_q(D, ub[None]), idx[b:b + 1], w[b:b + 1], nu[b:b + 1])[0]
        Ha = torch.autograd.functional.hessian(f, u[b])
        assert torch.allclose(H[b], Ha.reshape(J * p, J * p), rtol=1e-10, atol=1e-12)
        ub = u[b].clone().requires_grad_(True)
        (ga,) = torch.autograd.grad(pen.value(_q(D, ub[None]), idx[b:b + 1], w[b:b + 1], nu[b:b + 1]).sum(), ub)
        gu = (gq[b][:, :, None] * D).sum(0)       # chain rule q -> u
        assert torch.allclose(gu, ga, rtol=1e-10, atol=1e-12)
        assert torch.allclose(val[b], f(u[b]), rtol=1e-12, atol=1e-14)
        if inside[b]:
            assert torch.count_nonzero(H[b]) == 0
        # alone equals in the batch, bitwise
        Hb = pen.hessian(prob.constraint(q[b:b + 1], idx[b:b + 1]), w[b:b + 1], nu[b:b + 1])
        assert torch.equal(Hb[0], H[b])
    if (~inside).any():
        assert torch.count_nonzero(H[~inside]) > 0
