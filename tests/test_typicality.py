"""Conformal typicality: p-values and thresholds against reference scores, and MovementPrimitive.typicality."""
import math
import warnings

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import torchmove as tm
from torchmove.errors import NonFiniteError, ParameterError, ShapeError, TorchmoveWarning
from torchmove.typicality import conformal_p_value, typical_threshold


def test_p_values_by_hand():
    ref = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    p = conformal_p_value(torch.tensor([0.0, 1.0, 2.5, 3.0, 9.0, -math.inf], dtype=torch.float64), ref)
    torch.testing.assert_close(p, torch.tensor([0.25, 0.5, 0.75, 1.0, 1.0, 0.25], dtype=torch.float64))
    assert conformal_p_value(torch.zeros(2, 3), ref).shape == (2, 3)
    assert conformal_p_value(torch.zeros(2, dtype=torch.float32), ref).dtype == torch.float32


def test_threshold_by_hand():
    ref = torch.arange(9, dtype=torch.float64)        # N = 9: alpha 0.1 -> the smallest score
    assert typical_threshold(ref, 0.1) == 0.0
    assert typical_threshold(ref, 0.2) == 1.0
    with pytest.warns(TorchmoveWarning, match="no finite threshold .* 0.05.*>= 19 reference takes"):
        assert typical_threshold(ref, 0.05) == -math.inf   # 1 / (N + 1) = 0.1 > 0.05: nothing can be rejected


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1e3, 1e3), min_size=1, max_size=30), st.floats(-1.1e3, 1.1e3),
       st.floats(0.001, 0.999))
def test_threshold_is_the_p_value_decision(ref, score, alpha):
    ref = torch.tensor(ref, dtype=torch.float64)
    p = float(conformal_p_value(torch.tensor(score, dtype=torch.float64), ref))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TorchmoveWarning)    # alpha below 1 / (N + 1): -inf, said by a warning
        thr = typical_threshold(ref, alpha)
    assert (score < thr) == (p <= alpha)
    assert 1.0 / (len(ref) + 1) - 1e-15 <= p <= 1.0


@pytest.mark.parametrize("n", [9, 20])
def test_calibrated_for_exchangeable_scores(n):
    """A take drawn like the reference gets p <= alpha with probability <= alpha (here = alpha exactly
    at alpha = k / (n + 1)); the empirical 5 % quantile of the reference is not calibrated: a take drawn
    like it lies below it more than 10 % of the time for n = 9 (the docstring's point)."""
    g = torch.Generator().manual_seed(1)
    draws = 40000
    x = -torch.empty(draws, n + 1, dtype=torch.float64).exponential_(generator=g).log()   # skewed scores
    ref, new = x[:, :n], x[:, n]
    p = ((ref <= new[:, None]).sum(-1).double() + 1.0) / (n + 1)
    for k in (1, 2):
        alpha = k / (n + 1)
        rate = float((p <= alpha + 1e-12).double().mean())
        assert abs(rate - alpha) < 4 * math.sqrt(alpha * (1 - alpha) / draws) + 1e-3
    # the same decision through the public function on a few rows
    for i in range(5):
        assert float(conformal_p_value(new[i], ref[i])) == float(p[i])
    q05 = torch.tensor(np.quantile(ref.numpy(), 0.05, axis=1))
    below = float((new < q05).double().mean())
    if n == 9:
        assert below > 0.11      # ~0.13: a 90 % goal on this measure is above what a perfect model reaches


def test_bad_inputs():
    with pytest.raises(ShapeError, match="expected \\(N,\\)"):
        conformal_p_value(0.0, torch.zeros(2, 2))
    with pytest.raises(ShapeError):
        conformal_p_value(0.0, torch.zeros(0))
    with pytest.raises(NonFiniteError):
        conformal_p_value(0.0, torch.tensor([1.0, float("nan")]))
    with pytest.raises(ParameterError, match="NaN"):
        conformal_p_value(torch.tensor([0.0, float("nan")]), torch.tensor([1.0, 2.0]))
    for bad in (0.0, 1.0, -0.5, True, "0.1", float("nan")):
        with pytest.raises(ParameterError, match="alpha"):
            typical_threshold(torch.tensor([1.0, 2.0]), bad)


@pytest.fixture(scope="module")
def hand_raise():
    demos = tm.data.synthetic("hand_raise", n=10, seed=0)
    robot = tm.robots.load("human_arm")
    return demos, robot


def test_primitive_typicality(hand_raise):
    demos, robot = hand_raise
    prim = tm.MovementPrimitive.learn(demos[:7], robot, n_states=3, n_components=3,
                                      hmm_kwargs={"min_covar": 0.05})
    cv = prim.cross_validated_log_likelihood()
    assert cv.shape == (7,) and bool(torch.isfinite(cv).all())
    assert prim.cross_validated_log_likelihood() is cv                       # computed once
    # the in-sample scores are optimistic: on average the takes score better in-sample than held out
    assert float(prim.training_log_likelihood.mean()) > float(cv.mean())
    q = demos.to_tensor()
    p = prim.typicality(q)
    assert p.shape == (10,) and bool(((p >= 0.125 - 1e-12) & (p <= 1.0)).all())
    # the movement played backwards (hand lowering) is far from every demonstration: below every reference
    back = q[8:].flip(1)
    torch.testing.assert_close(prim.typicality(back), torch.full((2,), 0.125, dtype=p.dtype))
    # a training take's own in-sample score is at least its cross-validated one: p of take 0 >= rank-based p
    assert float(p[0]) >= float(conformal_p_value(cv[0], cv))
    with pytest.raises(ShapeError):
        prim.typicality(q[:, :5])


def test_typicality_needs_demonstrations(hand_raise):
    demos, robot = hand_raise
    prim = tm.MovementPrimitive.learn(demos[:5], robot, n_states=3, n_components=2)
    prim.demonstrations = None
    with pytest.raises(ParameterError, match="stores no training demonstrations"):
        prim.typicality(demos.to_tensor()[:1])


@pytest.mark.slow
def test_held_out_takes_typical_at_the_calibrated_rate(hand_raise):
    """Leave one out on 10 synthetic raises: the held-out take's p-value against the cross-validated
    scores of the other nine; under exchangeability at most ~1 of 10 gets p <= 0.1 (only the least
    likely take can be below all nine)."""
    demos, robot = hand_raise
    ps = []
    for i in range(10):
        keep = [k for k in range(10) if k != i]
        prim = tm.MovementPrimitive.learn(demos[keep], robot, n_states=5, n_components=4,
                                          hmm_kwargs={"min_covar": 0.05})
        ps.append(float(prim.typicality(demos.to_tensor()[i][None])[0]))
    assert sum(p <= 0.1 + 1e-12 for p in ps) <= 2
