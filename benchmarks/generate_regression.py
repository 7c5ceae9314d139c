"""Regression check of torchmove.generate against saved results (refactoring must not change them).

``python benchmarks/generate_regression.py save FILE`` (run in a checkout of the reference commit) saves
the results of ``generate`` on the benchmark requests (benchmarks/generate_bench.py's setup: hand-raising
primitive, humanoid2, elbow <= 2pi/3): 200 requests with the default method, 20 with ``method="adam"``,
a tight-elbow batch (the joint-limit penalty active) for both methods; ``... compare FILE`` recomputes
them here and prints the largest differences (rad for q, nats for the log-likelihood). Runs with
``strict_box=True`` where generate has it (the behaviour before box widening).
"""
from __future__ import annotations

import math
import sys

import torch


def _setup():
    import torchmove as tm
    demos = tm.data.synthetic("hand_raise", M=100)
    prim = tm.MovementPrimitive.learn(demos, tm.robots.load("human_arm"), n_states=5, n_components=4, M=100)
    robot = tm.robots.load("humanoid2")
    lim = robot.joint_limits.clone()
    lim[3, 1] = 2 * math.pi / 3
    return prim, robot, lim, demos.to_tensor()


def _requests(q, lim, B, seed, noise=0.03):
    g = torch.Generator().manual_seed(seed)
    n = torch.randint(0, q.shape[0], (B,), generator=g)
    qs = q[n, 0] + noise * torch.randn(B, q.shape[-1], generator=g, dtype=q.dtype)
    qg = q[n, -1] + noise * torch.randn(B, q.shape[-1], generator=g, dtype=q.dtype)
    qs = torch.minimum(torch.maximum(qs, lim[:, 0]), lim[:, 1])
    qg = torch.minimum(torch.maximum(qg, lim[:, 0]), lim[:, 1])
    return qs, qg


def run():
    import inspect
    from torchmove.generation import generate
    # today's behaviour (no box widening) where the option exists
    kw = {"strict_box": True} if "strict_box" in inspect.signature(generate).parameters else {}
    torch.manual_seed(0)
    prim, robot, lim, q = _setup()
    out = {}
    cases = {"qn200": (200, 1000, None, lim), "adam20": (20, 7, "adam", lim)}
    qs, qg = _requests(q, lim, 12, 3)
    tight = lim.clone()
    tight[3, 1] = float(torch.maximum(qs[:, 3], qg[:, 3]).max()) + 0.35
    cases["qn_tight"] = (12, 3, None, tight)
    cases["adam_tight"] = (12, 3, "adam", tight)
    for name, (B, seed, method, lm) in cases.items():
        qs, qg = _requests(q, lm, B, seed)
        r = generate(prim, robot, qs, qg, joint_limits=lm, method=method, **kw)
        out[name] = dict(q=r.q, weights=r.weights, ll=r.log_likelihood, feasible=r.feasible,
                         steps=r.request_steps)
        print(name, "feasible", float(r.feasible.double().mean()), "mean steps",
              float(r.request_steps.double().mean()), flush=True)
    return out


if __name__ == "__main__":
    mode, path = sys.argv[1], sys.argv[2]
    torch.set_num_threads(1)
    res = run()
    if mode == "save":
        torch.save(res, path)
    else:
        ref = torch.load(path)
        worst = 0.0
        for name, d in res.items():
            e = ref[name]
            dq = float((d["q"] - e["q"]).abs().max())
            dll = float((d["ll"] - e["ll"]).abs().max())
            same_steps = bool(torch.equal(d["steps"], e["steps"]))
            same_feas = bool(torch.equal(d["feasible"], e["feasible"]))
            worst = max(worst, dq)
            print(f"{name}: max |dq| {dq:.3g} rad, max |dLL| {dll:.3g}, same steps {same_steps}, "
                  f"same feasible {same_feas}")
        print("OK" if worst <= 1e-10 else "DIFFERENT", f"(worst {worst:.3g} rad)")
