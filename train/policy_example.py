"""NaturalnessLoss in someone else's model: a reaching policy trained with and without it.

    OMP_NUM_THREADS=1 python train/policy_example.py [--steps 400] [--weight 1.0] [--primitive PATH]

The policy is not torchmove's generator: a small MLP maps (start joints, hand target in the shoulder frame)
to a joint trajectory of its own parameterisation — a straight joint-space line from the start to a
predicted end posture plus K sine modes per joint, q(t) = q0 + t (q1 - q0) + sum_k a_k sin(k pi t).
Task loss: the squared hand-position error at the end (normalised by the arm's reach), a small effort
term (mean squared joint velocity) and a joint-limit penalty. The same network, seed and steps are trained twice: task loss alone,
and task loss + weight * NaturalnessLoss (the hand-raising primitive's -log P / M). Reported on 500 held-out
requests (sampled around the demonstrations, another seed): median HMM log-likelihood (humanlike-ness),
median final hand error (mm), and the median log-likelihood of torchmove.generate for the same start/goal
postures as a reference.
"""
from __future__ import annotations

import argparse
import json
import math
import time

import torch
from torch import nn

import torchmove as tm
from torchmove.lightning import NaturalnessLoss, sample_requests


class ReachingPolicy(nn.Module):
    """(q_start (B, J), hand target (B, 3)) -> trajectory (B, M, J)."""

    def __init__(self, J: int, M: int, modes: int = 4, hidden: int = 64):
        super().__init__()
        self.J, self.M, self.K = J, M, modes
        self.net = nn.Sequential(nn.Linear(J + 3, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                                 nn.Linear(hidden, J * (modes + 1)))
        t = torch.linspace(0, 1, M)
        self.register_buffer("t", t)
        self.register_buffer("modes", torch.sin(math.pi * torch.arange(1, modes + 1)[:, None] * t[None]))  # (K, M)

    def forward(self, q_start, target):
        out = self.net(torch.cat([q_start, target], -1)).view(-1, self.J, self.K + 1)
        q_end = q_start + out[..., 0]
        lin = q_start[:, None] + self.t[None, :, None] * (q_end - q_start)[:, None]
        return lin + torch.einsum("bjk,km->bmj", out[..., 1:], self.modes)


def train(prim, robot, qs, target, weight, steps, seed, batch=64, lr=3e-3):
    torch.manual_seed(seed)
    policy = ReachingPolicy(len(prim.joint_names), prim.M).to(qs.dtype)
    natural = NaturalnessLoss(prim, robot)
    lim = robot.joint_limits.to(qs)
    opt = torch.optim.Adam(policy.parameters(), lr=lr)
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        b = torch.randint(0, qs.shape[0], (batch,), generator=g)
        q = policy(qs[b], target[b])
        task = ((robot.fk(q[:, -1]) - target[b]) ** 2).sum(-1).mean() / robot.reach ** 2
        effort = ((q[:, 1:] - q[:, :-1]) * (q.shape[1] - 1)).pow(2).mean()
        limits = (torch.relu(q - lim[:, 1]) ** 2 + torch.relu(lim[:, 0] - q) ** 2).sum(-1).mean()
        loss = task + 1e-3 * effort + 10.0 * limits + (weight * natural(q) if weight > 0 else 0.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return policy


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--primitive", default=None, help="saved primitive (default: learned from 200 synthetic raises)")
    p.add_argument("--robot", default="humanoid2")
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--weight", type=float, default=0.02, help="weight of NaturalnessLoss")
    p.add_argument("--n-train", type=int, default=2000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.primitive:
        prim = tm.MovementPrimitive.load(args.primitive)
    else:
        prim = tm.MovementPrimitive.learn(tm.data.synthetic("hand_raise", n=200, seed=0), tm.robots.load("human_arm"),
                                          n_states=5, n_components=4)
    robot = tm.robots.load(args.robot)
    lim = robot.joint_limits
    qs, qg = sample_requests(prim, args.n_train, seed=0, joint_limits=lim)
    target = robot.fk(qg)
    qs_te, qg_te = sample_requests(prim, 500, seed=1, joint_limits=lim)
    target_te = robot.fk(qg_te)
    out = {"steps": args.steps, "weight": args.weight, "threads": args.threads, "robot": robot.name}
    for name, w in (("task_only", 0.0), ("task_plus_naturalness", args.weight)):
        t0 = time.perf_counter()
        policy = train(prim, robot, qs, target, w, args.steps, seed=0)
        with torch.no_grad():
            q = policy(qs_te, target_te)
            ll = prim.log_likelihood(q, robot)
            err = (robot.fk(q[:, -1]) - target_te).norm(dim=-1) * 1e3
            viol = torch.maximum((q - lim[:, 1]).clamp(min=0), (lim[:, 0] - q).clamp(min=0)).amax((-2, -1))
        out[name] = {"median_log_likelihood": float(ll.median()), "median_hand_error_mm": float(err.median()),
                     "p90_hand_error_mm": float(err.quantile(0.9)), "max_limit_violation": float(viol.max()),
                     "train_seconds": time.perf_counter() - t0}
    ref = tm.generate(prim, robot, qs_te, qg_te)
    out["generate_reference_median_log_likelihood"] = float(ref.log_likelihood.median())
    print(json.dumps(out, indent=1))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return out


if __name__ == "__main__":
    main()
