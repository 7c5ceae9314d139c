"""Adam vs the quasi-Newton method, side by side on the same requests (issue 16 item 3).

generate_bench.py's setup: hand-raising primitive (synthetic demonstrations, 5 states, 4 components)
learned on ``human_arm``, requests on ``humanoid2`` with the elbow limit 2pi/3, starts/goals near random
demonstrations' with 0.03 rad noise; ``--tight`` also runs a batch whose elbow limit cuts the movements
(the joint-limit penalty active). Both methods with their defaults, one after the other in one process,
1 thread. Reports per method: wall time, objective evaluations (= steps) per request (mean, median,
95 %, max), feasible fraction; and Adam's quality against the quasi-Newton result: the fraction of the
requests the quasi-Newton method solves feasibly where Adam is feasible with LL >= LL_qn - 0.5 (bar:
95 %), the paired differences' quantiles.

Usage: ``OMP_NUM_THREADS=1 python benchmarks/adam_bench.py [--B 1000] [--dtype float64] [--tight]``
(``--B 1000 --tight``: about 2-3 min on a quiet machine; ``--B 200 --tight`` about 1 min).
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
import warnings

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

from generate_bench import requests, setup  # noqa: E402


def run(prim, robot, qs, qg, lim, method):
    from torchmove.generation import generate
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        r = generate(prim, robot, qs, qg, joint_limits=lim, method=method)
        return r, time.perf_counter() - t0


def compare(label, prim, robot, qs, qg, lim):
    res = {}
    print(f"\n## {label}: B = {qs.shape[0]}, {str(qs.dtype)[6:]}")
    print("| method | s | ms / request | steps / request: mean | median | 95 % | max | feasible |")
    print("|---|---|---|---|---|---|---|---|")
    for method in ("quasi-newton", "adam"):   # warm-up (lazy extension loads, first-call costs) off the clock
        run(prim, robot, qs[:20], qg[:20], lim if lim is None or lim.dim() < 3 else lim[:20], method)
    for method in ("quasi-newton", "adam"):
        r, dt = run(prim, robot, qs, qg, lim, method)
        res[method] = (r, dt)
        s = r.request_steps.double()
        qv = s.quantile(torch.tensor([0.5, 0.95], dtype=s.dtype)).tolist()
        print(f"| {method} | {dt:.2f} | {1e3 * dt / qs.shape[0]:.2f} | {s.mean():.1f} | {qv[0]:.0f} | {qv[1]:.0f} | "
              f"{int(s.max())} | {r.feasible.double().mean():.3f} |", flush=True)
    (rq, tq), (ra, ta) = res["quasi-newton"], res["adam"]
    keep = rq.feasible
    d = torch.where(ra.feasible, ra.log_likelihood - rq.log_likelihood,
                    torch.full_like(rq.log_likelihood, -math.inf))[keep].double()
    frac = float((d >= -0.5).double().mean())
    fin = d[torch.isfinite(d)]
    qd = fin.quantile(torch.tensor([0.0, 0.05, 0.5, 0.95, 1.0], dtype=fin.dtype)).tolist() if fin.numel() else []
    print(f"Adam vs quasi-Newton on the {int(keep.sum())} requests it solves feasibly: LL >= LL_qn - 0.5 on "
          f"{100 * frac:.1f} % (bar 95 %); worse by > 0.5 on {int((d < -0.5).sum())}, better by > 0.5 on "
          f"{int((d > 0.5).sum())}; difference quantiles (0, 5, 50, 95, 100 %): "
          + " ".join(f"{x:.3g}" for x in qd), flush=True)
    print(f"time ratio adam / quasi-newton {ta / tq:.2f}; mean steps ratio "
          f"{ra.request_steps.double().mean() / rq.request_steps.double().mean():.2f}", flush=True)
    return frac, float(ra.request_steps.double().mean())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--B", type=int, default=1000)
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    ap.add_argument("--tight", action="store_true", help="also a batch with a tight elbow limit")
    ap.add_argument("--seed", type=int, default=1000)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    dtype = getattr(torch, args.dtype)
    print("command:", " ".join(["python"] + sys.argv), flush=True)
    print(f"torch {torch.__version__}, {args.dtype}, CPU, 1 thread", flush=True)
    prim, robot, lim, q = setup()
    if dtype != torch.float64:
        prim, robot = prim.to(dtype=dtype), robot.to(dtype=dtype)
    qs, qg = requests(q, lim, args.B, seed=args.seed)
    qs, qg, lim = qs.to(dtype), qg.to(dtype), lim.to(dtype)
    compare("benchmark requests", prim, robot, qs, qg, lim)
    if args.tight:
        tight = lim.clone()
        # the elbow limit 0.35 rad above the larger boundary value of each request: active for most
        tight = tight.expand(args.B, -1, -1).clone()
        tight[:, 3, 1] = torch.maximum(qs[:, 3], qg[:, 3]) + 0.35
        compare("tight elbow", prim, robot, qs, qg, tight)


if __name__ == "__main__":
    main()
