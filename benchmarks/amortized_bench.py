"""The amortized generator on held-out requests: quality, speed, and as a warm start for generate.

    OMP_NUM_THREADS=1 python benchmarks/amortized_bench.py --checkpoint CKPT                  # ~3-6 min quiet
    OMP_NUM_THREADS=1 python benchmarks/amortized_bench.py --checkpoint CKPT --timing-only    # seconds
    python benchmarks/amortized_bench.py --checkpoint CKPT --timing-only --device cuda --n 100000
    OMP_NUM_THREADS=1 python benchmarks/amortized_bench.py --checkpoint CKPT --robots human_arm,humanoid1,...

Requests: ``--n`` (1,000) per robot, sampled by torchmove.lightning.sample_requests with ``--seed``
(default 10,000: no training or validation seed), clamped to the robot's limits.

Timing protocol (:func:`time_amortized`): ``torch.set_num_threads(--threads)`` (1), the requests already
on the device, 3 warm-up calls, then the median (and min) wall time and the median thread CPU time of ``--repeat`` calls of
``AmortizedGenerator.initial_weights`` (the whole path: interpolation, network, exact projection, offsets),
and separately of the network forward alone (with the interpolation, standardisation and tangent map folded
into its first and last layers) and of the projection alone (on cuda each call is synchronised). Quality and warm start, per robot, on the same requests: torchmove.generate (cold: its
default init), the network alone (median log-likelihood, paired gap, boundary error, weight box, limit
violations), and generate warm-started from the network (``init=model``, so its time includes the
network) with its default steps, with ``steps`` = half of ``--cold-reference`` (28, the issue's
"today") and with ``--refine`` k steps (a fixed number of exact, batched refinement steps), evaluations per
request (``request_steps``) and end-to-end seconds, all in one process.
Prints a JSON object (``--json PATH`` writes it).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))   # this checkout's torchmove

import torch  # noqa: E402

import torchmove as tm  # noqa: E402
from torchmove.lightning import AmortizedGenerator, sample_requests  # noqa: E402
from torchmove.lightning._specs import load_robot  # noqa: E402


def _clock(device):
    def now():
        if torch.device(device).type == "cuda":
            torch.cuda.synchronize()
        return time.perf_counter()
    return now


def _repeat_ms(fn, repeat, now, warmup=3):
    for _ in range(warmup):
        fn()
    ts, cpu = [], []
    for _ in range(repeat):
        c, t = time.thread_time(), now()
        fn()
        ts.append(1e3 * (now() - t))
        cpu.append(1e3 * (time.thread_time() - c))
    # thread CPU time: on a loaded machine the wall clock also counts the time other processes ran
    return {"median_ms": statistics.median(ts), "min_ms": min(ts), "cpu_median_ms": statistics.median(cpu)}


def time_amortized(model, n=1000, device="cpu", repeat=50, seed=10_000, robot=None) -> dict:
    """Milliseconds for ``n`` requests on ``device``: the whole ``initial_weights`` path, the network
    forward alone and the exact projection alone (median and min of ``repeat`` calls after 3 warm-ups)."""
    model = model.to(device).eval()
    rb = model.robot if robot is None else robot
    qs, qg = sample_requests(model.primitive, n, seed=seed, joint_limits=rb.joint_limits.cpu())
    qs, qg = qs.to(device), qg.to(device)
    now = _clock(device)
    out = {"n": n, "device": str(device), "threads": torch.get_num_threads()}
    out["initial_weights"] = _repeat_ms(lambda: model.initial_weights(qs, qg, rb), repeat, now)
    with torch.no_grad():
        # the network with eq. (4)'s interpolation, the tangent map and the standardisation folded in
        out["network_forward"] = _repeat_ms(lambda: model._fused_unprojected(qs, qg, rb), repeat, now)
        y = model._fused_unprojected(qs, qg, rb)
        out["projection"] = _repeat_ms(lambda: model._project_requests(y, qs, qg, masked=True), repeat, now)
        st = model._statics(qs.dtype, qs.device)
        lo, hi, a = st["lo_u"], st["hi_u"], st["a_u"]
        aa = (a * a).sum(-1)
        x_h = y - (((a * y).sum(-1) - (qg - qs - st["dmean"])) / aa)[..., None] * a
        out["box_active_fraction"] = float(((x_h < lo) | (x_h > hi)).any(-1).double().mean())
    out["network_dtype"] = str(model.inference_dtype).replace("torch.", "")
    return out


def _timed(fn):
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


class _Cold:
    """The fields of a cold GenerationResult the comparison needs (also as read from --cold-cache)."""

    def __init__(self, d):
        self.log_likelihood, self.request_steps, self.feasible = d["log_likelihood"], d["request_steps"], d["feasible"]
        self.limit_violation = d["limit_violation"]


def _cold(model, robot, qs, qg, cache, key):
    """generate's optima for the requests (cold: its default init) and their seconds; from/to ``cache``."""
    store = torch.load(cache, weights_only=True) if cache and os.path.exists(cache) else {}
    if key in store and torch.equal(store[key]["q_start"], qs) and torch.equal(store[key]["q_goal"], qg):
        d = store[key]
        return _Cold(d), float(d["seconds"]), True
    res, t = _timed(lambda: tm.generate(model.primitive, robot, qs, qg, delta=model.delta))
    lim = robot.joint_limits.to(res.q)
    viol = torch.maximum((res.q - lim[:, 1]).clamp(min=0), (lim[:, 0] - res.q).clamp(min=0)).amax((-2, -1))
    d = {"q_start": qs, "q_goal": qg, "log_likelihood": res.log_likelihood, "request_steps": res.request_steps,
         "feasible": res.feasible, "limit_violation": viol, "seconds": torch.tensor(t)}
    if cache:
        store[key] = d
        torch.save(store, cache)
    return _Cold(d), t, False


def quality(model, robot, n, seed, cold_reference, warm=True, refine=(), cold_cache=None) -> dict:
    """Cold generate, the network alone and warm-started generate on the same n requests for one robot."""
    prim = model.primitive
    qs, qg = sample_requests(prim, n, seed=seed, joint_limits=robot.joint_limits)
    key = repr((str(model.hparams.get("primitive")), robot.name, n, seed, model.delta))
    cold, t_cold, cached = _cold(model, robot, qs, qg, cold_cache, key)
    ev = model.evaluate(qs, qg, robot)
    low, high = prim.basis.bounds(model.delta)
    box_excess = torch.maximum((ev["weights"] - high).clamp(min=0), (low - ev["weights"]).clamp(min=0)).amax()
    gap = cold.log_likelihood - ev["log_likelihood"]
    out = {
        "robot": robot.name, "n": n,
        "generate": {"median_ll": float(cold.log_likelihood.median()),
                     "mean_evaluations": float(cold.request_steps.float().mean()), "seconds": t_cold,
                     "seconds_from_cache": cached, "feasible": float(cold.feasible.float().mean()),
                     "max_limit_violation": float(cold.limit_violation.max())},
        "amortized": {"median_ll": float(ev["log_likelihood"].median()),
                      "median_ll_minus_generate": float(ev["log_likelihood"].median() - cold.log_likelihood.median()),
                      "median_paired_gap": float(gap.median()), "p90_paired_gap": float(gap.quantile(0.9)),
                      "max_boundary_error": float(ev["boundary_error"].max()), "max_box_excess": float(box_excess),
                      "feasible": float(ev["feasible"].float().mean()),
                      "n_limit_violations_over_1e-4_rad": int((ev["limit_violation"] > 1e-4).sum()),
                      "max_limit_violation": float(ev["limit_violation"].max())},
    }
    cap = max(1, int(cold_reference // 2))
    runs = ((("warm", {}), ("warm_capped", {"steps": cap})) if warm else ()) + tuple(
        (f"refined_{k}", {"steps": k}) for k in refine)
    for name, kw in runs:
        res, t = _timed(lambda: tm.generate(prim, robot, qs, qg, delta=model.delta, init=model, **kw))
        d = res.log_likelihood - cold.log_likelihood
        out[name] = {"steps": kw.get("steps"), "median_ll": float(res.log_likelihood.median()),
                     "mean_evaluations": float(res.request_steps.float().mean()), "seconds": t,
                     "speedup_vs_cold": t_cold / t,
                     "median_paired_diff_to_cold": float(d.median()), "p10_paired_diff_to_cold": float(d.quantile(0.1)),
                     "feasible": float(res.feasible.float().mean())}
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--robots", default=None, help="comma-separated bundled robots (default: the network's robot)")
    p.add_argument("--n", type=int, default=1000)
    p.add_argument("--seed", type=int, default=10_000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeat", type=int, default=50)
    p.add_argument("--device", default="cpu")
    p.add_argument("--cold-reference", type=float, default=28.0,
                   help="evaluations per request of today's cold generate (the warm cap is half of it)")
    p.add_argument("--timing-only", action="store_true")
    p.add_argument("--no-warm", action="store_true", help="skip the warm-started generate runs")
    p.add_argument("--refine", default="2,4", help="comma-separated k: generate(init=model, steps=k) (exact refinement)")
    p.add_argument("--json", default=None)
    p.add_argument("--cold-cache", default=None,
                   help="a .pt file of generate's cold results per (robot, n, seed): read if there, else written "
                        "(the cold seconds are then the cached run's)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    model = AmortizedGenerator.load_from_checkpoint(args.checkpoint, map_location="cpu").eval()
    dt = "float64" if model.primitive.dtype == torch.float64 else "float32"
    robots = [model.robot] if args.robots is None else [load_robot(r, dt) for r in args.robots.split(",")]
    out = {"timing": time_amortized(model, args.n, args.device, args.repeat, args.seed, robots[0])}
    model = model.to("cpu")
    if not args.timing_only:
        out["quality"] = [quality(model, rb, args.n, args.seed, args.cold_reference, not args.no_warm,
                                  [int(k) for k in args.refine.split(",") if k], args.cold_cache) for rb in robots]
    print(json.dumps(out, indent=1))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return out


if __name__ == "__main__":
    main()
