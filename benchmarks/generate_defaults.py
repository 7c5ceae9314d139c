"""Generation with the library's defaults (issue 11): is every request's movement usable?

Hand-raising primitive learned with ``MovementPrimitive.learn(demos, human_arm)`` (no component count:
4 per joint, 5 states; synthetic demonstrator), requests on ``humanoid2`` with the elbow limit 2pi/3, and
``generate`` with no delta (0.3) and no other option. Starts/goals are random demonstrations' start/goal plus
Gaussian noise of 0.05 and 0.2 rad, clipped into the limits (``generate_bench.requests``). Reports per noise:

* the boundary values met to 1e-9 rad (of the requests within the limits: all of them, by the clipping),
* how many boxes were widened (``box_scale > 1``) and by how much,
* the status counts; for the "limits_violated" requests an exact LP per violated joint
  (:func:`torchmove.generation.feasible.least_violation`) says whether any movement in the (widened) weight
  box meets the limits: "no movement meets them" vs "missed" (must be 0),
* the median log-likelihood against the training range (min..max of the demonstrations' own scores on the
  demonstrator) and the fraction of requests at or above the training minimum.

Usage: ``OMP_NUM_THREADS=1 python benchmarks/generate_defaults.py [--requests 1000] [--strict-too]``
(or ``python benchmarks/generate_bench.py --defaults``); writes benchmarks/results/generate_defaults.txt.
"""
from __future__ import annotations

import argparse
import math
import pathlib
import sys
import time
import warnings
from collections import Counter

import torch

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from generate_bench import requests  # noqa: E402

NOISES = (0.05, 0.2)
STATUS_ORDER = ("ok", "box_widened", "limits_violated", "start_outside_limits", "goal_outside_limits",
                "via_unreachable", "goal_unreachable", "not_finite")


def setup():
    """The defaults' primitive (hand raise on human_arm), humanoid2, its limits with the elbow <= 2pi/3, and
    the demonstrations (N, M, J)."""
    import torchmove as tm
    demos = tm.data.synthetic("hand_raise")
    prim = tm.MovementPrimitive.learn(demos, tm.robots.load("human_arm"))
    robot = tm.robots.load("humanoid2")
    lim = robot.joint_limits.clone().to(prim.dtype)
    lim[3, 1] = 2 * math.pi / 3
    return prim, robot, lim, demos.resample(prim.M).to_tensor(dtype=prim.dtype)


def measure(prim, robot, lim, q, B: int, noise: float, seed: int = 0, strict_box: bool = False) -> dict:
    """One row: ``generate`` with its defaults on B requests at this noise (rad)."""
    from torchmove.generation import boundary_tol, build_problem, feasibility_tol, generate
    from torchmove.generation.feasible import least_violation

    qs, qg = requests(q, lim, B, seed=seed, noise=noise)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = generate(prim, robot, qs, qg, joint_limits=lim, strict_box=strict_box)
    secs = time.perf_counter() - t0
    dtype = res.q.dtype
    inside = ((qs >= lim[:, 0]) & (qs <= lim[:, 1]) & (qg >= lim[:, 0]) & (qg <= lim[:, 1])).all(-1)
    met = res.boundary_error <= boundary_tol(dtype)
    widened = res.box_scale > 1
    counts = Counter(res.status)
    # the violated requests: does any movement in the (widened) box meet the limits? (exact LP)
    bad = torch.tensor([s == "limits_violated" for s in res.status]).nonzero().flatten()
    missed = 0
    if bad.numel():
        prob = build_problem(prim.basis, qs[bad], qg[bad], lim[:, 0].expand(bad.numel(), -1),
                             lim[:, 1].expand(bad.numel(), -1), 0.3)
        if bool((res.box_scale[bad] > 1).any()):
            prob.box_scale = res.box_scale[bad]
        lv = least_violation(prob).amax(-1)
        missed = int((lv <= feasibility_tol(dtype)).sum())
    train = prim.training_log_likelihood
    ll = res.log_likelihood
    return {"noise": noise, "requests": B, "strict_box": strict_box, "seconds": secs, "inside": int(inside.sum()),
            "met": int((met & inside).sum()), "widened": int(widened.sum()),
            "box_median": float(res.box_scale[widened].median()) if bool(widened.any()) else 1.0,
            "box_max": float(res.box_scale.max()), "status": dict(counts), "violated": int(bad.numel()),
            "missed": missed, "median_ll": float(ll.median()),
            "median_ll_usable": float(ll[[s in ("ok", "box_widened") for s in res.status]].median())
            if any(s in ("ok", "box_widened") for s in res.status) else math.nan,
            "train_min": float(train.min()), "train_max": float(train.max()),
            "at_or_above_min": float((ll >= train.min()).double().mean()),
            "feasible": int(res.feasible.sum())}


def render(rows: list, header: str = "") -> str:
    lines = [header] if header else []
    lines += ["| noise (rad) | box | requests | boundary met to 1e-9 (of those within limits) | widened (median / max "
              "factor) | status counts | limits_violated: no movement in the box meets them / missed | median LL "
              "(all; ok + box_widened) | training range | LL >= training min | s |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        st = ", ".join(f"{k} {r['status'][k]}" for k in STATUS_ORDER if k in r["status"])
        lines.append(
            f"| {r['noise']:g} | {'strict' if r['strict_box'] else 'default'} | {r['requests']} | "
            f"{100 * r['met'] / max(r['inside'], 1):.1f} % ({r['met']} / {r['inside']}) | "
            f"{100 * r['widened'] / r['requests']:.1f} % ({r['box_median']:.3g} / {r['box_max']:.3g}) | {st} | "
            f"{r['violated'] - r['missed']} / {r['missed']} | {r['median_ll']:.1f}; {r['median_ll_usable']:.1f} | "
            f"{r['train_min']:.1f} .. {r['train_max']:.1f} | {100 * r['at_or_above_min']:.1f} % | {r['seconds']:.0f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--requests", type=int, default=1000, help="requests per noise level (default 1000)")
    ap.add_argument("--quick", action="store_true", help="100 requests per noise level")
    ap.add_argument("--strict-too", action="store_true", help="also run with strict_box=True (the box never widened)")
    ap.add_argument("--noise", type=float, nargs="+", default=list(NOISES), help="noise levels (rad; default 0.05 0.2)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(HERE / "results" / "generate_defaults.txt"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    B = 100 if args.quick else args.requests
    prim, robot, lim, q = setup()
    dtype = str(prim.dtype).replace("torch.", "")
    header = (f"command: python {' '.join(sys.argv)}\ntorch {torch.__version__}, {dtype}, "
              f"1 thread; primitive: learn(synthetic hand_raise, human_arm) with no component count -> "
              f"{int(prim.basis.n_components)} components, {prim.hmm.n_states} states; humanoid2, elbow <= 2pi/3; "
              f"generate(..., joint_limits) with no delta")
    rows = []
    for noise in args.noise:
        for strict in ((False, True) if args.strict_too else (False,)):
            rows.append(measure(prim, robot, lim, q, B, noise, seed=args.seed, strict_box=strict))
            print(render(rows[-1:]), flush=True)
    text = render(rows, header)
    pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(args.out).write_text(text + "\n")
    print("\n" + text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
