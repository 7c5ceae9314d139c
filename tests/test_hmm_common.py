"""Shared helpers for the HMM tests (no tests here)."""
from __future__ import annotations

import numpy as np
import torch

from torchmove.hmm import GaussianHMM

hmmlearn = None
try:  # optional
    from hmmlearn import hmm as hmmlearn  # noqa: F401
except ImportError:  # pragma: no cover
    pass


def random_model(K, D, topology="left-right", covariance_type="full", seed=0, spread=3.0,
                 dtype=torch.float64, n_mix=1):
    """A GaussianHMM with random valid parameters (separated means, well-conditioned covariances)."""
    rng = np.random.default_rng(seed)
    m = GaussianHMM(K, D, topology=topology, covariance_type=covariance_type, n_mix=n_mix,
                    dtype=dtype)
    mask = m.transmat_mask.numpy()
    A = (rng.random((K, K)) + 0.2) * mask
    A /= A.sum(1, keepdims=True)
    s = (rng.random(K) + 0.2) * m.startprob_mask.numpy()
    s /= s.sum()
    m.transmat_ = A
    m.startprob_ = s
    lead = (K,) if n_mix == 1 else (K, n_mix)
    m.means_ = rng.normal(size=lead + (D,)) * spread
    if covariance_type == "full":
        B = rng.normal(size=lead + (D, D)) * 0.5
        C = B @ np.swapaxes(B, -1, -2) + 0.3 * np.eye(D)
    else:
        C = rng.random(lead + (D,)) + 0.3
    m.covars_ = C
    if n_mix > 1:
        w = rng.random((K, n_mix)) + 0.3
        m.weights_ = w / w.sum(1, keepdims=True)
    return m


def ragged(x: torch.Tensor, lengths) -> list:
    return [x[i, : int(L)].numpy() for i, L in enumerate(lengths)]


def hmmlearn_fit_model(m: GaussianHMM, n_iter: int):
    """hmmlearn model with the same parameters and EM configured like ours: no priors
    (means_weight=0, covars_prior=0, covars_weight=1 -> no pseudo-counts, startprob/transmat
    priors 1 -> none), no re-initialisation (init_params=""), never stops early (tol=-inf)."""
    h = hmmlearn.GaussianHMM(
        n_components=m.n_states, covariance_type=m.covariance_type, min_covar=m.min_covar,
        startprob_prior=1.0, transmat_prior=1.0, means_prior=0.0, means_weight=0.0,
        covars_prior=0.0, covars_weight=1.0, n_iter=n_iter, tol=-np.inf, init_params="",
        params="stmc", implementation="log")
    h.n_features = m.n_features
    h.startprob_ = m.startprob_.numpy()
    h.transmat_ = m.transmat_.numpy()
    h.means_ = m.means_.numpy()
    h.covars_ = m.covars.detach().numpy()
    return h
