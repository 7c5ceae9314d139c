"""Speed of the duration-aware objective (torchmove.occupancy, issue 13 item 4) against the default generation.

Hand-raising primitive (synthetic demonstrations, 5 states, 4 components) on ``human_arm``; B requests whose
start/goal are random demonstrations' start/goal plus 0.03 rad noise (clipped to the limits). For each B:
``tm.generate`` (the default: the fused HMM kernel, quasi-Newton), ``generate_with_occupancy`` with the per-instant
mixture (``strength=None``) and with the paced HMM (``strength=1``), both with the weight prior
(``prior=prim.weight_prior()``), each warmed up once, then timed (best of ``--repeat``). Reports wall time,
iterations, feasible fraction and the ratio to the default's time. Then (``--compare`` B requests, default 300)
the quasi-Newton model's start: the Gauss-Newton matrix of the occupancy score (what generation uses) against
a multiple of the identity (the objective without its ``curvature_posteriors``): mean iterations per request
and how often each start ends at the lower objective. Last (``--slsqp`` requests, default 20), the peer: scipy
SLSQP one request at a time on the same paced objective (``baselines.slsqp(objective_factory=...)``, no prior:
SLSQP takes none) against the batched solve of the same objective at B = 1,000 in the same run (ms per
request, the ratio, and the final objectives on the shared requests).

Usage: ``OMP_NUM_THREADS=1 python benchmarks/occupancy_bench.py [--sizes 1,100,1000] [--threads 1]``.
"""
from __future__ import annotations

import argparse
import time

import torch


def requests(q, lim, B, seed=0, noise=0.03):
    """Start/goal near a random demonstration's start/goal (Gaussian noise, rad), clipped to the limits."""
    g = torch.Generator().manual_seed(seed)
    n = torch.randint(0, q.shape[0], (B,), generator=g)
    qs = q[n, 0] + noise * torch.randn(B, q.shape[-1], generator=g, dtype=q.dtype)
    qg = q[n, -1] + noise * torch.randn(B, q.shape[-1], generator=g, dtype=q.dtype)
    return torch.minimum(torch.maximum(qs, lim[:, 0]), lim[:, 1]), torch.minimum(torch.maximum(qg, lim[:, 0]), lim[:, 1])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1,100,1000", help="comma-separated batch sizes")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--repeat", type=int, default=2, help="timed runs per entry (the best is reported)")
    ap.add_argument("--compare", type=int, default=300, help="requests of the start comparison (0: skip it)")
    ap.add_argument("--slsqp", type=int, default=20, help="requests SLSQP solves one at a time (0: skip it)")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.set_default_dtype(torch.float64)
    import torchmove as tm
    from torchmove.occupancy import generate_with_occupancy, state_occupancy

    robot = tm.robots.load("human_arm")
    demos = tm.data.synthetic("hand_raise", n=30, seed=0)
    prim = tm.MovementPrimitive.learn(demos, robot, n_states=5, n_components=4)
    lim = robot.joint_limits
    occ, prior = state_occupancy(prim), prim.weight_prior()
    methods = {
        "generate (default)": lambda qs, qg: tm.generate(prim, robot, qs, qg, joint_limits=lim),
        "occupancy mixture + prior": lambda qs, qg: generate_with_occupancy(
            prim, robot, qs, qg, occupancy=occ, prior=prior, joint_limits=lim),
        "paced HMM (strength 1) + prior": lambda qs, qg: generate_with_occupancy(
            prim, robot, qs, qg, occupancy=occ, strength=1.0, prior=prior, joint_limits=lim),
    }
    print(f"torch {torch.__version__}, {a.threads} thread(s), float64, human_arm, M = {prim.M}, K = 5")
    print("| B | method | time (s) | per request (ms) | steps | feasible | x default |")
    print("|---|---|---|---|---|---|---|")
    for B in (int(x) for x in a.sizes.split(",")):
        qs, qg = requests(demos.to_tensor(), lim, B)
        base = None
        for name, fn in methods.items():
            fn(qs[:2], qg[:2])   # warm-up (extensions, caches)
            best, res = float("inf"), None
            for _ in range(a.repeat):
                t0 = time.perf_counter()
                res = fn(qs, qg)
                best = min(best, time.perf_counter() - t0)
            base = best if base is None else base
            print(f"| {B} | {name} | {best:.3f} | {1e3 * best / B:.2f} | {res.steps} | "
                  f"{res.feasible.double().mean():.3f} | {best / base:.1f} |", flush=True)
    if a.compare > 0:
        compare_starts(prim, robot, demos, occ, prior, a.compare)
    if a.slsqp > 0:
        against_slsqp(prim, robot, demos, occ, a.slsqp)



def compare_starts(prim, robot, demos, occ, prior, B):
    """Gauss-Newton vs identity start of the quasi-Newton model on B requests (same requests, same objective)."""
    from torchmove.generation import solve
    from torchmove.occupancy import occupancy_objective

    qs, qg = requests(demos.to_tensor(), robot.joint_limits, B, seed=1)
    print(f"\nquasi-Newton start, B = {B} (seed 1): iterations per request and final objective (-score / M)")
    print("| score | iterations, Gauss-Newton start | identity start | same optimum (1e-6) | GN lower by > 1e-3 "
          "| identity lower by > 1e-3 | mean difference (GN - identity) |")
    print("|---|---|---|---|---|---|---|")
    for name, a in (("mixture + prior", None), ("paced + prior", 1.0)):
        runs = []
        for keep in (True, False):
            fac = occupancy_objective(occ, 1.0, a)
            if not keep:
                del fac.curvature_posteriors
            runs.append(solve(prim, robot, qs, qg, objective_factory=fac, history="objective", prior=prior,
                              joint_limits=robot.joint_limits))
        gn, ident = runs
        ok = gn.feasible & ident.feasible
        d = (gn.objective - ident.objective)[ok]
        print(f"| {name} | {gn.request_steps.double().mean():.1f} | {ident.request_steps.double().mean():.1f} | "
              f"{(d.abs() <= 1e-6).double().mean():.3f} | {(d < -1e-3).double().mean():.3f} | "
              f"{(d > 1e-3).double().mean():.3f} | {d.mean():.1e} |", flush=True)


def against_slsqp(prim, robot, demos, occ, n, B=1000):
    """The paced objective (no prior) batched at B against SLSQP per request on the first n of the requests."""
    from torchmove import baselines
    from torchmove.occupancy import generate_with_occupancy, occupancy_log_likelihood, occupancy_objective

    qs, qg = requests(demos.to_tensor(), robot.joint_limits, B, seed=2)
    lim = robot.joint_limits
    generate_with_occupancy(prim, robot, qs[:2], qg[:2], occupancy=occ, strength=1.0, joint_limits=lim)
    t0 = time.perf_counter()
    ours = generate_with_occupancy(prim, robot, qs, qg, occupancy=occ, strength=1.0, joint_limits=lim)
    t_ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    ref = baselines.slsqp(prim, robot, qs[:n], qg[:n], joint_limits=lim, objective_factory=occupancy_objective(occ, 1.0, 1.0))
    t_ref = time.perf_counter() - t0
    ok = ours.feasible[:n] & ref.feasible
    with torch.no_grad():   # the paced score / M of both (SLSQP's own objective field is not this score)
        score = lambda q: occupancy_log_likelihood(prim.hmm, prim.features(q), occ, 1.0) / prim.M  # noqa: E731
        d = (score(ref.q) - score(ours.q[:n]))[ok]
    print(f"\npaced objective (strength 1, no prior) vs scipy SLSQP per request (same run): batched B = {B} "
          f"{1e3 * t_ours / B:.2f} ms per request, SLSQP {1e3 * t_ref / n:.1f} ms per request ({n} requests): "
          f"{(t_ref / n) / (t_ours / B):.0f}x; feasible {int(ok.sum())}/{n} both; paced score / M: ours within 1e-3 "
          f"of SLSQP's or above on {(d <= 1e-3).double().mean():.3f}, median SLSQP - ours {d.median():.1e}, "
          f"max {d.max():.1e}", flush=True)


if __name__ == "__main__":
    main()
