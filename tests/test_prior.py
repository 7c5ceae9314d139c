"""Tests of torchmove.prior: the demonstrations' weight distribution, ProMP conditioning, MAP objective."""
from __future__ import annotations

import pytest
import torch

import torchmove as tm
from torchmove.basis import PCABasis
from torchmove.errors import ParameterError, ShapeError
from torchmove.prior import conditioned_weights, map_objective, weight_prior

F64 = torch.float64


@pytest.fixture(scope="module")
def demos():
    return tm.data.synthetic("hand_raise", n=12, seed=3, M=50)


@pytest.fixture(scope="module")
def basis(demos):
    return PCABasis.fit(demos, n_components=3)


def test_weight_prior_moments(basis, demos):
    q = demos.to_tensor()
    pr = weight_prior(basis, q, shrinkage=0.0, eps=1e-9)
    W = basis.project(q).reshape(len(demos), -1)
    torch.testing.assert_close(pr.mean, W.mean(0))
    S = (W - W.mean(0)).T @ (W - W.mean(0)) / len(demos)
    torch.testing.assert_close(pr.cov, S + 1e-9 * torch.diag(S).mean() * torch.eye(S.shape[0], dtype=F64),
                               atol=1e-12, rtol=1e-9)
    pr = weight_prior(basis, demos)
    assert bool((torch.linalg.eigvalsh(pr.cov) > 0).all())
    torch.testing.assert_close(pr.precision @ pr.cov, torch.eye(pr.cov.shape[0], dtype=F64), atol=1e-6, rtol=0)
    # the training weights' mean Mahalanobis distance is about the dimension (shrinkage lowers it)
    d2 = pr.mahalanobis2(basis.project(demos.to_tensor()))
    assert d2.shape == (len(demos),) and float(d2.mean()) < pr.mean.numel()
    with pytest.raises(ShapeError):
        weight_prior(basis, demos.to_tensor()[:1])
    with pytest.raises(ParameterError, match="shrinkage"):
        weight_prior(basis, demos, shrinkage=2.0)


def test_conditioned_weights_meet_the_boundary(basis, demos):
    pr = weight_prior(basis, demos)
    q = demos.to_tensor()
    g = torch.Generator().manual_seed(0)
    qs = q[:, 0] + 0.05 * torch.randn(q[:, 0].shape, generator=g, dtype=F64)
    qg = q[:, -1] + 0.05 * torch.randn(q[:, -1].shape, generator=g, dtype=F64)
    w = conditioned_weights(basis, pr, qs, qg)
    traj = basis.trajectory(w)
    torch.testing.assert_close(traj[:, 0], qs, atol=1e-9, rtol=0)
    torch.testing.assert_close(traj[:, -1], qg, atol=1e-9, rtol=0)
    # conditioning on the prior mean's own boundary values returns the prior mean
    tm_ = basis.trajectory(pr.mean.reshape(pr.shape))
    w0 = conditioned_weights(basis, pr, tm_[0], tm_[-1])
    torch.testing.assert_close(w0[0].reshape(-1), pr.mean, atol=1e-9, rtol=0)


def test_map_objective_value_and_gradient(basis, demos):
    robot = tm.robots.load("human_arm")
    prim = tm.MovementPrimitive.learn(demos, robot, n_states=3, n_components=3, M=50)
    pr = weight_prior(prim.basis, demos)
    q = demos.to_tensor()[:3].clone().requires_grad_(True)
    idx = torch.arange(3)
    f = map_objective(pr, weight=2.0)(prim, robot)(q, idx)
    ll = prim.log_likelihood(q, robot)
    manual = (-ll + 2.0 * 0.5 * pr.mahalanobis2(prim.basis.project(q))) / prim.M
    torch.testing.assert_close(f, manual)
    f.sum().backward()
    assert torch.isfinite(q.grad).all() and q.grad.abs().sum() > 0
    f0 = map_objective(pr, weight=0.0)(prim, robot)(q.detach(), idx)
    torch.testing.assert_close(f0, -prim.log_likelihood(q.detach(), robot) / prim.M)
    with pytest.raises(ParameterError, match="weight"):
        map_objective(pr, weight=-1.0)
