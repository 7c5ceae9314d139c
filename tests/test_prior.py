"""Tests of torchmove.prior: the demonstrations' weight distribution, ProMP conditioning, MAP objective."""
from __future__ import annotations

import pytest
import torch

import torchmove as tm
from torchmove.basis import PCABasis
from torchmove.errors import ParameterError, ShapeError
from torchmove.prior import conditioned_weights, map_objective, trajectory_weights, weight_prior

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
    manual = (-ll + 2.0 * 0.5 * pr.mahalanobis2(trajectory_weights(prim.basis, q))) / prim.M
    torch.testing.assert_close(f, manual)
    f.sum().backward()
    assert torch.isfinite(q.grad).all() and q.grad.abs().sum() > 0
    f0 = map_objective(pr, weight=0.0)(prim, robot)(q.detach(), idx)
    torch.testing.assert_close(f0, -prim.log_likelihood(q.detach(), robot) / prim.M)
    with pytest.raises(ParameterError, match="weight"):
        map_objective(pr, weight=-1.0)


# ---------------------------------------------------------------------- MAP in the fused generation path
@pytest.fixture(scope="module")
def map_setup(demos):
    robot = tm.robots.load("human_arm")
    prim = tm.MovementPrimitive.learn(demos[:8], robot, n_states=3, n_components=3, M=50)
    q = demos.to_tensor()[8:12]
    return robot, prim, prim.weight_prior(), q[:, 0] + 0.02, q[:, -1] - 0.02


def test_primitive_weight_prior_is_the_stored_demonstrations(map_setup, demos):
    robot, prim, pr, _, _ = map_setup
    ref = weight_prior(prim.basis, demos[:8])
    torch.testing.assert_close(pr.mean, ref.mean)
    torch.testing.assert_close(pr.precision, ref.precision)


def test_fused_prior_value_and_gradient_match_autograd(map_setup, demos):
    from torchmove.prior import PriorFusedObjective

    robot, prim, pr, _, _ = map_setup
    q = demos.to_tensor()[8:11] + 0.01
    fused = PriorFusedObjective(None, pr, 3.0, prim.basis, F64, q.device)
    f, g = fused.value_and_grad(q.permute(2, 1, 0).contiguous())
    qq = q.clone().requires_grad_(True)
    ref = 3.0 * 0.5 * pr.mahalanobis2(trajectory_weights(prim.basis, qq)) / prim.M
    (gr,) = torch.autograd.grad(ref.sum(), qq)
    torch.testing.assert_close(f, ref.detach(), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(g.permute(2, 1, 0), gr, rtol=1e-8, atol=1e-12)
    assert float(f.min()) > 0


def test_prior_hessian_in_u_matches_autograd(map_setup):
    from torchmove.generation.problem import build_problem
    from torchmove.prior import prior_hessian_u

    robot, prim, pr, qs, qg = map_setup
    lim = robot.joint_limits.to(F64)
    qs, qg = qs[:1], qg[:1]
    prob = build_problem(prim.basis, qs, qg, lim[:, 0].expand_as(qs), lim[:, 1].expand_as(qs), 0.3)
    H = prior_hessian_u(pr, 2.0, prob, prim.M)
    J, p = prob.scale.shape

    def f(u):
        w = prob.weights(u.reshape(1, J, p))
        return 2.0 * 0.5 * pr.mahalanobis2(w)[0] / prim.M

    Ha = torch.autograd.functional.hessian(f, torch.zeros(J * p, dtype=F64))
    torch.testing.assert_close(H, Ha, rtol=1e-9, atol=1e-9)
    # the quadratic's gradient in u is H u + const: the Hessian is the same at any u
    Hb = torch.autograd.functional.hessian(f, 0.3 * torch.ones(J * p, dtype=F64))
    torch.testing.assert_close(H, Hb, rtol=1e-9, atol=1e-9)


def test_generate_with_prior_matches_the_map_objective(map_setup):
    from torchmove.generation import solve

    robot, prim, pr, qs, qg = map_setup
    fast = tm.generate(prim, robot, qs, qg, prior=pr, prior_weight=5.0)
    slow = tm.generate(prim, robot, qs, qg, prior=pr, prior_weight=5.0, fused=False)
    ref = solve(prim, robot, qs, qg, objective_factory=map_objective(pr, 5.0), history="objective")
    assert bool(fast.feasible.all())
    torch.testing.assert_close(fast.q, slow.q, atol=1e-6, rtol=0)   # same steps, rounding apart
    # the same optimum as the autograd MAP objective (a different start model: the optimiser's tolerance)
    torch.testing.assert_close(fast.objective, ref.objective, atol=1e-7, rtol=1e-7)
    torch.testing.assert_close(fast.q, ref.q, atol=1e-4, rtol=0)
    # the prior pulls the weights towards the demonstrations' mean (in total: both problems are non-convex,
    # so a single request's local optimum need not move closer)
    plain = tm.generate(prim, robot, qs, qg)
    assert float(pr.mahalanobis2(fast.weights).sum()) < 0.5 * float(pr.mahalanobis2(plain.weights).sum())
    # weight 0 is the paper's objective
    zero = tm.generate(prim, robot, qs, qg, prior=pr, prior_weight=0.0)
    torch.testing.assert_close(zero.q, plain.q, atol=1e-7, rtol=0)


def test_adam_with_prior_uses_it_in_the_fused_path(map_setup):
    robot, prim, pr, qs, qg = map_setup
    fast = tm.generate(prim, robot, qs, qg, method="adam", prior=pr, prior_weight=5.0)
    slow = tm.generate(prim, robot, qs, qg, method="adam", prior=pr, prior_weight=5.0, fused=False)
    plain = tm.generate(prim, robot, qs, qg, method="adam")
    torch.testing.assert_close(fast.q, slow.q, atol=1e-6, rtol=0)
    assert float((fast.q - plain.q).abs().max()) > 1e-3   # the prior changed the movement


def test_generate_prior_bad_inputs(map_setup, basis):
    robot, prim, pr, qs, qg = map_setup
    with pytest.raises(ParameterError, match="prior is"):
        tm.generate(prim, robot, qs, qg, prior="demos")
    with pytest.raises(ParameterError, match="prior_weight"):
        tm.generate(prim, robot, qs, qg, prior=pr, prior_weight=-1.0)
    with pytest.raises(ParameterError, match="prior_weight"):
        tm.generate(prim, robot, qs, qg, prior=pr, prior_weight=float("nan"))
    other = weight_prior(PCABasis.fit(tm.data.synthetic("hand_raise", n=8, seed=1, M=50), n_components=2),
                         tm.data.synthetic("hand_raise", n=8, seed=1, M=50))
    with pytest.raises(ShapeError, match="prior has weight shape"):
        tm.generate(prim, robot, qs, qg, prior=other)


def test_select_prior_weight(map_setup):
    from torchmove.prior import select_prior_weight

    robot, prim, pr, _, _ = map_setup
    best, scores = select_prior_weight(prim, robot, weights=(0.0, 10.0))
    assert best in (0.0, 10.0) and set(scores) == {0.0, 10.0}
    assert scores[best] == min(scores.values()) and all(v > 0 for v in scores.values())
    with pytest.raises(ParameterError, match="weights"):
        select_prior_weight(prim, robot, weights=(-1.0,))


# ---------------------------------------------------------------------- trajectory prior (weights + smoothness)
@pytest.mark.parametrize("order,name", [(1, "MAV"), (2, "MAA")])
def test_smoothness_quadratic_is_the_baselines_criterion(basis, demos, order, name):
    from torchmove.baselines import criterion_objective
    from torchmove.prior import smoothness_quadratic

    class Prim:
        M = basis.M
        duration = float(demos.duration)

    H, g, e0 = smoothness_quadratic(basis, order, demos.duration)
    W = basis.project(demos.to_tensor())
    W = W + 0.3 * torch.randn(W.shape, dtype=F64, generator=torch.Generator().manual_seed(order))
    E = torch.einsum("nk,kl,nl->n", W.reshape(len(W), -1), H, W.reshape(len(W), -1)) + 2 * W.reshape(len(W), -1) @ g + e0
    ref = criterion_objective(name)(Prim, None)(basis.trajectory(W), None)
    torch.testing.assert_close(E, ref, rtol=1e-9, atol=1e-9)
    with pytest.raises(ParameterError, match="order"):
        smoothness_quadratic(basis, 3)


def test_trajectory_prior_is_the_sum_of_its_terms(basis, demos):
    """The fused prior term (value and gradient in the batch-last layout) equals weight * 0.5 m2_demo / M +
    velocity * MAV(q) / ref1 + acceleration * MAA(q) / ref2 on any trajectories (autograd for the gradient),
    and its weight-space curvature is the Hessian of that sum on the basis trajectories."""
    from torchmove.baselines import criterion_objective
    from torchmove.prior import PriorFusedObjective, trajectory_prior

    class Prim:
        M = basis.M
        duration = float(demos.duration)

    q = demos.to_tensor()
    M = basis.M
    lam, mv, ma = 2.0, 3.0, 0.5
    tp = trajectory_prior(basis, q, lam, mv, ma, duration=demos.duration)
    demo = weight_prior(basis, q)
    rec = basis.trajectory(basis.project(q))
    refs = [criterion_objective(n)(Prim, None)(rec, None).median() for n in ("MAV", "MAA")]
    x = (q[:3] + 0.05 * torch.randn(q[:3].shape, dtype=F64, generator=torch.Generator().manual_seed(0))).requires_grad_()
    want = lam * 0.5 * demo.mahalanobis2(trajectory_weights(basis, x)) / M + mv * criterion_objective("MAV")(Prim, None)(x, None) / refs[0] \
        + ma * criterion_objective("MAA")(Prim, None)(x, None) / refs[1]
    gwant, = torch.autograd.grad(want.sum(), x)
    f, g = PriorFusedObjective(None, tp, 1.0, basis, F64, "cpu").value_and_grad(x.detach().permute(2, 1, 0).contiguous())
    torch.testing.assert_close(f, want.detach(), rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(g.permute(2, 1, 0), gwant, rtol=1e-8, atol=1e-8)
    # the curvature: Hessian (x M / weight) of the same sum as a function of the weights
    w0 = basis.project(q[:1])[0]

    def total(wf):
        qq = basis.trajectory(wf.reshape(w0.shape))[None]
        return (lam * 0.5 * demo.mahalanobis2(wf.reshape(1, *w0.shape)) / M + mv * criterion_objective("MAV")(Prim, None)(qq, None)
                / refs[0] + ma * criterion_objective("MAA")(Prim, None)(qq, None) / refs[1])[0]

    H = torch.autograd.functional.hessian(total, w0.reshape(-1))
    torch.testing.assert_close(tp.curvature / M, H, rtol=1e-6, atol=1e-8 * float(H.abs().max()))
    # weight alone is the demonstrations' prior scaled by the weight
    only = trajectory_prior(basis, q, 4.0)
    torch.testing.assert_close(only.mean, demo.mean)
    torch.testing.assert_close(only.precision, 4.0 * demo.precision)
    assert only.smooth is None and only.curvature is None


def test_trajectory_prior_bad_inputs(basis, demos):
    from torchmove.prior import trajectory_prior

    with pytest.raises(ParameterError, match="all 0"):
        trajectory_prior(basis, demos, 0.0, 0.0, 0.0)
    with pytest.raises(ParameterError, match="velocity"):
        trajectory_prior(basis, demos, 1.0, -1.0)
    with pytest.raises(ParameterError, match="acceleration"):
        trajectory_prior(basis, demos, 1.0, 0.0, float("nan"))
    with pytest.raises(ParameterError, match="duration"):
        trajectory_prior(basis, demos, 1.0, duration=0.0)


def test_a_large_velocity_weight_gives_minimum_joint_velocity(map_setup):
    """The smoothness term dominating the HMM: generate(prior=trajectory_prior(velocity=1e4)) reaches the
    MAV baseline's movement (10x closer to it than the paper's objective is)."""
    from torchmove import baselines
    from torchmove.prior import trajectory_prior

    robot, prim, _, qs, qg = map_setup
    mav = baselines.minimum_joint_velocity(prim, robot, qs, qg)
    tp = trajectory_prior(prim.basis, prim.demonstrations, 0.0, 1e4, 0.0, duration=prim.duration)
    ours = tm.generate(prim, robot, qs, qg, prior=tp, prior_weight=1.0)
    paper = tm.generate(prim, robot, qs, qg)
    gap = (ours.q - mav.q).norm(dim=-1).mean(-1)
    assert float(gap.max()) < 0.1 * float((paper.q - mav.q).norm(dim=-1).mean(-1).max())


def test_select_trajectory_prior(map_setup):
    from torchmove.prior import select_trajectory_prior

    robot, prim, _, _, _ = map_setup
    cands = ((0.0, 0.0, 0.0), (10.0, 0.0, 0.0), (0.0, 10.0, 0.0))
    best, scores = select_trajectory_prior(prim, robot, candidates=cands)
    assert best in cands and set(scores) == set(cands)
    assert scores[best] == min(scores.values()) and all(v > 0 for v in scores.values())
    with pytest.raises(ParameterError, match="candidates"):
        select_trajectory_prior(prim, robot, candidates=((1.0, 0.0),))


def test_cross_validated_log_likelihood(map_setup):
    """Each training demonstration scored by the HMM refitted without it: not the in-sample score, lower on
    average (EM fitted the in-sample ones), and the same models feed select_trajectory_prior."""
    from torchmove.prior import cross_validated_log_likelihood, leave_one_out_hmms

    robot, prim, _, _, _ = map_setup
    hmms = leave_one_out_hmms(prim, robot)
    assert len(hmms) == prim.demonstrations.shape[0]
    cv = cross_validated_log_likelihood(prim, robot, hmms)
    feats = robot.task_features(prim.demonstrations, prim.duration)
    torch.testing.assert_close(cv[2], hmms[2].log_prob(feats[2]).detach())
    assert float(cv.mean()) < float(prim.training_log_likelihood.mean())
    with pytest.raises(ShapeError, match="hmms"):
        cross_validated_log_likelihood(prim, robot, hmms[:-1])


def test_leave_one_out_primitives_refit_basis_and_hmm(map_setup):
    """The fully nested refit: entry n is the primitive learned, with the same settings, from the stored
    demonstrations without n (its basis differs from the outer one; its HMM is leave_one_out_hmms' n-th)."""
    from torchmove.prior import leave_one_out_hmms, leave_one_out_primitives

    robot, prim, _, _, _ = map_setup
    subs = leave_one_out_primitives(prim, robot)
    q = prim.demonstrations
    assert len(subs) == q.shape[0]
    keep = [k for k in range(q.shape[0]) if k != 3]
    torch.testing.assert_close(subs[3].demonstrations, q[keep])
    ref = tm.MovementPrimitive.learn(q[keep], robot, n_states=3, n_components=3, M=50)
    torch.testing.assert_close(subs[3].basis.mean_, ref.basis.mean_)
    assert subs[3].hmm.n_states == prim.hmm.n_states and subs[3].basis.n_components == prim.basis.n_components
    assert float((subs[3].basis.mean_ - prim.basis.mean_).abs().max()) > 1e-6   # the basis was refitted
    feats = robot.task_features(q, prim.duration)
    hm = leave_one_out_hmms(prim, robot)[3]
    torch.testing.assert_close(subs[3].hmm.log_prob(feats).detach(), hm.log_prob(feats).detach())


def test_select_trajectory_prior_nested_is_the_generate_path(map_setup):
    """nested=True scores candidate c on demonstration n by tm.generate on the primitive learned without n,
    with c's trajectory prior built from that primitive: recomputed here for one candidate."""
    from torchmove.prior import leave_one_out_primitives, select_trajectory_prior, trajectory_prior

    robot, prim, _, _, _ = map_setup
    subs = leave_one_out_primitives(prim, robot)
    cands = ((0.0, 0.0, 0.0), (10.0, 0.0, 0.0))
    best, scores = select_trajectory_prior(prim, robot, candidates=cands, nested=True, primitives=subs)
    assert best in cands and scores[best] == min(scores.values())
    q = prim.demonstrations
    errs = []
    for n, sub in enumerate(subs):
        tp = trajectory_prior(sub.basis, sub.demonstrations, 10.0, 0.0, 0.0, duration=sub.duration)
        r = tm.generate(sub, robot, q[n:n + 1, 0], q[n:n + 1, -1], prior=tp, prior_weight=1.0)
        errs.append(float((robot.fk(r.q.detach()) - robot.fk(q[n:n + 1])).norm(dim=-1).mean() / robot.reach))
    assert abs(scores[(10.0, 0.0, 0.0)] - float(torch.tensor(errs).median())) < 1e-9
    with pytest.raises(ShapeError, match="primitives"):
        select_trajectory_prior(prim, robot, candidates=cands, nested=True, primitives=subs[:-1])
    with pytest.raises(ParameterError, match="hmms"):
        select_trajectory_prior(prim, robot, candidates=cands, nested=True, primitives=subs, hmms=[None] * len(subs))


def test_leave_one_out_primitives_bad_inputs(map_setup):
    import copy

    from torchmove.prior import leave_one_out_primitives

    robot, prim, _, _, _ = map_setup
    few = copy.deepcopy(prim)   # a module: copy.copy would share its buffers with the fixture
    few.demonstrations = prim.demonstrations[:2]
    with pytest.raises(ParameterError, match=">= 3 training demonstrations"):
        leave_one_out_primitives(few, robot)
    few.demonstrations = prim.demonstrations[:4]   # 3 components: a refit on 3 demonstrations cannot hold them
    with pytest.raises(ParameterError, match="expected >= 5 demonstrations"):
        leave_one_out_primitives(few, robot)
    bare = copy.deepcopy(prim)
    bare.info = {}
    with pytest.raises(ParameterError, match="learn\\(\\) settings"):
        leave_one_out_primitives(bare, robot)
