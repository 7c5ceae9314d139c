"""The C++ trajectory passes of the fused objective (torchmove/hmm/_traj.cpp) vs the Python path, same process,
alternating (issue 16 item 2).

Setup of benchmarks/generate_bench.py (hand-raising primitive, humanoid2, elbow limit 2pi/3), B = 1,000 requests.
  1. one evaluation as quasi_newton._evaluate does it: q_T, FusedObjective.value_and_grad, grad_u_T at the
     requests' initial weights (median of --reps, both paths alternating), and their agreement;
  2. tm.generate on the B requests (median of --gen-reps, alternating): time, LL agreement, statuses, steps.

Usage: ``OMP_NUM_THREADS=1 python benchmarks/traj_kernel_bench.py [--B 1000] [--reps 20] [--gen-reps 3]``
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--B", type=int, default=1000)
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--gen-reps", type=int, default=3)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    import torchmove as tm
    from generate_bench import requests, setup
    from torchmove.generation.objective import fused_objective
    from torchmove.generation.problem import build_problem
    from torchmove.kinematics import traj

    print("command:", " ".join(["python"] + sys.argv), flush=True)
    print("load before:", open("/proc/loadavg").read().strip(), flush=True)
    prim, robot, lim, q = setup()
    B = args.B
    qs, qg = requests(q, lim, B, seed=B)
    traj.available(qs)          # build / load the extension outside the timings
    assert traj.available(qs), "the C++ passes are not available"

    # 1. one evaluation
    prob = build_problem(prim.basis, qs, qg, lim[:, 0].expand(B, -1), lim[:, 1].expand(B, -1), 0.3)
    fo = fused_objective(prim, robot)
    M, J, p = prob.D.shape
    g = torch.Generator().manual_seed(0)
    u = prob.project(0.05 * torch.randn(B, J, p, generator=g, dtype=torch.float64)).x   # near the mean movement
    idx = torch.arange(B)

    def one():
        qT = prob.q_T(u, idx)
        f, gq = fo.value_and_grad(qT)
        return f, gq, prob.grad_u_T(gq)

    def py():
        with traj.python_only():
            return one()

    xt, _ = traj.features(fo.kernel, prob.q_T(u, idx), fo.reach, fo.h)
    lengths = torch.full((B,), M, dtype=torch.long)

    def hmm_only():     # the HMM part, the same in both paths
        with torch.enable_grad():
            x = xt.detach().requires_grad_(True)
            torch.autograd.grad(fo.hmm.log_prob_time_major(x, lengths).sum(), x)

    res = {"C++": one(), "Python": py()}
    ts = {"C++": [], "Python": [], "HMM": []}
    for _ in range(args.reps):
        for name, fn in (("C++", one), ("Python", py), ("HMM", hmm_only)):
            t0 = time.perf_counter()
            fn()
            ts[name].append(time.perf_counter() - t0)
    med = {k: sorted(v)[len(v) // 2] for k, v in ts.items()}
    (fc, gqc, guc), (fp, gqp, gup) = res["C++"], res["Python"]
    print(f"\n## 1. one evaluation (q_T + value_and_grad + grad_u_T), B = {B}, M = {M}, J = {J}, p = {p}, "
          f"median of {args.reps}")
    print(f"C++ {1e3 * med['C++']:.1f} ms, Python {1e3 * med['Python']:.1f} ms, ratio {med['Python'] / med['C++']:.2f}x; "
          f"of which the HMM (the same in both) {1e3 * med['HMM']:.1f} ms: the rest C++ "
          f"{1e3 * (med['C++'] - med['HMM']):.1f} ms, Python {1e3 * (med['Python'] - med['HMM']):.1f} ms, ratio "
          f"{(med['Python'] - med['HMM']) / max(med['C++'] - med['HMM'], 1e-9):.2f}x")
    print(f"max |f diff| {float((fc - fp).abs().max()):.2e} (|f| max {float(fp.abs().max()):.2e}); "
          f"max |dq diff| {float((gqc - gqp).abs().max()):.2e} (max {float(gqp.abs().max()):.2e}); "
          f"max |du diff| {float((guc - gup).abs().max()):.2e} (max {float(gup.abs().max()):.2e})", flush=True)

    # 2. generate
    if args.gen_reps <= 0:
        return
    tm.generate(prim, robot, qs[:1], qg[:1], joint_limits=lim, steps=5)
    out = {}
    tg = {"C++": [], "Python": []}
    for _ in range(args.gen_reps):
        for name in ("C++", "Python"):
            t0 = time.perf_counter()
            if name == "C++":
                r = tm.generate(prim, robot, qs, qg, joint_limits=lim)
            else:
                with traj.python_only():
                    r = tm.generate(prim, robot, qs, qg, joint_limits=lim)
            tg[name].append(time.perf_counter() - t0)
            out[name] = r
    medg = {k: sorted(v)[len(v) // 2] for k, v in tg.items()}
    a, b = out["C++"], out["Python"]
    dll = (a.log_likelihood - b.log_likelihood).abs()
    same_status = sum(x == y for x, y in zip(a.status, b.status))
    print(f"\n## 2. tm.generate, B = {B}, median of {args.gen_reps}")
    print(f"C++ {medg['C++']:.2f} s, Python {medg['Python']:.2f} s, ratio {medg['Python'] / medg['C++']:.2f}x "
          f"(all: C++ {[round(t, 2) for t in tg['C++']]}, Python {[round(t, 2) for t in tg['Python']]})")
    print(f"LL per request: max |diff| {float(dll.max()):.2e}, median {float(dll.median()):.2e}, "
          f"> 1e-9: {int((dll > 1e-9).sum())}; same status {same_status}/{B}; "
          f"mean evaluations C++ {a.request_steps.double().mean():.2f} Python {b.request_steps.double().mean():.2f}; "
          f"feasible C++ {a.feasible.double().mean():.3f} Python {b.feasible.double().mean():.3f}")
    print("load after:", open("/proc/loadavg").read().strip(), flush=True)


if __name__ == "__main__":
    main()
