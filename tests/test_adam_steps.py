"""Adam's step budget at the quasi-Newton method's quality (issue 16 item 3), on a small standard batch
of the hand-raising requests, and the invariants of its per-request step control."""
from __future__ import annotations

import math
import pathlib
import sys
import warnings

import pytest
import torch

from torchmove.generation import generate
from torchmove.generation.optim import adam

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from test_generation import FakePrimitive, FakeRobot, _fake_requests, hand_raise  # noqa: E402,F401


def _bench_requests(q, lim, B, seed, noise=0.03):
    """benchmarks/generate_bench.py's requests: start and goal near a random demonstration's (every joint
    free at the goal), clipped into the limits."""
    g = torch.Generator().manual_seed(seed)
    n = torch.randint(0, q.shape[0], (B,), generator=g)
    qs = q[n, 0] + noise * torch.randn(B, q.shape[-1], generator=g, dtype=q.dtype)
    qg = q[n, -1] + noise * torch.randn(B, q.shape[-1], generator=g, dtype=q.dtype)
    return (torch.minimum(torch.maximum(v, lim[:, 0]), lim[:, 1]) for v in (qs, qg))


@pytest.mark.slow
def test_adam_step_budget_at_quasi_newton_quality(hand_raise):
    prim, robot, lim, q = hand_raise
    qs, qg = _bench_requests(q, lim, 40, seed=11)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        qn = generate(prim, robot, qs, qg, joint_limits=lim)
        ad = generate(prim, robot, qs, qg, joint_limits=lim, method="adam")
    steps = ad.request_steps.double()
    # issue 16's goal is <= 150; with the Gauss-Newton eigenbasis first phase the benchmark's request sets
    # measure 104-112 (orthonormal coordinates throughout: 155-165)
    assert float(steps.mean()) <= 150, f"Adam took {float(steps.mean()):.1f} steps per request"
    assert int(ad.feasible.sum()) >= int(qn.feasible.sum())
    assert float(ad.boundary_error[ad.feasible].max()) <= 1e-9
    d = torch.where(ad.feasible, ad.log_likelihood - qn.log_likelihood,
                    torch.full_like(qn.log_likelihood, -math.inf))[qn.feasible]
    assert float((d >= -0.5).double().mean()) >= 0.95, d
    assert float(d.median()) >= -0.1          # the typical request converges, not just lands in the basin


def test_step_control_accepts_rejects_and_stops(monkeypatch):
    """Every evaluation is a trial point, accepted only where it does not increase the penalised objective
    (wide limits: no penalty updates): some trials are rejected, some accepted, the accepted value ends
    below the first, and every request stops by its own criterion long before the step cap."""
    prim, robot = FakePrimitive(), FakeRobot()
    qs, qg = _fake_requests(5, seed=3)
    seen = []
    real = adam._evaluate

    def spy(*args):
        out = real(*args)
        seen.append((args[6].clone(), out[1].clone()))       # (idx, penalised objective)
        return out

    monkeypatch.setattr(adam, "_evaluate", spy)
    res = generate(prim, robot, qs, qg, method="adam", steps=1500)
    assert res.converged.all()
    assert int(res.request_steps.max()) < 1500
    for b in range(5):
        vals = torch.stack([f[(i == b).nonzero().flatten()[0]] for i, f in seen if bool((i == b).any())])
        assert vals.numel() == int(res.request_steps[b])
        acc = torch.cummin(vals, 0).values               # the accepted value after each evaluation
        rejected = vals > acc
        assert bool(rejected.any()) and not bool(rejected.all())   # both branches of the control ran
        assert float(acc[-1]) <= float(vals[0])
