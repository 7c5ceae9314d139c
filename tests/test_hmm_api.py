"""GaussianHMM API: state_dict, interop with hmmlearn, bic/aic, sampling, mixtures, properties."""
from __future__ import annotations

import io

import numpy as np
import pytest
import torch

import torchmove
from torchmove.hmm import GaussianHMM
from test_hmm_common import hmmlearn, random_model


def test_exported_from_package():
    assert torchmove.GaussianHMM is GaussianHMM


@pytest.mark.parametrize("ctype", ["full", "diag"])
def test_state_dict_round_trip_bit_exact(ctype):
    m = random_model(4, 3, "left-right-skip", ctype, seed=1)
    buf = io.BytesIO()
    torch.save(m.state_dict(), buf)
    buf.seek(0)
    sd = torch.load(buf, weights_only=True)
    m2 = GaussianHMM(**m.config())
    m2.load_state_dict(sd)
    assert all(torch.is_tensor(v) for v in sd.values())  # safetensors-compatible
    for (k, a), (k2, b) in zip(m.state_dict().items(), m2.state_dict().items()):
        assert k == k2
        if torch.is_tensor(a):
            assert torch.equal(a, b), k
    x = m.sample(2, 10, generator=torch.Generator().manual_seed(0))[0]
    assert torch.equal(m.log_prob(x), m2.log_prob(x))


def test_config_round_trip_with_custom_mask():
    import json
    mask = torch.tensor([[True, True, True], [False, True, True], [False, True, True]])
    m = GaussianHMM(3, 2, topology=mask, covariance_type="diag", min_covar=1e-4)
    cfg = json.loads(json.dumps(m.config()))
    m2 = GaussianHMM(**cfg)
    m2.load_state_dict(m.state_dict())
    assert torch.equal(m2.transmat_mask, mask) and m2.min_covar == 1e-4


def test_properties_shapes_and_dtypes():
    m = GaussianHMM(5, 3, covariance_type="diag", dtype=torch.float32)
    assert m.n_states == 5 and m.n_features == 3
    assert m.startprob_.shape == (5,) and m.transmat_.shape == (5, 5)
    assert m.means_.shape == (5, 3) and m.covars_.shape == (5, 3, 3)
    assert m.covars_.dtype == torch.float32
    assert torch.all(m.transmat_[~m.transmat_mask] == 0)
    m.covars_ = torch.diag_embed(torch.full((5, 3), 2.0))  # full form accepted for diag
    assert torch.all(m.covars.detach() == 2.0)


@pytest.mark.skipif(hmmlearn is None, reason="hmmlearn not installed")
@pytest.mark.parametrize("ctype", ["full", "diag"])
def test_hmmlearn_round_trip(ctype):
    m = random_model(4, 2, "left-right", ctype, seed=2)
    h = m.to_hmmlearn()
    x = m.sample(3, 20, generator=torch.Generator().manual_seed(1))[0]
    np.testing.assert_allclose([h.score(s.numpy()) for s in x], m.log_prob(x).detach().numpy(),
                               rtol=1e-12)
    m2 = GaussianHMM.from_hmmlearn(h)
    torch.testing.assert_close(m2.log_prob(x), m.log_prob(x), rtol=1e-13, atol=0)
    assert torch.equal(m2.transmat_mask, m.transmat_mask)
    # a model fitted by hmmlearn
    h2 = hmmlearn.GaussianHMM(3, covariance_type=ctype, n_iter=5, random_state=0)
    X = np.random.default_rng(0).normal(size=(200, 2))
    h2.fit(X)
    m3 = GaussianHMM.from_hmmlearn(h2)
    assert float(m3.score(torch.tensor(X)).detach()) == pytest.approx(h2.score(X), rel=1e-10)


@pytest.mark.skipif(hmmlearn is None, reason="hmmlearn not installed")
def test_bic_aic_count_free_parameters_only():
    K, D = 5, 3
    m = random_model(K, D, "left-right", "full", seed=3)
    x = m.sample(4, 30, generator=torch.Generator().manual_seed(2))[0]
    ll = float(m.score(x).detach())
    p = 0 + (K - 1) + K * D + K * D * (D + 1) // 2   # start fixed, K-1 free transitions
    assert m.n_free_parameters() == p
    assert m.aic(x) == pytest.approx(-2 * ll + 2 * p)
    assert m.bic(x) == pytest.approx(-2 * ll + p * np.log(4 * 30))
    h = m.to_hmmlearn()
    X = x.reshape(-1, D).numpy()
    assert h.bic(X, [30] * 4) > m.bic(x)  # hmmlearn counts every transition


def test_sample_statistics():
    m = random_model(3, 2, "ergodic", "full", seed=4)
    x, z = m.sample(400, 30, generator=torch.Generator().manual_seed(3))
    assert x.shape == (400, 30, 2) and z.shape == (400, 30)
    for k in range(3):
        sel = x[z == k]
        torch.testing.assert_close(sel.mean(0), m.means_[k], atol=0.1, rtol=0)
        torch.testing.assert_close(torch.cov(sel.T), m.covars_[k], atol=0.15, rtol=0)
    counts = torch.zeros(3, 3, dtype=torch.float64)
    counts.index_put_((z[:, :-1].reshape(-1), z[:, 1:].reshape(-1)),
                      torch.ones(400 * 29, dtype=torch.float64), accumulate=True)
    torch.testing.assert_close(counts / counts.sum(1, keepdim=True), m.transmat_, atol=0.03,
                               rtol=0)
    a = m.sample(5, 7, generator=torch.Generator().manual_seed(9))
    b = m.sample(5, 7, generator=torch.Generator().manual_seed(9))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    # left-right samples never go backwards
    lr = random_model(4, 2, "left-right", "diag", seed=5)
    _, zl = lr.sample(50, 40, generator=torch.Generator().manual_seed(4))
    assert torch.all(zl[:, 1:] - zl[:, :-1] >= 0) and torch.all(zl[:, 1:] - zl[:, :-1] <= 1)
    assert torch.all(zl[:, 0] == 0)


@pytest.mark.parametrize("ctype", ["full", "diag"])
def test_mixture_log_prob_matches_hmmlearn_and_fits(ctype):
    if hmmlearn is None:
        pytest.skip("hmmlearn not installed")
    m = random_model(3, 2, "left-right", ctype, seed=6, n_mix=2)
    h = m.to_hmmlearn()
    x, _ = m.sample(4, 30, generator=torch.Generator().manual_seed(5))
    np.testing.assert_allclose(m.log_prob(x).detach().numpy(), [h.score(s.numpy()) for s in x],
                               rtol=1e-9)
    m2 = GaussianHMM.from_hmmlearn(h)
    torch.testing.assert_close(m2.log_prob(x), m.log_prob(x), rtol=1e-12, atol=0)
    xg = x.clone().requires_grad_(True)
    m.log_prob(xg).sum().backward()
    assert torch.isfinite(xg.grad).all()
    big, _ = m.sample(30, 40, generator=torch.Generator().manual_seed(6))
    f = GaussianHMM(3, 2, covariance_type=ctype, n_mix=2).fit(big, n_iter=30)
    hist = np.array(f.monitor_.history)
    assert np.all(np.diff(hist) >= -1e-8 * np.abs(hist[1:]))
    assert torch.allclose(f.weights_.sum(1), torch.ones(3, dtype=torch.float64))
    s_truth = float(m.score(big).detach())
    assert float(f.score(big).detach()) > s_truth - 0.05 * abs(s_truth)  # a local optimum near it


def test_to_device_and_dtype():
    m = random_model(3, 2, "left-right", "full", seed=7)
    m32 = m.to(torch.float32)
    x = torch.randn(2, 5, 2)
    assert m32.log_prob(x).dtype == torch.float32


def test_flush_denormal_mode_is_restored():
    from torchmove.hmm._fp import _ftz_enabled
    m = random_model(3, 2, "left-right", "full", seed=8)
    x = m.sample(2, 10, generator=torch.Generator().manual_seed(0))[0].requires_grad_(True)
    before = _ftz_enabled()
    m.log_prob(x).sum().backward()
    with torch.no_grad():
        m.log_prob(x)
    m.posteriors(x.detach())
    assert _ftz_enabled() == before
