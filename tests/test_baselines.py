"""Tests of torchmove.baselines: replay, interpolation, MV / MA / MAV / MAA, SLSQP reference."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchmove import baselines
from torchmove.errors import ShapeError

F64 = torch.float64


@pytest.fixture(scope="module")
def hand_raise():
    import torchmove as tm

    demos = tm.data.synthetic("hand_raise")
    prim = tm.MovementPrimitive.learn(demos, tm.robots.load("human_arm"), n_states=5, n_components=4)
    robot = tm.robots.load("humanoid2")
    lim = robot.joint_limits.clone()
    lim[3, 1] = 2 * math.pi / 3
    return prim, robot, lim, demos


def _requests(demos, lim, B, seed=0):
    import sys, pathlib
    sys.path.insert(0, str(pathlib.Path(__file__).parent))
    from test_generation import hand_raise_requests
    return hand_raise_requests(demos.to_tensor(), lim, B, seed=seed)


def test_replay_matches_primitive_log_likelihood(hand_raise):
    prim, robot, lim, demos = hand_raise
    res = baselines.replay(prim, robot, demos)
    q = demos.to_tensor()
    assert res.q.shape == q.shape
    torch.testing.assert_close(res.log_likelihood, prim.log_likelihood(q, robot), atol=1e-9, rtol=0)
    assert (res.boundary_error == 0).all()
    # replaying on the demonstrator itself gives the training log-likelihood
    import torchmove as tm
    own = baselines.replay(prim, tm.robots.load("human_arm"), q[:5])
    torch.testing.assert_close(own.log_likelihood, prim.training_log_likelihood[:5].to(F64), atol=1e-6, rtol=0)
    with pytest.raises(ShapeError):
        baselines.replay(prim, robot, q[:, :50, :3])


def test_interpolate_meets_boundary_and_derivatives(hand_raise):
    prim, robot, lim, demos = hand_raise
    qs, qg = _requests(demos, lim, 5)
    res = baselines.interpolate(prim, robot, qs, qg, joint_limits=lim)
    np.testing.assert_allclose(res.weights.numpy(), prim.basis.interpolate(qs, qg).numpy(), atol=1e-12)
    assert res.boundary_error.max() < 1e-6
    assert torch.isfinite(res.log_likelihood).all()


def test_criteria_objectives_match_numpy(hand_raise):
    prim, robot, lim, demos = hand_raise
    q = demos.to_tensor()[:3]
    idx = torch.arange(3)
    dt = prim.duration / (prim.M - 1)
    qn = q.numpy()
    vel = np.gradient(qn, dt, axis=1, edge_order=2)
    acc = np.gradient(vel, dt, axis=1, edge_order=2)
    f = lambda name: baselines.criterion_objective(name)(prim, robot)(q, idx).numpy()  # noqa: E731
    np.testing.assert_allclose(f("MAV"), (vel ** 2).sum(-1).mean(-1), rtol=1e-12)
    np.testing.assert_allclose(f("MAA"), (acc ** 2).sum(-1).mean(-1), rtol=1e-12)
    hand = robot.fk(q).numpy() / robot.reach
    hv = np.gradient(hand, dt, axis=1, edge_order=2)
    np.testing.assert_allclose(f("MV"), (hv ** 2).sum(-1).mean(-1), rtol=1e-9)
    ha = np.gradient(hv, dt, axis=1, edge_order=2)
    np.testing.assert_allclose(f("MA"), (ha ** 2).sum(-1).mean(-1), rtol=1e-9)
    with pytest.raises(ValueError):
        baselines.criterion_objective("XYZ")


def test_criteria_satisfy_constraints_and_are_less_likely(hand_raise):
    """Paper Sec. IV-D: the alternative criteria give far less likely movements than ours."""
    prim, robot, lim, demos = hand_raise
    qs, qg = _requests(demos, lim, 4, seed=4)
    out = baselines.compare(prim, robot, qs, qg, joint_limits=lim)
    assert set(out) == {"ours", "interpolate", "MV", "MA", "MAV", "MAA"}
    ours = out["ours"].log_likelihood
    lo, hi = prim.basis.bounds(0.3)
    for name in ("MV", "MA", "MAV", "MAA"):
        r = out[name]
        assert r.boundary_error.max() <= 1e-9, name
        assert r.limit_violation.max() <= 1e-4, name
        assert bool((r.weights >= lo - 1e-12).all() and (r.weights <= hi + 1e-12).all()), name
        assert (ours >= r.log_likelihood - 1e-6).all(), name
        assert torch.isfinite(r.log_likelihood).all()
    # each criterion is (close to) minimal for its own objective among the candidates
    idx = torch.arange(4)
    for name in ("MAV", "MAA"):   # convex problems: the optimiser reaches the minimum
        f = baselines.criterion_objective(name)(prim, robot)
        own = f(out[name].q, idx)
        for other in ("ours", "MV", "MA"):
            assert (own <= f(out[other].q, idx) * (1 + 1e-3) + 1e-9).all(), (name, other)


def test_slsqp_reference_solves_the_same_problem(hand_raise):
    prim, robot, lim, demos = hand_raise
    qs, qg = _requests(demos, lim, 2, seed=6)
    ref = baselines.slsqp(prim, robot, qs, qg, joint_limits=lim)
    assert ref.boundary_error.max() < 1e-7
    assert ref.limit_violation.max() < 1e-6
    from torchmove.generation import generate
    ours = generate(prim, robot, qs, qg, joint_limits=lim)
    assert (ours.log_likelihood >= ref.log_likelihood - 0.5).all()


# ------------------------------------------------------------------------------ task-space via-points
def _hand_targets(prim, robot, weights, t, shift, seed=0):
    """Hand positions at t of the movements with these weights, moved by ``shift`` m in random directions."""
    qt = prim.basis.trajectory(weights, t=torch.tensor([t], dtype=weights.dtype))[:, 0]
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(weights.shape[0], 3, generator=g, dtype=weights.dtype)
    return robot.fk(qt) + shift * d / d.norm(dim=-1, keepdim=True)


def _distance(prim, robot, weights, t, target):
    qt = prim.basis.trajectory(weights, t=torch.tensor([t], dtype=weights.dtype))[:, 0]
    return (robot.fk(qt) - target).norm(dim=-1)


def test_slsqp_meets_a_hand_via_point(hand_raise):
    prim, robot, lim, demos = hand_raise
    qs, qg = _requests(demos, lim, 2, seed=8)
    free = baselines.slsqp(prim, robot, qs, qg, joint_limits=lim)
    target = _hand_targets(prim, robot, free.weights, 0.5, 0.03)
    assert (_distance(prim, robot, free.weights, 0.5, target) > 0.02).all()   # the optimum misses it
    ref = baselines.slsqp(prim, robot, qs, qg, joint_limits=lim, via_hand=[(0.5, target, 0.01)])
    dist = _distance(prim, robot, ref.weights, 0.5, target)
    assert (dist <= 0.01).all() and ref.feasible.all(), dist
    torch.testing.assert_close(ref.via_hand_error, dist, atol=1e-12, rtol=0)
    assert ref.boundary_error.max() < 1e-7 and ref.limit_violation.max() < 1e-6
    assert (ref.log_likelihood <= free.log_likelihood + 1e-6).all()


@pytest.mark.parametrize("name", ["MAV", "MV"])
def test_criteria_meet_a_hand_via_point(hand_raise, name):
    prim, robot, lim, demos = hand_raise
    qs, qg = _requests(demos, lim, 3, seed=9)
    free = baselines.CRITERIA[name](prim, robot, qs, qg, joint_limits=lim)
    target = _hand_targets(prim, robot, free.weights, 0.4, 0.03, seed=1)
    res = baselines.CRITERIA[name](prim, robot, qs, qg, joint_limits=lim, via_hand=[(0.4, target, 0.01)])
    dist = _distance(prim, robot, res.weights, 0.4, target)
    # met on most requests (a target the box and limits cannot reach, SLSQP neither, is reported)
    met = dist <= 0.01
    assert int(met.sum()) >= 2 and res.feasible.tolist() == met.tolist(), (dist, res.status)
    assert [s == "ok" for s in res.status] == met.tolist()
    assert [s == "via_unreachable" for s in res.status] == (~met).tolist()
    torch.testing.assert_close(res.via_hand_error, dist, atol=1e-12, rtol=0)
    assert res.boundary_error.max() <= 1e-9
    # the criterion pays for it
    assert (res.objective[met] >= free.objective[met] * (1 - 1e-9)).all()


def test_criteria_meet_end_velocities(hand_raise):
    prim, robot, lim, demos = hand_raise
    qs, qg = _requests(demos, lim, 3, seed=10)
    res = baselines.minimum_joint_acceleration(prim, robot, qs, qg, joint_limits=lim, dq_start=0.0, dq_goal=0.0)
    v = prim.basis.trajectory(res.weights, t=torch.tensor([0.0, 1.0], dtype=F64), derivative=1)
    assert float(v.abs().max()) <= 1e-9 and float(res.velocity_error.max()) <= 1e-9 and res.feasible.all()


@pytest.mark.slow
def test_hand_via_point_generate_vs_slsqp(hand_raise):
    """10 requests, the hand at t = 0.5 moved 3 cm off the unconstrained optimum, tol 1 cm: generate meets it
    and is >= SLSQP - 0.5 on >= 80 % of SLSQP's feasible requests."""
    from torchmove.generation import generate
    prim, robot, lim, demos = hand_raise
    qs, qg = _requests(demos, lim, 10, seed=12)
    free = generate(prim, robot, qs, qg, joint_limits=lim)
    target = _hand_targets(prim, robot, free.weights, 0.5, 0.03, seed=3)
    via_hand = [(0.5, target, 0.01)]
    res = generate(prim, robot, qs, qg, joint_limits=lim, via_hand=via_hand)
    ref = baselines.slsqp(prim, robot, qs, qg, joint_limits=lim, via_hand=via_hand)
    ok = ref.feasible
    assert int(ok.sum()) >= 8
    assert res.feasible[ok].all() and float(res.via_hand_error[ok].max()) <= 0.01
    d = (res.log_likelihood - ref.log_likelihood)[ok]
    assert float((d >= -0.5).double().mean()) >= 0.8, d
