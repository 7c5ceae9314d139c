"""Bad inputs to GaussianHMM and torchmove.hmm.inference: each ends in a TorchmoveError subclass whose
message names the offending argument (or, where documented, in a correct result)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchmove.errors import (IncompatibleError, ModelFormatError, NonFiniteError, ParameterError,
                              ShapeError, TorchmoveError)
from torchmove.hmm import GaussianHMM, inference


def _model(dtype=torch.float64):
    m = GaussianHMM(3, 2, dtype=dtype)
    m.means_ = torch.tensor([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])
    return m


def _x(N=4, T=10):
    return torch.randn(N, T, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)


def _tamper(field, value):
    def go():
        m = _model()
        with torch.no_grad():
            getattr(m, field).fill_(value)
        return m.log_prob(_x())
    return go


def _unfitted_hmmlearn():
    hl = pytest.importorskip("hmmlearn.hmm")
    return GaussianHMM.from_hmmlearn(hl.GaussianHMM(3))


nan, inf = float("nan"), float("inf")
CASES = [
    # (id, call, error class, what the message must name)
    ("n_states=0", lambda: GaussianHMM(0, 2), ParameterError, "n_states"),
    ("n_states=-3", lambda: GaussianHMM(-3, 2), ParameterError, "n_states"),
    ("n_states float", lambda: GaussianHMM(2.5, 2), ParameterError, "n_states"),
    ("n_states huge", lambda: GaussianHMM(10 ** 9, 2), ParameterError, "n_states"),
    ("n_features=0", lambda: GaussianHMM(3, 0), ParameterError, "n_features"),
    ("n_mix=0", lambda: GaussianHMM(3, 2, n_mix=0), ParameterError, "n_mix"),
    ("dtype float16", lambda: GaussianHMM(3, 2, dtype=torch.float16), ParameterError, "dtype"),
    ("dtype bfloat16", lambda: GaussianHMM(3, 2, dtype=torch.bfloat16), ParameterError, "dtype"),
    ("dtype int64", lambda: GaussianHMM(3, 2, dtype=torch.int64), ParameterError, "dtype"),
    ("covariance_type", lambda: GaussianHMM(3, 2, covariance_type="tied"), ParameterError,
     "covariance_type"),
    ("topology name", lambda: GaussianHMM(3, 2, topology="circle"), ModelFormatError, "topology"),
    ("topology mask shape", lambda: GaussianHMM(3, 2, topology=np.ones((2, 2), bool)), ModelFormatError,
     "topology"),
    ("min_covar<0", lambda: GaussianHMM(3, 2, min_covar=-1.0), ParameterError, "min_covar"),
    ("obs 1-D", lambda: _model().log_prob(torch.zeros(5)), ShapeError, "obs"),
    ("obs wrong D", lambda: _model().log_prob(torch.zeros(2, 5, 3)), ShapeError, "obs"),
    ("obs T=0", lambda: _model().log_prob(torch.zeros(2, 0, 2)), ShapeError, "obs"),
    ("obs string", lambda: _model().log_prob("abc"), ShapeError, "obs"),
    ("obs None", lambda: _model().log_prob(None), ShapeError, "obs"),
    ("obs bool", lambda: _model().log_prob(torch.ones(2, 5, 2, dtype=torch.bool)), ShapeError, "obs"),
    ("obs complex", lambda: _model().log_prob(torch.ones(2, 5, 2, dtype=torch.complex64)), ShapeError,
     "obs"),
    ("obs NaN", lambda: _model().log_prob(torch.full((2, 5, 2), nan)), NonFiniteError, "obs"),
    ("obs inf", lambda: _model().log_prob(torch.full((2, 5, 2), inf)), NonFiniteError, "obs"),
    ("obs 1e200", lambda: _model().log_prob(torch.full((2, 5, 2), 1e200, dtype=torch.float64)),
     NonFiniteError, "too large / too far from every state"),
    ("obs 1e200 with grad", lambda: _model().log_prob(
        torch.full((2, 5, 2), 1e200, dtype=torch.float64, requires_grad=True)), NonFiniteError,
     "too large / too far from every state"),
    ("obs 1e200 posteriors", lambda: _model().posteriors(torch.full((2, 5, 2), 1e200, dtype=torch.float64)), NonFiniteError,
     "too far from every state"),
    ("obs 1e200 viterbi", lambda: _model().viterbi(torch.full((2, 5, 2), 1e200, dtype=torch.float64)), NonFiniteError,
     "too far from every state"),
    ("obs empty list", lambda: _model().log_prob([]), ShapeError, "obs"),
    ("obs list wrong D", lambda: _model().log_prob([torch.zeros(3, 2), torch.zeros(3, 4)]), ShapeError,
     r"obs\[1\]"),
    ("lengths fractional", lambda: _model().log_prob(_x(), torch.tensor([1.5, 2, 3, 4])), ShapeError,
     "lengths"),
    ("lengths NaN", lambda: _model().log_prob(_x(), torch.tensor([nan, 2, 3, 4])), ShapeError, "lengths"),
    ("lengths bool", lambda: _model().log_prob(_x(), torch.ones(4, dtype=torch.bool)), ShapeError,
     "lengths"),
    ("lengths string", lambda: _model().log_prob(_x(), "abc"), ShapeError, "lengths"),
    ("lengths wrong shape", lambda: _model().log_prob(_x(), torch.tensor([1, 2])), ShapeError, "lengths"),
    ("lengths 2-D", lambda: _model().log_prob(_x(), torch.ones(4, 1, dtype=torch.long)), ShapeError,
     "lengths"),
    ("lengths zero", lambda: _model().log_prob(_x(), torch.tensor([0, 2, 3, 4])), ShapeError, "lengths"),
    ("lengths > T", lambda: _model().log_prob(_x(), torch.tensor([11, 2, 3, 4])), ShapeError, "lengths"),
    ("lengths huge", lambda: _model().log_prob(_x(), torch.tensor([2 ** 62, 2, 3, 4])), ShapeError,
     "lengths"),
    ("lengths with a list", lambda: _model().log_prob([torch.zeros(3, 2)], lengths=[3]), ShapeError,
     "lengths"),
    ("concatenated lengths sum", lambda: _model().log_prob(torch.zeros(10, 2), [4, 4]), ShapeError,
     "lengths"),
    ("inference lengths", lambda: inference.forward(torch.zeros(2), torch.zeros(2, 2),
                                                    torch.zeros(2, 5, 2), torch.tensor([4, 6])),
     ShapeError, "lengths"),
    ("inference log_transmat shape", lambda: inference.forward(torch.zeros(2), torch.zeros(1, 2),
                                                               torch.zeros(2, 5, 2)),
     ShapeError, "log_transmat"),
    ("transmat_ NaN", lambda: setattr(_model(), "transmat_", np.full((3, 3), nan)), NonFiniteError,
     "transmat_"),
    ("transmat_ not stochastic", lambda: setattr(_model(), "transmat_",
                                                 np.array([[0.5, 0.4, 0], [0, 0.5, 0.5], [0, 0, 1.0]])),
     ParameterError, "transmat_"),
    ("transmat_ forbidden entry", lambda: setattr(_model(), "transmat_",
                                                  np.array([[0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0, 1.0]])),
     ModelFormatError, "transmat_"),
    ("startprob_ negative", lambda: setattr(_model(), "startprob_", np.array([1.5, -0.5, 0])),
     ParameterError, "startprob_"),
    ("covars_ not PD", lambda: setattr(_model(), "covars_", -np.tile(np.eye(2), (3, 1, 1))),
     ParameterError, "covars_"),
    ("means_ wrong shape", lambda: setattr(_model(), "means_", np.zeros((2, 2))), ShapeError, "means_"),
    ("tampered log_transmat NaN", _tamper("log_transmat", nan), ParameterError, "log_transmat"),
    ("tampered log_startprob NaN", _tamper("log_startprob", nan), ParameterError, "log_startprob"),
    ("tampered log_transmat all -inf", _tamper("log_transmat", -inf), ParameterError, "log_transmat"),
    ("tampered means inf", _tamper("means", inf), ParameterError, "means"),
    ("tampered covars NaN", _tamper("covars", nan), ParameterError, "covars"),
    ("from_hmmlearn not a model", lambda: GaussianHMM.from_hmmlearn("abc"), IncompatibleError,
     "hmmlearn"),
    ("from_hmmlearn unfitted", _unfitted_hmmlearn, IncompatibleError, "no fitted parameters"),
    ("bic of no frames", lambda: _model().bic(torch.zeros(0, 5, 2)), ShapeError, "obs"),
    ("aic of no frames", lambda: _model().aic(torch.zeros(0, 5, 2)), ShapeError, "obs"),
    ("fit no frames", lambda: _model().fit(torch.zeros(0, 5, 2)), ShapeError, "frames"),
    ("fit n_states > frames", lambda: GaussianHMM(50, 2).fit(_x(2, 10)), ShapeError, "50 states"),
    ("fit NaN obs", lambda: _model().fit(torch.full((2, 10, 2), nan)), NonFiniteError, "obs"),
    ("fit n_iter<0", lambda: _model().fit(_x(), n_iter=-1), ParameterError, "n_iter"),
    ("fit n_init=0", lambda: _model().fit(_x(), n_init=0), ParameterError, "n_init"),
    ("fit init", lambda: _model().fit(_x(), init="random"), ParameterError, "init"),
    ("fit tol NaN", lambda: _model().fit(_x(), tol=nan), ParameterError, "tol"),
    ("sample n=0", lambda: _model().sample(0, 5), ParameterError, "n"),
]


@pytest.mark.parametrize("call,error,names", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_gives_a_clear_error(call, error, names):
    with pytest.raises(error) as info:
        call()
    assert isinstance(info.value, TorchmoveError)
    assert names.lower() in str(info.value).lower() or __import__("re").search(names, str(info.value))


def test_enough_distinct_bad_inputs():
    assert len({c[0] for c in CASES}) == len(CASES) >= 25


# ------------------------------------------------------------------------------------------------
# inputs that are accepted with a correct result (documented choices)
# ------------------------------------------------------------------------------------------------

def test_empty_batches_give_empty_results():
    m = _model()
    e = torch.zeros(0, 5, 2, dtype=torch.float64)
    assert m.log_prob(e).shape == (0,)
    with torch.no_grad():
        assert m.log_prob(e).shape == (0,)
    assert m.log_prob(e.reshape(0, 3, 5, 2)[:, :0].reshape(0, 0, 5, 2)).shape == (0, 0)
    assert float(m.score(e).detach()) == 0.0
    assert m.posteriors(e).shape == (0, 5, 3)
    paths, lp = m.viterbi(e)
    assert paths.shape == (0, 5) and lp.shape == (0,)
    eg = e.clone().requires_grad_(True)
    m.log_prob(eg).sum().backward()
    assert eg.grad is not None and eg.grad.shape == e.shape


def test_length_one_batches_and_one_step():
    m = _model()
    x = _x(5, 8)
    full = m.log_prob(x).detach()
    for i in range(5):
        torch.testing.assert_close(m.log_prob(x[i:i + 1]).detach(), full[i:i + 1], rtol=1e-13, atol=0)
        torch.testing.assert_close(m.log_prob(x[i]).detach(), full[i], rtol=1e-13, atol=0)
    one = x[:, :1]
    lp = m.log_prob(one).detach()
    ref = torch.logsumexp(m.log_params()[0].detach()
                          + torch.stack([torch.distributions.MultivariateNormal(
                              m.means_[k], m.covars_[k]).log_prob(one[:, 0]) for k in range(3)], -1), -1)
    torch.testing.assert_close(lp, ref, rtol=1e-12, atol=0)
    assert m.posteriors(one).shape == (5, 1, 3)
    torch.testing.assert_close(m.posteriors(one).sum(-1), torch.ones(5, 1, dtype=torch.float64))


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.int32, torch.int64,
                                   torch.float32])
def test_other_input_dtypes_are_converted_to_the_model_dtype(dtype):
    m = _model()
    x = torch.round(_x() * 4) / 4                 # representable in every tested dtype
    ref = m.log_prob(x).detach()
    if dtype in (torch.int32, torch.int64):
        x = torch.round(x)
        ref = m.log_prob(x).detach()
    got = m.log_prob(x.to(dtype))
    assert got.dtype == torch.float64
    torch.testing.assert_close(got.detach(), ref, rtol=1e-13, atol=0)


def test_non_contiguous_inputs():
    m = _model()
    x = _x(4, 10)
    base = m.log_prob(x).detach()
    nc = x.transpose(1, 2).contiguous().transpose(1, 2)          # same values, other strides
    assert not nc.is_contiguous()
    torch.testing.assert_close(m.log_prob(nc).detach(), base, rtol=1e-13, atol=0)
    with torch.no_grad():
        torch.testing.assert_close(m.log_prob(nc), base, rtol=1e-13, atol=0)
    sliced = torch.stack([x, 0 * x], 1).reshape(8, 10, 2)[::2]           # every other sequence
    assert not sliced.is_contiguous()
    torch.testing.assert_close(m.log_prob(sliced).detach(), base, rtol=1e-13, atol=0)
    torch.testing.assert_close(m.posteriors(nc), m.posteriors(x), rtol=1e-13, atol=0)


def test_renormalised_log_parameters_are_a_documented_correct_result():
    """log_prob renormalises the (masked) log-parameters: a non-normalised log_transmat written into the
    Parameter gives the log-likelihood of the normalised model."""
    m = _model()
    ref = m.log_prob(_x()).detach()
    with torch.no_grad():
        m.log_transmat.add_(3.0)
    torch.testing.assert_close(m.log_prob(_x()).detach(), ref, rtol=1e-13, atol=0)
