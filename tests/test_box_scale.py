"""The exact batched box-widening LP (torchmove.generation.box_scale.min_box_scale) against scipy's HiGHS, on
random problems with several rows, binding slabs, masked coordinates, dependent rows and infeasible ones."""
from __future__ import annotations

import math
import os
import sys

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings, strategies as st

from torchmove.generation.box_scale import min_box_scale

sys.path.insert(0, os.path.dirname(__file__))
F64 = torch.float64


def _scipy_scale(E, e, g, s_lo, s_hi, lo, hi):
    from scipy.optimize import linprog
    k, p = E.shape
    A_ub = [np.append(np.eye(p)[i], -hi[i]) for i in range(p)] + [np.append(-np.eye(p)[i], lo[i]) for i in range(p)]
    b_ub = [0.0] * (2 * p)
    if np.isfinite(s_hi):
        A_ub.append(np.append(g, 0.0))
        b_ub.append(s_hi)
    if np.isfinite(s_lo):
        A_ub.append(np.append(-g, 0.0))
        b_ub.append(-s_lo)
    c = np.zeros(p + 1)
    c[-1] = 1.0
    res = linprog(c, A_ub=np.array(A_ub), b_ub=np.array(b_ub), A_eq=np.hstack([E, np.zeros((k, 1))]), b_eq=e,
                  bounds=[(None, None)] * p + [(0.0, None)], method="highs")
    return float(res.x[-1]) if res.status == 0 else math.inf


def _random_problem(rng, p, k, kind):
    lo = -rng.uniform(0.2, 1.5, p)
    hi = rng.uniform(0.2, 1.5, p)
    masked = rng.random(p) < 0.2
    E = rng.normal(size=(k, p))
    g = rng.normal(size=p)
    E[:, masked] = 0
    g[masked] = 0
    lo[masked] = hi[masked] = 0
    u = rng.normal(size=p) * rng.uniform(0.5, 4)          # a point the rows pass through (box often too small)
    u[masked] = 0
    e = E @ u
    c = g @ u
    w = rng.uniform(0, 0.5)
    s_lo, s_hi = c - w - rng.uniform(-1, 1) * (rng.random() < 0.5), c + w
    if rng.random() < 0.2:
        s_lo = -math.inf
    if rng.random() < 0.2:
        s_hi = math.inf
    if kind == "zero_row":                                # a free joint's row: all zero, rhs 0
        E[0] = 0
        e[0] = 0
    elif kind == "zero_row_bad":                          # a zero row that asks for a value: no box meets it
        E[0] = 0
        e[0] = 0.3
    elif kind == "duplicate":                             # a dependent row, consistent
        E[-1] = 2 * E[0]
        e[-1] = 2 * e[0]
    elif kind == "duplicate_bad":                         # a dependent row, inconsistent
        E[-1] = E[0]
        e[-1] = e[0] + 1.0
    elif kind == "slab_bad":                              # the rows fix g·u outside the slab
        g = E[0].copy()
        s_lo, s_hi = e[0] + 0.5, e[0] + 1.0
    elif kind == "no_slab_zero":                          # g = 0 and the slab excludes 0
        g = np.zeros(p)
        s_lo, s_hi = 0.1, 0.2
    return E, e, g, s_lo, s_hi, lo, hi


KINDS = ["generic", "generic", "generic", "zero_row", "zero_row_bad", "duplicate", "duplicate_bad", "slab_bad",
         "no_slab_zero"]


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10**6), p=st.integers(2, 6), k=st.integers(1, 4))
def test_min_box_scale_matches_scipy_lp(seed, p, k):
    rng = np.random.default_rng(seed)
    probs = [_random_problem(rng, p, k if kind not in ("duplicate", "duplicate_bad") else max(k, 2), kind)
             for kind in KINDS for _ in range(2)]
    kk = max(P[0].shape[0] for P in probs)
    pad = lambda E, e: (np.vstack([E, np.zeros((kk - E.shape[0], p))]), np.append(e, np.zeros(kk - e.shape[0])))  # noqa: E731
    Es, es = zip(*[pad(P[0], P[1]) for P in probs])
    t = lambda x: torch.tensor(np.array(x), dtype=F64)  # noqa: E731
    got = min_box_scale(t(Es), t(es), t([P[2] for P in probs]), t([P[3] for P in probs]), t([P[4] for P in probs]),
                        t([P[5] for P in probs]), t([P[6] for P in probs])).numpy()
    for i, (P, kind) in enumerate(zip(probs, [kd for kd in KINDS for _ in range(2)])):
        ref = _scipy_scale(Es[i], es[i], *P[2:])
        if kind.endswith("_bad"):
            assert math.isinf(ref) and math.isinf(got[i]), (kind, ref, got[i])
        elif math.isinf(ref):
            assert math.isinf(got[i]) or got[i] > 1e8, (kind, ref, got[i])
        else:
            assert got[i] == pytest.approx(ref, rel=1e-7, abs=1e-9), (kind, ref, got[i])


def test_min_box_scale_batch_shapes_and_one_row_closed_form():
    """One row, no slab: s* = r / max over the unit box of a·u (the closed form generation uses)."""
    g = torch.Generator().manual_seed(0)
    a = torch.randn(5, 3, 4, generator=g, dtype=F64)
    r = torch.randn(5, 3, generator=g, dtype=F64) * 3
    lo, hi = -torch.ones(4, dtype=F64), torch.ones(4, dtype=F64)
    inf = torch.tensor(math.inf, dtype=F64)
    s = min_box_scale(a[..., None, :], r[..., None], torch.zeros(4, dtype=F64), -inf, inf, lo, hi)
    assert s.shape == (5, 3)
    torch.testing.assert_close(s, r.abs() / a.abs().sum(-1), rtol=1e-13, atol=0)
    # batch independence: one problem alone gives the same number as in the batch
    one = min_box_scale(a[2:3, 1:2, None, :], r[2:3, 1:2, None], torch.zeros(4, dtype=F64), -inf, inf, lo, hi)
    assert float(one[0, 0]) == float(s[2, 1])


def test_minimal_box_scale_uses_no_scipy_and_meets_the_rows(monkeypatch):
    """Problem-level: with via rows the widened box meets them (the projection finds the set non-empty)."""
    from test_generation import FakePrimitive, _fake_requests  # noqa: F401
    from torchmove.generation import build_problem
    from torchmove.generation.problem import minimal_box_scale
    from torchmove.generation.projection import project_box_rows_slab
    monkeypatch.setitem(sys.modules, "scipy.optimize", None)   # importing scipy.optimize now fails
    prim = FakePrimitive()
    qs, qg = _fake_requests(6, seed=3)
    B, J = qs.shape
    t = torch.tensor([0.3, 0.7], dtype=F64)
    g = torch.Generator().manual_seed(1)
    vq = (qs[:, None] + (qg - qs)[:, None] * t[None, :, None]
          + 1.5 * torch.randn(B, 2, J, generator=g, dtype=F64))
    vq[0, 0, 1] = float("nan")
    prob = build_problem(prim.basis, qs, qg, qs - 10, qs + 10, 0.3, t, vq)
    s = minimal_box_scale(prob)
    assert s.shape == (B, J) and bool((s >= 1).all()) and bool(torch.isfinite(s).all())
    assert bool((s > 1).any())
    E, e = prob.rows()
    u0 = torch.zeros(B, J, prob.lo_u.shape[-1], dtype=F64)
    sc = s[..., None]
    empty = project_box_rows_slab(u0, E, e, prob.g_u, prob.s_lo, prob.s_hi, prob.lo_u * sc, prob.hi_u * sc).empty
    assert not bool(empty.any())
    small = project_box_rows_slab(u0, E, e, prob.g_u, prob.s_lo, prob.s_hi, prob.lo_u * (sc / (1 + 1e-6)),
                                  prob.hi_u * (sc / (1 + 1e-6))).empty
    assert bool(small[s > 1 + 1e-6].all())   # and it is the smallest such factor
