"""``torchmove.prior.select_hmm_min_covar``: the HMM covariance floor chosen by the cross-validated
log-likelihood of the training demonstrations (issue 13 item 4, the HMM's own hyperparameters)."""
from __future__ import annotations

import pytest
import torch

import torchmove as tm
from torchmove.errors import ParameterError
from torchmove.hmm import GaussianHMM
from torchmove.prior import select_hmm_min_covar

F64 = torch.float64


@pytest.fixture(scope="module")
def setup():
    demos = tm.data.synthetic("hand_raise", n=6, seed=4, M=40)
    robot = tm.robots.load("human_arm")
    prim = tm.MovementPrimitive.learn(demos, robot, n_states=3, n_components=3, M=40, hmm_kwargs={"min_covar": 0.05})
    return demos, robot, prim


def test_scores_are_the_leave_one_out_log_likelihoods(setup):
    demos, robot, prim = setup
    best, scores, hmms = select_hmm_min_covar(prim, robot, candidates=(0.01, 0.05))
    assert set(scores) == {0.01, 0.05}
    q = prim.demonstrations
    feats = robot.task_features(q, float(prim.duration)).to(F64)
    N = q.shape[0]
    for c, s in scores.items():   # independent reference: one GaussianHMM per left-out demonstration
        ref = []
        for n in range(N):
            keep = [k for k in range(N) if k != n]
            h = GaussianHMM(3, feats.shape[-1], topology="left-right", min_covar=c, dtype=F64).fit(feats[keep])
            with torch.no_grad():
                ref.append(float(h.log_prob(feats[n])))
        assert abs(s - sum(ref) / N) < 1e-6 * max(1.0, abs(s))
    want = max(scores, key=lambda c: scores[c])
    assert best.hmm.min_covar == want
    assert len(hmms) == N
    # the basis does not depend on the floor; the returned primitive keeps the other settings
    assert torch.allclose(best.basis.evaluate(None)[1], prim.basis.evaluate(None)[1])
    assert best.hmm.n_states == prim.hmm.n_states
    assert best.info["hmm_kwargs"]["min_covar"] == want
    # the leave-one-out HMMs returned are the chosen floor's: they give the chosen score
    with torch.no_grad():
        mine = torch.stack([h.log_prob(feats[n]) for n, h in enumerate(hmms)]).mean()
    assert abs(float(mine) - scores[want]) < 1e-9 * max(1.0, abs(scores[want]))


def test_a_single_candidate_is_returned(setup):
    _, robot, prim = setup
    best, scores, _ = select_hmm_min_covar(prim, robot, candidates=[0.05])
    assert list(scores) == [0.05] and best.hmm.min_covar == 0.05


@pytest.mark.parametrize("bad", [(), (0.0,), (-0.1, 0.05), (float("nan"),), (float("inf"),), "abc", None])
def test_bad_candidates_are_refused(setup, bad):
    _, robot, prim = setup
    with pytest.raises(ParameterError, match="candidates"):
        select_hmm_min_covar(prim, robot, candidates=bad)


def test_needs_three_demonstrations(setup):
    demos, robot, _ = setup
    few = tm.MovementPrimitive.learn(demos[:2], robot, n_states=2, n_components=1, M=40)
    with pytest.raises(ParameterError, match=">= 3 training demonstrations"):
        select_hmm_min_covar(few, robot, candidates=(0.05,))
