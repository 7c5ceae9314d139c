"""Joint limits are met wherever some movement in the (widened) weight box meets them (issue 11), and a
"limits_violated" reason says which of the two it is: no movement in the box meets them, or the optimiser
missed one. The oracle is an exact LP per (request, joint) (torchmove.generation.feasible), itself checked
here against sampled points of the constraint set."""
from __future__ import annotations

import math
import pathlib
import sys

import pytest
import torch
from hypothesis import HealthCheck, given, settings, strategies as st

from torchmove.generation import build_problem, feasibility_tol, generate
from torchmove.generation.feasible import _joint_lp, interior_point, least_violation, reachable_range

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from test_generation import FakePrimitive, FakeRobot, hand_raise, hand_raise_requests  # noqa: E402,F401

F64 = torch.float64


def _fake_problem(seed, B=4, width=0.6):
    """Fake-basis requests whose limits lie a random distance (up to ``width``) outside their boundary values."""
    g = torch.Generator().manual_seed(seed)
    prim = FakePrimitive()
    qs = torch.rand(B, 3, generator=g, dtype=F64) * 0.4 - 0.2
    qg = qs + 0.3
    lo = torch.minimum(qs, qg) - width * torch.rand(B, 3, generator=g, dtype=F64)
    hi = torch.maximum(qs, qg) + width * torch.rand(B, 3, generator=g, dtype=F64)
    return prim, qs, qg, torch.stack([lo, hi], -1), build_problem(prim.basis, qs, qg, lo, hi, 0.3)


def _joint_violation(problem, u):
    """(A, J) max violation over time of each joint's limits at u (A, J, p)."""
    q = problem.q(u)
    return torch.maximum(q - problem.high[:, None], problem.low[:, None] - q).clamp(min=0).amax(1)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10**6), width=st.floats(0.0, 1.0))
def test_least_violation_is_attained_and_no_point_of_the_set_does_better(seed, width):
    _, _, _, _, prob = _fake_problem(seed, width=width)
    lv = least_violation(prob)                                               # (B, J)
    B, J = lv.shape
    # the LP's minimiser is in the constraint set and attains the value
    u_star = torch.zeros(B, J, 3, dtype=F64)
    for b in range(B):
        for j in range(J):
            t, uj = _joint_lp(prob, b, j, 0.0)
            assert t == pytest.approx(float(lv[b, j]), abs=1e-12)
            u_star[b, j] = torch.as_tensor(uj)
    lo, hi = prob.box()
    assert bool((u_star >= lo - 1e-9).all()) and bool((u_star <= hi + 1e-9).all())
    E, e = prob.rows()
    assert float(((E * u_star[..., None, :]).sum(-1) - e).abs().max()) <= 1e-8
    torch.testing.assert_close(_joint_violation(prob, u_star), lv, atol=1e-7, rtol=0)
    # random points of box ∩ rows ∩ slab never violate less than the LP's least violation
    g = torch.Generator().manual_seed(seed)
    for _ in range(5):
        y = lo + (hi - lo) * torch.rand(B, J, 3, generator=g, dtype=F64)
        pr = prob.project(y)
        assert not bool(pr.empty.any())
        assert bool((_joint_violation(prob, pr.x) >= lv - 1e-9).all())
    # the interior point meets a joint's limits exactly where the least violation is 0
    u_in, margin = interior_point(prob, torch.arange(B))
    assert bool(((margin <= 1e-9) == (lv <= 1e-9)).all())
    assert bool((_joint_violation(prob, u_in)[margin <= 0] <= 1e-7).all())


@pytest.mark.parametrize("t_min", [0.0, -math.inf])
@pytest.mark.parametrize("unreachable", [False, True])
def test_block_lp_of_all_pairs_equals_one_lp_per_pair(monkeypatch, t_min, unreachable):
    """The pairs' programmes solved as one block-diagonal LP give each pair's own optimum (value and
    minimiser); where one pair's set is empty (a goal the strict box cannot reach) the block LP has none and
    every pair is solved on its own, that pair with t = inf."""
    import torchmove.generation.feasible as fz
    prim, qs, qg, lim, prob = _fake_problem(11, B=5, width=0.3)
    if unreachable:   # joint 1 of every request: a goal 2 rad away, which the box cannot reach
        prob = build_problem(prim.basis, qs, qg + torch.tensor([0.0, 2.0, 0.0], dtype=F64), lim[..., 0],
                             lim[..., 1] + 3.0, 0.3)
    pairs = [(b, j) for b in range(5) for j in range(3)]
    alone = [_joint_lp(prob, b, j, t_min) for b, j in pairs]
    calls = []
    solve = fz._solve_lp
    monkeypatch.setattr(fz, "_solve_lp", lambda *a: calls.append(a[1].shape[0]) or solve(*a))
    batched = fz._joint_lps(prob, pairs, t_min)
    assert len(calls) == (1 + len(pairs) if unreachable else 1)
    assert calls[0] == sum(_ for _ in [fz._joint_lp_parts(prob, b, j, t_min)[1].shape[0] for b, j in pairs])
    for (b_, j_), (t1, u1), (t2, u2) in zip(pairs, alone, batched):
        if math.isfinite(t1):
            assert t2 == pytest.approx(t1, abs=1e-9)
            # the minimiser need not be unique: the block LP's attains the pair's value
            uj = torch.as_tensor(u2, dtype=F64)
            qj = prob.q_start[b_, j_] + prob.base[:, j_] + prob.D[:, j_] @ uj
            margin = float(torch.maximum(qj - prob.high[b_, j_], prob.low[b_, j_] - qj).max())
            assert max(margin, t_min) == pytest.approx(t2, abs=1e-7)
            lo_b, hi_b = prob.box(torch.tensor([b_]))
            lo_b, hi_b = (lo_b[0, j_], hi_b[0, j_]) if lo_b.dim() == 3 else (lo_b[j_], hi_b[j_])
            assert bool((uj >= lo_b - 1e-9).all()) and bool((uj <= hi_b + 1e-9).all())
        else:
            assert t2 == t1
    if unreachable:
        assert all(math.isinf(t) for (b, j), (t, _) in zip(pairs, batched) if j == 1)
    # least_violation and the block LP agree
    lv = least_violation(prob)
    want = torch.tensor([t for t, _ in (alone if t_min == 0 else [_joint_lp(prob, b, j, 0.0) for b, j in pairs])],
                        dtype=F64).reshape(5, 3)
    torch.testing.assert_close(lv, want, atol=1e-9, rtol=0)


def test_reachable_range_brackets_every_point_of_the_set():
    prim, _, _, _, prob = _fake_problem(3)
    t = 0.37
    rr = reachable_range(prob, prim.basis, t)                               # (B, J, 2)
    g = torch.Generator().manual_seed(0)
    lo, hi = prob.box()
    y = lo + (hi - lo) * torch.rand(64, *prob.r.shape, 3, generator=g, dtype=F64)
    vals = []
    for k in range(64):
        u = prob.project(y[k]).x
        w = prob.weights(u)
        vals.append(prim.basis.trajectory(w, t=torch.tensor([t], dtype=F64))[:, 0])   # (B, J)
    vals = torch.stack(vals)
    assert bool((vals >= rr[..., 0] - 1e-9).all()) and bool((vals <= rr[..., 1] + 1e-9).all())
    assert bool((rr[..., 1] - rr[..., 0] > 1e-3).all())


def test_limits_violated_reason_says_no_movement_in_the_box_meets_them():
    """Limits that no weights reach: the reason says so and gives the least violation the LP finds."""
    prim, robot = FakePrimitive(), FakeRobot()
    qs, qg = torch.zeros(2, 3, dtype=F64), torch.full((2, 3), 0.3, dtype=F64)
    lim = torch.tensor([[-3.0, 3.0]] * 3, dtype=F64).repeat(2, 1, 1)
    lim[1, 1] = torch.tensor([-1e-3, 0.301])        # j1 must stay in [0, 0.3]: the fake basis cannot
    res = generate(prim, robot, qs, qg, joint_limits=lim)
    assert res.status[0] == "ok" and res.status[1] == "limits_violated"
    prob = build_problem(prim.basis, qs, qg, lim[..., 0], lim[..., 1], 0.3)
    lv = float(least_violation(prob, torch.tensor([1]))[0, 1])
    assert lv > feasibility_tol(F64)
    assert "no movement in the weight box meets the limits of joint 'j1'" in res.reason[1]
    assert f"{lv:.3g} rad" in res.reason[1]
    assert float(res.limit_violation[1]) >= lv - 1e-9


def test_limits_violated_reason_names_a_miss_when_a_movement_in_the_box_meets_them(monkeypatch):
    """Cut the optimiser short (steps=2, the exact limit repair switched off) on requests the LP says are
    feasible: the reason says it missed."""
    import torchmove.generation.optim.quasi_newton as qn
    prim, robot = FakePrimitive(), FakeRobot()
    _, qs, qg, lim, prob = _fake_problem(11, B=8, width=1.0)
    with monkeypatch.context() as mp:
        mp.setattr(qn, "_repair", lambda *a, **k: None)
        res = generate(prim, robot, qs, qg, joint_limits=lim, steps=2)
    lv = least_violation(prob).amax(-1)
    bad = [b for b, s in enumerate(res.status) if s == "limits_violated"]
    assert bad, "steps=2 should leave some request violated"
    for b in bad:
        if float(lv[b]) <= feasibility_tol(F64):
            assert "but the optimiser did not find it" in res.reason[b]
        else:
            assert "no movement in the weight box" in res.reason[b]
    assert any(float(lv[b]) <= feasibility_tol(F64) for b in bad)
    # with its default step cap the optimiser finds them
    full = generate(prim, robot, qs, qg, joint_limits=lim)
    assert bool((full.limit_violation[lv <= 1e-9] <= feasibility_tol(F64)).all())
    # and with the repair even steps=2 meets them exactly wherever the LP says a movement in the box does
    short = generate(prim, robot, qs, qg, joint_limits=lim, steps=2)
    ok = lv <= 1e-9
    assert bool((short.limit_violation[ok] <= 1e-9).all()), short.limit_violation[ok]
    assert float(short.boundary_error.max()) <= 1e-9


def _requests(q, lim, B, seed, noise):
    """Start/goal near a random demonstration's start/goal (Gaussian noise, rad), clipped into the limits (as
    benchmarks/generate_bench.py: the elbow's start and goal drawn independently)."""
    g = torch.Generator().manual_seed(seed)
    n = torch.randint(0, q.shape[0], (B,), generator=g)
    qs = q[n, 0] + noise * torch.randn(B, q.shape[-1], generator=g, dtype=q.dtype)
    qg = q[n, -1] + noise * torch.randn(B, q.shape[-1], generator=g, dtype=q.dtype)
    return (torch.minimum(torch.maximum(qs, lim[:, 0]), lim[:, 1]),
            torch.minimum(torch.maximum(qg, lim[:, 0]), lim[:, 1]))


def _edge_limits(prim, qs, qg, lim, joint, eps):
    """Limits (B, J, 2) with joint's upper limit eps above the least maximum any movement in the box reaches
    (feasible, but only just)."""
    B = qs.shape[0]
    lim = lim.expand(B, -1, -1).clone()
    prob = build_problem(prim.basis, qs, qg, lim[..., 0], lim[..., 1], 0.3)
    prob.high = prob.high.clone()
    prob.low = prob.low.clone()
    prob.high[:, joint], prob.low[:, joint] = 0.0, -math.inf
    least_max = torch.tensor([_joint_lp(prob, b, joint, -math.inf)[0] for b in range(B)], dtype=qs.dtype)
    lim[:, joint, 1] = least_max + eps
    return lim


@pytest.mark.slow
def test_limits_met_wherever_some_movement_in_the_box_meets_them(hand_raise):
    """Random hand-raising requests at 0.05 and 0.2 rad noise, with the elbow limit 2pi/3, and requests whose
    elbow limit lies just above what the box allows: every request the LP calls feasible comes back within
    1e-4 rad of its limits; every violated one is LP-infeasible and its reason says so."""
    prim, robot, lim, q = hand_raise
    cases = []
    for noise, seed in ((0.05, 21), (0.2, 22), (0.2, 23)):
        qs, qg = _requests(q, lim, 12, seed=seed, noise=noise)
        cases.append((qs, qg, lim.expand(12, -1, -1)))
    qs, qg = hand_raise_requests(q, lim, 8, seed=24, noise=0.1)
    cases.append((qs, qg, _edge_limits(prim, qs, qg, lim, 3, 1e-3)))
    n_violated = n_feasible = 0
    tol = feasibility_tol(F64)
    for qs, qg, lm in cases:
        res = generate(prim, robot, qs, qg, joint_limits=lm)
        prob = build_problem(prim.basis, qs, qg, lm[..., 0], lm[..., 1], 0.3)
        if bool((res.box_scale > 1).any()):
            prob.box_scale = res.box_scale
        lv = least_violation(prob).amax(-1)
        feasible = lv <= 1e-9
        n_feasible += int(feasible.sum())
        assert bool((res.limit_violation[feasible] <= tol).all()), res.limit_violation[feasible].max()
        for b, s in enumerate(res.status):
            if s == "limits_violated":
                n_violated += 1
                assert float(lv[b]) > tol
                assert "no movement in the weight box" in res.reason[b]
                assert float(res.limit_violation[b]) >= float(lv[b]) - 1e-9
    assert n_feasible >= 20 and n_violated >= 1
