"""``torchmove.prior.select_hmm_min_covar`` with relative floors (``min_covar_scale``) among its candidates."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import torchmove as tm
from torchmove.errors import ParameterError
from torchmove.hmm import GaussianHMM
from torchmove.prior import select_hmm_min_covar

F64 = torch.float64


@pytest.fixture(scope="module")
def setup():
    demos = tm.data.synthetic("hand_raise", n=5, seed=4, M=40)
    robot = tm.robots.load("human_arm")
    prim = tm.MovementPrimitive.learn(demos, robot, n_states=3, n_components=3, M=40, hmm_kwargs={"min_covar": 0.05})
    return demos, robot, prim


def test_relative_candidates_are_scored_by_leave_one_out(setup):
    demos, robot, prim = setup
    cands = [0.05, {"min_covar": 1e-4, "min_covar_scale": 0.05}, {"min_covar_scale": 0.2}]
    best, scores, hmms = select_hmm_min_covar(prim, robot, candidates=cands)
    assert set(scores) == {0.05, (1e-4, 0.05), (None, 0.2)}
    # the scores are the mean log-likelihood of each take under an HMM fitted on the others with that floor
    feats = robot.task_features(prim.demonstrations.to(F64), prim.duration).to(F64)
    N = feats.shape[0]
    for key, kw in (((1e-4, 0.05), {"min_covar": 1e-4, "min_covar_scale": 0.05}),
                    ((None, 0.2), {"min_covar": 0.05, "min_covar_scale": 0.2})):
        ll = []
        for n in range(N):
            keep = [k for k in range(N) if k != n]
            h = GaussianHMM(3, feats.shape[-1], topology="left-right", dtype=F64, **kw).fit(feats[keep])
            ll.append(float(h.log_prob(feats[n])))
        assert abs(sum(ll) / N - scores[key]) < 1e-8 * max(1.0, abs(scores[key]))
    want = max(scores, key=scores.get)
    if isinstance(want, tuple):
        assert best.hmm.min_covar_scale == want[1] and best.info["hmm_kwargs"]["min_covar_scale"] == want[1]
        assert best.hmm.min_covar == (want[0] if want[0] is not None else 0.05)
    else:
        assert best.hmm.min_covar == want and best.hmm.min_covar_scale is None
    with torch.no_grad():
        mine = torch.stack([h.log_prob(feats[n]) for n, h in enumerate(hmms)]).mean()
    assert abs(float(mine) - scores[want]) < 1e-9 * max(1.0, abs(scores[want]))


def test_a_number_candidate_switches_a_relative_floor_off(setup):
    demos, robot, _ = setup
    rel = tm.MovementPrimitive.learn(demos, robot, n_states=3, n_components=3, M=40,
                                     hmm_kwargs={"min_covar": 1e-4, "min_covar_scale": 0.05})
    best, scores, _ = select_hmm_min_covar(rel, robot, candidates=[0.05])
    assert list(scores) == [0.05] and best.hmm.min_covar == 0.05 and best.hmm.min_covar_scale is None


@pytest.mark.parametrize("bad", [[{}], [{"min_covar_scale": 0.0}], [{"min_covar_scale": -1}], [{"scale": 0.1}],
                                 [{"min_covar_scale": float("nan")}], [{"min_covar": "a"}], [{"min_covar_scale": True}],
                                 {"min_covar_scale": 0.1}, [[0.1]]])
def test_bad_relative_candidates_are_refused(setup, bad):
    _, robot, prim = setup
    with pytest.raises(ParameterError, match="candidates"):
        select_hmm_min_covar(prim, robot, candidates=bad)


def test_per_feature_floor_survives_save_load_and_relearn(setup, tmp_path):
    from torchmove.prior import _learn_settings
    demos, robot, _ = setup
    fl = [1e-3, 2e-3, 3e-3, 0.05, 0.06, 0.07]
    prim = tm.MovementPrimitive.learn(demos, robot, n_states=3, n_components=3, M=40, hmm_kwargs={"min_covar": fl})
    assert prim.hmm.min_covar == tuple(fl) and torch.equal(prim.hmm.covar_floor_, torch.tensor(fl, dtype=F64))
    back = tm.MovementPrimitive.load(prim.save(tmp_path / "p"))
    assert back.hmm.min_covar == tuple(fl)
    # an array works as well as a list (the saved metadata holds it as a list)
    arr = tm.MovementPrimitive.learn(demos, robot, n_states=3, n_components=3, M=40, hmm_kwargs={"min_covar": np.array(fl)})
    assert tm.MovementPrimitive.load(arr.save(tmp_path / "a")).hmm.min_covar == tuple(fl)
    assert _learn_settings(back)["hmm_kwargs"]["min_covar"] == fl
    best, scores, _ = select_hmm_min_covar(back, robot, candidates=[{"min_covar_scale": 0.1}])
    assert best.hmm.min_covar == tuple(fl) and best.hmm.min_covar_scale == 0.1
    feats = robot.task_features(best.demonstrations.to(F64), best.duration).to(F64)
    assert torch.allclose(best.hmm.covar_floor_, torch.maximum(0.1 * feats.reshape(-1, 6).var(0),
                                                               torch.tensor(fl, dtype=F64)), rtol=1e-10)
