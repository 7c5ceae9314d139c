"""log_prob / posteriors / Viterbi of torchmove.hmm against hmmlearn 0.3.3 and brute force."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from torchmove.hmm import inference
from test_hmm_common import hmmlearn, random_model, ragged

pytestmark = pytest.mark.skipif(hmmlearn is None, reason="hmmlearn (test extra) not installed")


def _batch(m, N, T, seed, lengths=None):
    g = torch.Generator().manual_seed(seed)
    x, _ = m.sample(N, T, generator=g)
    if lengths is None:
        lengths = torch.randint(1, T + 1, (N,), generator=g)
        lengths[0] = T
    return x, lengths


@pytest.mark.parametrize("K,D", list(itertools.product([1, 2, 5, 7, 12], [1, 3, 6])))
@pytest.mark.parametrize("ctype", ["full", "diag"])
@pytest.mark.parametrize("topology", ["left-right", "ergodic"])
def test_log_prob_matches_hmmlearn(K, D, ctype, topology):
    m = random_model(K, D, topology, ctype, seed=K * 10 + D)
    h = m.to_hmmlearn()
    x, L = _batch(m, 5, 40, seed=K + D)
    x[1] += 4.0  # some poorly explained sequences too
    ours = m.log_prob(x, L).detach().numpy()
    ref = np.array([h.score(s) for s in ragged(x, L)])
    np.testing.assert_allclose(ours, ref, rtol=1e-9, atol=0)
    assert float(m.score(x, L).detach()) == pytest.approx(ref.sum(), rel=1e-9)
    with torch.no_grad():  # the fused inference-only path
        np.testing.assert_allclose(m.log_prob(x, L).numpy(), ref, rtol=1e-9, atol=0)


@pytest.mark.parametrize("T", [1, 2, 3, 1000])
@pytest.mark.parametrize("topology", ["left-right", "left-right-skip", "ergodic"])
def test_log_prob_lengths_1_to_1000(T, topology):
    m = random_model(5, 3, topology, "full", seed=T)
    h = m.to_hmmlearn()
    x, _ = _batch(m, 3, T, seed=T)
    L = torch.tensor([T, max(1, T // 2), 1])
    ours = m.log_prob(x, L).detach().numpy()
    ref = np.array([h.score(s) for s in ragged(x, L)])
    np.testing.assert_allclose(ours, ref, rtol=1e-9)


def test_batch_shapes_and_padding_ignored():
    m = random_model(4, 2, "left-right", "diag", seed=1)
    x, L = _batch(m, 6, 30, seed=2)
    lp = m.log_prob(x, L)
    x2 = x.clone()
    for i, l in enumerate(L):
        x2[i, l:] = 1e6 * (i + 1)  # garbage in the padding
    assert torch.equal(m.log_prob(x2, L), lp)
    # leading batch dims
    lp2 = m.log_prob(x.reshape(2, 3, 30, 2), L.reshape(2, 3))
    assert lp2.shape == (2, 3)
    torch.testing.assert_close(lp2.reshape(-1), lp, rtol=1e-14, atol=0)
    # single sequence -> scalar
    assert m.log_prob(x[0]).shape == ()
    # list input
    lst = [torch.as_tensor(s) for s in ragged(x, L)]
    torch.testing.assert_close(m.log_prob(lst), lp, rtol=1e-14, atol=0)


@pytest.mark.parametrize("ctype", ["full", "diag"])
@pytest.mark.parametrize("topology", ["left-right", "ergodic"])
def test_posteriors_and_viterbi_match_hmmlearn(ctype, topology):
    m = random_model(6, 3, topology, ctype, seed=3, spread=1.5)
    h = m.to_hmmlearn()
    x, L = _batch(m, 5, 80, seed=4)
    gamma = m.posteriors(x, L).numpy()
    paths, logp = m.viterbi(x, L)
    for i, s in enumerate(ragged(x, L)):
        l = len(s)
        np.testing.assert_allclose(gamma[i, :l], h.predict_proba(s), atol=1e-10)
        assert np.all(gamma[i, l:] == 0)
        ref_lp, ref_path = h.decode(s, algorithm="viterbi")
        np.testing.assert_array_equal(paths[i, :l].numpy(), ref_path)
        assert np.all(paths[i, l:].numpy() == -1)
        assert float(logp[i]) == pytest.approx(ref_lp, rel=1e-10)
    np.testing.assert_array_equal(m.predict(x, L).numpy(), paths.numpy())


def _brute_force(lp, lA, lB):
    """Enumerate all paths of a tiny model: log Z, gamma (T, K), xi sum (K, K)."""
    T, K = lB.shape
    logZ = -np.inf
    scores = {}
    for path in itertools.product(range(K), repeat=T):
        s = lp[path[0]] + lB[0, path[0]]
        for t in range(1, T):
            s += lA[path[t - 1], path[t]] + lB[t, path[t]]
        scores[path] = s
        logZ = np.logaddexp(logZ, s)
    gamma = np.zeros((T, K))
    xi = np.zeros((K, K))
    for path, s in scores.items():
        p = np.exp(s - logZ)
        for t in range(T):
            gamma[t, path[t]] += p
        for t in range(1, T):
            xi[path[t - 1], path[t]] += p
    return logZ, gamma, xi


@pytest.mark.parametrize("mask", ["full", "band"])
def test_pure_functions_against_brute_force(mask):
    rng = np.random.default_rng(0)
    K, T = 3, 5
    A = rng.random((K, K)) + 0.1
    if mask == "band":
        A = np.triu(A) * (np.triu(np.ones((K, K)), 0) - np.triu(np.ones((K, K)), 2))
    A /= A.sum(1, keepdims=True)
    p = np.array([0.6, 0.4, 0.0]) if mask == "band" else rng.dirichlet(np.ones(K))
    with np.errstate(divide="ignore"):
        lp, lA = np.log(p), np.log(A)
    lB = rng.normal(size=(2, T, K)) * 3
    lengths = torch.tensor([T, 3])
    tlp, tlA, tlB = (torch.tensor(a) for a in (lp, lA, lB))
    logZ = inference.forward(tlp, tlA, tlB, lengths)
    post = inference.posteriors(tlp, tlA, tlB, lengths)
    lb = inference.backward(tlp, tlA, tlB, lengths)
    for n, l in enumerate([T, 3]):
        z, g, xi = _brute_force(lp, lA, lB[n, :l])
        assert float(logZ[n]) == pytest.approx(z, rel=1e-12)
        np.testing.assert_allclose(post.gamma[n, :l].numpy(), g, atol=1e-12)
        np.testing.assert_allclose(post.xi_sum[n].numpy(), xi, atol=1e-12)
        # log beta_0 + log alpha_0 -> log Z
        la0 = lp + lB[n, 0]
        assert np.logaddexp.reduce(la0 + lb[n, 0].numpy()) == pytest.approx(z, rel=1e-12)
    post2 = inference.posteriors(tlp, tlA, tlB, lengths, per_sequence_xi=False)
    torch.testing.assert_close(post2.xi_sum, post.xi_sum.sum(0))
    paths, vl = inference.viterbi(tlp, tlA, tlB, lengths)
    for n, l in enumerate([T, 3]):
        best = max(itertools.product(range(K), repeat=l),
                   key=lambda pth: lp[pth[0]] + lB[n, 0, pth[0]] + sum(
                       lA[pth[t - 1], pth[t]] + lB[n, t, pth[t]] for t in range(1, l)))
        assert tuple(paths[n, :l].tolist()) == best


def test_underflow_fallback_is_exact():
    """Observations that the reachable states cannot explain make the scaled recursion underflow;
    those sequences are redone in log space and agree with hmmlearn (log implementation)."""
    m = random_model(5, 2, "left-right", "diag", seed=5)
    m.means_ = torch.tensor([[0.0, 0.0], [1, 1], [2, 2], [3, 3], [500.0, 500.0]])
    m.covars_ = torch.full((5, 2), 0.01)
    h = m.to_hmmlearn()
    x = torch.full((3, 20, 2), 500.0, dtype=torch.float64)  # near the last (unreachable at t=0)
    x[1] = torch.linspace(0, 3, 20)[:, None].expand(20, 2)
    x[2, :5] = 0.0
    lp = m.log_prob(x).detach().numpy()
    ref = np.array([h.score(s.numpy()) for s in x])
    np.testing.assert_allclose(lp, ref, rtol=1e-9)
    with torch.no_grad():
        np.testing.assert_allclose(m.log_prob(x).numpy(), ref, rtol=1e-9)
        L = torch.tensor([20, 7, 3])
        np.testing.assert_allclose(m.log_prob(x, L).numpy(),
                                   [h.score(s.numpy()[:l]) for s, l in zip(x, L)], rtol=1e-9)
    g = m.posteriors(x).numpy()
    for i in range(3):
        np.testing.assert_allclose(g[i], h.predict_proba(x[i].numpy()), atol=1e-8)
    np.testing.assert_allclose(g.sum(-1), 1.0, atol=1e-10)


def test_far_away_and_long_sequences_are_finite():
    m = random_model(7, 6, "left-right", "full", seed=6)
    g = torch.Generator().manual_seed(0)
    x, _ = m.sample(2, 10_000, generator=g)
    lp = m.log_prob(x)
    assert torch.isfinite(lp).all()
    h = m.to_hmmlearn()
    assert float(lp[0].detach()) == pytest.approx(h.score(x[0].numpy()), rel=1e-9)
    sd = m.covars_.diagonal(dim1=-2, dim2=-1).sqrt().max()
    far = torch.randn(3, 50, 6, generator=g, dtype=torch.float64) + 1e3 * float(sd) + 50
    lpf = m.log_prob(far)
    assert torch.isfinite(lpf).all()
    with torch.no_grad():
        torch.testing.assert_close(m.log_prob(far), lpf.detach(), rtol=1e-12, atol=0)
        torch.testing.assert_close(m.log_prob(x), lp.detach(), rtol=1e-12, atol=0)
    np.testing.assert_allclose(lpf.detach().numpy(), [h.score(s.numpy()) for s in far], rtol=1e-9)


def test_float32_works():
    m64 = random_model(7, 6, "left-right", "full", seed=7)
    m32 = random_model(7, 6, "left-right", "full", seed=7, dtype=torch.float32)
    x, L = _batch(m64, 8, 100, seed=8)
    lp64 = m64.log_prob(x, L)
    lp32 = m32.log_prob(x.float(), L)
    assert lp32.dtype == torch.float32
    torch.testing.assert_close(lp32.double(), lp64, rtol=1e-4, atol=1e-3)
    with torch.no_grad():
        torch.testing.assert_close(m32.log_prob(x.float(), L).double(), lp64.detach(), rtol=1e-4,
                                   atol=1e-3)
    g32 = m32.posteriors(x.float(), L)
    torch.testing.assert_close(g32.double(), m64.posteriors(x, L), atol=1e-3, rtol=0)


def test_chunked_emission_paths_agree(monkeypatch):
    """The per-step (mm) and the batched (broadcast matmul) emission paths give the same result."""
    from torchmove.hmm import emissions
    m = random_model(3, 2, "ergodic", "full", seed=9)
    x, L = _batch(m, 40, 25, seed=9)
    a = m.log_prob(x, L)
    with torch.no_grad():
        c = m.log_prob(x, L)
    monkeypatch.setattr(emissions, "_CHUNK_ELEMS", 8)
    b = m.log_prob(x, L)
    torch.testing.assert_close(a, b, rtol=1e-13, atol=0)
    # the inference-only stepper: column chunks, time blocks and copy blocks that do not divide the data
    monkeypatch.setattr(emissions, "_STEP_CHUNK_BYTES", 8)
    monkeypatch.setattr(emissions, "_TIME_BLOCK", 4)
    monkeypatch.setattr(emissions, "_COPY_ROWS", 7)
    with torch.no_grad():
        torch.testing.assert_close(m.log_prob(x, L), a.detach(), rtol=1e-13, atol=0)
        torch.testing.assert_close(m.log_prob(x, L), c, rtol=1e-13, atol=0)


def test_log_prob_exact_for_observations_far_from_every_state():
    """Sequences that jump between states with emission gaps of thousands of nats: the scaled recursion
    must not add spurious mass (an exp floor once did: 135 nats too high) nor silently drop a path that
    later dominates (up to 692 nats too low before the underflow threshold was raised); gradients finite."""
    from hmmlearn.hmm import GaussianHMM as HL
    from torchmove.hmm import GaussianHMM
    K, D = 5, 2
    m = GaussianHMM(K, D, covariance_type="full", dtype=torch.float64)
    A = np.zeros((K, K))
    for k in range(K):
        A[k, k] = 0.9 if k < K - 1 else 1.0
        if k < K - 1:
            A[k, k + 1] = 0.1
    m.transmat_ = A
    m.startprob_ = np.eye(K)[0]
    m.means_ = np.arange(K)[:, None].repeat(D, 1) * 6.0
    m.covars_ = np.tile(0.05 * np.eye(D), (K, 1, 1))
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-10, 35, size=(40, 60, D)),                       # jumps anywhere
                        np.cumsum(rng.normal(0, 3, size=(40, 60, D)), 1)], 0)        # wandering
    # the path that stays in state 0 falls > 700 nats behind (flushed to zero by the scaled recursion) and
    # then wins by 1,200 nats, 200 nats per step: every scale c_t ~ 1e-87 (was above the old threshold)
    m2 = GaussianHMM(2, 1, covariance_type="full", dtype=torch.float64)
    m2.transmat_ = np.array([[0.9, 0.1], [0.0, 1.0]])
    m2.startprob_ = np.array([1.0, 0.0])
    m2.means_ = np.array([[0.0], [10.0]])
    m2.covars_ = np.ones((2, 1, 1))
    swing = np.array([25.0] * 5 + [-15.0] * 10)[None, :, None]
    ref2 = HL(n_components=2, covariance_type="full", init_params="", params="")
    ref2.startprob_, ref2.transmat_ = m2.startprob_.numpy(), m2.transmat_.numpy()
    ref2.means_, ref2.covars_ = m2.means_.numpy(), m2.covars_.numpy()
    np.testing.assert_allclose(m2.log_prob(torch.tensor(swing)).detach().numpy(), [ref2.score(swing[0])], rtol=1e-9)
    ref = HL(n_components=K, covariance_type="full", init_params="", params="")
    ref.startprob_, ref.transmat_ = m.startprob_.numpy(), m.transmat_.numpy()
    ref.means_, ref.covars_ = m.means_.numpy(), m.covars_.numpy()
    want = np.array([ref.score(s) for s in x])
    xt = torch.tensor(x, requires_grad=True)
    got = m.log_prob(xt)
    np.testing.assert_allclose(got.detach().numpy(), want, rtol=1e-9, atol=0)
    (g,) = torch.autograd.grad(got.sum(), xt)
    assert torch.isfinite(g).all()
