"""torchmove.occupancy: the duration-aware score (the HMM's states at the demonstrations' pace)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

import torchmove as tm
from torchmove.errors import NonFiniteError, ParameterError, ShapeError
from torchmove.hmm import GaussianHMM
from torchmove.occupancy import (generate_with_occupancy, occupancy_log_likelihood, occupancy_objective,
                                 state_occupancy)

F64 = torch.float64


@pytest.fixture(scope="module")
def prim():
    demos = tm.data.synthetic("hand_raise", n=8, seed=4, M=40)
    robot = tm.robots.load("human_arm")
    return tm.MovementPrimitive.learn(demos, robot, n_states=4, n_components=3,
                                      hmm_kwargs={"min_covar": 1e-4, "min_covar_scale": 0.02}), robot


def _random_hmm(K, D, cov_type, n_mix, seed, topology="left-right"):
    g = np.random.default_rng(seed)
    hmm = GaussianHMM(K, D, topology=topology, covariance_type=cov_type, n_mix=n_mix).double()
    shape = (K, D) if n_mix == 1 else (K, n_mix, D)
    hmm.means_ = torch.as_tensor(g.normal(size=shape))
    if cov_type == "full":
        A = g.normal(size=shape[:-1] + (D, D))
        hmm.covars_ = torch.as_tensor(A @ np.swapaxes(A, -1, -2) + 0.5 * np.eye(D))
    else:
        hmm.covars_ = torch.as_tensor(g.uniform(0.3, 2.0, size=shape))
    if n_mix > 1:
        w = g.uniform(0.2, 1.0, size=(K, n_mix))
        hmm.weights_ = torch.as_tensor(w / w.sum(-1, keepdims=True))
    return hmm


@pytest.mark.parametrize("cov_type,n_mix", [("full", 1), ("diag", 1), ("full", 3), ("diag", 2)])
def test_score_matches_an_independent_density(cov_type, n_mix):
    K, D, T = 3, 4, 7
    hmm = _random_hmm(K, D, cov_type, n_mix, seed=K * 10 + n_mix)
    g = np.random.default_rng(1)
    x = g.normal(size=(2, 5, T, D))
    occ = g.uniform(size=(T, K))
    occ[2, 1] = 0.0                              # an unoccupied state at one instant drops out
    occ /= occ.sum(-1, keepdims=True)
    mu = hmm.means_.detach().numpy().reshape(K, n_mix, D)
    cov = hmm.covars_.detach().numpy().reshape(K, n_mix, D, D)   # covars_ is (.., D, D) for "diag" too
    w = hmm.weights_.detach().numpy().reshape(K, n_mix) if n_mix > 1 else np.ones((K, 1))
    ref = np.zeros(x.shape[:2])
    for idx in np.ndindex(*x.shape[:2]):
        for t in range(T):
            p = 0.0
            for k in range(K):
                for m in range(n_mix):
                    p += occ[t, k] * w[k, m] * multivariate_normal(mu[k, m], cov[k, m]).pdf(x[idx][t])
            ref[idx] += np.log(p)
    got = occupancy_log_likelihood(hmm, torch.as_tensor(x), torch.as_tensor(occ))
    assert got.shape == (2, 5)
    np.testing.assert_allclose(got.detach().numpy(), ref, rtol=1e-10, atol=1e-9)
    # float32 features: float32 result, same values to float32 rounding
    got32 = occupancy_log_likelihood(hmm, torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(occ))
    assert got32.dtype == torch.float32
    np.testing.assert_allclose(got32.detach().numpy(), ref, rtol=1e-5, atol=1e-4)


def _ergodic_case(hmm_seed, seed, N, unoccupied):
    """A 3-state ergodic HMM on 2-D features (every state path has probability > 0), N random sequences of 5
    frames and a random occupancy with one entry zero: (hmm, x (N, 5, 2), occ (5, 3))."""
    K, D, T = 3, 2, 5
    hmm = _random_hmm(K, D, "full", 1, seed=hmm_seed, topology="ergodic")
    g = np.random.default_rng(seed)
    with torch.no_grad():   # a full (ergodic) transition matrix so that every path counts
        A = g.uniform(0.1, 1.0, size=(K, K))
        hmm.transmat_ = torch.as_tensor(A / A.sum(-1, keepdims=True))
        pi = g.uniform(0.1, 1.0, size=K)
        hmm.startprob_ = torch.as_tensor(pi / pi.sum())
    x = g.normal(size=(N, T, D))
    occ = g.uniform(size=(T, K))
    occ[unoccupied] = 0.0
    occ /= occ.sum(-1, keepdims=True)
    return hmm, x, occ


def _state_paths(hmm, x, occ, strength):
    """For one sequence x (T, D): the emission log-densities (T, K) by scipy and every state path z through
    occupied states with its log weight log P(z) + sum_t (strength log g[t, z_t] + log p_{z_t}(x_t))."""
    import itertools

    T, K = occ.shape
    lp, lA = (t.detach().numpy() for t in hmm.log_params())
    mu, cov = hmm.means_.detach().numpy(), hmm.covars_.detach().numpy()
    logB = np.array([[multivariate_normal(mu[k], cov[k]).logpdf(x[t]) for k in range(K)] for t in range(T)])
    paths = []
    for z in itertools.product(range(K), repeat=T):
        if any(occ[t, z[t]] == 0 for t in range(T)):
            continue
        v = lp[z[0]] + sum(lA[z[t - 1], z[t]] for t in range(1, T))
        paths.append((z, v + sum(strength * np.log(occ[t, z[t]]) + logB[t, z[t]] for t in range(T))))
    return logB, paths


@pytest.mark.parametrize("strength", [0.5, 1.0, 3.0])
def test_paced_score_matches_path_enumeration(strength):
    """strength=a: log sum over every state path of P(z) prod_t g[t, z_t]^a p_{z_t}(x_t), enumerated."""
    hmm, x, occ = _ergodic_case(7, 3, 3, (1, 2))
    ref = [np.logaddexp.reduce([w for _, w in _state_paths(hmm, x[n], occ, strength)[1]]) for n in range(3)]
    got = occupancy_log_likelihood(hmm, torch.as_tensor(x), torch.as_tensor(occ), strength=strength)
    np.testing.assert_allclose(got.detach().numpy(), ref, rtol=1e-10, atol=1e-9)


def test_one_state_per_instant_is_that_state_density():
    """A one-hot occupancy (a fixed state sequence) scores each frame under its state only."""
    K, D, T = 4, 3, 9
    hmm = _random_hmm(K, D, "full", 1, seed=5)
    x = torch.randn(T, D, dtype=F64, generator=torch.Generator().manual_seed(2))
    path = torch.tensor([0, 0, 1, 1, 1, 2, 3, 3, 3])
    occ = torch.nn.functional.one_hot(path, K).to(F64)
    mu, cov = hmm.means_.detach(), hmm.covars_.detach()
    ref = sum(torch.distributions.MultivariateNormal(mu[k], cov[k]).log_prob(x[t]) for t, k in enumerate(path.tolist()))
    torch.testing.assert_close(occupancy_log_likelihood(hmm, x, occ), ref, rtol=1e-12, atol=1e-10)


def test_state_occupancy_is_the_mean_posterior(prim):
    p, robot = prim
    occ = state_occupancy(p)
    K = p.hmm.n_states
    assert occ.shape == (p.M, K) and occ.dtype == p.dtype
    assert bool((occ >= 0).all())
    torch.testing.assert_close(occ.sum(-1), torch.ones(p.M, dtype=F64), atol=1e-10, rtol=0)
    q = p.demonstrations.to_tensor() if hasattr(p.demonstrations, "to_tensor") else p.demonstrations
    ref = p.hmm.posteriors(p.features(q)).mean(0)
    torch.testing.assert_close(occ, ref, atol=1e-12, rtol=0)
    # the left-right HMM: the demonstrations start in the first state and end in the last
    assert float(occ[0, 0]) > 0.99 and float(occ[-1, -1]) > 0.99
    # explicit demonstrations give the same; a subset gives another mean
    torch.testing.assert_close(state_occupancy(p, q), occ)
    assert not torch.allclose(state_occupancy(p, q[:2]), occ)


@pytest.mark.parametrize("strength", [None, 1.0])
def test_gradient_matches_finite_differences(prim, strength):
    p, robot = prim
    occ = state_occupancy(p)
    obj = occupancy_objective(occ, weight=2.0, strength=strength)(p, robot)
    q0 = p.demonstrations.to_tensor()[:2] if hasattr(p.demonstrations, "to_tensor") else p.demonstrations[:2]
    q = (q0 + 0.01 * torch.randn(q0.shape, dtype=F64, generator=torch.Generator().manual_seed(3))).requires_grad_(True)
    torch.autograd.gradcheck(lambda z: obj(z, torch.arange(2)), (q,), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_generation_raises_the_score_and_meets_the_constraints(prim):
    p, robot = prim
    demos = p.demonstrations.to_tensor() if hasattr(p.demonstrations, "to_tensor") else p.demonstrations
    g = torch.Generator().manual_seed(11)
    qs = demos[:, 0] + 0.03 * torch.randn(demos[:, 0].shape, generator=g, dtype=F64)
    qg = demos[:, -1] + 0.03 * torch.randn(demos[:, -1].shape, generator=g, dtype=F64)
    occ = state_occupancy(p)
    res = generate_with_occupancy(p, robot, qs, qg)
    paper = tm.generate(p, robot, qs, qg)
    assert res.q.shape == paper.q.shape and bool(torch.isfinite(res.q).all())
    torch.testing.assert_close(res.q[:, 0], qs, atol=1e-9, rtol=0)
    torch.testing.assert_close(res.q[:, -1], qg, atol=1e-9, rtol=0)
    assert bool(res.feasible.all())
    # it optimised the duration-aware score: higher than the paper objective's movement on every request
    score = lambda q: occupancy_log_likelihood(p.hmm, p.features(q), occ)  # noqa: E731
    assert bool((score(res.q) > score(paper.q) - 1e-6).all())
    assert float((score(res.q) - score(paper.q)).mean()) > 0.3
    # and the paper's objective its own, on most requests (both are local maximisers): two different objectives
    assert float((paper.log_likelihood > res.log_likelihood).double().mean()) >= 0.75
    assert float((res.q - paper.q).abs().max()) > 1e-3
    # batch independence: a request alone gives the batch's result
    alone = generate_with_occupancy(p, robot, qs[3], qg[3])
    torch.testing.assert_close(alone.q[0], res.q[3], atol=1e-8, rtol=0)
    # with the weight prior and with Adam
    pr = generate_with_occupancy(p, robot, qs[:3], qg[:3], prior=p.weight_prior(), prior_weight=1.0)
    assert bool(pr.feasible.all()) and not torch.allclose(pr.q, res.q[:3])
    paced = generate_with_occupancy(p, robot, qs[:3], qg[:3], strength=1.0)
    paced_score = lambda q: occupancy_log_likelihood(p.hmm, p.features(q), occ, strength=1.0)  # noqa: E731
    assert bool(paced.feasible.all()) and bool((paced_score(paced.q) > paced_score(paper.q[:3]) - 1e-6).all())
    ad = generate_with_occupancy(p, robot, qs[:3], qg[:3], method="adam")
    assert bool(ad.feasible.all())
    assert bool((score(ad.q) > score(res.q[:3]) - 0.1).all())   # Adam ends near the quasi-Newton optimum


def test_float32_generation(prim):
    import copy

    p, robot = prim
    p32 = copy.deepcopy(p).to(torch.float32)   # Module.to is in place: the shared fixture stays float64
    robot32 = copy.deepcopy(robot).to(torch.float32)
    demos = p.demonstrations
    res = generate_with_occupancy(p32, robot32, demos[:4, 0].float(), demos[:4, -1].float())
    assert res.q.dtype == torch.float32 and bool(torch.isfinite(res.q).all())
    assert p.dtype == torch.float64


def test_bad_inputs(prim):
    p, robot = prim
    occ = state_occupancy(p)
    x = p.features(p.demonstrations.to_tensor() if hasattr(p.demonstrations, "to_tensor") else p.demonstrations)
    with pytest.raises(ShapeError, match=rf"expected \({p.M}, 4\)"):
        occupancy_log_likelihood(p.hmm, x, occ[:-1])
    with pytest.raises(ShapeError, match="expected"):
        occupancy_log_likelihood(p.hmm, x[..., :3], occ)
    bad = occ.clone()
    bad[3, 0] = float("nan")
    with pytest.raises(NonFiniteError):
        occupancy_log_likelihood(p.hmm, x, bad)
    bad = occ.clone()
    bad[5] = -bad[5]
    with pytest.raises(ParameterError, match="negative"):
        occupancy_log_likelihood(p.hmm, x, bad)
    with pytest.raises(ParameterError, match="row 0 sums to 2"):
        occupancy_log_likelihood(p.hmm, x, 2 * occ)
    for bad_strength in (0.0, -1.0, float("nan"), float("inf"), "paced", True, [1.0]):
        with pytest.raises(ParameterError, match="strength"):
            occupancy_log_likelihood(p.hmm, x, occ, strength=bad_strength)
    for bad_weight in (0.0, -1.0, float("nan"), "one", None):
        with pytest.raises(ParameterError, match="weight"):
            occupancy_objective(occ, weight=bad_weight)
    with pytest.raises(ParameterError, match="fused"):
        generate_with_occupancy(p, robot, x.new_zeros(4), x.new_zeros(4), fused=True)
    with pytest.raises(ShapeError, match="demonstrations"):
        state_occupancy(p, torch.zeros(40, 4, dtype=F64))


@pytest.mark.parametrize("strength", [None, 0.5, 2.0])
def test_state_weights_match_enumeration(strength):
    """occupancy_posteriors: the per-instant responsibilities (mixture) / the paced HMM's state marginals,
    from every state path enumerated."""
    from torchmove.occupancy import occupancy_posteriors

    hmm, x, occ = _ergodic_case(11, 5, 2, (3, 0))
    T, K = occ.shape
    ref = np.zeros((2, T, K))
    for n in range(2):
        logB, paths = _state_paths(hmm, x[n], occ, 1.0 if strength is None else strength)
        if strength is None:
            with np.errstate(divide="ignore"):
                r = np.log(occ) + logB
            ref[n] = np.exp(r - np.logaddexp.reduce(r, axis=-1, keepdims=True))
            continue
        w = np.array([v for _, v in paths])
        w = np.exp(w - np.logaddexp.reduce(w))
        for (z, _), wz in zip(paths, w):
            ref[n, np.arange(T), z] += wz
    got = occupancy_posteriors(hmm, torch.as_tensor(x), torch.as_tensor(occ), strength)
    assert got.shape == (2, T, K) and not got.requires_grad
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("strength", [None, 1.0])
def test_generation_starts_from_the_scores_gauss_newton_matrix(prim, strength):
    """The objective carries its state weights, so the quasi-Newton model starts from its Gauss-Newton matrix:
    fewer iterations than the identity start, and an optimum at least as good on most requests."""
    from torchmove.generation import solve

    p, robot = prim
    q = p.demonstrations
    prior = p.weight_prior()
    runs = []
    for keep in (True, False):
        fac = occupancy_objective(state_occupancy(p), 1.0, strength)
        assert callable(fac.curvature_posteriors)
        if not keep:
            del fac.curvature_posteriors
        runs.append(solve(p, robot, q[:, 0], q[:, -1], objective_factory=fac, history="objective", prior=prior))
    gn, ident = runs
    ok = gn.feasible & ident.feasible   # (one of these 8 requests is infeasible: no weights meet the elbow limit)
    assert int(ok.sum()) >= 6 and bool(gn.converged[ok].all())
    assert gn.request_steps.double().mean() < 0.7 * ident.request_steps.double().mean()
    assert float(((gn.objective - ident.objective)[ok] <= 1e-6).double().mean()) >= 0.75
