"""Generation inside ``torch.no_grad()`` / ``torch.inference_mode()`` (an evaluation loop, Lightning's predict):
every optimiser path gives the movements it gives with autograd on, from inputs made inside the block."""
from __future__ import annotations

import pytest
import torch

import torchmove as tm
from torchmove import baselines
from torchmove.occupancy import generate_with_occupancy


@pytest.fixture(scope="module")
def setup():
    robot = tm.robots.load("human_arm")
    prim = tm.MovementPrimitive.learn(tm.data.synthetic("hand_raise", n=12, seed=3), robot, n_states=4)
    return prim, robot


PATHS = {
    "fused quasi-Newton": lambda p, r, qs, qg: tm.generate(p, r, qs, qg),
    "autograd quasi-Newton": lambda p, r, qs, qg: tm.generate(p, r, qs, qg, fused=False),
    "adam": lambda p, r, qs, qg: tm.generate(p, r, qs, qg, method="adam", steps=40),
    "weight prior": lambda p, r, qs, qg: tm.generate(p, r, qs, qg, prior=p.weight_prior()),
    "MV baseline": lambda p, r, qs, qg: baselines.CRITERIA["MV"](p, r, qs, qg),
    "occupancy, paced": lambda p, r, qs, qg: generate_with_occupancy(p, r, qs, qg, strength=1.0),
    "SLSQP baseline": lambda p, r, qs, qg: baselines.slsqp(p, r, qs[:1], qg[:1], maxiter=30),
}


@pytest.mark.parametrize("mode", ["no_grad", "inference_mode"])
@pytest.mark.parametrize("path", list(PATHS))
def test_generation_runs_the_same_without_grad_mode(setup, path, mode):
    prim, robot = setup
    q = prim.demonstrations
    fn = PATHS[path]
    ref = fn(prim, robot, q[:2, 0], q[:2, -1])
    with getattr(torch, mode)():
        qs, qg = q[:2, 0] + 0.0, q[:2, -1] + 0.0          # made inside the block (inference tensors there)
        res = fn(prim, robot, qs, qg)
    assert not res.q.requires_grad and not res.q.is_inference()
    assert bool(res.feasible.all()) and bool(ref.feasible.all())
    torch.testing.assert_close(res.q, ref.q, rtol=0, atol=1e-12)
    torch.testing.assert_close(res.log_likelihood, ref.log_likelihood, rtol=0, atol=1e-9)


@pytest.mark.parametrize("mode", ["enable_grad", "no_grad", "inference_mode"])
def test_inference_tensors_made_earlier_are_accepted(setup, mode):
    """A prior and requests made under inference_mode (then used in any mode), a primitive learned under it,
    and via-points as named tuples: the autograd paths take them all."""
    from collections import namedtuple

    prim, robot = setup
    q = prim.demonstrations
    with torch.inference_mode():
        prior = prim.weight_prior()
        qs, qg = q[:2, 0] + 0.0, q[:2, -1] + 0.0
        learned = tm.MovementPrimitive.learn(tm.data.synthetic("hand_raise", n=8, seed=4), robot, n_states=3)
    assert prior.mean.is_inference() and qs.is_inference()
    Via = namedtuple("Via", "t q")
    via = [Via(0.5, q[0, 50])]
    ref = {"prior": tm.generate(prim, robot, q[:2, 0], q[:2, -1], prior=prim.weight_prior(), fused=False),
           "occupancy": generate_with_occupancy(prim, robot, q[:2, 0], q[:2, -1], strength=1.0,
                                                prior=prim.weight_prior()),
           "via": tm.generate(prim, robot, q[:2, 0], q[:2, -1], via=[(0.5, q[0, 50])], fused=False)}
    with getattr(torch, mode)():
        got = {"prior": tm.generate(prim, robot, qs, qg, prior=prior, fused=False),
               "occupancy": generate_with_occupancy(prim, robot, qs, qg, strength=1.0, prior=prior),
               "via": tm.generate(prim, robot, qs, qg, via=via, fused=False)}
        sl = baselines.slsqp(learned, robot, q[:1, 0], q[:1, -1], maxiter=20)
    for k in ref:
        torch.testing.assert_close(got[k].q, ref[k].q, rtol=0, atol=1e-12)
    assert torch.isfinite(sl.q).all() and bool(sl.feasible.all())
