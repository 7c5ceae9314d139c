"""Forward-kinematics benchmark (issue 3): torchmove's Robot.fk against pytorch-kinematics and a closed form.

The 4-DOF arm (`human_arm`) at 1e3, 1e4, 1e5 and 1e6 configurations, forward and forward+backward, float64
and float32, on one CPU thread (torch.set_num_threads(1) and OMP_NUM_THREADS=1; say so when quoting).

Methods
  torchmove      Robot.fk (position-only kernel, analytic backward)
  torchmove-ad   Robot.fk(analytic_grad=False) (the same kernel, plain autograd backward)
  pk             pytorch-kinematics SerialChain.forward_kinematics_tensor (all frames' 4x4 transforms; its
                 analytical backward, the default when the input requires grad); the hand translation is taken
                 from the result
  closed-form    the contract's closed form of this arm written out in torch ops (plain autograd): the floor
  torchmove-pk   Robot.fk with kernel="pk": the fallback for chains the fast kernel does not cover
                 (pytorch-kinematics' FK on float64 constants behind the kernel contract)

Forward+backward = p = fk(q) for q.requires_grad, then p.backward(w) with a fixed random w (same for all).

Each (method, size, dtype, mode) runs in its own subprocess: the peak memory is that process's
ru_maxrss growth during the first (cold) call, after the inputs were built; the time is the median of
repeated warm calls (>= 3, about 0.3 s in all; one when a call takes > 3 s) and the best of them (the
machine may be shared: the best is the least disturbed; both are in --json). Output: a table (ns per configuration) and, with
--json, the raw records.

Results of one full run (2026-12-14, 2-core VM shared with other jobs, so noisy; torch 2.13 CPU, pk 0.10, 1 thread;
best-of-reps ns per configuration; speedup = pk / torchmove time; memory = pk / torchmove peak):

    dtype    mode         n   torchmove  tm-autograd  closed-form      pk   speedup  memory
    float64  fwd       1e3       127.3       125.0        89.6     5053.5    39.7x   (tiny)
    float64  fwd       1e4        30.0        29.6        39.9     9153.7   304.7x    34.7x
    float64  fwd       1e5        57.8        71.6        41.7    10933.3   189.3x    34.6x
    float64  fwd       1e6       106.4        87.1       203.0    13636.5   128.2x    34.7x
    float64  fwd+bwd   1e3       217.7       321.9       219.8     5501.6    25.3x   (tiny)
    float64  fwd+bwd   1e4        75.9       131.6       154.5     5441.9    71.7x    13.2x
    float64  fwd+bwd   1e5       191.7       289.8       536.9    14984.2    78.2x    13.0x
    float64  fwd+bwd   1e6       253.0       589.5       256.7    11726.3    46.4x    13.0x
    float32  fwd       1e3        83.3       134.2        60.6     2012.9    24.2x   (tiny)
    float32  fwd       1e4        23.0        23.9        33.0     2637.7   114.7x    35.8x
    float32  fwd       1e5        32.8        39.7        41.4     3824.9   116.7x    34.7x
    float32  fwd       1e6        69.6        40.2       124.4     7515.3   108.0x    31.2x
    float32  fwd+bwd   1e3       219.9       323.1       221.3     3406.7    15.5x   (tiny)
    float32  fwd+bwd   1e4       105.9        84.4        67.1     3554.0    33.6x    17.9x
    float32  fwd+bwd   1e5        96.0        88.3        71.2     6377.6    66.4x    14.5x
    float32  fwd+bwd   1e6        72.6       142.7       198.1    11903.2   163.9x    16.4x

Peaks at 1e5 fwd+bwd: torchmove 36.6 MiB (float64) / 16.4 MiB (float32), pk 476 / 238 MiB; at 1e6 pk needs
4.8 GB (float64). The medians were up to 2-3x the best on this busy machine (see --json).

    OMP_NUM_THREADS=1 python benchmarks/fk_bench.py            # full run (about 8 minutes here)
    OMP_NUM_THREADS=1 python benchmarks/fk_bench.py --quick    # 1e3 and 1e4 only, fewer repeats
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _REPO not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, _REPO)

METHODS = ("torchmove", "torchmove-ad", "pk", "closed-form", "torchmove-pk")
L_UPPER, L_FORE = 0.28, 0.29


def closed_form(q):
    """Hand position of the 4-DOF convention arm relative to the shoulder: R1 R2 [(0,0,-Lu) + R3 R4 (0,0,-Lf)]."""
    import torch

    qT = q.t()
    c = torch.cos(qT)
    s = torch.sin(qT)
    ca, cf, cr, ce = c
    sa, sf, sr, se = s
    ux = (L_FORE * se) * cr
    uy = (L_FORE * se) * sr
    uz = -L_UPPER - L_FORE * ce
    x1 = ux * cf - uz * sf
    z1 = ux * sf + uz * cf
    return torch.stack([x1, uy * ca + z1 * sa, z1 * ca - uy * sa], -1)


def worker(method: str, n: int, dtype_name: str, mode: str, min_time: float, max_reps: int) -> dict:
    import resource

    import torch

    torch.set_num_threads(1)
    import torchmove as tm

    dtype = getattr(torch, dtype_name)
    robot = tm.robots.load("human_arm")
    g = torch.Generator().manual_seed(0)
    lim = robot.joint_limits.to(dtype)
    q0 = lim[:, 0] + torch.rand(n, 4, generator=g, dtype=dtype) * (lim[:, 1] - lim[:, 0])
    w = torch.randn(n, 3, generator=g, dtype=dtype)
    if method == "pk":
        chain = robot.pk_chain.to(dtype=dtype)
        hand = chain.frame_to_idx["hand"]
        shoulder = robot.shoulder_position.to(dtype)
        fk = lambda x: chain.forward_kinematics_tensor(x)[hand, :, :3, 3] - shoulder  # noqa: E731
    elif method == "torchmove":
        fk = robot.fk
    elif method == "torchmove-ad":
        fk = lambda x: robot.fk(x, analytic_grad=False)  # noqa: E731
    elif method == "closed-form":
        fk = closed_form
    elif method == "torchmove-pk":
        fk = tm.robots.load("human_arm", kernel="pk").fk
    else:
        raise SystemExit(f"unknown method {method}")

    if mode == "fwd":
        def run():
            with torch.no_grad():
                return fk(q0)
    else:
        def run():
            x = q0.detach().requires_grad_(True)
            fk(x).backward(w)
            return x.grad

    # one-time initialisation (autograd engine, kernels, allocator arenas) on a tiny batch, outside the peak
    xs = q0[:8].detach().requires_grad_(True)
    fk(xs).backward(w[:8])
    with torch.no_grad():
        fk(q0[:8])
    del xs
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    t0 = time.perf_counter()
    out = run()
    t_cold = time.perf_counter() - t0
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    del out
    reps = 1 if t_cold > 3.0 else max(3, min(max_reps, int(min_time / max(t_cold, 1e-9)) + 1))
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        run()
        ts.append(time.perf_counter() - t0)
    ts.sort()
    med = ts[len(ts) // 2]
    # check the result against the closed form once (every method computes the same quantity)
    with torch.no_grad():
        ok = float((fk(q0[:1000]) - closed_form(q0[:1000])).abs().max())
    return {"method": method, "n": n, "dtype": dtype_name, "mode": mode, "median_s": med, "min_s": ts[0],
            "reps": reps, "ns_per_config": ts[0] / n * 1e9, "ns_per_config_median": med / n * 1e9, "peak_mib": (rss1 - rss0) / 1024.0,
            "max_abs_diff_vs_closed_form": ok, "torch": torch.__version__, "threads": torch.get_num_threads()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="sizes 1e3 and 1e4 only, fewer repeats")
    ap.add_argument("--sizes", type=str, default=None, help="comma-separated sizes (default 1e3,1e4,1e5,1e6)")
    ap.add_argument("--methods", type=str, default=",".join(METHODS))
    ap.add_argument("--dtypes", type=str, default="float64,float32")
    ap.add_argument("--pk-max", type=float, default=1e6, help="largest size run for pk (memory: ~GBs at 1e6)")
    ap.add_argument("--json", type=str, default=None, help="write the raw records to this file")
    ap.add_argument("--worker", nargs=4, metavar=("METHOD", "N", "DTYPE", "MODE"), help=argparse.SUPPRESS)
    ap.add_argument("--min-time", type=float, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--max-reps", type=int, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    min_time = a.min_time if a.min_time is not None else (0.1 if a.quick else 0.3)
    max_reps = a.max_reps if a.max_reps is not None else (10 if a.quick else 50)
    if a.worker:
        m, n, dt, mode = a.worker
        print(json.dumps(worker(m, int(float(n)), dt, mode, min_time, max_reps)))
        return

    sizes = ([int(float(s)) for s in a.sizes.split(",")] if a.sizes else
             ([1000, 10000] if a.quick else [1000, 10000, 100000, 1000000]))
    methods = a.methods.split(",")
    dtypes = a.dtypes.split(",")
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join([_REPO] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    recs = []
    print(f"FK benchmark: human_arm (4 DOF), 1 thread, {os.uname().nodename}; times = best of reps, ns per configuration;"
          f" peak = RSS growth of a fresh process during one cold call")
    for dt in dtypes:
        for mode in ("fwd", "fwd+bwd"):
            for n in sizes:
                for m in methods:
                    if m == "pk" and n > a.pk_max:
                        continue
                    cmd = [sys.executable, os.path.abspath(__file__), "--worker", m, str(n), dt, mode,
                           "--min-time", str(min_time), "--max-reps", str(max_reps)]
                    res = subprocess.run(cmd, capture_output=True, text=True, env=env)
                    if res.returncode != 0:
                        print(f"  {m} {n} {dt} {mode} FAILED: {res.stderr.strip()[-300:]}", flush=True)
                        continue
                    rec = json.loads(res.stdout.strip().splitlines()[-1])
                    recs.append(rec)
                    print(f"  {dt:8s} {mode:8s} n={n:>8d} {m:13s} {rec['ns_per_config']:10.1f} ns/config "
                          f"(median {rec['ns_per_config_median']:9.1f})  "
                          f"peak {rec['peak_mib']:9.1f} MiB  (reps {rec['reps']}, "
                          f"|diff| {rec['max_abs_diff_vs_closed_form']:.1e})", flush=True)

    # summary: ratios vs pk and vs the closed form
    def get(m, n, dt, mode):
        for r in recs:
            if (r["method"], r["n"], r["dtype"], r["mode"]) == (m, n, dt, mode):
                return r
        return None

    print("\nSummary (best-of-reps ns per configuration; speedup = pk time / torchmove time; "
          "memory = pk peak / torchmove peak)")
    print(f"{'dtype':8s} {'mode':8s} {'n':>8s} {'torchmove':>10s} {'tm-autograd':>11s} {'closed-form':>11s} "
          f"{'pk':>10s} {'tm-pk':>10s} {'speedup':>8s} {'memory':>8s}")
    for dt in dtypes:
        for mode in ("fwd", "fwd+bwd"):
            for n in sizes:
                t, ad, pk, cf, tpk = (get(m, n, dt, mode) for m in METHODS)
                f = lambda r: f"{r['ns_per_config']:.1f}" if r else "-"  # noqa: E731
                sp = f"{pk['min_s'] / t['min_s']:.1f}x" if (t and pk) else "-"
                mem = (f"{pk['peak_mib'] / t['peak_mib']:.1f}x" if (t and pk and t["peak_mib"] > 0.5) else
                       ("-" if not (t and pk) else f"({pk['peak_mib']:.0f}/{t['peak_mib']:.1f} MiB)"))
                print(f"{dt:8s} {mode:8s} {n:>8d} {f(t):>10s} {f(ad):>11s} {f(cf):>11s} {f(pk):>10s} {f(tpk):>10s} {sp:>8s} "
                      f"{mem:>8s}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(recs, fh, indent=1)


if __name__ == "__main__":
    main()
