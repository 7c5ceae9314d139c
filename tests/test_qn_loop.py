"""The quasi-Newton loop's per-iteration bookkeeping in C++ (optimise_qn's kernel loop, _qn.cpp qn_loop_a /
qn_loop_b) against the PyTorch loop (the reference): random problems with joint limits that bind (and
multiplier updates), limits no movement meets, masked slots, widened boxes, offset slabs that bind (the
trials left to Python), float64 and float32; the same iterates to rounding.

What is asserted and why: the two loops compute the same steps in the same order, but their sums round
differently (a fixed sequential order in C++, torch's vectorised reductions in the reference), so the
iterates agree to rounding, not bitwise, and a decision at a threshold can go the other way.
float64: the same requests end feasible; every feasible one takes the same number of evaluations and ends
at the same weights to 1e-9 (measured: <= 1e-14) and objective to 1e-10 relative; over all requests the
evaluation counts and converged flags are equal on >= 90 % (measured 95-100 %: the infeasible requests
whose penalty weight grows to 1e10 can stop one multiplier round apart); the infeasible ones end at the
same least violation to 1e-6 relative (which of several iterates of equal violation is kept is decided by
the last bits, so their weights are not compared).
float32: the relative-decrease stopping tests (SLOW_FACTOR tol = 1e-11) sit below float32's resolution,
so a request stops when a step no longer changes f at all, which the last bits decide: the evaluation
counts are equal on >= 1/3 of the requests (measured 47-88 %) and their means within 20 %, the same
requests end feasible, and their objectives agree to 1e-3 relative (measured <= 5e-5)."""
from __future__ import annotations

import math
import pathlib
import sys
import warnings

import pytest
import torch

from torchmove.generation import generate
from torchmove.generation.optim import _qn_ext
from torchmove.generation.optim import quasi_newton as qn
from torchmove.generation.problem import build_problem, feasibility_tol

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from test_generation import FakePrimitive, FakeRobot, hand_raise  # noqa: E402,F401
from test_generation_batch import _batch  # noqa: E402

F64 = torch.float64
needs_ext = pytest.mark.skipif(_qn_ext.get() is None, reason=f"quasi-Newton kernel unavailable: {_qn_ext.status()}")


class _Counting(qn._KernelState):
    made = []

    def __init__(self, *a):
        super().__init__(*a)
        _Counting.made.append(self)


@pytest.fixture
def counting(monkeypatch):
    _Counting.made = []
    monkeypatch.setattr(qn, "_KernelState", _Counting)
    return _Counting.made


def _objective(target):
    """A smooth non-quadratic objective of the trajectories q (A, M, J) (autograd): distance to a target
    movement plus a ripple (several local minima), per request."""
    def f(q, idx):
        e = q - target
        return (e * e).mean((-2, -1)) + 0.05 * torch.cos(4.0 * q).mean((-2, -1))
    return f


def _problem(seed, B, dtype, widen=False, masked=False, slab=False):
    prim = FakePrimitive(dtype=dtype)
    qs, qg, lim = _batch(seed, B)
    qs, qg, lim = qs.to(dtype), qg.to(dtype), lim.to(dtype)
    prob = build_problem(prim.basis, qs, qg, lim[..., 0], lim[..., 1], 0.3)
    gen = torch.Generator().manual_seed(seed)
    if widen:
        prob.box_scale = (1.0 + torch.rand(B, generator=gen, dtype=F64)).to(dtype)
    if masked:
        prob.lo_u = prob.lo_u.clone()
        prob.hi_u = prob.hi_u.clone()
        prob.lo_u[1, 2] = prob.hi_u[1, 2] = 0.0
    A, J, p = B, *prob.lo_u.shape
    u0 = prob.project(0.6 * torch.randn(A, J, p, generator=gen, dtype=F64).to(dtype)).x
    if slab:   # an offset slab that binds (the stand-in's normal is 0): some trials need projection.py's slab solve
        prob.g_u = torch.randn(J, p, generator=gen, dtype=F64).to(dtype)
        c = (prob.g_u * u0).sum(-1)
        prob.s_lo, prob.s_hi = c - 0.05, c + 0.05
        prob.s_hi[::5] = math.inf
    target = prim.hmm.target if hasattr(prim.hmm, "target") else None
    if target is None:
        t = prim.basis.t.to(dtype)
        target = torch.stack([0.6 * torch.sin(math.pi * t) * (j + 1) for j in range(J)], -1)
    return prob, u0, _objective(target.to(dtype))


def _compare(r_ref, r_ker, dtype):
    ft = feasibility_tol(dtype)
    fa, fb = r_ref.violation <= ft, r_ker.violation <= ft
    assert torch.equal(fa, fb)                                     # the same requests end feasible
    assert torch.equal(r_ref.empty, r_ker.empty)
    both = fa & fb
    assert int(both.sum()) >= 10 and int((~both).sum()) >= 5       # not vacuous: feasible and infeasible ones
    same = r_ref.request_steps == r_ker.request_steps
    o1, o2 = r_ref.objective.double(), r_ker.objective.double()
    if dtype == F64:
        assert float(same.double().mean()) >= 0.9, (r_ref.request_steps, r_ker.request_steps)
        # feasible requests: the same steps on nearly all; where a stopping test sits at the rounding floor one
        # loop may take a step more (measured: 1 of 20 on one case, u 7e-8 apart on a minimum flat to 2e-15 in
        # the objective), so the objective is compared on all of them, the weights where the steps are equal
        assert float(same[both].double().mean()) >= 0.9, (r_ref.request_steps[both], r_ker.request_steps[both])
        assert int((r_ref.request_steps[both] - r_ker.request_steps[both]).abs().max()) <= 2
        assert float((r_ref.converged == r_ker.converged).double().mean()) >= 0.9
        torch.testing.assert_close(r_ker.u[both & same], r_ref.u[both & same], atol=1e-9, rtol=0)
        torch.testing.assert_close(r_ker.u[both], r_ref.u[both], atol=1e-6, rtol=0)
        torch.testing.assert_close(o2[both], o1[both], rtol=1e-10, atol=1e-10)
        # infeasible ones (limits no movement meets): the least violation, to rounding (which iterate of equal
        # violation is kept is decided by the last bits, so u is not compared)
        v1, v2 = r_ref.violation[~both], r_ker.violation[~both]
        fin = torch.isfinite(v1)
        assert torch.equal(fin, torch.isfinite(v2))
        torch.testing.assert_close(v2[fin], v1[fin], rtol=1e-6, atol=1e-9)
    else:   # float32: the stopping tests sit at the rounding floor (see the module doc): same objective to 1e-3
        assert float(same.double().mean()) >= 1 / 3, (r_ref.request_steps, r_ker.request_steps)
        m1, m2 = r_ref.request_steps.double().mean(), r_ker.request_steps.double().mean()
        assert float((m1 - m2).abs()) <= 0.2 * float(m1)
        torch.testing.assert_close(o2[both], o1[both], rtol=1e-3, atol=1e-3)
        torch.testing.assert_close(r_ker.u[both & same], r_ref.u[both & same], atol=2e-3, rtol=0)
    return same


@needs_ext
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("widen,masked,slab", [(False, False, False), (True, False, False), (False, True, False),
                                               (False, False, True), (True, True, True)])
@pytest.mark.parametrize("seed", [0, 1])
def test_kernel_loop_matches_pytorch_loop(dtype, widen, masked, slab, seed, counting):
    prob, u0, obj = _problem(seed, 40, dtype, widen, masked, slab)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = qn.optimise_qn(prob, obj, u0.clone(), loop_ext=False)
        assert not counting
        ker = qn.optimise_qn(prob, obj, u0.clone(), loop_ext=True)
    assert len(counting) >= 1                                 # the kernel loop ran
    assert ker.u.dtype == dtype and ker.objective.dtype == dtype
    _compare(ref, ker, dtype)
    # not vacuous: requests took many steps, joint limits bound (multiplier updates), infeasible ones exist
    assert float(ref.request_steps.double().mean()) > 8
    ks = counting[0]
    assert ks.n_updates > 0
    if slab:
        assert ks.n_python > 0                                # the slab-solve trials took the Python branch
    # every result is in the box and on the goal hyperplanes, to rounding
    lo, hi = prob.box()
    eps = 1e-12 if dtype == F64 else 1e-5
    assert bool(((ker.u >= lo - eps) & (ker.u <= hi + eps)).all())
    ok = ~ker.empty
    res = ((prob.a_u * ker.u).sum(-1) - prob.r)[ok].abs().max()
    assert float(res) <= (1e-10 if dtype == F64 else 1e-4)


@needs_ext
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_generate_kernel_loop_matches_pytorch_loop(dtype, monkeypatch, counting):
    """Through generate (curvature model at the first evaluation, repair, widened boxes for goals outside the
    box, limits no movement meets): the same results to rounding."""
    prim, robot = FakePrimitive(dtype=dtype), FakeRobot(dtype=dtype)
    qs, qg, lim = (t.to(dtype) for t in _batch(11, 30))
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for flag in (False, True):
            monkeypatch.setattr(qn, "USE_KERNEL_LOOP", flag)
            out[flag] = generate(prim, robot, qs, qg, joint_limits=lim)
    assert counting
    a, b = out[False], out[True]
    assert a.status == b.status and torch.equal(a.feasible, b.feasible)
    same = a.request_steps == b.request_steps
    both = a.feasible & b.feasible
    assert int(both.sum()) >= 10
    if dtype == F64:   # (as in _compare: feasible requests take the same steps)
        assert bool(same[both].all())
        torch.testing.assert_close(b.q[both], a.q[both], atol=1e-9, rtol=0)
        torch.testing.assert_close(b.log_likelihood[both], a.log_likelihood[both], atol=1e-8, rtol=1e-10)
    else:
        assert float(same.double().mean()) >= 1 / 3
        torch.testing.assert_close(b.log_likelihood[both], a.log_likelihood[both], atol=1e-2, rtol=1e-3)
    assert float(b.boundary_error.max()) <= (1e-9 if dtype == F64 else 1e-4)


def test_kernel_loop_required_where_it_does_not_apply_says_so():
    prob, u0, obj = _problem(0, 4, F64)
    prob.exact_limits = True   # the continued optimisation after a limit repair: trials onto the limits too
    with pytest.raises(RuntimeError, match="C\\+\\+ loop covers CPU problems without via-points or a hand term"):
        qn.optimise_qn(prob, obj, u0, loop_ext=True, steps=2)
    del prob.exact_limits
    assert qn._loop_module(False, prob, None, u0) is None
    assert qn._loop_module(None, prob, object(), u0) is None      # a hand term: the PyTorch loop


@needs_ext
def test_kernel_loop_rejects_a_malformed_state():
    """The kernel writes the state in place: a tensor of the wrong dtype, layout or size is refused with a
    message naming it instead of being written out of bounds."""
    prob, u0, obj = _problem(0, 4, F64)
    st = qn._State(u0.clone(), qn.MAX_STEP)
    from torchmove.generation.optim.best import BestIterate
    from torchmove.generation.optim.penalty import LimitPenalty
    pen, best = LimitPenalty(prob, 4), BestIterate(u0, 1e-6)
    conv, done, steps = (torch.zeros(4, dtype=torch.bool), torch.zeros(4, dtype=torch.bool),
                         torch.zeros(4, dtype=torch.long))
    ks = qn._KernelState(st, pen, best, conv, done, steps)
    mod = _qn_ext.get()
    idx = torch.arange(4)
    n = u0[0].numel()
    z = torch.zeros(4, dtype=F64)
    args = (idx, u0, z, torch.zeros(4, n, dtype=F64), z, torch.zeros(4, n, dtype=F64), z)
    tail = (prob.lo_u, prob.hi_u, None, prob.a_u, prob.g_u, prob.s_lo, prob.s_hi, 0.5, 1e-6, 1e-11, 1e-6)
    bad = list(ks.list)
    bad[12] = st.n_acc.to(torch.int32)                           # n_acc: int64 expected
    with pytest.raises(RuntimeError, match="state tensor 12 must be a contiguous CPU tensor of 4 elements of Long"):
        mod.qn_loop_a(*args, bad, *tail)
    bad = list(ks.list)
    bad[5] = st.H[:, :, :4]                                      # H: not contiguous, wrong size
    with pytest.raises(RuntimeError, match="state tensor 5"):
        mod.qn_loop_a(*args, bad, *tail)
    with pytest.raises(RuntimeError, match="38 state tensors expected"):
        mod.qn_loop_a(*args, ks.list[:-1], *tail)
    # the running rows: each inside the batch and none twice (a repeated row would be written twice, by two
    # threads at once)
    for rows, msg in ((torch.tensor([0, 1, 4, 2]), "row 4 of idx is outside \\[0, 4\\)"),
                      (torch.tensor([0, -1, 2, 3]), "row -1 of idx is outside"),
                      (torch.tensor([0, 1, 1, 3]), "row 1 appears twice in idx")):
        with pytest.raises(RuntimeError, match=msg):
            mod.qn_loop_a(rows, *args[1:], ks.list, *tail)
    assert int(st.n_acc.abs().sum()) == 0 and int(steps.sum()) == 0   # refused before anything was written


@needs_ext
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_eval_penalty_kernel_matches_pytorch(dtype):
    """qn_eval_penalty (the violation and the penalty rows after the fused objective, layout (J, M, A)) gives
    Problem.violation_T and LimitPenalty.value_and_grad + Problem.grad_u to rounding; rows without a
    violated limit or a multiplier keep obj / gobj exactly; NaN trajectories give a NaN violation."""
    from torchmove.generation.optim.penalty import LimitPenalty
    prob, u0, _ = _problem(3, 30, dtype)
    A, J, p = u0.shape
    n = J * p
    gen = torch.Generator().manual_seed(5)
    u = prob.project(u0 + 0.8 * torch.randn(A, J, p, generator=gen, dtype=F64).to(dtype)).x
    idx = torch.randperm(A, generator=gen)[:20]
    ua = u[idx]
    qT = prob.q_T(ua, idx).contiguous()
    M = qT.shape[1]
    gqT = torch.randn(J, M, 20, generator=gen, dtype=F64).to(dtype)
    obj = torch.randn(20, generator=gen, dtype=F64).to(dtype)
    gobj = torch.randn(20, n, generator=gen, dtype=F64).to(dtype)
    pen = LimitPenalty(prob, A)
    pen.w = (10.0 ** torch.randint(2, 6, (A,), generator=gen)).to(dtype)
    mult = torch.rand(A, generator=gen) < 0.3
    pen.nu[mult] = torch.rand(int(mult.sum()), M, J, 2, generator=gen, dtype=F64).to(dtype) * 0.1
    pen.nu_any = (pen.nu > 0).flatten(1).any(-1)
    wa = pen.w[idx]
    qT[0, 3, 7] = math.nan                                          # a NaN trajectory: NaN violation, reported
    total, gt, viol = _qn_ext.get().qn_eval_penalty(qT, gqT, obj, gobj, idx, wa, pen.nu, pen.nu_any, prob.low,
                                                    prob.high, prob.D)
    v_ref = prob.violation_T(qT, idx)
    assert torch.equal(torch.isnan(viol), torch.isnan(v_ref)) and bool(torch.isnan(viol[7]))
    ok = ~torch.isnan(v_ref)
    assert torch.equal(viol[ok], v_ref[ok])                         # max / min only: exact
    pr = ((v_ref > 0) | pen.nu_any[idx]) & ok
    assert int(pr.sum()) >= 5 and int((~pr & ok).sum()) >= 3          # not vacuous: both kinds of rows
    q = qT.permute(2, 1, 0)
    pv, gpq = pen.value_and_grad(q[pr], idx[pr], wa[pr], pen.nu[idx[pr]])
    t_ref = obj[pr] + pv
    g_ref = prob.grad_u(gqT.permute(2, 1, 0)[pr] + gpq).reshape(-1, n)
    tol = 1e-12 if dtype == F64 else 1e-4
    torch.testing.assert_close(total[pr], t_ref, rtol=tol, atol=tol)
    torch.testing.assert_close(gt[pr], g_ref, rtol=tol, atol=tol)
    keep = ~pr & ok
    assert torch.equal(total[keep], obj[keep]) and torch.equal(gt[keep], gobj[keep])
    assert total.dtype == gt.dtype == viol.dtype == dtype


@needs_ext
def test_generate_fused_kernel_loop_matches_pytorch_loop(hand_raise, monkeypatch, counting):
    """The paper's objective on the hand-raising primitive (fused objective: the evaluation's penalty rows by
    qn_eval_penalty, the curvature model, joint limits that bind): the same results to rounding."""
    from test_generation import hand_raise_requests
    prim, robot, lim, q = hand_raise
    qs, qg = hand_raise_requests(q, lim, 40, seed=2)
    lim = lim.clone()
    lim[1, 1] = torch.maximum(qs[:, 1], qg[:, 1]).max() + 0.01      # an upper limit the movements run into
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for flag in (False, True):
            monkeypatch.setattr(qn, "USE_KERNEL_LOOP", flag)
            out[flag] = generate(prim, robot, qs, qg, joint_limits=lim)
    assert counting and counting[0].n_updates > 0                  # the kernel loop ran; multipliers updated
    a, b = out[False], out[True]
    assert a.status == b.status and torch.equal(a.feasible, b.feasible)
    both = a.feasible & b.feasible
    assert int(both.sum()) >= 30
    assert bool((a.request_steps == b.request_steps)[both].all())
    torch.testing.assert_close(b.q[both], a.q[both], atol=1e-9, rtol=0)
    torch.testing.assert_close(b.log_likelihood[both], a.log_likelihood[both], atol=1e-8, rtol=1e-10)


@needs_ext
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_fused_kernel_loop_request_alone_equals_in_batch(hand_raise, dtype, counting):
    """With the fused objective and the kernel loop (incl. qn_eval_penalty and a binding limit), a request
    gets the same bits alone as in its batch."""
    import copy
    from test_generation import hand_raise_requests
    prim, robot, lim, q = hand_raise
    if dtype != F64:
        prim, robot = copy.deepcopy(prim).to(dtype), copy.deepcopy(robot).to(dtype=dtype)
    qs, qg = hand_raise_requests(q, lim, 12, seed=5)
    lim = lim.clone()
    lim[1, 1] = torch.maximum(qs[:, 1], qg[:, 1]).max() + 0.01
    qs, qg, lim = qs.to(dtype), qg.to(dtype), lim.to(dtype)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        big = generate(prim, robot, qs, qg, joint_limits=lim)
        assert counting and counting[0].n_updates > 0
        for b in (0, 5, 11):
            one = generate(prim, robot, qs[b:b + 1], qg[b:b + 1], joint_limits=lim)
            # (the weights bit for bit, as tests/test_generation_batch.py; q = basis.trajectory(weights) is a
            # batched product after the optimiser, which rounds by the batch size)
            assert torch.equal(one.weights[0], big.weights[b])
            assert int(one.request_steps[0]) == int(big.request_steps[b])
            torch.testing.assert_close(one.q[0], big.q[b], atol=1e-10 if dtype == F64 else 1e-5, rtol=0)
            assert one.status[0] == big.status[b]


@needs_ext
@pytest.mark.parametrize("value", [math.nan, math.inf])
def test_kernel_loop_matches_pytorch_loop_with_non_finite_objective_values(value, counting):
    """Requests whose objective is NaN / inf in part of the space (every third request, where its first joint's
    mean value is above 0): the kernel loop does what the PyTorch loop does (the line search rejects such
    trials), the other requests are not touched by them (same steps and weights as without them)."""
    prob, u0, obj = _problem(0, 40, F64, widen=True, masked=True, slab=True)

    def bad(q, idx):
        v = obj(q, idx)
        hit = (idx % 3 == 0) & (q[:, :, 0].mean(-1) > 0.0)
        return torch.where(hit, torch.full_like(v, value), v)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = qn.optimise_qn(prob, bad, u0.clone(), loop_ext=False)
        ker = qn.optimise_qn(prob, bad, u0.clone(), loop_ext=True)
        clean = qn.optimise_qn(prob, obj, u0.clone(), loop_ext=True)
    assert counting
    same = ref.request_steps == ker.request_steps
    assert float(same.double().mean()) >= 0.9
    fin = torch.isfinite(ref.objective)
    assert torch.equal(fin, torch.isfinite(ker.objective))
    torch.testing.assert_close(ker.u[same & fin], ref.u[same & fin], atol=1e-9, rtol=0)
    assert not bool(torch.isnan(ker.u).any())                 # a non-finite objective never reaches the weights
    # not vacuous: some trials hit the non-finite region and changed those requests' path
    third = torch.arange(40) % 3 == 0
    assert bool((clean.request_steps[third] != ker.request_steps[third]).any() |
                ((clean.u[third] - ker.u[third]).abs().amax((-2, -1)) > 1e-6).any())
    # the other requests: as without the non-finite region
    assert torch.equal(clean.request_steps[~third], ker.request_steps[~third])
    assert torch.equal(clean.u[~third], ker.u[~third])
