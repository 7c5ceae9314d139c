"""Task-space via-points of tm.generate (``via_hand=[(t, xyz, tol)]``) on the hand-raising primitive."""
from __future__ import annotations

import os
import sys
import warnings

import pytest
import torch

sys.path.insert(0, os.path.dirname(__file__))
from test_generation import hand_raise, hand_raise_requests  # noqa: E402,F401

from torchmove.errors import GenerationWarning, NonFiniteError, ParameterError, ShapeError  # noqa: E402
from torchmove.generation import generate  # noqa: E402

T_VIA = 0.5
TOL = 0.01


def _hand_at(prim, robot, weights, t):
    qt = prim.basis.trajectory(weights, t=torch.tensor([t], dtype=weights.dtype))[:, 0]
    return robot.fk(qt)


def _shifted_targets(prim, robot, res, shift, seed=0):
    """Hand positions at T_VIA of the unconstrained optimum, moved by ``shift`` m in a random direction."""
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(res.q.shape[0], 3, generator=g, dtype=res.q.dtype)
    return _hand_at(prim, robot, res.weights, T_VIA) + shift * d / d.norm(dim=-1, keepdim=True)


def _quiet(**kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GenerationWarning)
        return generate(**kw)


@pytest.fixture(scope="module")
def setup(hand_raise):
    prim, robot, lim, q = hand_raise
    qs, qg = hand_raise_requests(q, lim, 5, seed=4)
    free = generate(prim, robot, qs, qg, joint_limits=lim)
    assert free.feasible.all()
    target = _shifted_targets(prim, robot, free, 0.04)
    return prim, robot, lim, qs, qg, free, target


def _check_met(prim, robot, res, target, qs, qg):
    dist = (_hand_at(prim, robot, res.weights, T_VIA) - target).norm(dim=-1)
    assert (dist <= TOL).all(), dist
    torch.testing.assert_close(res.via_hand_error, dist, atol=1e-12, rtol=0)
    assert res.feasible.all() and res.status == ["ok"] * len(res.status)
    assert res.boundary_error.max() <= 1e-9 and res.limit_violation.max() <= 1e-4
    torch.testing.assert_close(res.q[:, 0], qs, atol=1e-9, rtol=0)
    torch.testing.assert_close(res.q[:, -1], qg, atol=1e-9, rtol=0)


def test_hand_via_point_missed_by_the_optimum_is_met(setup):
    prim, robot, lim, qs, qg, free, target = setup
    # the unconstrained optimum misses the targets by 4 cm (3 cm beyond the tolerance)
    assert ((_hand_at(prim, robot, free.weights, T_VIA) - target).norm(dim=-1) > 0.039).all()
    res = generate(prim, robot, qs, qg, joint_limits=lim, via_hand=[(T_VIA, target, TOL)])
    _check_met(prim, robot, res, target, qs, qg)
    # the constraint binds: the hand stops at the edge of the ball, and the movement is less likely
    assert (res.via_hand_error >= 0.9 * TOL).all()
    assert (res.log_likelihood < free.log_likelihood).all()
    assert torch.isfinite(res.log_likelihood).all()


def test_via_point_never_active_changes_nothing(setup, monkeypatch):
    prim, robot, lim, qs, qg, free, _ = setup
    near = _hand_at(prim, robot, free.weights, T_VIA) + 0.1
    # with the default loops (C++ without the term, PyTorch with it): the same result to rounding
    res = generate(prim, robot, qs, qg, joint_limits=lim, via_hand=[(T_VIA, near, 1.0)])
    assert res.feasible.all()
    torch.testing.assert_close(res.q, free.q, atol=1e-9, rtol=0)
    torch.testing.assert_close(res.log_likelihood, free.log_likelihood, atol=1e-8, rtol=1e-10)
    # the same optimiser loop with and without the term: a hand term takes the PyTorch loop, which the C++
    # loop (no hand term) agrees with to rounding, not bitwise
    from torchmove.generation.optim import quasi_newton as qn
    monkeypatch.setattr(qn, "USE_KERNEL_LOOP", False)
    free = generate(prim, robot, qs, qg, joint_limits=lim)
    res = generate(prim, robot, qs, qg, joint_limits=lim, via_hand=[(T_VIA, near, 1.0)])
    assert res.feasible.all()
    assert torch.equal(res.q, free.q) and torch.equal(res.request_steps, free.request_steps)


def test_met_via_point_inside_tolerance_changes_little(setup):
    # active at most on the way (the iterates can leave the 5 cm ball): the same optimum to tolerance
    prim, robot, lim, qs, qg, free, _ = setup
    near = _hand_at(prim, robot, free.weights, T_VIA)
    res = generate(prim, robot, qs, qg, joint_limits=lim, via_hand=[(T_VIA, near, 0.05)])
    assert res.feasible.all()
    torch.testing.assert_close(res.q, free.q, atol=1e-5, rtol=0)
    # relative to the optimiser's own stopping tolerance (1e-6 relative improvement): the same optimum
    torch.testing.assert_close(res.log_likelihood, free.log_likelihood, atol=0, rtol=1e-7)


def test_unreachable_hand_via_point_is_reported_and_others_unaffected(setup):
    prim, robot, lim, qs, qg, free, target = setup
    far = target.clone()
    far[2, 2] += 10.0
    with pytest.warns(GenerationWarning, match="via_unreachable"):
        res = generate(prim, robot, qs, qg, joint_limits=lim, via_hand=[(T_VIA, far, TOL)])
    assert not bool(res.feasible[2]) and res.status[2] == "via_unreachable"
    assert "via_hand[0]" in res.reason[2] and "t = 0.5" in res.reason[2] and "0.01 m" in res.reason[2]
    assert f"{float(res.via_hand_error[2]):.4g} m" in res.reason[2]
    assert res.via_hand_error[2] > 5.0
    assert res.boundary_error[2] <= 1e-9          # the boundary values still hold
    ok = [0, 1, 3, 4]
    met = generate(prim, robot, qs[ok], qg[ok], joint_limits=lim, via_hand=[(T_VIA, target[ok], TOL)])
    assert res.feasible[ok].all() and all(res.status[i] == "ok" for i in ok)
    assert (res.via_hand_error[ok] <= TOL).all()
    torch.testing.assert_close(res.q[ok], met.q, atol=1e-9, rtol=0)


def test_alone_equals_in_batch(setup):
    prim, robot, lim, qs, qg, _, target = setup
    res = generate(prim, robot, qs, qg, joint_limits=lim, via_hand=[(T_VIA, target, TOL)])
    one = generate(prim, robot, qs[3:4], qg[3:4], joint_limits=lim, via_hand=[(T_VIA, target[3], TOL)])
    torch.testing.assert_close(one.q[0], res.q[3], atol=1e-10, rtol=0)
    assert int(one.request_steps[0]) == int(res.request_steps[3])


def test_two_hand_via_points_and_a_joint_via_point(setup):
    prim, robot, lim, qs, qg, _, target = setup
    one = generate(prim, robot, qs, qg, joint_limits=lim, via_hand=[(T_VIA, target, TOL)])
    t2 = 0.7
    x2 = _hand_at(prim, robot, one.weights, t2) + torch.tensor([0.015, 0.0, 0.0], dtype=qs.dtype)
    k = round(0.2 * (prim.M - 1))
    qv = torch.full_like(qs, float("nan"))
    qv[:, 2] = one.q[:, k, 2] + 0.01     # shoulder rotation near its value at t_j = k / (M - 1)
    res = _quiet(primitive=prim, robot=robot, q_start=qs, q_goal=qg, joint_limits=lim,
                 via=[(k / (prim.M - 1), qv)], via_hand=[(T_VIA, target, TOL), (t2, x2, TOL)])
    assert res.feasible.all(), res.reason
    for t, x in ((T_VIA, target), (t2, x2)):
        assert ((_hand_at(prim, robot, res.weights, t) - x).norm(dim=-1) <= TOL).all()
    assert res.via_error.max() <= 1e-9


def test_adam_meets_hand_via_point(setup):
    prim, robot, lim, qs, qg, _, target = setup
    res = generate(prim, robot, qs[:2], qg[:2], joint_limits=lim, via_hand=[(T_VIA, target[:2], TOL)],
                   method="adam")
    _check_met(prim, robot, res, target[:2], qs[:2], qg[:2])


def test_without_via_hand_unchanged(setup):
    prim, robot, lim, qs, qg, free, _ = setup
    for empty in (None, []):
        res = generate(prim, robot, qs, qg, joint_limits=lim, via_hand=empty)
        assert torch.equal(res.q, free.q) and torch.equal(res.request_steps, free.request_steps)
        assert torch.equal(res.via_hand_error, torch.zeros_like(res.via_hand_error))


@pytest.mark.parametrize("via_hand, err, match", [
    ("0.5", ParameterError, "via_hand is str"),
    ([(0.5, [0.1, 0.2, 0.3])], ParameterError, r"via_hand\[0\] is"),
    ([(1.0, [0.1, 0.2, 0.3], 0.01)], ParameterError, r"via_hand\[0\] has time 1.0"),
    ([(0.5, [0.1, 0.2, 0.3], 0.01), (float("nan"), [0.1, 0.2, 0.3], 0.01)], ParameterError,
     r"via_hand\[1\] has time nan"),
    ([(0.5, [0.1, 0.2, 0.3], 0.0)], ParameterError, r"via_hand\[0\] has tolerance 0.0"),
    ([(0.5, [0.1, 0.2, 0.3], -1)], ParameterError, r"via_hand\[0\] has tolerance -1"),
    ([(0.5, [0.1, 0.2, 0.3], float("inf"))], ParameterError, r"via_hand\[0\] has tolerance inf"),
    ([(0.5, [0.1, 0.2], 0.01)], ShapeError, r"via_hand\[0\] position has shape \(1, 2\)"),
    ([(0.5, torch.zeros(3, 3, dtype=torch.float64), 0.01)], ShapeError, r"via_hand\[0\] position has shape"),
    ([(0.5, [0.1, float("nan"), 0.3], 0.01)], NonFiniteError, r"via_hand\[0\] position contains NaN"),
    ([(0.5, [0.1, float("inf"), 0.3], 0.01)], NonFiniteError, r"via_hand\[0\] position"),
])
def test_bad_inputs_refused(setup, via_hand, err, match):
    prim, robot, lim, qs, qg, _, _ = setup
    with pytest.raises(err, match=match):
        generate(prim, robot, qs[:2], qg[:2], joint_limits=lim, via_hand=via_hand)
