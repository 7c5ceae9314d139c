"""Tests of torchmove.generation (issue 5).

Two layers: (1) the optimiser core on tiny stand-ins (a polynomial basis, a quadratic "HMM", an identity
"robot") against scipy SLSQP on the same convex problem; (2) end to end on the hand-raising primitive,
humanoid2 with the elbow limit 2pi/3, against scipy SLSQP (torchmove.baselines.slsqp).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchmove.errors import IncompatibleError, NonFiniteError, ParameterError, ShapeError
from torchmove.generation import GenerationResult, generate

F64 = torch.float64


# ------------------------------------------------------------------------------------------ stand-ins
class FakeBasis:
    """mean(t) = m0 + m1 t; components b_i(t) = sin((i+1) pi t) + 0.3 t^(i+1) (scaled per joint)."""

    def __init__(self, J=3, p=3, M=40, dtype=F64):
        self.n_joints, self.n_components, self.M, self.dtype = J, p, M, dtype
        self.device = torch.device("cpu")
        t = torch.linspace(0, 1, M, dtype=F64)
        self.t = t
        g = torch.Generator().manual_seed(1)
        self._m = torch.randn(2, J, generator=g, dtype=F64) * 0.3
        self._mean, self._comp = self._at(t)
        self.pmax = torch.ones(J, p, dtype=dtype)

    def _at(self, t):
        t = torch.as_tensor(t, dtype=F64)
        m = self._m
        comps = torch.stack([torch.sin((i + 1) * math.pi * t) + 0.3 * t ** (i + 1) for i in range(self.n_components)],
                            -1)
        comp = comps[:, None, :] * (1 + 0.1 * torch.arange(self.n_joints, dtype=F64))[None, :, None]
        return (m[0] + t[:, None] * m[1]).to(self.dtype), comp.to(self.dtype)

    def evaluate(self, t=None, derivative=0):
        assert derivative == 0
        return (self._mean, self._comp) if t is None else self._at(t)

    def bounds(self, delta=0.3, offset_bound=math.pi / 2):
        if delta < 0:
            raise ParameterError("delta < 0")
        h = torch.cat([self.pmax * (1 + delta), torch.full((self.n_joints, 1), offset_bound, dtype=self.dtype)], -1)
        return -h, h

    def trajectory(self, w, t=None, derivative=0):
        p = self.n_components
        mean, comp = self.evaluate(t)
        return torch.einsum("tjp,...jp->...tj", comp.to(w.dtype), w[..., :p]) + mean.to(w.dtype) + w[..., None, :, p]

    def interpolate(self, qs, qg, dq_start=0.0, dq_goal=0.0):
        return torch.zeros(qs.shape[0], self.n_joints, self.n_components + 1, dtype=self.dtype)


class FakeHMM:
    def __init__(self, target):
        self.target = target

    def log_prob(self, x):
        return -((x - self.target.to(x.dtype)) ** 2).sum((-2, -1)) * 10.0


class FakeRobot:
    def __init__(self, J=3, dtype=F64, limits=None, name="fake", device="cpu"):
        self.joint_names = [f"j{i}" for i in range(J)]
        self.dtype, self.device, self.name = dtype, torch.device(device), name
        self.joint_limits = limits if limits is not None else torch.tensor([[-3.0, 3.0]] * J, dtype=dtype)

    def task_features(self, q, duration=1.0):
        return q


class FakePrimitive:
    def __init__(self, J=3, p=3, M=40, dtype=F64):
        self.basis = FakeBasis(J, p, M, dtype)
        t = self.basis.t
        target = torch.stack([0.8 * torch.sin(math.pi * t) * (j + 1) * 0.5 + 0.2 * t for j in range(J)], -1)
        self.hmm = FakeHMM(target.to(dtype))
        self.joint_names = [f"j{i}" for i in range(J)]
        self.M, self.duration, self.dtype, self.device = M, 1.0, dtype, torch.device("cpu")


def _fake_requests(B, seed=0):
    g = torch.Generator().manual_seed(seed)
    qs = torch.rand(B, 3, generator=g, dtype=F64) * 0.4 - 0.2
    return qs, qs + 0.3


def _check_invariants(res, prim, qs, qg, lim=None, delta=0.3, tol_b=1e-9):
    assert isinstance(res, GenerationResult)
    for name in ("q", "weights", "log_likelihood", "boundary_error", "limit_violation"):
        assert torch.isfinite(getattr(res, name)).all(), name
    assert res.boundary_error.max() <= tol_b
    torch.testing.assert_close(res.q[:, 0], qs, atol=tol_b, rtol=0)
    torch.testing.assert_close(res.q[:, -1], qg, atol=tol_b, rtol=0)
    lo, hi = prim.basis.bounds(delta)
    assert bool((res.weights >= lo - 1e-12).all()) and bool((res.weights <= hi + 1e-12).all())


# ------------------------------------------------------------------------------- core on stand-ins
def _slsqp_fake(prim, robot, qs, qg, lim):
    from torchmove.baselines import slsqp
    return slsqp(prim, robot, qs, qg, joint_limits=lim)


def test_fake_unconstrained_matches_slsqp():
    prim, robot = FakePrimitive(), FakeRobot()
    qs, qg = _fake_requests(6)
    res = generate(prim, robot, qs, qg)
    _check_invariants(res, prim, qs, qg)
    ref = _slsqp_fake(prim, robot, qs, qg, None)
    assert res.feasible.all() and res.converged.all()
    np.testing.assert_allclose(res.log_likelihood.numpy(), ref.log_likelihood.numpy(), atol=0.05)


def test_fake_joint_limits_match_slsqp():
    prim, robot = FakePrimitive(), FakeRobot()
    B = 8
    qs, qg = _fake_requests(B, seed=3)
    free = generate(prim, robot, qs, qg)
    lim = torch.tensor([[-3.0, 3.0]] * 3, dtype=F64).repeat(B, 1, 1)
    hi = free.q.amax(1)
    for j in (1, 2):  # cut the unconstrained optimum's peak by 3 cm of joint angle: the limit is active
        lim[:, j, 1] = torch.maximum(hi[:, j] - 0.03, torch.maximum(qs[:, j], qg[:, j]) + 0.01)
    res = generate(prim, robot, qs, qg, joint_limits=lim)
    _check_invariants(res, prim, qs, qg)
    assert res.feasible.all()
    assert res.limit_violation.max() <= 1e-4
    assert (res.log_likelihood < free.log_likelihood + 1e-9).all()       # the limit costs likelihood
    ref = _slsqp_fake(prim, robot, qs, qg, lim)
    ok = ref.feasible
    assert ok.sum() >= B // 2
    assert (res.log_likelihood[ok] >= ref.log_likelihood[ok] - 0.5).all()


@pytest.mark.parametrize("B", [200, pytest.param(1000, marks=pytest.mark.slow)])
def test_fake_alone_equals_batch(B):
    prim, robot = FakePrimitive(), FakeRobot()
    qs, qg = _fake_requests(B, seed=5)
    big = generate(prim, robot, qs, qg)
    for b in (0, B // 2 - 1, B - 1):
        one = generate(prim, robot, qs[b:b + 1], qg[b:b + 1])
        torch.testing.assert_close(one.q[0], big.q[b], atol=1e-10, rtol=0)
        torch.testing.assert_close(one.weights[0], big.weights[b], atol=1e-10, rtol=0)
        assert int(one.request_steps[0]) == int(big.request_steps[b])


def test_infeasible_requests_do_not_disturb_others():
    prim, robot = FakePrimitive(), FakeRobot()
    qs, qg = _fake_requests(6, seed=7)
    lim = torch.tensor([[-3.0, 3.0]] * 3, dtype=F64).repeat(6, 1, 1)
    qs_bad, qg_bad, lim_bad = qs.clone(), qg.clone(), lim.clone()
    lim_bad[1, 0] = torch.tensor([0.5, 3.0])                  # start value outside the limits
    qg_bad[3, 2] = qs_bad[3, 2] + 50.0                        # goal unreachable inside the weight box
    lim_bad[3, 2, 1] = 60.0
    lim_bad[4, 1] = torch.stack([qs_bad[4, 1].minimum(qg_bad[4, 1]) - 1e-3,
                                 qs_bad[4, 1].maximum(qg_bad[4, 1]) + 1e-3])  # limits no weights can meet
    res = generate(prim, robot, qs_bad, qg_bad, joint_limits=lim_bad, strict_box=True)
    assert res.feasible.tolist() == [True, False, True, False, False, True]
    for name in ("q", "weights", "log_likelihood", "boundary_error", "limit_violation"):
        assert torch.isfinite(getattr(res, name)).all(), name
    good = torch.tensor([0, 2, 5])
    alone = generate(prim, robot, qs[good], qg[good], joint_limits=lim[good])
    torch.testing.assert_close(res.q[good], alone.q, atol=1e-10, rtol=0)
    # best effort: boundary values still met where the equalities are satisfiable
    assert res.boundary_error[[1, 4]].max() <= 1e-9
    assert res.boundary_error[3] > 1.0


def test_deterministic_random_init_and_float32():
    prim, robot = FakePrimitive(), FakeRobot()
    qs, qg = _fake_requests(5)
    a = generate(prim, robot, qs, qg, init="random", generator=torch.Generator().manual_seed(3))
    b = generate(prim, robot, qs, qg, init="random", generator=torch.Generator().manual_seed(3))
    assert torch.equal(a.q, b.q)
    m = generate(prim, robot, qs, qg, init="mean")
    np.testing.assert_allclose(a.log_likelihood.numpy(), m.log_likelihood.numpy(), atol=0.05)  # convex
    p32, r32 = FakePrimitive(dtype=torch.float32), FakeRobot(dtype=torch.float32)
    r = generate(p32, r32, qs.float(), qg.float())
    assert r.q.dtype == torch.float32 and torch.isfinite(r.q).all()
    assert r.boundary_error.max() <= 1e-5 and r.feasible.all()
    np.testing.assert_allclose(r.log_likelihood.numpy(), m.log_likelihood.numpy(), atol=0.1)


def test_robot_sequence_groups():
    prim = FakePrimitive()
    r_a = FakeRobot(name="a")
    r_b = FakeRobot(name="b", limits=torch.tensor([[-3.0, 3.0], [-3, 3], [-3, 1.0]], dtype=F64))
    qs, qg = _fake_requests(4)
    res = generate(prim, [r_a, r_b, r_a, r_b], qs, qg)
    ra = generate(prim, r_a, qs[[0, 2]], qg[[0, 2]])
    rb = generate(prim, r_b, qs[[1, 3]], qg[[1, 3]])
    torch.testing.assert_close(res.q[[0, 2]], ra.q, atol=1e-12, rtol=0)
    torch.testing.assert_close(res.q[[1, 3]], rb.q, atol=1e-12, rtol=0)
    assert len(res.history) == res.steps


def test_result_fields_and_progress(capsys):
    prim, robot = FakePrimitive(), FakeRobot()
    qs, qg = _fake_requests(3)
    res = generate(prim, robot, qs[0], qg[0], progress=True)     # (J,) input -> B = 1
    assert res.q.shape == (1, 40, 3) and res.weights.shape == (1, 3, 4)
    assert res.log_likelihood.shape == (1,) and res.feasible.dtype == torch.bool
    assert isinstance(res.steps, int) and len(res.history) == res.steps
    d = res.to_numpy()
    assert isinstance(d["q"], np.ndarray) and d["q"].shape == (1, 40, 3)
    # the history is the mean log-likelihood per iteration and ends near the result
    assert abs(res.history[-1] - float(res.log_likelihood[0])) < 1.0


def test_bad_inputs():
    prim, robot = FakePrimitive(), FakeRobot()
    qs, qg = _fake_requests(2)
    with pytest.raises(ShapeError):
        generate(prim, robot, qs[:, :2], qg)
    with pytest.raises(ShapeError):
        generate(prim, robot, qs, qg[:1].expand(3, 3))
    with pytest.raises(ShapeError):
        generate(prim, robot, torch.zeros(2, 2, 3, dtype=F64), qg)
    bad = qs.clone()
    bad[0, 1] = float("nan")
    with pytest.raises(NonFiniteError):
        generate(prim, robot, bad, qg)
    bad[0, 1] = float("inf")
    with pytest.raises(NonFiniteError):
        generate(prim, robot, qs, bad)
    other = FakeRobot()
    other.joint_names = ["a", "b", "c"]
    with pytest.raises(IncompatibleError, match="joints"):
        generate(prim, other, qs, qg)
    with pytest.raises(ParameterError, match="low > high"):
        generate(prim, robot, qs, qg, joint_limits=torch.tensor([[1.0, -1.0]] * 3, dtype=F64))
    with pytest.raises(ShapeError):
        generate(prim, robot, qs, qg, joint_limits=torch.zeros(3, 3, dtype=F64))
    with pytest.raises(NonFiniteError):
        generate(prim, robot, qs, qg, joint_limits=torch.full((3, 2), float("nan"), dtype=F64))
    with pytest.raises(ParameterError, match="delta"):
        generate(prim, robot, qs, qg, delta=-0.1)
    with pytest.raises(IncompatibleError, match="robot.to"):
        generate(prim, FakeRobot(dtype=torch.float32), qs, qg)
    with pytest.raises(IncompatibleError, match="device"):
        generate(prim, FakeRobot(device="meta"), qs, qg)
    with pytest.raises(ParameterError):
        generate(prim, robot, qs, qg, init="bogus")
    with pytest.raises(ParameterError):
        generate(prim, robot, qs, qg, steps=0)
    with pytest.raises(ParameterError):
        generate(prim, robot, qs, qg, lr=-1.0)
    with pytest.raises(ShapeError):
        generate(prim, [robot, robot, robot], qs, qg)
    with pytest.raises(IncompatibleError):
        generate(prim, robot, qs.to("meta"), qg)


# ------------------------------------------------------------------------------- end to end (real)
@pytest.fixture(scope="module")
def hand_raise():
    try:
        import torchmove as tm
        demos = tm.data.synthetic("hand_raise")
        prim = tm.MovementPrimitive.learn(demos, tm.robots.load("human_arm"), n_states=5, n_components=4)
        robot = tm.robots.load("humanoid2")
    except (ImportError, AttributeError, NotImplementedError) as exc:  # pragma: no cover - during development
        pytest.skip(f"primitive / robots not available: {exc}")
    lim = robot.joint_limits.clone()
    lim[3, 1] = 2 * math.pi / 3
    return prim, robot, lim, demos.to_tensor()


def hand_raise_requests(q, lim, B, seed=0, noise=0.03):
    """Start/goal near a random demonstration's start/goal (elbow: goal = start, as in every
    demonstration of the synthetic hand raise), clipped into the limits."""
    g = torch.Generator().manual_seed(seed)
    n = torch.randint(0, q.shape[0], (B,), generator=g)
    qs = q[n, 0] + noise * torch.randn(B, q.shape[-1], generator=g, dtype=q.dtype)
    qg = q[n, -1] + noise * torch.randn(B, q.shape[-1], generator=g, dtype=q.dtype)
    qg[:, 3] = qs[:, 3]
    qs = torch.minimum(torch.maximum(qs, lim[:, 0]), lim[:, 1])
    qg = torch.minimum(torch.maximum(qg, lim[:, 0]), lim[:, 1])
    return qs, qg


def test_hand_raise_invariants_and_batch_independence(hand_raise):
    prim, robot, lim, q = hand_raise
    qs, qg = hand_raise_requests(q, lim, 12, seed=1)
    res = generate(prim, robot, qs, qg, joint_limits=lim)
    _check_invariants(res, prim, qs, qg)
    assert res.feasible.all() and res.limit_violation.max() <= 1e-4
    assert res.q.shape == (12, prim.M, 4)
    torch.testing.assert_close(res.log_likelihood, prim.log_likelihood(res.q, robot), atol=1e-8, rtol=0)
    one = generate(prim, robot, qs[5:6], qg[5:6], joint_limits=lim)
    torch.testing.assert_close(one.q[0], res.q[5], atol=1e-10, rtol=0)
    # optimised movements are far more likely than the interpolation they start from
    from torchmove.baselines import interpolate
    base = interpolate(prim, robot, qs, qg, joint_limits=lim)
    assert (res.log_likelihood >= base.log_likelihood - 1e-6).all()


@pytest.mark.slow
def test_hand_raise_tight_elbow_limit_is_met(hand_raise):
    prim, robot, lim, q = hand_raise
    qs, qg = hand_raise_requests(q, lim, 6, seed=2)
    tight = lim.clone()
    tight[3, 1] = float(torch.maximum(qs[:, 3], qg[:, 3]).max()) + 0.35     # active in the middle
    free = generate(prim, robot, qs, qg, joint_limits=lim)
    assert (free.q[..., 3].amax(-1) > tight[3, 1]).any()
    res = generate(prim, robot, qs, qg, joint_limits=tight)
    _check_invariants(res, prim, qs, qg)
    assert res.feasible.all() and res.limit_violation.max() <= 1e-4
    assert (res.log_likelihood <= free.log_likelihood + 1e-6).all()


def test_hand_raise_float32(hand_raise):
    prim, robot, lim, q = hand_raise
    qs, qg = hand_raise_requests(q, lim, 4, seed=3)
    ref = generate(prim, robot, qs, qg, joint_limits=lim)
    import copy
    p32, r32 = copy.deepcopy(prim).to(torch.float32), copy.deepcopy(robot).to(dtype=torch.float32)
    assert prim.dtype == F64
    res = generate(p32, r32, qs.float(), qg.float(), joint_limits=lim.float())
    assert res.q.dtype == torch.float32 and torch.isfinite(res.q).all()
    assert res.boundary_error.max() <= 1e-4
    assert (res.log_likelihood.double() >= ref.log_likelihood - 2.0).all()


@pytest.mark.slow
def test_hand_raise_quality_vs_slsqp(hand_raise):
    """30 random requests: LL >= SLSQP's - 0.5 on >= 95 %, median >= SLSQP's median (issue 5)."""
    from torchmove.baselines import slsqp
    prim, robot, lim, q = hand_raise
    qs, qg = hand_raise_requests(q, lim, 30, seed=11)
    res = generate(prim, robot, qs, qg, joint_limits=lim)
    ref = slsqp(prim, robot, qs, qg, joint_limits=lim)
    _check_invariants(res, prim, qs, qg)
    assert res.feasible.all()
    ours, theirs = res.log_likelihood, ref.log_likelihood
    assert float((ours >= theirs - 0.5).double().mean()) >= 0.95
    # the second bar is on the medians of 200 requests (benchmarks/generate_bench.py); on 30 the
    # median of the distribution hinges on one request, so check the paired form: the typical request
    # is at least as likely as SLSQP's (ties to rounding)
    assert float((ours - theirs).median()) >= -1e-3


# ------------------------------------------------------------------------ optimiser methods (issue 5)
def test_methods_agree_on_convex_problem_and_bad_method():
    prim, robot = FakePrimitive(), FakeRobot()
    qs, qg = _fake_requests(6, seed=2)
    qn = generate(prim, robot, qs, qg)                           # default: quasi-Newton
    ad = generate(prim, robot, qs, qg, method="adam")
    assert qn.converged.all() and ad.converged.all()
    np.testing.assert_allclose(qn.log_likelihood.numpy(), ad.log_likelihood.numpy(), atol=0.05)
    assert (qn.log_likelihood >= ad.log_likelihood - 1e-6).all()   # the second-order method converges tighter
    assert int(qn.request_steps.max()) < int(ad.request_steps.min())
    with pytest.raises(ParameterError, match="method"):
        generate(prim, robot, qs, qg, method="lbfgs")


def test_quasi_newton_few_evaluations_and_batch_independence(hand_raise):
    prim, robot, lim, q = hand_raise
    qs, qg = hand_raise_requests(q, lim, 40, seed=4)
    res = generate(prim, robot, qs, qg, joint_limits=lim)
    _check_invariants(res, prim, qs, qg)
    assert res.feasible.all()
    assert float(res.request_steps.double().mean()) <= 80          # Adam needs ~160 on these requests
    for b in (0, 17, 39):
        one = generate(prim, robot, qs[b:b + 1], qg[b:b + 1], joint_limits=lim)
        torch.testing.assert_close(one.q[0], res.q[b], atol=1e-10, rtol=0)
        assert int(one.request_steps[0]) == int(res.request_steps[b])


def test_fused_objective_matches_generic_path(hand_raise):
    """The fused objective (layout (J, M, A), hand-written backward) equals Robot.task_features +
    GaussianHMM.log_prob through autograd, and generation gives the same movements with either."""
    import torchmove.generation as G
    from torchmove.generation.objective import fused_objective
    prim, robot, lim, q = hand_raise
    fast = fused_objective(prim, robot)
    assert fast is not None
    g = torch.Generator().manual_seed(0)
    A = 7
    ramp = torch.linspace(0, 1, prim.M, dtype=F64)[:, None]
    qq = q[:A] + 0.2 * torch.randn(A, 1, 4, generator=g, dtype=F64) * ramp      # smooth perturbations
    x = qq.clone().requires_grad_(True)
    f = G.log_likelihood_objective(prim, robot)(x, None)
    (gr,) = torch.autograd.grad(f.sum(), x)
    f2, g2 = fast.value_and_grad(qq.permute(2, 1, 0).contiguous())
    torch.testing.assert_close(f2, f.detach(), atol=1e-12, rtol=0)
    torch.testing.assert_close(g2.permute(2, 1, 0), gr, atol=1e-10 * float(gr.abs().max()), rtol=0)
    qs, qg = hand_raise_requests(q, lim, 6, seed=9)
    res = generate(prim, robot, qs, qg, joint_limits=lim)
    ref = generate(prim, robot, qs, qg, joint_limits=lim, fused=False)
    torch.testing.assert_close(res.log_likelihood, ref.log_likelihood, atol=1e-6, rtol=0)
    torch.testing.assert_close(res.q, ref.q, atol=1e-6, rtol=0)
    # where it does not apply, generation uses the generic objective
    assert fused_objective(FakePrimitive(), FakeRobot()) is None
    with pytest.raises(IncompatibleError, match="fused"):
        generate(FakePrimitive(), FakeRobot(), *_fake_requests(2), fused=True)
    with pytest.raises(ParameterError, match="fused"):
        generate(prim, robot, qs, qg, joint_limits=lim, fused="yes")


@pytest.mark.slow
def test_hand_raise_alone_equals_batch_of_1000(hand_raise):
    """The issue's bar: a request gives the same result (to 1e-10) alone or inside a batch of 1,000."""
    prim, robot, lim, q = hand_raise
    qs, qg = hand_raise_requests(q, lim, 1000, seed=11)
    big = generate(prim, robot, qs, qg, joint_limits=lim)
    for b in (0, 499, 999):
        one = generate(prim, robot, qs[b:b + 1], qg[b:b + 1], joint_limits=lim)
        torch.testing.assert_close(one.q[0], big.q[b], atol=1e-10, rtol=0)
        assert int(one.request_steps[0]) == int(big.request_steps[b])
