"""Unit tests of the Adam optimiser's pieces (torchmove.generation.optim.adam): trajectories and gradients
equal the reference forms, are row-independent bit for bit, and the whitened coordinates are what they say."""
from __future__ import annotations

import pathlib
import sys

import pytest
import torch

from torchmove.generation.objective import log_likelihood_objective
from torchmove.generation.optim import adam
from torchmove.generation.optim.penalty import LimitPenalty
from torchmove.generation.problem import build_problem

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from test_generation import FakePrimitive, FakeRobot  # noqa: E402
from test_generation_batch import _batch  # noqa: E402

F64 = torch.float64


def _setup(B, seed=3):
    prim, robot = FakePrimitive(), FakeRobot()
    qs, qg, lim = _batch(seed, B)
    prob = build_problem(prim.basis, qs, qg, lim[..., 0], lim[..., 1], 0.3)
    pen = LimitPenalty(prob, B)
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(B, 3, 3, generator=g, dtype=F64) * 2 - 1
    w = torch.full((B,), 1e6, dtype=F64)
    nu = torch.rand(B, prim.M, 3, 2, generator=g, dtype=F64) * (torch.rand(B, prim.M, 3, 2, generator=g) < 0.2)
    return prim, robot, prob, pen, u, w, nu


def test_trajectories_and_gradient_match_reference():
    prim, robot, prob, pen, u, w, nu = _setup(7)
    idx = torch.arange(7)
    torch.testing.assert_close(adam._trajectories(prob, u, idx), prob.q(u, idx), atol=1e-14, rtol=0)
    obj_fn = log_likelihood_objective(prim, robot)
    D_jpm = prob.D.permute(1, 2, 0).contiguous()
    obj, total, grad_u, gcon, viol = adam._evaluate(prob, obj_fn, None, pen, D_jpm, u, idx, w, nu)
    ua = u.clone().requires_grad_(True)
    q = prob.q(ua, idx)
    ref_total = obj_fn(q, idx) + pen.value(q, idx, w, nu)
    (ref_grad,) = torch.autograd.grad(ref_total.sum(), ua)
    torch.testing.assert_close(total, ref_total.detach(), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(grad_u, ref_grad, rtol=1e-10, atol=1e-9)
    torch.testing.assert_close(viol, prob.violation(q.detach(), idx), rtol=0, atol=1e-14)
    assert float(viol.max()) > 0          # some rows violate their limits: the penalty term is exercised


def test_evaluation_is_row_independent_bit_for_bit():
    B = 12
    prim, robot, prob, pen, u, w, nu = _setup(B, seed=5)
    obj_fn = log_likelihood_objective(prim, robot)
    D_jpm = prob.D.permute(1, 2, 0).contiguous()
    idx = torch.arange(B)
    full = adam._evaluate(prob, obj_fn, None, pen, D_jpm, u, idx, w, nu)
    for sub in (torch.tensor([4]), torch.tensor([0, 11]), torch.tensor([1, 2, 3, 9, 10])):
        part = adam._evaluate(prob, obj_fn, None, pen, D_jpm, u[sub], sub, w[sub], nu[sub])
        for a, b in zip(full, part):
            assert torch.equal(a[sub], b)


def _random_curvature(n, seed):
    """A random SPD matrix C (n, n) and the curvature callable sharing it over the requests."""
    g = torch.Generator().manual_seed(seed)
    R = torch.randn(n, n, generator=g, dtype=F64)
    C = R @ R.T + 0.1 * torch.eye(n, dtype=F64)
    return C, (lambda u_, idx: C.expand(u_.shape[0], n, n).clone())


def test_whitening_identity_on_tangent_space(monkeypatch):
    B = 3
    prim, robot, prob, pen, u, w, nu = _setup(B)
    n = 9
    C, curv = _random_curvature(n, seed=0)
    # with the default floor the curvature seen in z is at most 1 (flat directions are not blown up)
    Gf = adam.whitening(prob, curv, u)[0]
    evf = torch.linalg.eigvalsh(Gf.T @ C @ Gf)
    assert float(evf.max()) <= 1 + 1e-10 and float(evf[-6:].min()) > 0
    monkeypatch.setattr(adam, "EIG_FLOOR", 1e-12)
    T = adam.whitening(prob, curv, u)
    assert T.shape == (1, n, n)                       # one matrix shared by every request
    a = prob.a_u.reshape(-1)                          # goal rows: du keeps a_j · du_j = 0 for every joint
    du = T[0]                                         # columns = images of the unit z directions
    per_joint = (a[:, None] * du).reshape(3, 3, n).sum(1)
    assert float(per_joint.abs().max()) < 1e-12
    G = T[0].T @ C @ T[0]                             # identity on the 6 tangent directions, 0 elsewhere
    ev = torch.linalg.eigvalsh(0.5 * (G + G.T))
    torch.testing.assert_close(ev[-6:], torch.ones(6, dtype=F64), atol=1e-10, rtol=0)
    assert float(ev[:-6].abs().max()) < 1e-10
    T0 = adam.whitening(prob, None, u)                # no curvature: the orthonormal tangent basis
    torch.testing.assert_close(T0[0].T @ T0[0], torch.diag((T0[0] ** 2).sum(0)), atol=1e-12, rtol=0)


def test_curvature_power_scales_the_eigenbasis():
    """power 0: an orthonormal rotation of the tangent basis (same span, TᵀT = I there); power 0.25: the
    curvature seen in z is C's reduced eigenvalues to the power 0.5 (floored); the default is 0.25."""
    B = 2
    prim, robot, prob, pen, u, w, nu = _setup(B)
    n = 9
    C, curv = _random_curvature(n, seed=1)
    N0 = adam.whitening(prob, None, u)[0]
    T0 = adam.whitening(prob, curv, u, power=0.0)[0]
    P0, Pr = N0 @ N0.T, T0 @ T0.T                      # the same tangent space
    torch.testing.assert_close(Pr, P0, atol=1e-12, rtol=0)
    ev0 = torch.linalg.eigvalsh(T0.T @ T0)
    torch.testing.assert_close(ev0[-6:], torch.ones(6, dtype=F64), atol=1e-12, rtol=0)
    Th = adam.whitening(prob, curv, u, power=0.5)[0]
    Tq = adam.whitening(prob, curv, u, power=0.25)[0]
    lh = torch.linalg.eigvalsh(Th.T @ C @ Th)[-6:]      # whitened: 1 (or below, where floored)
    lq = torch.linalg.eigvalsh(Tq.T @ C @ Tq)[-6:]
    lam = torch.linalg.eigvalsh(T0.T @ C @ T0)[-6:]     # the reduced eigenvalues themselves
    lam_f = torch.maximum(lam, adam.EIG_FLOOR * lam.max())
    torch.testing.assert_close(lq.sort().values, (lam / lam_f.sqrt()).sort().values, atol=1e-10, rtol=1e-10)
    assert float(lh.max()) <= 1 + 1e-10
    assert adam.CURVATURE_POWER == 0.25


def test_per_request_tangents_run_orthonormal(monkeypatch):
    """With per-request tangent bases (via rows) optimise ignores the curvature: a batched eigh's rounding
    depends on a matrix's place in the batch (checked here, so the guard stays needed or is dropped
    knowingly), which would make a request's iterates depend on its batch."""
    g = torch.Generator().manual_seed(0)
    A = torch.randn(6, 9, 9, generator=g, dtype=F64)
    A = A + A.transpose(1, 2)
    V = torch.linalg.eigh(A).eigenvectors
    same = [torch.equal(V[b], torch.linalg.eigh(A[b:b + 1]).eigenvectors[0]) for b in range(6)]
    seen = []
    real = adam.whitening
    monkeypatch.setattr(adam, "whitening", lambda prob, curv, u, *a: seen.append(curv) or real(prob, curv, u, *a))
    B = 3
    prim, robot, prob, pen, u, w, nu = _setup(B)
    prob.N = prob.N[None].expand(B, *prob.N.shape).contiguous()
    n = 9
    C = torch.eye(n, dtype=F64)
    out = adam.optimise(prob, lambda q, idx: (q ** 2).sum((-2, -1)), u, steps=3,
                        curvature=lambda u_, idx: C.expand(u_.shape[0], n, n).clone())
    assert out.u.shape == u.shape and bool((out.request_steps >= 1).all())
    assert seen and all(c is None for c in seen)
    if all(same):
        pytest.skip("this LAPACK's batched eigh happens to be row-independent here: the guard is optional")


def test_non_finite_curvature_falls_back_to_the_orthonormal_basis():
    B = 2
    prim, robot, prob, pen, u, w, nu = _setup(B)
    n = 9
    C = torch.full((n, n), float("nan"), dtype=F64)
    T = adam.whitening(prob, lambda u_, idx: C.expand(u_.shape[0], n, n).clone(), u)
    assert torch.equal(T, adam.whitening(prob, None, u))


@pytest.fixture(scope="module")
def hand_raise_f32():
    import copy
    import math
    import warnings

    import torchmove as tm
    from test_generation import hand_raise_requests
    demos = tm.data.synthetic("hand_raise")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prim = tm.MovementPrimitive.learn(demos, tm.robots.load("human_arm"), n_states=5, n_components=4)
    robot = tm.robots.load("humanoid2")
    lim = robot.joint_limits.clone()
    lim[3, 1] = 2 * math.pi / 3
    qs, qg = hand_raise_requests(demos.to_tensor(), lim, 8, seed=3)
    f32 = torch.float32
    return copy.deepcopy(prim).to(f32), robot.to(dtype=f32), qs.to(f32), qg.to(f32), lim.to(f32)


def test_fused_float32_evaluation_is_row_independent_bit_for_bit(hand_raise_f32):
    """The fused path's gradient in u, float32: the same bits for a request alone and in any batch (the sum
    over the M instants of torch's (A, J, p, M) product was not: a float32 request's gradient moved by an ulp
    with its batch, and Adam's normalised steps grew that to 6e-2 rad by the end)."""
    from torchmove.generation.objective import fused_objective
    prim, robot, qs, qg, lim = hand_raise_f32
    fused = fused_objective(prim, robot)
    assert fused is not None
    B = qs.shape[0]
    prob = build_problem(prim.basis, qs, qg, lim[:, 0].expand(B, -1), lim[:, 1].expand(B, -1), 0.3)
    pen = LimitPenalty(prob, B)
    g = torch.Generator().manual_seed(0)
    u = prob.project((torch.rand(B, 4, prob.D.shape[-1], generator=g, dtype=F64) * 2 - 1).to(torch.float32)).x
    w = torch.full((B,), 1e3, dtype=torch.float32)
    nu = torch.zeros(B, prim.M, 4, 2, dtype=torch.float32)
    D_jpm = prob.D.permute(1, 2, 0).contiguous()
    idx = torch.arange(B)
    full = adam._evaluate(prob, None, fused, pen, D_jpm, u, idx, w, nu)
    for sub in (torch.tensor([4]), torch.tensor([0, 7]), torch.tensor([1, 2, 3, 5, 6])):
        part = adam._evaluate(prob, None, fused, pen, D_jpm, u[sub], sub, w[sub], nu[sub])
        for a, b in zip(full, part):
            assert torch.equal(a[sub], b)


def test_adam_float32_alone_and_in_a_batch_agree(hand_raise_f32):
    import warnings

    from torchmove.generation import generate
    prim, robot, qs, qg, lim = hand_raise_f32
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        big = generate(prim, robot, qs, qg, joint_limits=lim, method="adam")
        for i in (2, 4, 7):
            one = generate(prim, robot, qs[i:i + 1], qg[i:i + 1], joint_limits=lim, method="adam")
            assert float((one.q[0] - big.q[i]).abs().max()) <= 1e-5
