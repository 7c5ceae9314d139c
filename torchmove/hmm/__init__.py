"""Hidden Markov models for torchmove.

- :mod:`torchmove.hmm.inference`: pure functions over (log_startprob, log_transmat,
  log_likelihoods (..., T, K), lengths): ``forward`` (differentiable log normaliser whose backward
  is the beta recursion), ``backward``, ``posteriors`` (state marginals + pairwise sums),
  ``viterbi``. Independent of the emission model.
- :mod:`torchmove.hmm.emissions`: Gaussian log-densities for all states and frames by one matrix
  product with the precision Cholesky factors; EM sufficient statistics and M-step.
- :class:`GaussianHMM`: the ``nn.Module`` (full/diag covariances, Gaussian mixtures, left-right /
  left-right-skip / ergodic / masked topologies), with ``log_prob``, ``fit`` (Baum-Welch),
  ``posteriors``, ``viterbi``, ``sample``, ``bic``/``aic`` and hmmlearn interop.

Example::

    hmm = GaussianHMM(n_states=7, n_features=6)          # left-right, full covariance
    hmm.fit(features, lengths)                           # (N, T, 6) padded + (N,) lengths
    ll = hmm.log_prob(new_features)                      # (B,), differentiable
"""
from .model import ConvergenceMonitor, GaussianHMM
from . import emissions, inference, topology

__all__ = ["GaussianHMM", "ConvergenceMonitor", "inference", "emissions", "topology"]
