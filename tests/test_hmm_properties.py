"""Hypothesis property tests: EM is monotone, masks are preserved, sampled models are fitted back."""
from __future__ import annotations

import numpy as np
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchmove.hmm import GaussianHMM
from test_hmm_common import random_model

SETTINGS = settings(max_examples=12, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])

topologies = st.sampled_from(["left-right", "left-right-skip", "ergodic"])
ctypes = st.sampled_from(["full", "diag"])


def _monotone(history, rel=1e-9):
    h = np.asarray(history)
    return np.all(np.diff(h) >= -rel * np.abs(h[1:]) - 1e-9)


@SETTINGS
@given(K=st.integers(1, 5), D=st.integers(1, 3), topology=topologies, ctype=ctypes,
       seed=st.integers(0, 10_000))
def test_em_is_monotone_and_masks_preserved(K, D, topology, ctype, seed):
    truth = random_model(K, D, topology, ctype, seed=seed)
    g = torch.Generator().manual_seed(seed)
    x, _ = truth.sample(8, 30, generator=g)
    L = torch.randint(10, 31, (8,), generator=g)
    m = GaussianHMM(K, D, topology=topology, covariance_type=ctype)
    m.fit(x, L, n_iter=15, tol=-np.inf)
    assert _monotone(m.monitor_.history) or m.monitor_.reseeded
    assert torch.all(m.transmat_[~m.transmat_mask] == 0)
    assert torch.all(m.startprob_[~m.startprob_mask] == 0)
    torch.testing.assert_close(m.transmat_.sum(1), torch.ones(K, dtype=torch.float64))
    assert np.all(np.isfinite(m.monitor_.history))


@SETTINGS
@given(seed=st.integers(0, 10_000), mask_bits=st.integers(0, 2 ** 9 - 1))
def test_random_masks_preserved(seed, mask_bits):
    K = 3
    mask = torch.tensor([[(mask_bits >> (3 * i + j)) & 1 for j in range(K)] for i in range(K)],
                        dtype=torch.bool) | torch.eye(K, dtype=torch.bool)
    try:
        m = GaussianHMM(K, 2, topology=mask)
    except ValueError:
        return  # unreachable states: rejected (tested elsewhere)
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(6, 25, 2, generator=g, dtype=torch.float64) * 2
    m.fit(x, n_iter=10, tol=-np.inf)
    assert torch.all(m.transmat_[~mask] == 0)
    assert torch.all(m.startprob_[~m.startprob_mask] == 0)


@SETTINGS
@given(K=st.integers(2, 4), ctype=ctypes, seed=st.integers(0, 10_000))
def test_sample_then_fit_recovers(K, ctype, seed):
    """A left-right model with movement-like durations is recovered from its own samples."""
    D = 2
    truth = random_model(K, D, "left-right", ctype, seed=seed, spread=0.0)
    # well separated means along a path, durations ~ 10 frames per state
    truth.means_ = torch.arange(K, dtype=torch.float64)[:, None].repeat(1, D) * 6.0
    A = torch.zeros(K, K, dtype=torch.float64)
    for k in range(K):
        A[k, k] = 0.9 if k < K - 1 else 1.0
        if k < K - 1:
            A[k, k + 1] = 0.1
    truth.transmat_ = A
    x, z = truth.sample(40, 10 * K, generator=torch.Generator().manual_seed(seed))
    # three restarts: a single EM run can end in a local optimum (hypothesis found K=4, full, seed 8496:
    # score -5324 vs the truth's -4473 with one start, -4453 with three)
    m = GaussianHMM(K, D, covariance_type=ctype).fit(x, n_iter=50, n_init=3)
    torch.testing.assert_close(m.means_, truth.means_, atol=0.6, rtol=0)
    # transitions: compare with the frequencies of the sampled paths (what the data says)
    counts = torch.zeros(K, K, dtype=torch.float64)
    counts.index_put_((z[:, :-1].reshape(-1), z[:, 1:].reshape(-1)),
                      torch.ones(z[:, 1:].numel(), dtype=torch.float64), accumulate=True)
    emp = counts / counts.sum(1, keepdim=True).clamp_min(1)
    seen = counts.sum(1) > 0
    torch.testing.assert_close(m.transmat_[seen], emp[seen], atol=0.05, rtol=0)
    assert float(m.score(x).detach()) >= float(truth.score(x).detach()) - 1e-6 * 1e3
