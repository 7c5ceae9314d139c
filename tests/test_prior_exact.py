"""The weight prior is evaluated on the optimiser's own weights: the exact inverse of eq. (3)
(``torchmove.prior.trajectory_weights``), not ``basis.project``'s re-projection, so a dominant prior reproduces
the ProMP conditioned mean where no constraint binds."""
from __future__ import annotations

import copy

import pytest
import torch

import torchmove as tm
from torchmove.prior import (PriorFusedObjective, conditioned_weights, trajectory_prior, trajectory_weights,
                             weight_prior)

F64 = torch.float64


@pytest.fixture(scope="module")
def setup():
    demos = tm.data.synthetic("hand_raise", n=12, seed=3, M=50)
    robot = tm.robots.load("human_arm")
    prim = tm.MovementPrimitive.learn(demos[:9], robot, n_states=3, n_components=3, M=50)
    return demos, robot, prim


def test_trajectory_weights_invert_eq3_exactly(setup):
    demos, _, prim = setup
    b = prim.basis
    w = b.project(demos.to_tensor()) + 0.2 * torch.randn(12, b.n_joints, b.n_components + 1, dtype=F64,
                                                         generator=torch.Generator().manual_seed(1))
    w = w * torch.cat([b.component_mask, torch.ones(b.n_joints, 1, dtype=torch.bool)], -1)   # masked slots 0
    q = b.trajectory(w)
    torch.testing.assert_close(trajectory_weights(b, q), w, atol=1e-10, rtol=0)
    # basis.project is not this inverse: its offset-after-components fit misses w (what made the prior inexact)
    assert float((b.project(q) - w).abs().max()) > 1e-4
    # batched over leading dimensions, dtype follows q
    assert trajectory_weights(b, q.reshape(3, 4, *q.shape[1:])).shape == (3, 4, *w.shape[1:])
    w32 = trajectory_weights(b, q.float())
    assert w32.dtype == torch.float32
    torch.testing.assert_close(w32.double(), w, atol=2e-4, rtol=0)


def test_trajectory_weights_bad_inputs(setup):
    from torchmove.errors import ParameterError, ShapeError

    _, _, prim = setup
    b = prim.basis
    with pytest.raises(ShapeError, match=r"expected \(\.\.\., 50, 4\)"):
        trajectory_weights(b, torch.zeros(2, 49, 4, dtype=F64))
    with pytest.raises(ShapeError, match="expected"):
        trajectory_weights(b, torch.zeros(50, dtype=F64))
    with pytest.raises(ParameterError, match="floating-point"):
        trajectory_weights(b, torch.zeros(50, 4, dtype=torch.int64))
    with pytest.raises(ParameterError, match="floating-point"):
        trajectory_weights(b, [[0.0] * 4] * 50)


def test_fused_prior_gradient_matches_finite_differences(setup):
    demos, _, prim = setup
    tp = trajectory_prior(prim.basis, prim.demonstrations, 7.0, 2.0, 0.5, duration=prim.duration)
    fused = PriorFusedObjective(None, tp, 1.0, prim.basis, F64, "cpu")
    qT = (demos.to_tensor()[9:12] + 0.01).permute(2, 1, 0).contiguous()     # (J, M, A)
    f, g = fused.value_and_grad(qT)
    gen = torch.Generator().manual_seed(2)
    h = 1e-6
    for _ in range(5):
        d = torch.randn(qT.shape, dtype=F64, generator=gen)
        fp, _ = fused.value_and_grad(qT + h * d)
        fm, _ = fused.value_and_grad(qT - h * d)
        fd = (fp - fm) / (2 * h)
        torch.testing.assert_close(fd, (g * d).sum((0, 1)), rtol=1e-6, atol=1e-8)
    # the value is the Mahalanobis term on the exact weights plus the smoothness term
    q = qT.permute(2, 1, 0)
    want = 0.5 * tp.mahalanobis2(trajectory_weights(prim.basis, q)) / prim.M + tp.smooth_value(q)
    torch.testing.assert_close(f, want, rtol=1e-10, atol=1e-12)


def _free_requests(prim, robot, demos):
    """Held-out starts / goals whose conditioned mean lies well inside the weight box and the joint limits."""
    b = prim.basis
    q = demos.to_tensor()
    qs = torch.cat([q[9:, 0], q[:9, 0] + 0.01])
    qg = torch.cat([q[9:, -1], q[:9, -1] - 0.01])
    wc = conditioned_weights(b, prim.weight_prior(), qs, qg)
    lo, hi = b.bounds(0.3)
    traj = b.trajectory(wc)
    lim = robot.joint_limits.to(F64)
    inside = ((wc[..., :-1] >= 0.9 * lo[:, :-1]) & (wc[..., :-1] <= 0.9 * hi[:, :-1])).flatten(1).all(-1) \
        & ((traj > lim[:, 0] + 0.02) & (traj < lim[:, 1] - 0.02)).flatten(1).all(-1)
    return qs[inside], qg[inside], wc[inside]


def test_a_dominant_prior_reproduces_the_conditioned_mean(setup):
    demos, robot, prim = setup
    qs, qg, wc = _free_requests(prim, robot, demos)
    assert qs.shape[0] >= 3
    tp = trajectory_prior(prim.basis, prim.demonstrations, 1e5, duration=prim.duration)
    res = tm.generate(prim, robot, qs, qg, prior=tp, prior_weight=1.0)
    assert bool(res.feasible.all())
    want = prim.basis.trajectory(wc)
    assert float((res.q - want).abs().max()) < 1e-4
    torch.testing.assert_close(res.weights, wc, atol=1e-4, rtol=0)
    # the generic autograd path agrees
    slow = tm.generate(prim, robot, qs, qg, prior=tp, prior_weight=1.0, fused=False)
    assert float((slow.q - want).abs().max()) < 1e-4


def test_prior_generation_in_float32(setup):
    demos, robot, prim = setup
    qs, qg, wc = _free_requests(prim, robot, demos)
    prim32, robot32 = copy.deepcopy(prim).to(torch.float32), copy.deepcopy(robot).to(dtype=torch.float32)
    tp = trajectory_prior(prim.basis, prim.demonstrations, 1e3, duration=prim.duration)
    r32 = tm.generate(prim32, robot32, qs.float(), qg.float(), prior=tp, prior_weight=1.0)
    r64 = tm.generate(prim, robot, qs, qg, prior=tp, prior_weight=1.0)
    assert r32.q.dtype == torch.float32 and bool(torch.isfinite(r32.q).all())
    assert float((r32.q.double() - r64.q).abs().max()) < 5e-3


# ---------------------------------------------------------------------- the prediction box
def test_prediction_box_margin_holds_every_left_out_demonstration(setup):
    from torchmove.basis import PCABasis
    from torchmove.errors import ParameterError
    from torchmove.prior import prediction_box_margin

    _, _, prim = setup
    delta = prediction_box_margin(prim, floor=0.0)
    q = prim.demonstrations
    N, p = q.shape[0], prim.basis.n_components
    ratios = []
    for k in range(N):   # independent reference: refit without k, k's weights against the box of the others
        b = PCABasis.fit(q[[i for i in range(N) if i != k]], n_components=p, degree=prim.basis.degree)
        lo, hi = b.bounds(delta)
        c = b.project(q[k])[:, :p]
        assert bool(((c >= lo[:, :p] - 1e-9) & (c <= hi[:, :p] + 1e-9)).all())
        ratios.append(float((c.abs() / b.projection_max_.clamp_min(1e-300))[b.component_mask].max()))
    assert abs(delta - (max(ratios) - 1.0)) < 1e-9 or (delta == 0.0 and max(ratios) <= 1.0)
    assert prediction_box_margin(prim) == max(0.3, delta)   # generate's default is the floor
    with pytest.raises(ParameterError, match="floor"):
        prediction_box_margin(prim, floor=-1.0)
    few = tm.MovementPrimitive.learn(tm.data.synthetic("hand_raise", n=4, seed=3, M=50), tm.robots.load("human_arm"),
                                     n_states=3, n_components=3, M=50)
    with pytest.raises(ParameterError, match=">= 5 demonstrations"):
        prediction_box_margin(few)


def test_select_trajectory_prior_delta(setup):
    from torchmove.errors import ParameterError
    from torchmove.prior import select_trajectory_prior

    _, robot, prim = setup
    cands = ((0.0, 0.0, 0.0), (1000.0, 0.0, 0.0))
    _, narrow = select_trajectory_prior(prim, robot, candidates=cands, delta=0.0)
    _, wide = select_trajectory_prior(prim, robot, candidates=cands, delta=3.0)
    assert narrow != wide   # the box reaches the inner generations
    with pytest.raises(ParameterError, match="delta"):
        select_trajectory_prior(prim, robot, candidates=cands, delta=-0.1)
