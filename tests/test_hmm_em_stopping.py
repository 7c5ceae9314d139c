"""EM stopping on a per-frame tolerance, and hmmlearn's (X_concatenated, lengths) calling convention."""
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
def test_fit_accepts_hmmlearn_concatenated_form(ctype):
    # the setting of test_hmm_fit.test_em_follows_hmmlearn (no state loses its mass, so no re-seeding)
    truth = random_model(5, 3, "left-right", ctype, seed=1)
    x, L = _data(truth, seed=2)
    seqs = ragged(x, L)
    X = np.concatenate(seqs)
    lens = [len(s) for s in seqs]
    start = random_model(5, 3, "left-right", ctype, seed=3, spread=2.0)
    h = hmmlearn_fit_model(start, n_iter=15)
    h.fit(X, lens)
    ours = GaussianHMM(**start.config())
    ours.load_state_dict(start.state_dict())
    ours.fit(X, lens, n_iter=15, tol=-np.inf, init=None)              # numpy, list of lengths
    padded = GaussianHMM(**start.config())
    padded.load_state_dict(start.state_dict())
    padded.fit(x, L, n_iter=15, tol=-np.inf, init=None)
    np.testing.assert_allclose(ours.monitor_.history, h.monitor_.history, rtol=1e-7)
    np.testing.assert_allclose(ours.monitor_.history, padded.monitor_.history, rtol=1e-12)
    np.testing.assert_allclose(ours.means_.numpy(), h.means_, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(ours.transmat_.numpy(), h.transmat_, atol=1e-6)
    # score / log_prob take the same form
    assert float(ours.score(torch.as_tensor(X), torch.tensor(lens)).detach()) == pytest.approx(h.score(X, lens),
                                                                                        rel=1e-9)
    assert ours.log_prob(X, lens).shape == (len(lens),)


def test_concatenated_form_with_wrong_lengths_is_refused():
    from torchmove.errors import ShapeError
    m = random_model(3, 2, "left-right", "full", seed=1)
    X = torch.zeros(10, 2, dtype=torch.float64)
    with pytest.raises(ShapeError, match="lengths"):
        m.fit(X, [4, 4])
    with pytest.raises(ShapeError, match="lengths"):
        m.log_prob(X, [3, 3, 3])


def test_em_stops_on_per_frame_tolerance():
    truth = random_model(4, 2, "left-right", "full", seed=21, spread=3.0)
    x, L = _data(truth, N=20, T=50, seed=22)
    n_frames = int(L.sum())
    full = GaussianHMM(4, 2).fit(x, L, n_iter=60, tol=-np.inf)
    assert full.n_iter_ == 60 and not full.converged_
    gains = np.diff(full.monitor_.history) / n_frames
    tol = float(np.quantile(np.abs(gains[gains > 0]), 0.5))
    first = int(np.argmax(gains < tol)) + 2 if bool((gains < tol).any()) else 60
    m = GaussianHMM(4, 2).fit(x, L, n_iter=60, tol=tol)
    assert m.n_iter_ == m.monitor_.iter == len(m.monitor_.history) == first
    assert m.converged_ and m.monitor_.converged_by_tol
    assert m.monitor_.n_frames == n_frames
    assert m.monitor_.gain_per_frame < tol
    np.testing.assert_allclose(m.monitor_.history, full.monitor_.history[:first], rtol=1e-12)


def test_default_tolerance_stops_before_n_iter():
    truth = random_model(5, 3, "left-right", "full", seed=31, spread=3.0)
    x, L = _data(truth, N=30, T=60, seed=32)
    m = GaussianHMM(5, 3).fit(x, L)
    assert m.converged_ and m.n_iter_ < 100
    assert m.monitor_.gain_per_frame < 1e-5


@pytest.mark.parametrize("bad", [float("nan"), "x", None])
def test_bad_tolerance(bad):
    from torchmove.errors import ParameterError
    m = GaussianHMM(2, 1)
    with pytest.raises(ParameterError, match="tol"):
        m.fit(torch.randn(3, 10, 1, dtype=torch.float64), tol=bad)
