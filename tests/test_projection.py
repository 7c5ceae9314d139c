"""Tests of torchmove.projection against an independent brute-force active-set reference (numpy)."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st, HealthCheck

from torchmove.errors import ParameterError, ShapeError, NonFiniteError
from torchmove.generation.projection import (hyperplane_range, project_box_hyperplane,
                                  project_box_hyperplane_slab)


def reference_projection(y, a, r, lo, hi, g=None, s_lo=None, s_hi=None, tol=1e-9):
    """Exact projection by enumerating the active sets (coords at lo / hi / free, slab side).

    Returns the closest feasible candidate, or None when no candidate is feasible (empty set)."""
    p = len(y)
    best, best_d = None, np.inf
    slab_opts = [None] if g is None else [None, s_lo, s_hi]
    for pattern in itertools.product((0, 1, 2), repeat=p):
        fixed = np.array([k != 2 for k in pattern])
        x = y.copy()
        for i, k in enumerate(pattern):
            if k == 0:
                x[i] = lo[i]
            elif k == 1:
                x[i] = hi[i]
        F = ~fixed
        for sv in slab_opts:
            rows, rhs = [a], [r]
            if sv is not None:
                rows.append(g)
                rhs.append(sv)
            A = np.array(rows)
            b = np.array(rhs) - A[:, fixed] @ x[fixed]
            xc = x.copy()
            if F.any():
                AF = A[:, F]
                corr = np.linalg.pinv(AF @ AF.T) @ (AF @ y[F] - b)
                xc[F] = y[F] - AF.T @ corr
            if np.any(xc < lo - tol) or np.any(xc > hi + tol):
                continue
            if abs(a @ xc - r) > tol * (1 + abs(r)):
                continue
            if g is not None and (g @ xc < s_lo - tol or g @ xc > s_hi + tol):
                continue
            d = np.sum((xc - y) ** 2)
            if d < best_d - 1e-13:
                best, best_d = xc, d
    return best


def _case(seed, p, with_zero=False):
    rng = np.random.default_rng(seed)
    y = rng.normal(size=p) * 2
    a = rng.normal(size=p)
    if with_zero:
        a[rng.integers(p)] = 0.0
    lo = -rng.uniform(0.1, 2, size=p)
    hi = rng.uniform(0.1, 2, size=p)
    if p > 1 and rng.random() < 0.3:
        k = rng.integers(p)
        lo[k] = hi[k] = 0.0   # masked component
    smin, smax = np.minimum(a * lo, a * hi).sum(), np.maximum(a * lo, a * hi).sum()
    r = rng.uniform(smin, smax) if rng.random() < 0.85 else smax + rng.uniform(0.1, 1)
    return y, a, r, lo, hi


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10**6), p=st.integers(1, 4), with_zero=st.booleans())
def test_box_hyperplane_matches_reference(seed, p, with_zero):
    y, a, r, lo, hi = _case(seed, p, with_zero)
    t = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    out = project_box_hyperplane(t(y), t(a), t(r), t(lo), t(hi))
    ref = reference_projection(y, a, r, lo, hi)
    x = out.x.numpy()
    assert np.all(x >= lo) and np.all(x <= hi)
    if ref is None:
        assert bool(out.empty)
        # best effort: the box point closest to the hyperplane
        smin, smax = np.minimum(a * lo, a * hi).sum(), np.maximum(a * lo, a * hi).sum()
        assert abs(a @ x - np.clip(r, smin, smax)) < 1e-9
    else:
        assert not bool(out.empty)
        assert abs(a @ x - r) <= 1e-12 * (1 + abs(r) + np.abs(a).sum() * 2)
        np.testing.assert_allclose(x, ref, atol=1e-9)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10**6), p=st.integers(1, 4))
def test_box_hyperplane_slab_matches_reference(seed, p):
    y, a, r, lo, hi = _case(seed, p)
    rng = np.random.default_rng(seed + 1)
    g = rng.normal(size=p)
    c = rng.normal() * 0.5
    w = abs(rng.normal()) * 0.5
    s_lo, s_hi = c - w, c + w
    t = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    out = project_box_hyperplane_slab(t(y), t(a), t(r), t(g), t(s_lo), t(s_hi), t(lo), t(hi))
    ref = reference_projection(y, a, r, lo, hi, g, s_lo, s_hi)
    x = out.x.numpy()
    assert np.all(x >= lo) and np.all(x <= hi)
    assert torch.isfinite(out.x).all()
    if ref is None:
        assert bool(out.empty)
    else:
        assert not bool(out.empty), (out, ref)
        assert abs(a @ x - r) <= 1e-11 * (1 + abs(r))
        assert s_lo - 1e-11 <= g @ x <= s_hi + 1e-11
        assert float(out.residual) <= 1e-12
        np.testing.assert_allclose(x, ref, atol=1e-8)


def test_batched_equals_single_and_shapes():
    gen = torch.Generator().manual_seed(0)
    B, J, p = 64, 4, 4
    y = torch.randn(B, J, p, generator=gen, dtype=torch.float64) * 2
    a = torch.randn(J, p, generator=gen, dtype=torch.float64)
    g = torch.randn(J, p, generator=gen, dtype=torch.float64)
    lo = -torch.ones(J, p, dtype=torch.float64)
    hi = torch.ones(J, p, dtype=torch.float64)
    r = torch.randn(B, J, generator=gen, dtype=torch.float64)
    s_lo = torch.full((B, J), -0.3, dtype=torch.float64)
    s_hi = torch.full((B, J), 0.3, dtype=torch.float64)
    out = project_box_hyperplane_slab(y, a, r, g, s_lo, s_hi, lo, hi)
    assert out.x.shape == (B, J, p) and out.empty.shape == (B, J) and out.mu.shape == (B, J)
    for b in (0, 7, 63):
        one = project_box_hyperplane_slab(y[b:b + 1], a, r[b:b + 1], g, s_lo[b:b + 1], s_hi[b:b + 1], lo, hi)
        torch.testing.assert_close(one.x[0], out.x[b], atol=1e-13, rtol=0)
        assert torch.equal(one.empty[0], out.empty[b])
    # projection is idempotent
    again = project_box_hyperplane_slab(out.x, a, r, g, s_lo, s_hi, lo, hi)
    ok = ~out.empty
    torch.testing.assert_close(again.x[ok], out.x[ok], atol=1e-12, rtol=0)


def test_float32_and_no_nan_on_degenerate():
    y = torch.tensor([[0.5, -2.0, 3.0], [1.0, 1.0, 1.0]], dtype=torch.float32)
    a = torch.tensor([0.0, 0.0, 0.0], dtype=torch.float32)
    lo = -torch.ones(3)
    hi = torch.ones(3)
    out = project_box_hyperplane(y, a, torch.tensor([0.0, 1.0]), lo, hi)
    assert out.x.dtype == torch.float32 and torch.isfinite(out.x).all()
    assert out.empty.tolist() == [False, True]          # 0 = 0 is feasible, 0 = 1 is not
    torch.testing.assert_close(out.x[0], torch.tensor([0.5, -1.0, 1.0]))


def test_hyperplane_range():
    a = torch.tensor([1.0, -2.0], dtype=torch.float64)
    lo = torch.tensor([-1.0, -1.0], dtype=torch.float64)
    hi = torch.tensor([2.0, 1.0], dtype=torch.float64)
    mn, mx = hyperplane_range(a, lo, hi)
    assert float(mn) == -3.0 and float(mx) == 4.0


def test_bad_inputs():
    y = torch.zeros(2, 3, dtype=torch.float64)
    a = torch.ones(3, dtype=torch.float64)
    with pytest.raises(ShapeError):
        project_box_hyperplane(y, torch.ones(4, dtype=torch.float64), torch.zeros(2), -a, a)
    with pytest.raises(ParameterError):
        project_box_hyperplane(y, a, torch.zeros(2), a, -a)
    with pytest.raises(NonFiniteError):
        project_box_hyperplane(torch.full((2, 3), float("nan"), dtype=torch.float64), a, torch.zeros(2), -a, a)
    with pytest.raises(ParameterError):
        project_box_hyperplane_slab(y, a, torch.zeros(2), a, torch.ones(2), -torch.ones(2), -a, a)
    with pytest.raises(ShapeError):
        project_box_hyperplane(torch.tensor(1.0), a, torch.zeros(()), -a, a)
