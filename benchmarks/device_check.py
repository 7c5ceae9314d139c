"""Device check: the whole pipeline on an accelerator against the CPU, in one short run.

    python benchmarks/device_check.py                 # CUDA if available, else says so and checks the CPU path
    python benchmarks/device_check.py --device cpu    # the same script on the CPU (smoke test)

For a session that is lent a GPU: FK (float64/float32), HMM log_prob and its gradient, and generate()
with both methods (quasi-Newton and Adam) at B = 1,000 / 10,000 / 100,000 (float32 and float64) on the
device, timed (CUDA-synchronised), the smallest B also on the CPU and compared (median log-likelihood).
Prints one table; exits non-zero if a device result disagrees with the CPU. A size whose time, projected
from the previous size, would overrun ``--budget`` seconds is skipped (and says so), so that the run fits a
15-minute device lease with room for a rerun.

    python benchmarks/device_check.py --device cpu --sizes 20,50 --budget 120   # CPU smoke test (~2 min)
"""
from __future__ import annotations

import argparse
import os
import sys
import time
import warnings

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

import torchmove as tm  # noqa: E402


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device, reps=3):
    out = fn()
    _sync(device)
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        _sync(device)
        ts.append(time.perf_counter() - t0)
    return out, sorted(ts)[len(ts) // 2]


def timed_once(fn, device):
    """One call, timed (no warm-up: generate() calls are warmed up once per dtype and method)."""
    _sync(device)
    t0 = time.perf_counter()
    out = fn()
    _sync(device)
    return out, time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--quick", action="store_true", help="B = 1,000 only")
    ap.add_argument("--sizes", default="1000,10000,100000", help="generate() batch sizes (comma-separated)")
    ap.add_argument("--methods", default="quasi-newton,adam", help="generate() methods (comma-separated)")
    ap.add_argument("--budget", type=float, default=240.0, help="seconds for the generate() part in all")
    args = ap.parse_args(argv)
    sizes = [int(x) for x in args.sizes.split(",")][:1 if args.quick else None]
    methods = args.methods.split(",")
    device = torch.device(args.device)
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, device {device}"
          + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else ""))
    ok = True
    rows = []

    def check(name, dev_val, cpu_val, tol, t_dev, t_cpu):
        nonlocal ok
        err = float((dev_val.detach().double().cpu() - cpu_val.detach().double()).abs().max())
        good = err <= tol
        ok &= good
        rows.append((name, err, tol, t_dev, t_cpu, "ok" if good else "MISMATCH"))

    demos = tm.data.synthetic("hand_raise", n=50, seed=0)
    prim = tm.MovementPrimitive.learn(demos, tm.robots.load("human_arm"), n_states=5, n_components=4)
    q = demos.to_tensor()

    for dtype, tol, rtol in ((torch.float64, 1e-12, 1e-9), (torch.float32, 1e-5, 2e-4)):
        robot_c = tm.robots.load("humanoid2", dtype=dtype)
        robot_d = robot_c.to(device=device)
        x = (torch.rand(100_000, 4, dtype=torch.float64) * 2 - 1).to(dtype)
        p_cpu, t_cpu = timed(lambda: robot_c.fk(x), torch.device("cpu"))
        p_dev, t_dev = timed(lambda: robot_d.fk(x.to(device)), device)
        check(f"fk 1e5 {str(dtype)[6:]}", p_dev, p_cpu, tol, t_dev, t_cpu)

        prim_c = prim.to(dtype=dtype)
        prim_d = prim_c.to(device)
        feats = robot_c.task_features(q.to(dtype).repeat(200, 1, 1), prim.duration)  # (10000, 100, 6)
        ll_cpu, t_cpu = timed(lambda: prim_c.hmm.log_prob(feats), torch.device("cpu"))
        ll_dev, t_dev = timed(lambda: prim_d.hmm.log_prob(feats.to(device)), device)
        check(f"hmm log_prob 1e4 {str(dtype)[6:]}", ll_dev, ll_cpu, rtol * float(ll_cpu.abs().max()), t_dev, t_cpu)

        def grad(h, f):
            f = f.clone().requires_grad_(True)
            h.log_prob(f).sum().backward()
            return f.grad
        g_cpu, t_cpu = timed(lambda: grad(prim_c.hmm, feats), torch.device("cpu"))
        g_dev, t_dev = timed(lambda: grad(prim_d.hmm, feats.to(device)), device)
        check(f"hmm grad 1e4 {str(dtype)[6:]}", g_dev, g_cpu, rtol * float(g_cpu.abs().max()), t_dev, t_cpu)

    t_start = time.perf_counter()
    for dtype in (torch.float64, torch.float32):
        robot_c = tm.robots.load("humanoid2", dtype=dtype)
        robot_d = robot_c.to(device=device)
        prim_c = prim.to(dtype=dtype)
        prim_d = prim_c.to(device)
        for method in methods:
            with warnings.catch_warnings():   # warm-up (CUDA context, kernels) outside the timings
                warnings.simplefilter("ignore")
                tm.generate(prim_d, robot_d, q[:4, 0].to(dtype).to(device), q[:4, -1].to(dtype).to(device),
                            method=method, steps=5)
            last = None                                   # (B, seconds) of the previous size
            for B in sizes:
                left = args.budget - (time.perf_counter() - t_start)
                if last is not None and last[1] * B / last[0] > left / 2:
                    rows.append((f"  generate {method} B={B} {str(dtype)[6:]}: skipped (budget)", float("nan"),
                                 float("nan"), float("nan"), float("nan"), ""))
                    continue
                g = torch.Generator().manual_seed(B)
                idx = torch.randint(0, q.shape[0], (B,), generator=g)
                qs, qg = q[idx, 0].to(dtype), q[idx, -1].to(dtype)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    r_dev, t_dev = timed_once(lambda: tm.generate(prim_d, robot_d, qs.to(device), qg.to(device),
                                                                  method=method), device)
                    if B == sizes[0]:
                        r_cpu, t_cpu = timed_once(lambda: tm.generate(prim_c, robot_c, qs, qg, method=method),
                                                  torch.device("cpu"))
                        check(f"generate {method} B={B} {str(dtype)[6:]} (median LL)", r_dev.log_likelihood.median(),
                              r_cpu.log_likelihood.median(), 0.5, t_dev, t_cpu)
                    else:
                        t_cpu = float("nan")
                last = (B, t_dev)
                feas = float(r_dev.feasible.double().mean())
                bnd = float(r_dev.boundary_error.max())
                st = float(r_dev.request_steps.double().mean())
                rows.append((f"  {method} B={B} {str(dtype)[6:]}: feas {feas:.3f}, steps {st:.0f}, bnd {bnd:.0e}",
                             float("nan"), float("nan"), t_dev, t_cpu, f"{1e6 * t_dev / B:.0f} us/request"))

    ok &= amortized_rows(prim, device, rows, quick=args.quick)
    print(f"{'check':<44} {'max |dev-cpu|':>14} {'tol':>9} {'device s':>9} {'cpu s':>9}")
    for name, err, tol, t_dev, t_cpu, flag in rows:
        print(f"{name:<44} {err:>14.2e} {tol:>9.1e} {t_dev:>9.4f} {t_cpu:>9.4f}  {flag}")
    print("all device results agree with the CPU" if ok else "SOME DEVICE RESULTS DISAGREE")
    return 0 if ok else 1


def amortized_rows(prim, device, rows, quick=False) -> bool:
    """The amortized generator (tm.lightning) on the device against the CPU: weights of 1,000 requests
    (float32 network, float64 projection) and the time per batch of 1,000 / 100,000 requests (whole path,
    network alone, projection alone; benchmarks/amortized_bench.py's protocol). A trained checkpoint from
    $TORCHMOVE_AMORTIZED_CKPT, else a randomly initialised network on ``prim``. Appends to ``rows``."""
    from benchmarks.amortized_bench import time_amortized
    from torchmove.lightning import AmortizedGenerator, sample_requests

    ckpt = os.environ.get("TORCHMOVE_AMORTIZED_CKPT")
    if ckpt:
        model = AmortizedGenerator.load_from_checkpoint(ckpt, map_location="cpu").eval()
    else:
        model = AmortizedGenerator(prim.to(torch.float64), "humanoid2", hidden=256).eval()
        g = torch.Generator().manual_seed(0)
        with torch.no_grad():
            for prm in model.net.parameters():
                prm.copy_(0.1 * torch.randn(prm.shape, generator=g, dtype=prm.dtype))
    qs, qg = sample_requests(model.primitive, 1000, seed=10_000, joint_limits=model.robot.joint_limits)
    w_cpu, t_cpu = timed(lambda: model.initial_weights(qs, qg), torch.device("cpu"))
    model = model.to(device)
    w_dev, t_dev = timed(lambda: model.initial_weights(qs.to(device), qg.to(device)), device)
    err = float((w_dev.cpu() - w_cpu).abs().max())
    good = err <= 1e-4
    rows.append(("amortized initial_weights B=1000", err, 1e-4, t_dev, t_cpu, "ok" if good else "MISMATCH"))
    for n in ((1000,) if quick else (1000, 100_000)):
        t = time_amortized(model, n, device, repeat=20, robot=model.robot)
        rows.append((f"  amortized B={n}: net {t['network_forward']['median_ms']:.2f} ms, "
                     f"proj {t['projection']['median_ms']:.2f} ms", float("nan"), float("nan"),
                     t["initial_weights"]["median_ms"] / 1e3, float("nan"), ""))
    return good


if __name__ == "__main__":
    sys.exit(main())
