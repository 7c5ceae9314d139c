"""EM (fit) of torchmove.hmm.GaussianHMM against hmmlearn 0.3.3 and its own guarantees.

hmmlearn is configured without priors (covars_prior=0, covars_weight=1, means_weight=0,
startprob/transmat priors 1 = no pseudo-counts) and init_params="" so that both run plain
maximum-likelihood Baum-Welch from the same parameters. Our min_covar floor (1e-6, eigenvalues) is
inactive on this data, and no state loses its mass, so both algorithms are the same map.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchmove.hmm import GaussianHMM
from test_hmm_common import hmmlearn, hmmlearn_fit_model, random_model, ragged


def _data(m, N=12, T=60, seed=0):
    g = torch.Generator().manual_seed(seed)
    x, _ = m.sample(N, T, generator=g)
    L = torch.randint(T // 2, T + 1, (N,), generator=g)
    return x, L


@pytest.mark.skipif(hmmlearn is None, reason="hmmlearn not installed")
@pytest.mark.parametrize("ctype", ["full", "diag"])
@pytest.mark.parametrize("topology", ["left-right", "ergodic"])
def test_em_follows_hmmlearn(ctype, topology):
    truth = random_model(5, 3, topology, ctype, seed=1)
    x, L = _data(truth, seed=2)
    start = random_model(5, 3, topology, ctype, seed=3, spread=2.0)
    h = hmmlearn_fit_model(start, n_iter=20)
    seqs = ragged(x, L)
    h.fit(np.concatenate(seqs), [len(s) for s in seqs])
    start.fit(x, L, n_iter=20, tol=-np.inf, init=None)
    ours = np.array(start.monitor_.history)
    ref = np.array(h.monitor_.history)
    assert len(ours) == len(ref) == 20
    np.testing.assert_allclose(ours, ref, rtol=1e-7)
    np.testing.assert_allclose(start.startprob_.numpy(), h.startprob_, atol=1e-6)
    np.testing.assert_allclose(start.transmat_.numpy(), h.transmat_, atol=1e-6)
    np.testing.assert_allclose(start.means_.numpy(), h.means_, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(start.covars_.numpy(), h.covars_, rtol=1e-6, atol=1e-6)


def test_structural_zeros_stay_exactly_zero_and_monotone():
    truth = random_model(6, 2, "left-right-skip", "full", seed=4)
    x, L = _data(truth, seed=5)
    m = GaussianHMM(6, 2, topology="left-right-skip").fit(x, L, n_iter=30)
    A = m.transmat_
    assert torch.all(A[~m.transmat_mask] == 0)
    assert torch.all(m.startprob_[1:] == 0)
    h = np.array(m.monitor_.history)
    assert np.all(np.diff(h) >= -1e-8 * np.abs(h[1:]))
    torch.testing.assert_close(A.sum(1), torch.ones(6, dtype=A.dtype))


def test_init_auto_recovers_left_right_model():
    truth = random_model(4, 2, "left-right", "full", seed=6, spread=4.0)
    # movement-like durations: about T / K frames per state
    truth.transmat_ = torch.tensor([[0.9, 0.1, 0, 0], [0, 0.9, 0.1, 0], [0, 0, 0.9, 0.1],
                                    [0, 0, 0, 1.0]], dtype=torch.float64)
    x, L = _data(truth, N=30, T=40, seed=7)
    L[:] = 40
    m = GaussianHMM(4, 2).fit(x, L, n_iter=50)
    # left-right: state order is identifiable, so the means should be close to the truth's
    torch.testing.assert_close(m.means_, truth.means_, atol=0.5, rtol=0)
    assert float(m.score(x, L).detach()) >= float(truth.score(x, L).detach()) - 1.0


def test_init_auto_ergodic_kmeans_and_n_init():
    truth = random_model(3, 2, "ergodic", "diag", seed=8, spread=5.0)
    x, L = _data(truth, N=10, T=50, seed=9)
    m1 = GaussianHMM(3, 2, topology="ergodic", covariance_type="diag").fit(x, L, n_iter=40)
    m3 = GaussianHMM(3, 2, topology="ergodic", covariance_type="diag").fit(x, L, n_iter=40,
                                                                          n_init=3)
    s_truth = float(truth.score(x, L).detach())
    assert float(m1.score(x, L).detach()) > s_truth - 5
    assert float(m3.score(x, L).detach()) >= float(m1.score(x, L).detach()) - 1e-6
    # matched means (up to permutation)
    d = torch.cdist(m3.means_, truth.means_)
    assert float(d.min(1).values.max()) < 0.5


def test_init_none_continues_and_history():
    truth = random_model(3, 2, "left-right", "full", seed=10)
    x, L = _data(truth, seed=11)
    m = GaussianHMM(3, 2).fit(x, L, n_iter=5, tol=-np.inf)
    h1 = list(m.monitor_.history)
    assert len(h1) == 5 and m.monitor_.iter == 5
    m.fit(x, L, n_iter=3, init=None, tol=-np.inf)
    h2 = m.monitor_.history
    assert h2[0] >= h1[-1] - 1e-8  # continues where it stopped
    # converged stop
    m.fit(x, L, n_iter=500, init=None, tol=1e-3)
    assert m.monitor_.converged and m.monitor_.iter < 500


def test_fit_list_input_equals_padded():
    truth = random_model(3, 2, "left-right", "diag", seed=12)
    x, L = _data(truth, seed=13)
    seqs = [torch.as_tensor(s) for s in ragged(x, L)]
    a = GaussianHMM(3, 2, covariance_type="diag").fit(x, L, n_iter=10)
    b = GaussianHMM(3, 2, covariance_type="diag").fit(seqs, n_iter=10)
    np.testing.assert_allclose(a.monitor_.history, b.monitor_.history, rtol=1e-12)
    torch.testing.assert_close(a.means_, b.means_)


def test_min_covar_floor_and_reseeding_never_nan():
    # degenerate data: a constant feature and a state that gets no data at all
    g = torch.Generator().manual_seed(0)
    x = torch.randn(4, 30, 2, generator=g, dtype=torch.float64)
    x[..., 1] = 1.0
    m = GaussianHMM(3, 2, topology="ergodic", min_covar=1e-3)
    m.means_ = torch.tensor([[0.0, 1.0], [0.1, 1.0], [1e6, 1e6]])
    m.fit(x, n_iter=10, init=None)
    for name, p in m.named_parameters():
        assert not torch.isnan(p).any(), name
        if not name.startswith("log_"):
            assert torch.isfinite(p).all(), name
    assert torch.isfinite(m.startprob_).all() and torch.isfinite(m.transmat_).all()
    ev = torch.linalg.eigvalsh(m.covars_)
    assert float(ev.min()) >= 1e-3 * (1 - 1e-9)
    assert m.monitor_.reseeded, "the empty state should have been re-seeded"
    assert np.all(np.isfinite(m.monitor_.history))
    md = GaussianHMM(2, 2, covariance_type="diag", min_covar=1e-2).fit(x, n_iter=5)
    assert float(md.covars.detach().min()) >= 1e-2


def test_fit_float32_model_uses_float64_statistics():
    truth = random_model(3, 2, "left-right", "full", seed=14)
    x, L = _data(truth, seed=15)
    m64 = GaussianHMM(3, 2).fit(x, L, n_iter=10, tol=-np.inf)
    m32 = GaussianHMM(3, 2, dtype=torch.float32).fit(x.float(), L, n_iter=10, tol=-np.inf)
    assert m32.means.dtype == torch.float32
    np.testing.assert_allclose(m32.monitor_.history, m64.monitor_.history, rtol=1e-5)


def test_progress_bar(capsys):
    truth = random_model(2, 1, "left-right", "full", seed=16)
    x, L = _data(truth, N=3, T=20, seed=17)
    GaussianHMM(2, 1).fit(x, L, n_iter=3, progress=True)
    err = capsys.readouterr().err
    assert "EM" in err
