"""Generation end to end with the fused HMM kernel vs the eager HMM path, in one process.

The benchmark requests of benchmarks/generate_regression.py (hand-raising primitive, humanoid2,
elbow <= 2pi/3), B requests (default 1,000), the default method; the two paths alternate ``--rounds``
times (default 2) and the medians of wall and process CPU time are printed, with the largest
difference of the results (q in rad, log-likelihood in nats).

    OMP_NUM_THREADS=1 python benchmarks/hmm_generate_ab.py [--B 1000] [--rounds 2]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))   # this checkout first


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--B", type=int, default=1000)
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    from generate_regression import _requests, _setup
    from torchmove.generation import generate
    from torchmove.hmm import _ext, fused
    torch.manual_seed(0)
    prim, robot, lim, q = _setup()
    qs, qg = _requests(q, lim, a.B, 1000)
    print(f"fused kernel: {'loaded' if _ext.get() is not None else _ext.status()}")
    generate(prim, robot, qs[:10], qg[:10], joint_limits=lim)          # warm-up (and build)
    times = {"kernel": [], "eager": []}
    res = {}
    for _ in range(a.rounds):
        for name in ("kernel", "eager"):
            t0, c0 = time.perf_counter(), time.process_time()
            if name == "eager":
                with fused.eager_only():
                    r = generate(prim, robot, qs, qg, joint_limits=lim)
            else:
                r = generate(prim, robot, qs, qg, joint_limits=lim)
            times[name].append((time.perf_counter() - t0, time.process_time() - c0))
            res[name] = r
    med = {k: sorted(v)[len(v) // 2] for k, v in times.items()}
    medc = {k: sorted(c for _, c in v)[len(v) // 2] for k, v in times.items()}
    print(f"B = {a.B}: kernel {med['kernel'][0]:.2f} s wall / {medc['kernel']:.2f} s cpu, eager "
          f"{med['eager'][0]:.2f} s wall / {medc['eager']:.2f} s cpu; eager / kernel "
          f"{med['eager'][0] / med['kernel'][0]:.2f}x wall, {medc['eager'] / medc['kernel']:.2f}x cpu "
          f"({a.rounds} alternating rounds; all: {times})")
    k, e = res["kernel"], res["eager"]
    d = k.log_likelihood - e.log_likelihood
    dq = (k.q - e.q).abs().flatten(1).amax(1)
    print(f"max |dq| {float(dq.max()):.3g} rad, max |dLL| {float(d.abs().max()):.3g} nats, "
          f"same steps {bool(torch.equal(k.request_steps, e.request_steps))}, same feasible "
          f"{bool(torch.equal(k.feasible, e.feasible))}; requests with |dq| > 1e-9: "
          f"{int((dq > 1e-9).sum())} of {dq.numel()}; LL kernel - eager: mean {float(d.mean()):.3g}, "
          f"median {float(d.median()):.3g}, min {float(d.min()):.3g}, max {float(d.max()):.3g} nats; "
          f"quality (median LL) kernel {float(k.log_likelihood.median()):.4f}, eager "
          f"{float(e.log_likelihood.median()):.4f}")


if __name__ == "__main__":
    main()
