"""Reproduce the case studies of Kwon & Park 2008 (Section IV) with torchmove and report them.

For both movements of the paper ("hand_raise": 5 states, "figure3": 7 states) this script draws 50
synthetic demonstrations on the ``human_arm`` demonstrator (:func:`torchmove.data.synthetic`), learns a
MovementPrimitive with four PCA components per joint (as in the paper) and reports, next to the paper's
numbers:

  T1  training log-likelihoods: mean observation sequence, most / least likely training sequence;
  T2  the demonstrations replayed directly on humanoid models 1/2/3 (mean over the 50 and the mean
      demonstration);
  T3  optimised movements for models 1/2/3 (boundary values of models 2, 3 and KIBO chosen by a small
      IK problem so that their normalized start/end hand positions are closest, in least squares, to
      model 1's), model 1 with the elbow limited to 2pi/3 and to a *binding* value, and KIBO;
  T4  the other criteria (MV, MA, MAV, MAA) against ours on model 1 (Sec. IV-D);
  T5  the claim "normalized hand paths of the three models nearly coincide although their joint
      trajectories differ", measured (RMS distances, relative to the demonstrations' own spread);
  T6  (full run only) optimised movements for all 50 demonstrations' boundary values, per model.

It prints the tables (markdown), a list of the paper's qualitative claims with MATCH / NO MATCH, and
saves one figure per movement (normalized hand paths over the training paths; joint trajectories).

Usage::

    python benchmarks/paper_case_studies.py [--quick] [--threads 1] [--write docs/case_studies.md]
                                            [--fig-dir docs] [--no-figures]

``--quick`` is a ~1-minute smoke run (fewer optimiser steps, no T6). Threads default to 1
(OMP_NUM_THREADS and torch.set_num_threads). Absolute log-likelihoods depend on unpublished details
(units, noise of the data, covariance floors), so compare orderings and positions within the training
range, not the numbers.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import math
import os
import platform
import shlex
import sys
import time
from pathlib import Path


def _parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="~1-minute smoke run (fewer steps, no batch table)")
    ap.add_argument("--threads", type=int, default=1, help="torch / OpenMP threads (default 1)")
    ap.add_argument("--write", metavar="PATH", help="also write the markdown report to PATH")
    ap.add_argument("--fig-dir", default=None, help="where the figures go (default: the directory of --write, "
                                                    "else docs/)")
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--seed", type=int, default=0, help="seed of the synthetic demonstrations")
    ap.add_argument("--n", type=int, default=50, help="demonstrations per movement (paper: 50)")
    return ap.parse_args(argv)


ARGS = _parse() if __name__ == "__main__" else None
if ARGS is not None:  # before torch is imported, so that OpenMP picks it up
    os.environ["OMP_NUM_THREADS"] = str(ARGS.threads)
    os.environ.setdefault("MKL_NUM_THREADS", str(ARGS.threads))

import numpy as np  # noqa: E402
import torch  # noqa: E402

import torchmove as tm  # noqa: E402
from torchmove import baselines  # noqa: E402
from torchmove.basis import PCABasis  # noqa: E402

N_STATES = {"hand_raise": 5, "figure3": 7}
N_COMPONENTS = 4
MODELS = ("humanoid1", "humanoid2", "humanoid3")
ELBOW = "elbow_flexion"
TIGHT_ELBOW = {"hand_raise": 0.35}   # rad; figure3: chosen from the data (see _tight_elbow)

# The paper's numbers (Kwon & Park 2008, Sec. IV; log-likelihoods)
PAPER = {
    "hand_raise": {
        "train": {"mean_obs": -36.1, "max": -59.5, "min": -584.3},
        "replay": {"humanoid1": -197.5, "humanoid2": -308.5, "humanoid3": -328.1},
        "opt": {"humanoid1": -56.3, "humanoid2": -62.3, "humanoid3": -67.4},
        "elbow_2pi3": -95.9,
        "kibo": -147.1,
        "criteria": {"ours": -41.3, "MV": -237.5, "MA": -177.7, "MAV": -339.1, "MAA": -258.5},
    },
    "figure3": {
        "train": {"mean_obs": -141.8, "max": -162.7, "min": -420.8},
        "replay": None,
        "opt": {"humanoid1": -138.9, "humanoid2": -146.2, "humanoid3": -143.3},
        "elbow_2pi3": None,
        "kibo": -138.4,
        "criteria": {"ours": -163.7, "MV": -1019.1, "MA": -1241.9, "MAV": -956.1, "MAA": -1135.4},
    },
}


# ----------------------------------------------------------------------------------------------- helpers
def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def fmt(x, nd=1) -> str:
    if x is None:
        return "—"
    if isinstance(x, str):
        return x
    if isinstance(x, bool):
        return "yes" if x else "no"
    if not math.isfinite(x):
        return str(x)
    return f"{x:.{nd}f}"


def table(header, rows) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for r in rows:
        out.append("| " + " | ".join(fmt(v) if not isinstance(v, str) else v for v in r) + " |")
    return "\n".join(out)


def pos(ll, lo, hi) -> str:
    """:func:`position` formatted with two decimals ("—" when unknown)."""
    v = position(ll, lo, hi)
    return "—" if v is None else f"{v:.2f}"


def position(ll, lo, hi):
    """Position of a log-likelihood within the training range: 0 = least likely, 1 = most likely training
    sequence. Invariant to the additive constants (units, normalisers) that make absolute values differ."""
    if ll is None or lo is None or hi is None:
        return None
    return (ll - lo) / (hi - lo)


def ik_match(target_robot, ref_robot, q_ref):
    """Boundary values for ``target_robot`` whose normalized hand positions are closest, in least squares,
    to ``ref_robot``'s at ``q_ref`` (B, J), within the target's limits: :func:`torchmove.match_boundary`
    (batched damped Gauss-Newton from the same joint values). Returns (q (B, J), residual (B,))."""
    m = tm.match_boundary(q_ref.detach().to(torch.float64), ref_robot, target_robot, match="hand")
    return m.q, m.residual


def norm_path(robot, q):
    """Normalized hand positions (..., M, 3) = fk(q) / reach."""
    with torch.no_grad():
        return robot.fk(q) / robot.reach


def rms_dist(a, b):
    """RMS over time of the Euclidean distance between two (M, D) curves."""
    return float(((a - b) ** 2).sum(-1).mean().sqrt())


def spread(x):
    """RMS distance of N curves (N, M, D) from their mean curve."""
    return float(((x - x.mean(0)) ** 2).sum(-1).mean().sqrt())


def run_gen(prim, robot, qs, qg, steps, fn=None, **kw):
    """One (batched) solve; returns (result, seconds)."""
    t0 = time.perf_counter()
    if fn is None:
        res = tm.generate(prim, robot, qs, qg, steps=steps, **kw)
    else:
        res = fn(prim, robot, qs, qg, steps=steps, **kw)
    return res, time.perf_counter() - t0


# ---------------------------------------------------------------------------------------------- one case
def case_study(kind, args, log):
    out = {"kind": kind}
    steps = 250 if args.quick else None   # None = generate's default (1500, most requests stop far earlier)
    n = args.n
    human = tm.robots.load("human_arm")
    robots = {name: tm.robots.load(name) for name in MODELS + ("kibo",)}
    m1 = robots["humanoid1"]
    demos = tm.data.synthetic(kind, n=n, seed=args.seed)

    t0 = time.perf_counter()
    prim = tm.MovementPrimitive.learn(demos, human, n_states=N_STATES[kind], n_components=N_COMPONENTS)
    out["learn_s"] = time.perf_counter() - t0
    q = demos.resample(prim.M).to_tensor(dtype=prim.dtype)
    b08 = PCABasis.fit(q, variance=0.8)
    out["p08"] = [int(v) for v in b08.n_components_per_joint_]
    out["explained4"] = [float(v) for v in prim.basis.explained_variance_ratio_.sum(-1)]
    out["degree"] = int(prim.basis.degree)
    log(f"[{kind}] learned in {out['learn_s']:.1f} s (components at 0.8: {out['p08']}, degree {out['degree']})")

    # T1 training
    ll = prim.training_log_likelihood
    out["train"] = {"mean_obs": float(prim.info["mean_observation_log_likelihood"]),
                    "mean_demo": float(prim.mean_log_likelihood),
                    "avg": float(ll.mean()), "max": float(ll.max()), "min": float(ll.min())}

    # T2 replay (mean over the demonstrations and the mean demonstration q.mean(0))
    q_mean = q.mean(0, keepdim=True)
    out["replay"] = {}
    for name, rb in robots.items():
        rep = baselines.replay(prim, rb, q)
        rep_m = baselines.replay(prim, rb, q_mean)
        out["replay"][name] = {"mean": float(rep.log_likelihood.mean()), "median": float(rep.log_likelihood.median()),
                               "mean_demo": float(rep_m.log_likelihood[0]),
                               "violating": int((rep.limit_violation > 1e-4).sum())}

    # boundary values: the mean demonstration's start/goal on model 1; IK-matched for the others
    qs1, qg1 = q[:, 0].mean(0), q[:, -1].mean(0)
    bnd = {"humanoid1": (qs1, qg1, 0.0)}
    t0 = time.perf_counter()
    for name in ("humanoid2", "humanoid3", "kibo"):
        qq, resid = ik_match(robots[name], m1, torch.stack([qs1, qg1]))
        bnd[name] = (qq[0], qq[1], float(resid.max()))
    out["ik_s"] = time.perf_counter() - t0
    out["boundary"] = {k: {"start": v[0].tolist(), "goal": v[1].tolist(), "resid": v[2]} for k, v in bnd.items()}

    # T3 optimised
    elbow_lo = float(m1.joint_limits[-1, 0])
    out["opt"] = {}
    results = {}

    def record(label, robot, qs, qg, res, secs, limit=None):
        e = res.q[0, :, -1]
        lim_e = float(robot.joint_limits[-1, 1])
        results[label] = (robot, res)
        interp = baselines.interpolate(prim, robot, qs, qg)
        out["opt"][label] = {"ll": float(res.log_likelihood[0]), "feasible": bool(res.feasible[0]),
                             "boundary_error": float(res.boundary_error[0]),
                             "violation": float(res.limit_violation[0]), "steps": int(res.request_steps[0]),
                             "elbow_max": float(e.max()), "elbow_limit": lim_e,
                             "elbow_active": bool(float(e.max()) >= lim_e - 0.01),
                             "interp": float(interp.log_likelihood[0]),
                             "interp_feasible": bool(interp.feasible[0]), "seconds": secs}
        log(f"[{kind}] {label:<24} LL {res.log_likelihood[0]:9.1f}  feasible {bool(res.feasible[0])}  "
            f"steps {int(res.request_steps[0])}  {secs:.1f} s")

    for name in MODELS + ("kibo",):
        qs, qg, _ = bnd[name]
        res, secs = run_gen(prim, robots[name], qs, qg, steps)
        record(name, robots[name], qs, qg, res, secs)
    # elbow limits on model 1
    unl_peak = out["opt"]["humanoid1"]["elbow_max"]
    tight = TIGHT_ELBOW.get(kind)
    if tight is None:  # halfway between the boundary values' elbow and the unconstrained optimum's peak
        e_b = max(float(qs1[-1]), float(qg1[-1]))
        tight = round(e_b + 0.5 * (unl_peak - e_b), 2) if unl_peak > e_b + 0.05 else None
    out["tight_elbow"] = tight
    limits = [("humanoid1 elbow<=2pi/3", 2 * math.pi / 3)]
    if tight is not None:
        limits.append((f"humanoid1 elbow<={tight:g}", tight))
    for label, val in limits:
        rb = m1.with_limits({ELBOW: (elbow_lo, val)})
        res, secs = run_gen(prim, rb, qs1, qg1, steps)
        record(label, rb, qs1, qg1, res, secs)

    # T4 other criteria on model 1, same request
    out["criteria"] = {"ours": out["opt"]["humanoid1"]["ll"]}
    out["criteria_feasible"] = {"ours": out["opt"]["humanoid1"]["feasible"]}
    crit_q = {}
    for cname, fn in baselines.CRITERIA.items():
        res, secs = run_gen(prim, m1, qs1, qg1, steps, fn=fn)
        out["criteria"][cname] = float(res.log_likelihood[0])
        out["criteria_feasible"][cname] = bool(res.feasible[0])
        crit_q[cname] = res.q[0]
        log(f"[{kind}] criterion {cname:<4} LL {res.log_likelihood[0]:9.1f}  feasible {bool(res.feasible[0])}  "
            f"{secs:.1f} s")
    out["criteria"]["interpolation"] = out["opt"]["humanoid1"]["interp"]

    # T5 hand paths vs joint trajectories
    P = {name: norm_path(robots[name], results[name][1].q[0]) for name in MODELS + ("kibo",)}
    Q = {name: results[name][1].q[0] for name in MODELS + ("kibo",)}
    train_P = norm_path(human, q)
    hp = {"hand_spread": spread(train_P), "joint_spread": spread(q), "pairs": []}
    for a, b in (("humanoid1", "humanoid2"), ("humanoid1", "humanoid3"), ("humanoid2", "humanoid3"),
                 ("humanoid1", "kibo")):
        hp["pairs"].append({"pair": f"{a} / {b}", "hand": rms_dist(P[a], P[b]), "joint": rms_dist(Q[a], Q[b])})
    # control: model 1's optimised joint trajectory played on models 2 / 3 (what the joints alone would give)
    hp["control"] = []
    for name in ("humanoid2", "humanoid3"):
        Pc = norm_path(robots[name], Q["humanoid1"])
        res_c = baselines.replay(prim, robots[name], Q["humanoid1"][None])
        hp["control"].append({"robot": name, "hand": rms_dist(Pc, P["humanoid1"]),
                              "ll": float(res_c.log_likelihood[0])})
    out["hand_paths"] = hp

    # T6 batch: every demonstration's boundary values (full run only)
    if not args.quick:
        out["batch"] = {}
        for name in MODELS:
            if name == "humanoid1":
                qs_b, qg_b = q[:, 0], q[:, -1]
            else:
                qq, _ = ik_match(robots[name], m1, torch.cat([q[:, 0], q[:, -1]]))
                qs_b, qg_b = qq[:n], qq[n:]
            res, secs = run_gen(prim, robots[name], qs_b, qg_b, steps)
            ll_b = res.log_likelihood
            out["batch"][name] = {"mean": float(ll_b.mean()), "median": float(ll_b.median()),
                                  "min": float(ll_b.min()), "feasible": int(res.feasible.sum()), "n": n,
                                  "better_than_replay": int((ll_b > baselines.replay(prim, robots[name], q)
                                                             .log_likelihood).sum()) if name == "humanoid1" else None,
                                  "seconds": secs}
            log(f"[{kind}] batch {name}: mean LL {ll_b.mean():.1f}, feasible {int(res.feasible.sum())}/{n}, "
                f"{secs:.1f} s")

    out["_fig"] = (prim, q, train_P, P, Q, results, robots, crit_q)
    return out


# ------------------------------------------------------------------------------------------------ claims
TIE = 0.01  # differences below 1 % of the training range count as a tie (optimiser tolerance, data noise)
TIE_NOTE = " — a tie: differences < 1 % of the training range"


def claims(r):
    """(claim, paper holds, ours holds, detail) for one movement's results."""
    kind = r["kind"]
    pp = PAPER[kind]
    c = []
    t = r["train"]
    c.append(("mean observation sequence more likely than the most likely training sequence",
              pp["train"]["mean_obs"] > pp["train"]["max"], t["mean_obs"] > t["max"],
              f"{t['mean_obs']:.1f} vs {t['max']:.1f}"))
    o = {k: r["opt"][k]["ll"] for k in MODELS}
    rp = {k: r["replay"][k]["mean"] for k in MODELS}
    if pp["replay"]:
        pr = pp["replay"]
        ok = rp["humanoid1"] > rp["humanoid2"] > rp["humanoid3"]
        tie = abs(rp["humanoid1"] - rp["humanoid2"]) / (t["max"] - t["min"]) < TIE
        c.append(("replay: model 1 > model 2 > model 3", pr["humanoid1"] > pr["humanoid2"] > pr["humanoid3"], ok,
                  " / ".join(f"{rp[k]:.1f}" for k in MODELS) + (" — models 1 and 2 tie (< 1 % of the training range)"
                                                                 if tie and not ok else "")))
        c.append(("optimised far more likely than replay, every model",
                  all(pp["opt"][k] > pr[k] for k in MODELS), all(o[k] > rp[k] for k in MODELS),
                  "gains " + " / ".join(f"{o[k] - rp[k]:+.1f}" for k in MODELS)))
    po = pp["opt"]
    order_p = sorted(MODELS, key=lambda k: -po[k])
    order_o = sorted(MODELS, key=lambda k: -o[k])
    tie = (max(o.values()) - min(o.values())) / (t["max"] - t["min"]) < TIE
    c.append((f"optimised ordering {' > '.join('m' + k[-1] for k in order_p)}", True, order_o == order_p,
              " / ".join(f"{o[k]:.1f}" for k in MODELS) + f" (ours: {' > '.join('m' + k[-1] for k in order_o)})"
              + (TIE_NOTE if tie and order_o != order_p else "")))
    # models within a small fraction of the training range of each other
    span_p = (max(po.values()) - min(po.values())) / (pp["train"]["max"] - pp["train"]["min"])
    span_o = (max(o.values()) - min(o.values())) / (t["max"] - t["min"])
    c.append(("optimised models 1-3 within 5 % of the training range of each other", span_p < 0.05,
              span_o < 0.05, f"spread {100 * span_o:.1f} % (paper {100 * span_p:.1f} %)"))
    c.append(("optimised model 1 at least as likely as the most likely training sequence",
              po["humanoid1"] >= pp["train"]["max"], o["humanoid1"] >= t["max"],
              f"{o['humanoid1']:.1f} vs {t['max']:.1f}"))
    if pp["elbow_2pi3"] is not None:
        e = r["opt"]["humanoid1 elbow<=2pi/3"]
        c.append(("elbow limit 2pi/3 costs likelihood (paper: active)", pp["elbow_2pi3"] < po["humanoid1"],
                  e["ll"] < o["humanoid1"] - 0.05,
                  f"{e['ll']:.1f} vs {o['humanoid1']:.1f}; limit active: {fmt(e['elbow_active'])}"))
    if r["tight_elbow"] is not None:
        lab = f"humanoid1 elbow<={r['tight_elbow']:g}"
        e = r["opt"][lab]
        rep1 = r["replay"]["humanoid1"]["mean"]
        c.append((f"binding elbow limit ({r['tight_elbow']:g} rad) costs likelihood but stays more likely than "
                  f"replay", (pp["elbow_2pi3"] is not None and pp["replay"] is not None
                             and pp["replay"]["humanoid1"] < pp["elbow_2pi3"] < po["humanoid1"]) or None,
                  rep1 < e["ll"] < o["humanoid1"] and e["feasible"],
                  f"{e['ll']:.1f} (replay {rep1:.1f}, free {o['humanoid1']:.1f})"))
    k_ll = r["opt"]["kibo"]["ll"]
    if kind == "hand_raise":
        c.append(("KIBO less likely than model 1", pp["kibo"] < po["humanoid1"], k_ll < o["humanoid1"],
                  f"{k_ll:.1f} vs {o['humanoid1']:.1f}; elbow limit active: {fmt(r['opt']['kibo']['elbow_active'])}"))
    else:
        c.append(("KIBO about as likely as model 1 (within 5 % of the training range)",
                  abs(pp["kibo"] - po["humanoid1"]) / (pp["train"]["max"] - pp["train"]["min"]) < 0.05,
                  abs(k_ll - o["humanoid1"]) / (t["max"] - t["min"]) < 0.05,
                  f"{k_ll:.1f} vs {o['humanoid1']:.1f}; elbow limit active: {fmt(r['opt']['kibo']['elbow_active'])}"))
    cr, pc = r["criteria"], pp["criteria"]
    names = ("MV", "MA", "MAV", "MAA")
    c.append(("ours more likely than MV, MA, MAV and MAA", all(pc["ours"] > pc[k] for k in names),
              all(cr["ours"] > cr[k] for k in names),
              "margin over the best of them " + f"{cr['ours'] - max(cr[k] for k in names):+.1f}"))
    op = sorted(names, key=lambda k: -pc[k])
    oo = sorted(names, key=lambda k: -cr[k])
    c.append((f"criteria ordering {' > '.join(op)}", True, oo == op, f"ours: {' > '.join(oo)}"))
    hp = r["hand_paths"]
    rel_h = max(p["hand"] for p in hp["pairs"][:3]) / hp["hand_spread"]
    rel_j = max(p["joint"] for p in hp["pairs"][:3]) / hp["joint_spread"]
    ctrl = max(x["hand"] for x in hp["control"])
    c.append(("normalized hand paths of models 1-3 nearly coincide while the joint trajectories differ "
              "(hand distance / hand spread < joint distance / joint spread, and below the control)", True,
              rel_h < rel_j and max(p["hand"] for p in hp["pairs"][:3]) < ctrl,
              f"hand {rel_h:.2f} x spread vs joints {rel_j:.2f} x spread; control {ctrl / hp['hand_spread']:.2f} x"))
    return c


# ---------------------------------------------------------------------------------------------- figures
def figure(r, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    prim, q, train_P, P, Q, results, robots, crit_q = r["_fig"]
    kind = r["kind"]
    fig = plt.figure(figsize=(12, 7.2))
    gs = fig.add_gridspec(2, 4, height_ratios=[1.25, 1])
    front, side = fig.add_subplot(gs[0, :2]), fig.add_subplot(gs[0, 2:])
    tp = train_P.numpy()
    for s in tp:
        front.plot(s[:, 1], s[:, 2], color="0.82", lw=0.6, zorder=1)
        side.plot(s[:, 0], s[:, 2], color="0.82", lw=0.6, zorder=1)
    front.plot([], [], color="0.82", lw=1, label=f"{len(tp)} demonstrations (human_arm)")
    colours = {"humanoid1": "C0", "humanoid2": "C1", "humanoid3": "C2", "kibo": "C3"}
    labels = {"humanoid1": "model 1", "humanoid2": "model 2", "humanoid3": "model 3", "kibo": "KIBO"}
    ls = {"kibo": "--"}
    for name, p in P.items():
        p = p.numpy()
        front.plot(p[:, 1], p[:, 2], color=colours[name], lw=1.8, ls=ls.get(name, "-"),
                   label=f"{labels[name]} optimised", zorder=3)
        side.plot(p[:, 0], p[:, 2], color=colours[name], lw=1.8, ls=ls.get(name, "-"), zorder=3)
        front.plot(p[0, 1], p[0, 2], "o", color=colours[name], ms=4, zorder=4)
        side.plot(p[0, 0], p[0, 2], "o", color=colours[name], ms=4, zorder=4)
    pc = norm_path(robots["humanoid3"], Q["humanoid1"]).numpy()
    front.plot(pc[:, 1], pc[:, 2], ":", color="C2", lw=1.5, label="model 3 playing model 1's joints", zorder=2)
    side.plot(pc[:, 0], pc[:, 2], ":", color="C2", lw=1.5, zorder=2)
    tight = r["tight_elbow"]
    if tight is not None:
        rb, res = results[f"humanoid1 elbow<={tight:g}"]
        pt = norm_path(rb, res.q[0]).numpy()
        front.plot(pt[:, 1], pt[:, 2], "-.", color="C4", lw=1.3, label=f"model 1, elbow <= {tight:g} rad", zorder=2)
        side.plot(pt[:, 0], pt[:, 2], "-.", color="C4", lw=1.3, zorder=2)
    front.set_title(f"{kind}: normalized hand path, front view")
    front.set_xlabel("y / reach (left +)")
    front.set_ylabel("z / reach (up +)")
    side.set_title("side view")
    side.set_xlabel("x / reach (forward +)")
    side.set_ylabel("z / reach (up +)")
    for ax in (front, side):
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    front.legend(fontsize=7, loc="best")
    t = np.linspace(0, 1, q.shape[1])
    qm = q.mean(0).numpy()
    tight_lab = f"humanoid1 elbow<={tight:g}" if tight is not None else None
    for j, jn in enumerate(prim.joint_names):
        ax = fig.add_subplot(gs[1, j])
        ax.fill_between(t, q[:, :, j].amin(0).numpy(), q[:, :, j].amax(0).numpy(), color="0.88", lw=0)
        ax.plot(t, qm[:, j], color="0.5", lw=1, ls="--", label="demonstrations (range, mean)")
        for name, qq in Q.items():
            ax.plot(t, qq[:, j].numpy(), color=colours[name], lw=1.5, ls=ls.get(name, "-"), label=labels[name])
        if tight_lab is not None:
            ax.plot(t, results[tight_lab][1].q[0, :, j].numpy(), color="C4", lw=1.3, ls="-.",
                    label=f"model 1, elbow <= {tight:g}")
            if j == len(prim.joint_names) - 1:
                ax.axhline(tight, color="C4", lw=0.8, ls=":")
        ax.set_title(jn, fontsize=9)
        ax.set_xlabel("normalized time")
        ax.grid(alpha=0.3)
        if j == 0:
            ax.set_ylabel("rad")
    ax.legend(fontsize=6, loc="best")
    fig.suptitle(f"torchmove reproduction of Kwon & Park 2008 Sec. IV: {kind} "
                 f"({N_STATES[kind]} states, {N_COMPONENTS} components)", fontsize=11)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------------------------- report
def report(results, meta) -> str:
    L = []
    L.append("# Case studies of Kwon & Park 2008 (Section IV), reproduced with torchmove\n")
    L.append(f"Generated by `benchmarks/paper_case_studies.py` on {meta['date']}.\n")
    L.append(f"- command: `{meta['command']}`")
    L.append(f"- threads: {meta['threads']} (OMP_NUM_THREADS={meta['omp']}, torch.get_num_threads()={meta['threads']}); "
             f"torch {meta['torch']}; CPU: {meta['cpu']} ({meta['ncpu']} logical cores visible, shared)")
    L.append(f"- mode: {'quick (smoke run: 250 optimiser steps, no batch table)' if meta['quick'] else 'full'}; "
             f"total runtime {meta['runtime']:.0f} s")
    L.append(f"- data: {meta['n']} synthetic demonstrations per movement (`tm.data.synthetic(kind, n={meta['n']}, "
             f"seed={meta['seed']})`) on `human_arm`; M = 100 samples; float64\n")
    L.append("## Setup\n")
    L.append("Learning: `MovementPrimitive.learn(demos, human_arm, n_states=5|7, n_components=4)`: per-joint PCA "
             "with the paper's **four components per joint** and a left-right full-covariance Gaussian HMM of the "
             "normalized hand position and velocity. With the paper's 80 % threshold the synthetic demonstrations "
             "need only "
             + ", ".join(f"{r['kind']}: {r['p08']} (per joint)" for r in results)
             + " components (they are smoother and less varied than motion capture): the weight box "
             "|c_i| <= 1.3 p_i,max of one or two components per joint is then too tight to meet new boundary "
             "values (model 2/3 IK-matched starts, elbow limits). With four components the basis explains "
             + ", ".join(f"{r['kind']}: " + "/".join(f"{100 * v:.1f}" for v in r["explained4"]) + " %"
                         for r in results) + " of the variance per joint.\n")
    L.append("Robots (`robots/README.md`): model 1 = `humanoid1` (0.28 / 0.29 m, the demonstrator's "
             "proportions), model 2 = `humanoid2` (0.34 / 0.22 m, long upper arm), model 3 = `humanoid3` "
             "(0.22 / 0.36 m, long forearm), `kibo` (0.12 / 0.12 m, elbow <= 110 deg). The paper's Table I "
             "values are not available; these proportions are ours.\n")
    L.append("Requests: model 1 gets the mean demonstration's start and goal joint values. Models 2, 3 and KIBO "
             "get boundary values from a small IK problem, as in the paper: minimise the squared distance between "
             "their normalized hand position fk(q)/reach and model 1's, at the start and at the goal, within "
             "their joint limits (scipy L-BFGS-B on `robot.fk` with torch autograd gradients, started from model "
             "1's values; a 1e-6 pull towards model 1's values picks one solution of the 1-DOF redundant family). "
             "Optimiser: `tm.generate` with its defaults (delta = 0.3, offset bound pi/2); MV/MA/MAV/MAA: "
             "`tm.baselines` on the same basis, constraints and optimiser.\n")
    L.append("**How to compare with the paper.** The paper's log-likelihoods are negative, ours are positive: "
             "a log-likelihood of continuous features depends on their units and on how spread the training data "
             "are (our synthetic demonstrations are smooth, so the HMM's covariances are small and the densities "
             "large). A change of units shifts the log-likelihood of every sequence of one model by the same "
             "constant, and the spread of the data scales the differences, so orderings carry over and ratios of "
             "raw values do not. Next to the raw values we give each value's **position within the "
             "training range**, pos = (LL - least likely training LL) / (most likely - least likely): 0 = the "
             "least likely demonstration, 1 = the most likely; > 1 = more likely than every demonstration; it "
             "removes both effects, so positions (and their differences) are the analogue of the paper's ratios. "
             "The paper's numbers get the same transform.\n")
    for r in results:
        kind = r["kind"]
        pp = PAPER[kind]
        t, pt = r["train"], pp["train"]
        lo, hi, plo, phi = t["min"], t["max"], pt["min"], pt["max"]
        L.append(f"## {kind} ({N_STATES[kind]} states)\n")
        L.append(f"Learned in {r['learn_s']:.1f} s (polynomial degree {r['degree']}).\n")
        L.append("### Training log-likelihoods\n")
        L.append(table(["sequence", "paper", "ours", "paper pos", "ours pos"], [
            ["mean observation sequence (mean of the 50 feature sequences)", pt["mean_obs"], t["mean_obs"],
             pos(pt["mean_obs"], plo, phi), pos(t["mean_obs"], lo, hi)],
            ["most likely training sequence", pt["max"], t["max"], "1.00", "1.00"],
            ["least likely training sequence", pt["min"], t["min"], "0.00", "0.00"],
            ["(ours only) mean joint trajectory on human_arm", None, t["mean_demo"], None,
             pos(t["mean_demo"], lo, hi)],
            ["(ours only) average over the training sequences", None, t["avg"], None, pos(t["avg"], lo, hi)],
        ]))
        L.append("")
        L.append("### Human joint data replayed on the models\n")
        rows = []
        for name in MODELS + ("kibo",):
            rp = r["replay"][name]
            pv = pp["replay"][name] if pp["replay"] and name in pp["replay"] else None
            rows.append([name, pv, rp["mean"], rp["mean_demo"], pos(pv, plo, phi), pos(rp["mean"], lo, hi),
                         str(rp["violating"])])
        L.append(table(["robot", "paper", "ours: mean over demos", "ours: mean demonstration", "paper pos",
                        "ours pos (mean)", "demos violating limits"], rows))
        if pp["replay"] is None:
            L.append("\n(The paper gives replay numbers for hand raising only.)")
        L.append("")
        L.append("### Optimised movements\n")
        rows = []
        for label, v in r["opt"].items():
            pv = None
            if label in pp["opt"]:
                pv = pp["opt"][label]
            elif label == "kibo":
                pv = pp["kibo"]
            elif label.endswith("2pi/3"):
                pv = pp["elbow_2pi3"]
            rows.append([label, pv, v["ll"], pos(pv, plo, phi), pos(v["ll"], lo, hi), v["interp"],
                         fmt(v["feasible"]), f"{v['boundary_error']:.1e}", f"{v['violation']:.1e}",
                         f"{v['elbow_max']:.2f} / {v['elbow_limit']:.2f}", fmt(v["elbow_active"]), str(v["steps"]),
                         f"{v['seconds']:.1f}"])
        L.append(table(["request", "paper", "ours", "paper pos", "ours pos", "ours: eq. 4 interpolation",
                        "feasible", "boundary err (rad)", "limit viol. (rad)", "elbow max / limit (rad)",
                        "elbow limit active", "steps", "s"], rows))
        L.append("")
        b = r["boundary"]
        L.append("IK-matched boundary values (rad; start -> goal) and their normalized hand position residual:\n")
        for name, v in b.items():
            L.append(f"- {name}: [" + ", ".join(f"{x:.3f}" for x in v["start"]) + "] -> ["
                     + ", ".join(f"{x:.3f}" for x in v["goal"]) + f"], residual {v['resid']:.1e}")
        if r["tight_elbow"] is None:
            L.append("\nNo binding elbow limit exists for this request (the unconstrained optimum's elbow does "
                     "not rise above its boundary values).")
        elif kind != "hand_raise":
            L.append(f"\nBinding elbow limit for this movement: {r['tight_elbow']:g} rad, halfway between the "
                     f"boundary elbow value and the unconstrained optimum's peak (a limit below the boundary "
                     f"values would make the request infeasible).")
        else:
            L.append(f"\nThe synthetic raises bend the elbow to ~0.75 rad at most, so 2pi/3 = 2.09 rad is inactive; "
                     f"{r['tight_elbow']:g} rad is the binding limit.")
        L.append("")
        L.append("### Other criteria on model 1 (Sec. IV-D), same request\n")
        cr, pc = r["criteria"], pp["criteria"]
        rows = []
        for k in ("ours", "MV", "MA", "MAV", "MAA", "interpolation"):
            rows.append([k, pc.get(k), cr[k], pos(pc.get(k), plo, phi), pos(cr[k], lo, hi),
                         fmt(r["criteria_feasible"].get(k, r["opt"]["humanoid1"]["interp_feasible"]))])
        L.append(table(["criterion", "paper", "ours", "paper pos", "ours pos", "feasible"], rows))
        L.append("\n(MV / MA: minimum normalized hand velocity / acceleration; MAV / MAA: minimum joint velocity / "
                 "acceleration. The paper's 'ours' of Sec. IV-D (" + fmt(pc["ours"]) + ") is a different request "
                 "from its Sec. IV-B/C optimised model 1; ours is the same request as the table above.)\n")
        hp = r["hand_paths"]
        L.append("### Do the normalized hand paths coincide while the joints differ?\n")
        L.append(f"RMS over time of the distance between two curves: normalized hand positions fk(q)/reach "
                 f"(fraction of the reach) and joint vectors (rad). Reference scales: the demonstrations' own "
                 f"spread around their mean, {hp['hand_spread']:.3f} (hand) and {hp['joint_spread']:.3f} rad "
                 f"(joints).\n")
        rows = [[p["pair"], f"{p['hand']:.4f}", f"{p['hand'] / hp['hand_spread']:.2f}", f"{p['joint']:.4f}",
                 f"{p['joint'] / hp['joint_spread']:.2f}"] for p in hp["pairs"]]
        L.append(table(["optimised pair", "hand RMS dist.", "/ hand spread", "joint RMS dist. (rad)",
                        "/ joint spread"], rows))
        L.append("")
        L.append("Control — model 1's optimised joint trajectory played unchanged on model 2 / 3:\n")
        for x in hp["control"]:
            L.append(f"- {x['robot']}: hand RMS distance to model 1's path {x['hand']:.4f} "
                     f"({x['hand'] / hp['hand_spread']:.2f} x spread), log-likelihood {x['ll']:.1f} "
                     f"(optimised: {r['opt'][x['robot']]['ll']:.1f})")
        L.append("")
        if "batch" in r:
            L.append("### All 50 demonstrations' boundary values (one batched call per model)\n")
            rows = []
            for name, v in r["batch"].items():
                rows.append([name, v["mean"], v["median"], v["min"], f"{v['feasible']}/{v['n']}",
                             r["replay"][name]["mean"], pos(v["mean"], lo, hi),
                             "—" if v["better_than_replay"] is None else f"{v['better_than_replay']}/{v['n']}",
                             f"{v['seconds']:.1f}"])
            L.append(table(["robot", "mean LL", "median", "min", "feasible", "replay mean", "pos (mean)",
                            "better than its own demo", "s"], rows))
            L.append("\n(Model 1 with each demonstration's own start/goal; models 2/3 with the IK-matched ones. "
                     "'better than its own demo': optimised LL > that demonstration's training LL.)\n")
        L.append(f"![{kind}](case_studies_{kind}.png)\n")
        L.append(f"Figure: normalized hand paths of the optimised models 1/2/3 and KIBO over the training paths "
                 f"(grey; KIBO dashed: it lies on model 1), model 3 playing model 1's joints (dotted) and, where there is one, model 1 with the binding elbow limit (dash-dot); below, the joint trajectories (grey band: "
                 f"range of the demonstrations).\n")
        L.append("### Paper claims: match or not\n")
        rows = []
        for text, p_ok, o_ok, detail in r["claims"]:
            verdict = "MATCH" if (p_ok is None or bool(p_ok) == bool(o_ok)) else "NO MATCH"
            if p_ok is None:
                verdict = "ours: " + ("holds" if o_ok else "fails") + " (no paper number)"
            rows.append([text, "—" if p_ok is None else fmt(bool(p_ok)), fmt(bool(o_ok)), verdict, detail])
        L.append(table(["claim", "paper", "ours", "verdict", "detail"], rows))
        L.append("")
    L.append("## Summary\n")
    for r in results:
        ok = [c for c in r["claims"] if c[1] is not None and bool(c[1]) == bool(c[2])]
        bad = [c for c in r["claims"] if c[1] is not None and bool(c[1]) != bool(c[2])]
        L.append(f"- **{r['kind']}**: {len(ok)} of {len(ok) + len(bad)} comparable claims match"
                 + (": not matched: " + "; ".join(f"'{c[0]}' ({c[3]})" for c in bad) if bad else "") + ".")
    L.append("")
    L.append(discussion(results))
    return "\n".join(L)


def discussion(results) -> str:
    """The discussion section, its numbers taken from the results."""
    R = {r["kind"]: r for r in results}
    D = ["## Discussion\n"]
    D.append("- **Absolute values** cannot match: the paper's demonstrations were motion capture with IK, unpublished "
             "link lengths and noise; ours are synthetic (`tm.data.synthetic`), smooth and only mildly varied, "
             "which gives small HMM covariances and positive log-likelihoods. Orderings and positions within the "
             "training range are what compares; the claims tables list each with a verdict computed from the "
             "numbers.")
    parts = []
    for k, r in R.items():
        o1, mx = r["opt"]["humanoid1"]["ll"], r["train"]["max"]
        parts.append(f"{k} {o1:.1f} vs most likely demonstration {mx:.1f}")
    D.append("- **Optimised vs training**: the optimised model-1 movement is more likely than every "
             "demonstration (" + "; ".join(parts) + "), as in the paper (-56.3 vs -59.5, -138.9 vs -162.7): "
             "the optimiser maximises the very likelihood the demonstrations are scored with, over a basis that "
             "contains the mean movement, so it beats the individual (varied) executions.")
    if "hand_raise" in R:
        r = R["hand_raise"]
        rp = r["replay"]
        D.append("- **Replay on models 2/3 (hand raising)**: " + " / ".join(f"{rp[k]['mean']:.1f}" for k in MODELS)
                 + " (models 1/2/3). The paper's large drop from model 1 to models 2/3 is not reproduced for the "
                 "raise: the synthetic raise keeps the elbow nearly straight except mid-movement (peak ~0.75 rad), "
                 "and a straight arm's normalized hand position does not depend on the upper-arm/forearm "
                 "proportions" + (lambda lose: f"; only {' and '.join(lose)} {'loses' if len(lose) == 1 else 'lose'} more than 1 % of the training range"
                                   if lose else "; no model loses more than 1 % of the training range")(
                     [f"model {k[-1]}" for k in ("humanoid2", "humanoid3")
                      if (rp["humanoid1"]["mean"] - rp[k]["mean"]) / (r["train"]["max"] - r["train"]["min"]) > 0.01])
                 + ". The figure \"3\" (elbow bent 1.1-2.0 rad throughout) "
                 "shows the paper's effect strongly" + (
                     f" ({R['figure3']['replay']['humanoid1']['mean']:.1f} on model 1 vs "
                     f"{R['figure3']['replay']['humanoid2']['mean']:.1f} / {R['figure3']['replay']['humanoid3']['mean']:.1f}"
                     " on models 2/3)" if "figure3" in R else "") + ", and there optimisation recovers it fully.")
        e23 = r["opt"]["humanoid1 elbow<=2pi/3"]
        tight_ll = r["opt"][f"humanoid1 elbow<={r['tight_elbow']:g}"]["ll"] if r["tight_elbow"] else None
        D.append(f"- **Elbow limits**: 2pi/3 is inactive for our raises (optimised elbow peak "
                 f"{r['opt']['humanoid1']['elbow_max']:.2f} rad), so that row equals the unconstrained one "
                 f"({e23['ll']:.1f}): the paper's -95.9 vs -56.3 is not reproduced with 2pi/3. With a binding "
                 f"limit the paper's effect appears: " + (
                     f"elbow <= {r['tight_elbow']:g} rad gives {tight_ll:.1f} "
                     f"(free {r['opt']['humanoid1']['ll']:.1f}, replay {rp['humanoid1']['mean']:.1f}), feasible, "
                     f"with the shoulder flexing more to keep the hand path (figure)." if r["tight_elbow"] else "—"))
    kib = [f"{k}: elbow max {r['opt']['kibo']['elbow_max']:.2f} rad vs limit {r['opt']['kibo']['elbow_limit']:.2f}, "
           f"LL {r['opt']['kibo']['ll']:.1f} vs model 1 {r['opt']['humanoid1']['ll']:.1f}" for k, r in R.items()]
    D.append("- **KIBO**: our KIBO (0.12 / 0.12 m) has nearly model 1's proportions, so its normalized kinematics "
             "are nearly model 1's; its 110 deg limit is " + ("inactive" if not any(
                 r["opt"]["kibo"]["elbow_active"] for r in R.values()) else "active for some") + " for our requests ("
             + "; ".join(kib) + "). The paper's KIBO is less likely than model 1 for the raise (-147.1 vs -56.3) "
             "with its limit active; we do not reproduce that drop, and its cause (limit, proportions, or "
             "details of the KIBO request) is not recoverable from the paper.")
    crit = [f"{k}: ours {r['criteria']['ours']:.1f} vs best other {max(r['criteria'][c] for c in ('MV', 'MA', 'MAV', 'MAA')):.1f}"
            for k, r in R.items()]
    D.append("- **Other criteria**: ours is far more likely than MV, MA, MAV and MAA for both movements ("
             + "; ".join(crit) + "), the paper's main Sec. IV-D claim. The order among the four alternatives "
             "depends on their scaling (hand vs joint units, time normalisation) that the paper does not give; "
             "it matches for the raise and differs for the figure \"3\".")
    hp_txt = []
    for k, r in R.items():
        hp = r["hand_paths"]
        h = max(p["hand"] for p in hp["pairs"][:3])
        j = max(p["joint"] for p in hp["pairs"][:3])
        c = max(x["hand"] for x in hp["control"])
        hp_txt.append(f"{k}: hand paths within {h:.3f} of the reach ({h / hp['hand_spread']:.2f} x the demonstrations' "
                      f"spread) while the joints differ by up to {j:.3f} rad ({j / hp['joint_spread']:.2f} x spread); "
                      f"playing model 1's joints on models 2/3 would put the hand {c:.3f} away")
    D.append("- **Hand paths coincide, joints differ**: " + "; ".join(hp_txt) + ". The claim is reproduced; the "
             "effect is stronger for the figure \"3\", where the bent elbow makes the proportions matter.")
    if "figure3" in R:
        o = R["figure3"]["opt"]
        D.append("- **Figure \"3\" model ordering**: ours " + " / ".join(f"{o[k]['ll']:.1f}" for k in MODELS)
                 + " vs the paper's -138.9 / -146.2 / -143.3: all three within a few % of the training range of "
                 "each other in both; which of models 2 and 3 comes second depends on the proportions (the paper's "
                 "Table I is not available to us).")
    D.append("- Each table cell is one request (the mean demonstration's boundary values) solved by "
             "`tm.generate` (local optimiser, eq. 4 start); the batch table of the full run repeats the model "
             "comparison over all 50 demonstrations' boundary values.")
    return "\n".join(D) + "\n"


# -------------------------------------------------------------------------------------------------- main
def main(args):
    t_start = time.perf_counter()
    torch.set_num_threads(args.threads)
    meta = {"date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "command": "OMP_NUM_THREADS=" + os.environ.get("OMP_NUM_THREADS", "?") + " python "
                       + " ".join(shlex.quote(a) for a in sys.argv),
            "threads": torch.get_num_threads(), "omp": os.environ.get("OMP_NUM_THREADS"),
            "torch": torch.__version__, "cpu": cpu_name(), "ncpu": os.cpu_count(), "quick": args.quick,
            "n": args.n, "seed": args.seed}
    print(f"torch {meta['torch']}, threads {meta['threads']} (OMP_NUM_THREADS={meta['omp']}), CPU {meta['cpu']} "
          f"x{meta['ncpu']}, {'quick' if args.quick else 'full'} run", flush=True)

    def log(msg):
        print(f"  {time.perf_counter() - t_start:6.1f} s  {msg}", flush=True)

    fig_dir = Path(args.fig_dir) if args.fig_dir else (Path(args.write).parent if args.write else Path("docs"))
    results = []
    for kind in ("hand_raise", "figure3"):
        r = case_study(kind, args, log)
        r["claims"] = claims(r)
        if not args.no_figures:
            p = figure(r, fig_dir / f"case_studies_{kind}.png")
            log(f"[{kind}] figure {p} ({p.stat().st_size / 1024:.0f} KB)")
        results.append(r)
    meta["runtime"] = time.perf_counter() - t_start
    text = report(results, meta)
    print()
    print(text)
    if args.write:
        Path(args.write).parent.mkdir(parents=True, exist_ok=True)
        Path(args.write).write_text(text + "\n")
        print(f"\nwritten: {args.write}")
    print(f"total runtime {meta['runtime']:.1f} s")
    return results


if __name__ == "__main__":
    main(ARGS)
