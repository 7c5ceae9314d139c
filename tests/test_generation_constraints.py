"""Tests of generation's constraint machinery: the k-row projection (against scipy), the KKT step (against a
dense KKT solve), the active set (against its definition), the Gauss-Newton curvature (against an autograd
Hessian of the Gauss-Newton model), and joint-space via-points end to end (against scipy SLSQP)."""
from __future__ import annotations

import math
import pathlib
import sys

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings, strategies as st

from torchmove.errors import NonFiniteError, ParameterError, ShapeError
from torchmove.generation import build_problem, generate
from torchmove.generation.optim.kkt import active_set, kkt_step, newton_step
from torchmove.generation.projection import project_box_hyperplane_slab, project_box_rows_slab

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from test_generation import FakePrimitive, FakeRobot, _fake_requests, hand_raise, hand_raise_requests  # noqa: E402,F401

F64 = torch.float64
t64 = lambda v: torch.tensor(v, dtype=F64)  # noqa: E731


# ------------------------------------------------------------------------------ k-row projection
def _scipy_projection(y, E, e, g, s_lo, s_hi, lo, hi):
    from scipy.optimize import minimize
    cons = [dict(type="eq", fun=lambda x: E @ x - e, jac=lambda x: E),
            dict(type="ineq", fun=lambda x: np.array([g @ x - s_lo, s_hi - g @ x]), jac=lambda x: np.vstack([g, -g]))]
    return minimize(lambda x: (0.5 * ((x - y) ** 2).sum(), x - y), np.clip(y, lo, hi), jac=True, method="SLSQP",
                    bounds=list(zip(lo, hi)), constraints=cons, options=dict(ftol=1e-15, maxiter=500))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10**6), p=st.integers(2, 6), k=st.integers(1, 3))
def test_k_row_projection_matches_scipy(seed, p, k):
    k = min(k, p - 1)
    rng = np.random.default_rng(seed)
    y = rng.normal(size=p) * 2
    E = rng.normal(size=(k, p))
    lo, hi = -rng.uniform(0.1, 2, p), rng.uniform(0.1, 2, p)
    e = E @ rng.uniform(lo, hi)                       # a box point meets the rows: the set is not empty
    g = rng.normal(size=p)
    c = g @ rng.uniform(lo, hi)
    w = abs(rng.normal()) * 0.3 + 10.0 * (rng.random() < 0.3)
    out = project_box_rows_slab(t64(y), t64(E), t64(e), t64(g), t64(c - w), t64(c + w), t64(lo), t64(hi))
    ref = _scipy_projection(y, E, e, g, c - w, c + w, lo, hi)
    x = out.x.numpy()
    assert np.all(x >= lo) and np.all(x <= hi)
    ref_ok = ref.success and np.abs(E @ ref.x - e).max() < 1e-8 and c - w - 1e-8 <= g @ ref.x <= c + w + 1e-8
    if not bool(out.empty):
        assert np.abs(E @ x - e).max() <= 1e-12 * (1 + np.abs(e).max())
        assert c - w - 1e-12 <= g @ x <= c + w + 1e-12
        if ref_ok:
            np.testing.assert_allclose(x, ref.x, atol=1e-7)
            assert 0.5 * ((x - y) ** 2).sum() <= ref.fun + 1e-10
    else:
        assert not ref_ok, "the projection says empty where scipy finds a feasible point"


def test_k_row_projection_one_row_equals_closed_form_and_detects_empty():
    g_ = torch.Generator().manual_seed(0)
    B, p = 500, 4
    y = torch.randn(B, p, generator=g_, dtype=F64) * 2
    a = torch.randn(B, p, generator=g_, dtype=F64)
    lo = -torch.rand(B, p, generator=g_, dtype=F64) - 0.1
    hi = torch.rand(B, p, generator=g_, dtype=F64) + 0.1
    r = (a * (lo + torch.rand(B, p, generator=g_, dtype=F64) * (hi - lo))).sum(-1) * 1.3
    gs = torch.randn(B, p, generator=g_, dtype=F64)
    sc = (gs * (lo + torch.rand(B, p, generator=g_, dtype=F64) * (hi - lo))).sum(-1)
    one = project_box_hyperplane_slab(y, a, r, gs, sc - 0.2, sc + 0.2, lo, hi)
    rows = project_box_rows_slab(y, a[:, None], r[:, None], gs, sc - 0.2, sc + 0.2, lo, hi)
    assert torch.equal(one.empty, rows.empty) and 0 < int(one.empty.sum()) < B
    ok = ~one.empty
    torch.testing.assert_close(rows.x[ok], one.x[ok], atol=1e-12, rtol=0)
    # two copies of one row with different right-hand sides: empty
    E = torch.stack([a, a], 1)
    out = project_box_rows_slab(y, E, torch.stack([r * 0, r * 0 + 0.1], 1), gs, -math.inf, math.inf, lo, hi)
    assert bool(out.empty.all())
    # an all-zero row (a joint free at a via-point) is ignored
    E0 = torch.cat([a[:, None], torch.zeros_like(a)[:, None]], 1)
    z = project_box_rows_slab(y, E0, torch.stack([r, r * 0], 1), gs, sc - 0.2, sc + 0.2, lo, hi)
    torch.testing.assert_close(z.x[ok], one.x[ok], atol=1e-12, rtol=0)


# ------------------------------------------------------------------------------ KKT step, active set
def _dense_kkt(H, g, free, rows):
    """min gᵀd + ½dᵀHd s.t. d_i = 0 off free, C d = 0 for the constraint rows C: one dense KKT solve."""
    n = len(g)
    fixed = np.flatnonzero(~free)
    C = np.vstack([rows] + [np.eye(n)[fixed]]) if len(fixed) else rows
    K = np.block([[H, C.T], [C, np.zeros((C.shape[0], C.shape[0]))]])
    sol = np.linalg.lstsq(K, np.concatenate([-g, np.zeros(C.shape[0])]), rcond=None)[0]
    return sol[:n]


@pytest.mark.parametrize("with_via", [False, True])
def test_kkt_step_matches_dense_kkt_solve(with_via):
    gen = torch.Generator().manual_seed(3)
    A, J, p = 5, 3, 4
    n = J * p
    Q = torch.randn(A, n, n, generator=gen, dtype=F64)
    H = Q @ Q.transpose(1, 2) + n * torch.eye(n, dtype=F64)
    g = torch.randn(A, n, generator=gen, dtype=F64)
    free = torch.rand(A, J, p, generator=gen) > 0.25
    a = torch.randn(J, p, generator=gen, dtype=F64)
    gs = torch.randn(J, p, generator=gen, dtype=F64)
    bind_s = torch.rand(A, J, generator=gen) > 0.5
    if with_via:
        rows = torch.cat([a[None, :, None].expand(A, J, 1, p), torch.randn(A, J, 1, p, generator=gen, dtype=F64)], 2)
        rows[0, 1, 1] = 0.0                                   # a joint free at the via-point
        d = kkt_step(H, g, free, bind_s, rows, gs)
    else:
        rows = a[None, :, None].expand(A, J, 1, p)
        d = kkt_step(H, g, free, bind_s, a, gs)
    for b in range(A):
        C = []
        for j in range(J):
            for row in list(rows[b, j]) + ([gs[j]] if bind_s[b, j] else []):
                c = torch.zeros(J, p, dtype=F64)
                c[j] = row * free[b, j]
                if c.abs().sum() > 0:
                    C.append(c.reshape(-1).numpy())
        ref = _dense_kkt(H[b].numpy(), g[b].numpy(), free[b].reshape(-1).numpy(), np.array(C).reshape(-1, n))
        np.testing.assert_allclose(d[b].numpy(), ref, atol=1e-9)


@pytest.mark.parametrize("with_via", [False, True])
def test_active_set_definition(with_via):
    """Masked slots never move; a weight at a bound is free exactly when the Lagrangian gradient (with the
    least-squares equality multipliers on the free weights) points into the box; the reduced gradient is
    zero off the free weights and tangent to every equality row."""
    prim = FakePrimitive(J=3, p=3)
    qs, qg = _fake_requests(6, seed=4)
    lim = torch.tensor([[-3.0, 3.0]] * 3, dtype=F64).expand(6, 3, 2)
    via = (torch.tensor([0.4], dtype=F64), (qs + 0.1)[:, None]) if with_via else (None, None)
    prob = build_problem(prim.basis, qs, qg, lim[..., 0], lim[..., 1], 0.3, *via)
    gen = torch.Generator().manual_seed(5)
    u = prob.project(torch.randn(6, 3, 3, generator=gen, dtype=F64) * 1.5).x
    g = torch.randn(6, 3, 3, generator=gen, dtype=F64)
    idx = torch.arange(6)
    act = active_set(prob, u, g, idx, torch.full((6,), 1e-10, dtype=F64))
    E = prob.rows(idx)[0]
    at_lo = u <= prob.lo_u + 1e-10
    at_hi = u >= prob.hi_u - 1e-10
    free0 = ~at_lo & ~at_hi
    for b in range(6):
        for j in range(3):
            Ef = (E[b, j] * free0[b, j]).numpy()
            lam = np.linalg.lstsq(Ef.T, -g[b, j].numpy() * free0[b, j].numpy(), rcond=None)[0]
            gl = g[b, j].numpy() + E[b, j].numpy().T @ lam
            want = free0[b, j].numpy() | (at_lo[b, j].numpy() & (gl < 0)) | (at_hi[b, j].numpy() & (gl > 0))
            assert (act.free[b, j].numpy() == want).all()
    assert (act.pg[~act.free] == 0).all()
    np.testing.assert_allclose((E * act.pg[..., None, :]).sum(-1).numpy(), 0.0, atol=1e-12)
    # the projected-Newton step keeps every equality row and moves no fixed weight
    n = 9
    d = newton_step(prob, u, g.reshape(6, n), torch.eye(n, dtype=F64).expand(6, n, n), act, idx).reshape(6, 3, 3)
    np.testing.assert_allclose((E * d[..., None, :]).sum(-1).numpy(), 0.0, atol=1e-12)
    assert (d[~act.free] == 0).all()


# ------------------------------------------------------------------------------ Gauss-Newton curvature
def test_gauss_newton_curvature_matches_autograd_hessian_of_the_model(hand_raise):
    """H = Σ_t J_tᵀ (Σ_k γ_tk Σ_k⁻¹) J_t / M equals the autograd Hessian of the Gauss-Newton model
    ½ Σ_t Σ_k γ_tk (x_t + J_t δ − μ_k)ᵀ Σ_k⁻¹ (x_t + J_t δ − μ_k) / M (γ fixed, J_t by autograd)."""
    from torchmove.generation.objective import gauss_newton_curvature
    prim, robot, lim, q = hand_raise
    qs, qg = hand_raise_requests(q, lim, 2, seed=6)
    prob = build_problem(prim.basis, qs, qg, lim[:, 0].expand(2, -1), lim[:, 1].expand(2, -1), 0.3)
    u = prob.project(torch.zeros(2, 4, prim.basis.n_components, dtype=F64)).x
    idx = torch.arange(2)
    H = gauss_newton_curvature(prim, robot, prob, reference=False)(u, idx)
    hmm = prim.hmm
    prec = torch.linalg.inv(hmm.covars_.to(F64))
    mu = hmm.means_.to(F64)
    for b in range(2):
        feat = lambda v: robot.task_features(prob.q(v[None], idx[b:b + 1]), prim.duration)[0]  # noqa: E731
        x0 = feat(u[b]).detach()
        Jt = torch.autograd.functional.jacobian(feat, u[b])                 # (M, 6, J, p)
        gam = hmm.posteriors(x0[None])[0].to(F64)                           # (M, K)
        M = x0.shape[0]

        def model(delta):
            x = x0 + (Jt * delta).sum((-2, -1))                             # (M, 6)
            r = x[:, None, :] - mu[None]                                     # (M, K, 6)
            return 0.5 * (gam * torch.einsum("tki,kij,tkj->tk", r, prec, r)).sum() / M

        Href = torch.autograd.functional.hessian(model, torch.zeros_like(u[b])).reshape(u[b].numel(), -1)
        torch.testing.assert_close(H[b], Href, atol=1e-8 * float(Href.abs().max()), rtol=1e-7)


# ------------------------------------------------------------------------------ via-points
def _fake_via(B, seed=0):
    prim, robot = FakePrimitive(), FakeRobot()
    qs, qg = _fake_requests(B, seed=seed)
    free = generate(prim, robot, qs, qg)
    k = 14
    t = float(prim.basis.t[k])
    qv = free.q[:, k] + 0.05
    qv[0, 1] = float("nan")                                    # joint 1 of request 0 free at t
    return prim, robot, qs, qg, free, t, qv


@pytest.mark.parametrize("method", ["quasi-newton", "adam"])
def test_via_points_are_met_exactly(method):
    prim, robot, qs, qg, free, t, qv = _fake_via(5)
    res = generate(prim, robot, qs, qg, via=[(t, qv)], method=method)
    assert res.feasible.all() and res.boundary_error.max() <= 1e-9
    assert float(res.via_error.max()) <= 1e-9
    k = 14
    got = res.q[:, k]
    on = torch.isfinite(qv)
    assert float((got - qv)[on].abs().max()) <= 1e-9
    assert (res.log_likelihood <= free.log_likelihood + 1e-8).all()    # a constraint costs likelihood
    # scipy SLSQP on the same constraints (the problem is convex here: same optimum)
    from torchmove.baselines import slsqp
    ref = slsqp(prim, robot, qs, qg, via=[(t, qv)])
    assert ref.feasible.all()
    np.testing.assert_allclose(res.log_likelihood.numpy(), ref.log_likelihood.numpy(), atol=0.05)


def test_via_points_batch_independence_and_unreachable():
    prim, robot, qs, qg, free, t, qv = _fake_via(6, seed=2)
    qv_bad = qv.clone()
    qv_bad[3, 2] = qs[3, 2] + 40.0                             # far outside what the weight box reaches
    lim = torch.tensor([[-3.0, 3.0], [-3.0, 3.0], [-200.0, 200.0]], dtype=F64)
    via = [(t, qv_bad), (0.8, torch.full((3,), float("nan"), dtype=F64))]
    res = generate(prim, robot, qs, qg, joint_limits=lim, via=via, strict_box=True)
    assert res.feasible.tolist() == [True, True, True, False, True, True]
    assert res.status[3] == "via_unreachable" and "'j2'" in res.reason[3]
    assert float(res.via_error[3]) > 1.0 and res.boundary_error[3] <= 1e-9   # best effort keeps the ends
    for b in (0, 3, 5):
        one = generate(prim, robot, qs[b:b + 1], qg[b:b + 1], joint_limits=lim, strict_box=True,
                       via=[(t, qv_bad[b:b + 1]), (0.8, torch.full((3,), float("nan"), dtype=F64))])
        torch.testing.assert_close(one.q[0], res.q[b], atol=1e-10, rtol=0)
    # by default the box of that request is widened until the via-point is met
    wide = generate(prim, robot, qs, qg, joint_limits=lim, via=via)
    assert wide.status[3] == "box_widened" and float(wide.via_error.max()) <= 1e-9
    torch.testing.assert_close(wide.q[[0, 1, 2, 4, 5]], res.q[[0, 1, 2, 4, 5]], atol=1e-10, rtol=0)


def test_via_bad_inputs():
    prim, robot = FakePrimitive(), FakeRobot()
    qs, qg = _fake_requests(2)
    with pytest.raises(ParameterError, match="via"):
        generate(prim, robot, qs, qg, via=[(1.0, qs[0])])
    with pytest.raises(ParameterError, match="via"):
        generate(prim, robot, qs, qg, via=[(float("nan"), qs[0])])
    with pytest.raises(ParameterError, match="via"):
        generate(prim, robot, qs, qg, via=[0.5])
    with pytest.raises(ParameterError, match="via"):
        generate(prim, robot, qs, qg, via="0.5:1,2,3")
    with pytest.raises(ShapeError, match="via"):
        generate(prim, robot, qs, qg, via=[(0.5, torch.zeros(2, dtype=F64))])
    with pytest.raises(ShapeError, match="via"):
        generate(prim, robot, qs, qg, via=[(0.5, torch.zeros(3, 3, dtype=F64))])
    with pytest.raises(NonFiniteError, match="via"):
        generate(prim, robot, qs, qg, via=[(0.5, torch.tensor([0.0, math.inf, 0.0], dtype=F64))])
    # an empty list is no via-point
    a = generate(prim, robot, qs, qg, via=[])
    b = generate(prim, robot, qs, qg)
    assert torch.equal(a.q, b.q)


@pytest.mark.slow
def test_hand_raise_via_points_vs_slsqp(hand_raise):
    """30 requests with a via-point at t = 0.5 (all joints, one left free in a third of them), 0.03 rad off
    the unconstrained optimum: met to 1e-9 rad, LL >= SLSQP's - 0.5 on >= 95 % of SLSQP's feasible ones."""
    from torchmove.baselines import slsqp
    prim, robot, lim, q = hand_raise
    B = 30
    qs, qg = hand_raise_requests(q, lim, B, seed=31)
    free = generate(prim, robot, qs, qg, joint_limits=lim)
    mid = (prim.M - 1) // 2
    t = mid / (prim.M - 1)
    g = torch.Generator().manual_seed(0)
    qv = free.q[:, mid] + 0.03 * torch.randn(B, 4, generator=g, dtype=F64)
    qv[::3, 2] = float("nan")
    res = generate(prim, robot, qs, qg, joint_limits=lim, via=[(t, qv)])
    ref = slsqp(prim, robot, qs, qg, joint_limits=lim, via=[(t, qv)])
    ok = ref.feasible
    assert int(ok.sum()) >= 25
    assert res.feasible[ok].all() and float(res.via_error[res.feasible].max()) <= 1e-9
    d = (res.log_likelihood - ref.log_likelihood)[ok]
    assert float((d >= -0.5).double().mean()) >= 0.95


# ------------------------------------------------------------------------------ box widening and status
def _bad_batch():
    prim, robot = FakePrimitive(), FakeRobot()
    qs, qg = _fake_requests(6, seed=7)
    lim = torch.tensor([[-3.0, 3.0]] * 3, dtype=F64).repeat(6, 1, 1)
    lim[1, 0] = torch.tensor([0.5, 3.0])                       # start value outside the limits
    qg = qg.clone()
    qg[3, 2] = qs[3, 2] + 50.0                                 # goal outside the weight box
    lim[3, 2] = torch.tensor([-200.0, 200.0])
    lim[4, 1] = torch.stack([qs[4, 1].minimum(qg[4, 1]) - 1e-3, qs[4, 1].maximum(qg[4, 1]) + 1e-3])
    return prim, robot, qs, qg, lim


def test_box_widened_exactly_and_statuses():
    from torchmove.errors import GenerationWarning
    from torchmove.generation.result import STATUSES
    prim, robot, qs, qg, lim = _bad_batch()
    with pytest.warns(GenerationWarning, match="3 of 6") as rec:
        res = generate(prim, robot, qs, qg, joint_limits=lim)
    assert len([w for w in rec if issubclass(w.category, GenerationWarning)]) == 1
    assert res.status == ["ok", "start_outside_limits", "ok", "box_widened", "limits_violated", "ok"]
    assert set(res.status) <= set(STATUSES)
    assert [r == "" for r in res.reason] == [s == "ok" for s in res.status]
    assert "'j0'" in res.reason[1] and "0.5" in res.reason[1]
    assert "'j1'" in res.reason[4] and "limit" in res.reason[4]
    assert res.feasible[3] and res.boundary_error[3] <= 1e-9 and float(res.box_scale[3]) > 10
    assert torch.equal(res.box_scale[[0, 1, 2, 4, 5]], torch.ones(5, dtype=F64))
    # the factor is the smallest: 1e-6 less and the goal is out of reach
    from torchmove.generation.problem import build_problem
    prob = build_problem(prim.basis, qs[3:4], qg[3:4], lim[3:4, :, 0], lim[3:4, :, 1], 0.3)
    prob.box_scale = res.box_scale[3:4] * (1 - 1e-6)
    assert bool(prob.project(torch.zeros(1, 3, 3, dtype=F64)).empty[0, 2])
    prob.box_scale = res.box_scale[3:4]
    assert not bool(prob.project(torch.zeros(1, 3, 3, dtype=F64)).empty.any())
    # the other requests are as without the widened one; strict_box keeps the box
    good = torch.tensor([0, 2, 5])
    alone = generate(prim, robot, qs[good], qg[good], joint_limits=lim[good])
    torch.testing.assert_close(res.q[good], alone.q, atol=1e-10, rtol=0)
    assert alone.status == ["ok"] * 3
    strict = generate(prim, robot, qs, qg, joint_limits=lim, strict_box=True)
    assert strict.status[3] == "goal_unreachable" and not strict.feasible[3]
    assert float(strict.box_scale.max()) == 1.0


def test_huge_delta_and_bad_strict_box_refused():
    prim, robot = FakePrimitive(), FakeRobot()
    qs, qg = _fake_requests(2)
    for d in (1e12, 1e300):
        with pytest.raises(ParameterError, match="delta"):
            generate(prim, robot, qs, qg, delta=d)
    with pytest.raises(ParameterError, match="strict_box"):
        generate(prim, robot, qs, qg, strict_box="yes")
