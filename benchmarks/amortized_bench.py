"""The amortized generator on held-out requests: quality, speed, and as a warm start for generate.

    OMP_NUM_THREADS=1 python benchmarks/amortized_bench.py --checkpoint runs/amortized_hand_raise/.../best.ckpt

Requests: ``--n`` (1,000) sampled by torchmove.lightning.sample_requests with ``--seed`` (default 10,000:
no training or validation seed), clamped to the robot's limits. Reports, for the same requests:
torchmove.generate (cold: its default init), the amortized network alone (median log-likelihood, paired
gap, boundary error, weight box, limit violations, time for the batch at 1 thread, best of ``--repeat``),
and generate warm-started from the network's weights, with its default steps and capped at half of the
cold mean evaluations per request. Prints a JSON object (and --json PATH writes it).
"""
from __future__ import annotations

import argparse
import json
import time

import torch

import torchmove as tm
from torchmove.lightning import AmortizedGenerator, sample_requests
from torchmove.lightning._specs import load_robot


def _timed(fn):
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--robot", default=None, help="bundled robot (default: the network's)")
    p.add_argument("--n", type=int, default=1000)
    p.add_argument("--seed", type=int, default=10_000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeat", type=int, default=20)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    model = AmortizedGenerator.load_from_checkpoint(args.checkpoint, map_location="cpu").eval()
    prim = model.primitive
    robot = model.robot if args.robot is None else load_robot(args.robot)
    qs, qg = sample_requests(prim, args.n, seed=args.seed, joint_limits=robot.joint_limits)

    cold, t_cold = _timed(lambda: tm.generate(prim, robot, qs, qg, delta=model.delta))
    times = []
    for _ in range(args.repeat):
        w, dt = _timed(lambda: model.initial_weights(qs, qg, robot))
        times.append(dt)
    ev = model.evaluate(qs, qg, robot)
    low, high = prim.basis.bounds(model.delta)
    box_excess = torch.maximum((ev["weights"] - high).clamp(min=0), (low - ev["weights"]).clamp(min=0)).amax()
    gap = cold.log_likelihood - ev["log_likelihood"]
    cold_steps = float(cold.request_steps.float().mean())
    warm, t_warm = _timed(lambda: tm.generate(prim, robot, qs, qg, delta=model.delta, init=w))
    cap = max(1, int(cold_steps // 2))
    warm_cap, t_warm_cap = _timed(lambda: tm.generate(prim, robot, qs, qg, delta=model.delta, init=w, steps=cap))
    out = {
        "n": args.n, "threads": args.threads, "robot": robot.name,
        "generate": {"median_ll": float(cold.log_likelihood.median()), "mean_evaluations": cold_steps,
                     "seconds": t_cold, "feasible": float(cold.feasible.float().mean())},
        "amortized": {"median_ll": float(ev["log_likelihood"].median()), "median_paired_gap": float(gap.median()),
                      "p90_paired_gap": float(gap.quantile(0.9)), "ms_per_batch_best": 1e3 * min(times),
                      "ms_per_batch_median": 1e3 * sorted(times)[len(times) // 2],
                      "max_boundary_error": float(ev["boundary_error"].max()), "max_box_excess": float(box_excess),
                      "feasible": float(ev["feasible"].float().mean()),
                      "max_limit_violation": float(ev["limit_violation"].max())},
        "warm": {"median_ll": float(warm.log_likelihood.median()),
                 "mean_evaluations": float(warm.request_steps.float().mean()), "seconds": t_warm,
                 "median_paired_diff_to_cold": float((warm.log_likelihood - cold.log_likelihood).median()),
                 "min_paired_diff_to_cold": float((warm.log_likelihood - cold.log_likelihood).min()),
                 "feasible": float(warm.feasible.float().mean())},
        "warm_capped": {"steps": cap, "median_ll": float(warm_cap.log_likelihood.median()),
                        "mean_evaluations": float(warm_cap.request_steps.float().mean()), "seconds": t_warm_cap,
                        "median_paired_diff_to_cold": float((warm_cap.log_likelihood - cold.log_likelihood).median()),
                        "p10_paired_diff_to_cold": float((warm_cap.log_likelihood - cold.log_likelihood).quantile(0.1)),
                        "feasible": float(warm_cap.feasible.float().mean())},
    }
    print(json.dumps(out, indent=1))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return out


if __name__ == "__main__":
    main()
