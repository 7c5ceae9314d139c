"""Every bad input to GaussianHMM raises a torchmove.errors exception naming the problem."""
from __future__ import annotations

import pytest
import torch

from torchmove.errors import (ModelFormatError, NonFiniteError, ParameterError, ShapeError,
                              TorchmoveError)
from torchmove.hmm import GaussianHMM, inference
from test_hmm_common import random_model


@pytest.fixture
def m():
    return random_model(3, 2, "left-right", "full", seed=0)


@pytest.fixture
def x(m):
    return m.sample(2, 10, generator=torch.Generator().manual_seed(0))[0]


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_nonfinite_obs(m, x, bad):
    x = x.clone()
    x[1, 4, 0] = bad
    for f in (m.log_prob, m.posteriors, m.viterbi, m.fit):
        with pytest.raises(NonFiniteError, match="obs"):
            f(x)
    with torch.no_grad(), pytest.raises(NonFiniteError, match="obs"):  # fused inference path
        m.log_prob(x)


def test_nonfinite_in_padding_is_ignored(m, x):
    x = x.clone()
    x[1, 8:] = float("nan")
    L = torch.tensor([10, 8])
    assert torch.isfinite(m.log_prob(x, L)).all()
    with pytest.raises(NonFiniteError):
        m.log_prob(x, torch.tensor([10, 9]))


def test_wrong_feature_dimension(m, x):
    with pytest.raises(ShapeError, match="n_features"):
        m.log_prob(x[..., :1])
    with pytest.raises(ShapeError, match="n_features"):
        m.fit([x[0], x[1, :, :1]])
    with pytest.raises(ShapeError):
        m.log_prob(torch.zeros(3, dtype=torch.float64))


@pytest.mark.parametrize("lengths,match", [
    (torch.tensor([10]), "shape"),          # does not match the batch
    (torch.tensor([10, 0]), r"\[1, T"),     # < 1
    (torch.tensor([11, 5]), r"\[1, T"),     # > T
    (torch.tensor([5.5, 3.0]), "integers"),
])
def test_bad_lengths(m, x, lengths, match):
    with pytest.raises(ShapeError, match=match):
        m.log_prob(x, lengths)
    with pytest.raises(ShapeError):
        m.fit(x, lengths, n_iter=1)


def test_bad_lengths_pure_functions():
    lp = torch.log(torch.tensor([1.0, 0.0], dtype=torch.float64))
    lA = torch.log(torch.tensor([[0.5, 0.5], [0.0, 1.0]], dtype=torch.float64))
    lB = torch.zeros(2, 4, 2, dtype=torch.float64)
    with pytest.raises(ShapeError):
        inference.forward(lp, lA, lB, torch.tensor([4, 5]))
    with pytest.raises(ShapeError):
        inference.forward(lp, lA[:1], lB)


@pytest.mark.parametrize("n", [0, -1, 1.5, True])
def test_bad_n_states(n):
    with pytest.raises(ParameterError, match="n_states"):
        GaussianHMM(n, 2)


def test_bad_constructor_args():
    with pytest.raises(ParameterError, match="n_features"):
        GaussianHMM(2, 0)
    with pytest.raises(ParameterError, match="covariance_type"):
        GaussianHMM(2, 2, covariance_type="tied")
    with pytest.raises(ParameterError, match="min_covar"):
        GaussianHMM(2, 2, min_covar=0.0)
    with pytest.raises(ModelFormatError, match="topology"):
        GaussianHMM(2, 2, topology="circular")


def test_mask_with_empty_row():
    mask = torch.tensor([[True, True, False], [False, False, False], [False, False, True]])
    with pytest.raises(ModelFormatError, match="no transition"):
        GaussianHMM(3, 2, topology=mask)


def test_mask_with_unreachable_state():
    # initial states of a mask = states without incoming transitions from other states (state 0
    # here); the 2 <-> 3 cycle can never be entered
    mask = torch.tensor([[True, True, False, False], [False, True, False, False],
                         [False, False, True, True], [False, False, True, True]])
    with pytest.raises(ModelFormatError, match="cannot be reached"):
        GaussianHMM(4, 2, topology=mask)
    # an ergodic-like mask (no sources) allows every initial state: fine
    ok = torch.tensor([[True, True], [True, True]])
    assert bool(GaussianHMM(2, 2, topology=ok).startprob_mask.all())


def test_mask_wrong_shape_or_values():
    with pytest.raises(ModelFormatError, match="shape"):
        GaussianHMM(3, 2, topology=torch.ones(2, 2, dtype=torch.bool))
    with pytest.raises(ModelFormatError, match="boolean"):
        GaussianHMM(2, 2, topology=torch.tensor([[0.5, 1.0], [1.0, 1.0]]))


def test_non_stochastic_or_negative_probabilities(m):
    with pytest.raises(ParameterError, match="sum to 1"):
        m.startprob_ = [0.5, 0.0, 0.0]
    with pytest.raises(ParameterError, match="negative"):
        m.transmat_ = [[1.5, -0.5, 0], [0, 0.5, 0.5], [0, 0, 1]]
    with pytest.raises(ParameterError, match="sum to 1"):
        m.transmat_ = [[0.5, 0.4, 0], [0, 0.5, 0.5], [0, 0, 1]]
    with pytest.raises(NonFiniteError):
        m.transmat_ = [[float("nan"), 1, 0], [0, 0.5, 0.5], [0, 0, 1]]
    with pytest.raises(ShapeError):
        m.startprob_ = [1.0, 0.0]


def test_transmat_violating_mask(m):
    with pytest.raises(ModelFormatError, match="forbids"):
        m.transmat_ = [[0.5, 0.25, 0.25], [0, 0.5, 0.5], [0, 0, 1]]


def test_mask_contradicting_startprob(m):
    with pytest.raises(ModelFormatError, match="initial"):
        m.startprob_ = [0.5, 0.5, 0.0]


def test_non_symmetric_or_non_psd_covariances(m):
    c = m.covars_.clone()
    c[0, 0, 1] += 0.3
    with pytest.raises(ParameterError, match="symmetric"):
        m.covars_ = c
    c = torch.eye(2, dtype=torch.float64).repeat(3, 1, 1)
    c[1] = torch.tensor([[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(ParameterError, match="positive definite"):
        m.covars_ = c
    md = GaussianHMM(3, 2, covariance_type="diag")
    with pytest.raises(ParameterError):
        md.covars_ = torch.tensor([[1.0, -1.0], [1, 1], [1, 1]])
    with pytest.raises(ParameterError, match="diagonal"):
        md.covars_ = torch.ones(3, 2, 2)
    with pytest.raises(ShapeError):
        m.covars_ = torch.ones(3, 2)
    with pytest.raises(ShapeError):
        m.means_ = torch.zeros(2, 2)


def test_fewer_frames_than_states():
    m = GaussianHMM(5, 2)
    with pytest.raises(ShapeError, match="frames"):
        m.fit(torch.zeros(1, 3, 2, dtype=torch.float64))


def test_bad_fit_arguments(m, x):
    with pytest.raises(ParameterError, match="init"):
        m.fit(x, init="random")
    with pytest.raises(ParameterError, match="n_iter"):
        m.fit(x, n_iter=-1)
    with pytest.raises(ParameterError, match="n_init"):
        m.fit(x, n_init=0)
    with pytest.raises(ShapeError):
        m.fit([])
    with pytest.raises(ParameterError):
        m.sample(0, 5)


def test_all_are_valueerrors():
    assert issubclass(ShapeError, ValueError) and issubclass(ShapeError, TorchmoveError)


def test_nan_error_names_the_index_in_the_users_layout():
    import re

    from torchmove import GaussianHMM
    from torchmove.errors import NonFiniteError

    hmm = GaussianHMM(3, 2)
    x = torch.randn(4, 9, 2, dtype=torch.float64)
    x[2, 7, 1] = float("nan")
    with pytest.raises(NonFiniteError, match=re.escape("(2, 7, 1)")):
        hmm.log_prob(x)
    with pytest.raises(NonFiniteError, match=re.escape("(2, 7, 1)")):
        hmm.fit(x, n_iter=2)
