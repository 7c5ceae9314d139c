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
