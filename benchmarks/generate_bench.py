"""Benchmark of torchmove.generate (issue 5) against scipy SLSQP (the stand-in for the paper's fmincon).

Hand-raising primitive (synthetic demonstrations, 5 states, 4 components) learned on ``human_arm``,
requests on ``humanoid2`` with the elbow limit 2pi/3; starts/goals near random demonstrations' with noise.

Reports
  1. B in {1, 10, 100, 1000, 10000}: total wall time, time per request, iterations, feasible fraction
     (1 thread; 2 threads up to B = 1000); peak RSS growth at B = 10000.
  2. SLSQP one request at a time on a random subset (>= 50) of the B = 1000 requests, scaled to 1000;
     speed-up of the batched solve.
  3. Quality on 200 requests: torchmove LL >= SLSQP LL - 0.5 on >= 95 %, median >= SLSQP's median.
  4. Scaling with M (50, 100, 200, 400) and with the number of HMM states (3, 5, 7, 10), B = 100.

Usage: ``OMP_NUM_THREADS=1 python benchmarks/generate_bench.py [--quick]`` (threads are set explicitly
with torch.set_num_threads for each measurement).
"""
from __future__ import annotations

import argparse
import math
import resource
import sys
import time

import torch


def requests(q, lim, B, seed=0, noise=0.03):
    """Start/goal near a random demonstration's start/goal (Gaussian noise, rad), clipped to the limits."""
    g = torch.Generator().manual_seed(seed)
    n = torch.randint(0, q.shape[0], (B,), generator=g)
    qs = q[n, 0] + noise * torch.randn(B, q.shape[-1], generator=g, dtype=q.dtype)
    qg = q[n, -1] + noise * torch.randn(B, q.shape[-1], generator=g, dtype=q.dtype)
    qs = torch.minimum(torch.maximum(qs, lim[:, 0]), lim[:, 1])
    qg = torch.minimum(torch.maximum(qg, lim[:, 0]), lim[:, 1])
    return qs, qg


def setup(n_states=5, M=100):
    import torchmove as tm
    demos = tm.data.synthetic("hand_raise", M=M)
    prim = tm.MovementPrimitive.learn(demos, tm.robots.load("human_arm"), n_states=n_states, n_components=4, M=M)
    robot = tm.robots.load("humanoid2")
    lim = robot.joint_limits.clone()
    lim[3, 1] = 2 * math.pi / 3
    return prim, robot, lim, demos.to_tensor()


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes (a minute or two)")
    ap.add_argument("--slsqp-subset", type=int, default=50)
    ap.add_argument("--sizes", default=None, help="comma-separated batch sizes of part 1 (default 1,10,100,1000,10000; "
                    "must include 1000, the SLSQP comparison's batch); e.g. --sizes 1000 for the ratio alone")
    ap.add_argument("--quality-requests", type=int, default=200)
    ap.add_argument("--method", default=None, choices=["quasi-newton", "adam"],
                    help="generate()'s optimiser (default: generate's default, quasi-newton)")
    ap.add_argument("--defaults", action="store_true", help="only the library-defaults measurement (issue 11): "
                    "benchmarks/generate_defaults.py, 1,000 requests at 0.05 and 0.2 rad noise")
    args = ap.parse_args(argv)
    if args.defaults:   # benchmarks/ is on sys.path when this file runs as a script
        from generate_defaults import main as defaults_main
        return defaults_main(["--quick"] if args.quick else [])
    print("command:", " ".join(["python"] + sys.argv), flush=True)
    print(f"torch {torch.__version__}, float64, CPU, method {args.method or 'default'}", flush=True)
    from torchmove.baselines import slsqp
    from torchmove.generation import generate as _generate

    def generate(*a, **kw):
        return _generate(*a, method=args.method, **kw)

    Bs = [1, 10, 100] if args.quick else [1, 10, 100, 1000, 10000]
    if args.sizes:
        Bs = [int(b) for b in args.sizes.split(",")]
        if (100 if args.quick else 1000) not in Bs:
            ap.error(f"--sizes must include {100 if args.quick else 1000} (the batch SLSQP is compared with)")
    subset = 10 if args.quick else max(50, args.slsqp_subset)
    nq = 20 if args.quick else args.quality_requests
    Ms = [50, 100] if args.quick else [50, 100, 200, 400]
    states = [3, 5] if args.quick else [3, 5, 7, 10]

    torch.set_num_threads(1)
    prim, robot, lim, q = setup()
    print("\n## 1. batch size (1 thread; 2 threads up to B = 100: on the shared 2-core machine 2 threads are ~10x slower)")
    print("| threads | B | total s (median of 3 up to B = 1000) | ms / request | iterations | mean evaluations "
          "per request | feasible |")
    print("|---|---|---|---|---|---|---|")
    times = {}
    for threads in (1, 2):
        torch.set_num_threads(threads)
        for B in Bs:
            if threads == 2 and B > (100 if not args.quick else 10):
                continue
            qs, qg = requests(q, lim, B, seed=B)
            generate(prim, robot, qs[:1], qg[:1], joint_limits=lim, steps=5)  # warm-up
            before = rss_mb()
            # the median of 3 runs up to B = 1000 (the shared machine's timings vary by ~10 %)
            runs = [timed(lambda: generate(prim, robot, qs, qg, joint_limits=lim)) for _ in range(3 if B <= 1000 else 1)]
            res = runs[0][0]
            dt = sorted(t for _, t in runs)[len(runs) // 2]
            times[(threads, B)] = dt
            extra = ""
            if B == max(Bs) and threads == 1:
                extra = f" (peak RSS growth {rss_mb() - before:.0f} MB, peak RSS {rss_mb():.0f} MB)"
            print(f"| {threads} | {B} | {dt:.2f} | {1e3 * dt / B:.2f} | {res.steps} | "
                  f"{res.request_steps.double().mean():.0f} | {res.feasible.double().mean():.3f} |{extra}", flush=True)
    torch.set_num_threads(1)

    Bref = 1000 if not args.quick else 100
    print(f"\n## 2. SLSQP one by one on {subset} random requests of the B = {Bref} batch, scaled to {Bref}")
    qs, qg = requests(q, lim, Bref, seed=Bref)
    pick = torch.randperm(Bref, generator=torch.Generator().manual_seed(0))[:subset]
    # one request at a time (as a user of SLSQP would), each timed: a run that stops at SLSQP's iteration
    # cap (500) costs ~15 ordinary ones and whether one occurs in the subset is luck (rounding-level changes
    # of the objective move a request in and out of it), so the ratio is also given without such runs
    per, iters = [], []
    for b in pick.tolist():
        r1, t1 = timed(lambda: slsqp(prim, robot, qs[b:b + 1], qg[b:b + 1], joint_limits=lim))
        per.append(t1)
        iters.append(int(r1.request_steps[0]))
    per_t = torch.tensor(per, dtype=torch.float64)
    it_t = torch.tensor(iters)
    capped = it_t >= 500
    dt_ref = float(per_t.sum())
    scaled = dt_ref / subset * Bref
    scaled_ok = float(per_t[~capped].mean()) * Bref
    ours_t = times[(1, Bref)]
    print(f"SLSQP: {dt_ref:.1f} s for {subset} ({1e3 * dt_ref / subset:.0f} ms / request, median "
          f"{1e3 * float(per_t.median()):.0f} ms; mean {it_t.double().mean():.1f} iterations, "
          f"{int(capped.sum())} run(s) at the 500-iteration cap) -> {scaled:.0f} s for {Bref}; torchmove "
          f"(1 thread, median of 3) {ours_t:.2f} s: speed-up {scaled / ours_t:.1f}x; without the capped "
          f"run(s): {1e3 * scaled_ok / Bref:.0f} ms / request -> {scaled_ok:.0f} s, speed-up {scaled_ok / ours_t:.1f}x; "
          f"from the median: {float(per_t.median()) * Bref / ours_t:.1f}x", flush=True)

    print(f"\n## 3. quality on {nq} requests (torchmove batch vs SLSQP one by one)")
    qs, qg = requests(q, lim, nq, seed=12345)
    ours = generate(prim, robot, qs, qg, joint_limits=lim)
    ref = slsqp(prim, robot, qs, qg, joint_limits=lim)
    # compare on the requests SLSQP solves feasibly (an infeasible request has no optimum to compare);
    # one that torchmove leaves infeasible there counts as a failure
    keep = ref.feasible
    d = torch.where(ours.feasible, ours.log_likelihood - ref.log_likelihood,
                    torch.full_like(ref.log_likelihood, -math.inf))[keep]
    frac = float((d >= -0.5).double().mean())
    print(f"on the {int(keep.sum())} of {nq} requests SLSQP solves feasibly: LL >= SLSQP - 0.5 on {100 * frac:.1f} % "
          f"(bar 95 %); median torchmove {ours.log_likelihood[keep].median():.4f} vs SLSQP "
          f"{ref.log_likelihood[keep].median():.4f} (bar: >=); paired median difference {d.median():.2e}; "
          f"better by > 0.5 on {int((d > 0.5).sum())}, worse by > 0.5 on {int((d < -0.5).sum())}; "
          f"feasible {ours.feasible.double().mean():.3f} vs SLSQP {ref.feasible.double().mean():.3f}", flush=True)
    d = d[torch.isfinite(d)]
    qd = d.quantile(torch.tensor([0.0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0], dtype=d.dtype))
    print("difference quantiles (0, 5, 25, 50, 75, 95, 100 %):", " ".join(f"{x:.3g}" for x in qd.tolist()))

    print("\n## 4. scaling with M and with the number of HMM states (B = 100, 1 thread)")
    print("| M | states | total s | ms / request | iterations |")
    print("|---|---|---|---|---|")
    for M in Ms:
        p, r, l, qq = setup(5, M)
        qs, qg = requests(qq, l, 100, seed=7)
        res, dt = timed(lambda: generate(p, r, qs, qg, joint_limits=l))
        print(f"| {M} | 5 | {dt:.2f} | {10 * dt:.1f} | {res.steps} |", flush=True)
    for S in states:
        p, r, l, qq = setup(S, 100)
        qs, qg = requests(qq, l, 100, seed=7)
        res, dt = timed(lambda: generate(p, r, qs, qg, joint_limits=l))
        print(f"| 100 | {S} | {dt:.2f} | {10 * dt:.1f} | {res.steps} |", flush=True)


if __name__ == "__main__":
    main()
