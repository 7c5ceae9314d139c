"""Prediction benchmark (issue 13): does a generated movement predict what a person actually did?

Leave-one-out on every demonstration set: learn a primitive (4 components per joint, 5 states (7 for the
letters and the figure "3"), min_covar 0.05, human_arm) from the other demonstrations, ask each method for
a movement with the held-out demonstration's own start and goal on the demonstrator, and compare it with
the held-out demonstration:

* hand error: mean over time of |hand_pred(t) - hand_true(t)| / reach (normalised time, no alignment), and
  the same after dynamic time warping of the two hand paths ("aligned");
* joint error: mean over time of the Euclidean joint-angle difference (rad), unaligned and aligned.

Methods:

* ours — the library's recommended prediction: ``tm.generate(prim, robot, q_s, q_g, prior=tp, prior_weight=1)``
  with ``tp = torchmove.prior.trajectory_prior(prim.basis, prim.demonstrations, weight, velocity,
  acceleration)``: the HMM likelihood + the training demonstrations' weight distribution + minimum joint
  velocity / acceleration terms (fused path), with ``(weight, velocity, acceleration)`` chosen per fold
  by ``torchmove.prior.select_trajectory_prior`` among CANDIDATES (leave-one-out inside the training set,
  the HMM refitted per inner fold; ``--nested``: basis and HMM relearned per inner fold; the held-out take
  is never used). The prior's weight term is evaluated on the generated trajectory's own weights
  (``torchmove.prior.trajectory_weights``). ``--box loo``: ours' weight box from
  ``torchmove.prior.prediction_box_margin`` instead of generate's delta = 0.3 (measured worse:
  docs/predict_humans_box.md). ``--hmm-floor cv``: ours' HMM covariance floor chosen per fold by cross-validated
  log-likelihood of the training takes (``torchmove.prior.select_hmm_min_covar``; a number: that floor; the
  paper column keeps 0.05); ``--hmm-floor-scale c``: ours' HMM floor relative to each feature's variance over the
  training frames (``GaussianHMM(min_covar_scale=c)``, an eigenvalue floor in the whitened space, never below
  ``--hmm-floor-min``, default 1e-4; ``cv``: c chosen per fold among ``--hmm-floor-scales`` by the same
  cross-validated log-likelihood; measured on letter S: docs/predict_humans_S.md section 5); ``--retime demos|promp``: also the columns "ours rt" / "paper rt", the same
  movements re-timed to the training takes' average pace or the ProMP mean's
  (``torchmove.prior.retime_to_demonstrations``; measured on letter S: docs/predict_humans_S.md). (0, 0, 0) is
  the paper's objective;
  large velocity / acceleration / weight reproduce MAV / MAA / the ProMP mean;
* ours occ (``--occupancy c``) — the duration-aware score (``torchmove.occupancy.generate_with_occupancy``: the HMM's
  emission densities weighted per instant by the training takes' mean state occupancy, so the movement keeps the
  demonstrators' pace) + the weight prior (``prior=prim.weight_prior()``, weight 1), with an HMM whose floor is c times
  each feature's variance over the training frames (``min_covar_scale=c``, never below ``--hmm-floor-min``);
* ours paced (``--paced a``) — the paper's HMM (the benchmark's floor) with the training takes' state occupancy as a
  per-instant state prior of strength a in the forward algorithm (``generate_with_occupancy(strength=a)``), no
  weight prior;
* paper — ``tm.generate`` with the paper's objective alone (the HMM likelihood; what "ours" was before);
* eq. 4 interpolation, MV, MA, MAV, MAA (tm.baselines), ProMP (the Gaussian of the training weights
  conditioned on start and goal: torchmove.prior.conditioned_weights), MAP(w) for fixed prior weights w
  (``--map-weights``, none by default).

Also the held-out log-likelihoods against the training 5 % quantile.

Run: ``OMP_NUM_THREADS=1 python -m benchmarks.predict_humans [--jobs 6] [--quick] [--out docs/predict_humans.md]``
(``--jobs 6``: one single-threaded process per set; ``PREDICT_HUMANS_FOLD_LOG=path`` appends one JSON line per
fold; ``--from-fold-log path`` renders the (possibly partial) table from such a log).
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time
import warnings

import numpy as np
import torch

import torchmove as tm
from torchmove import baselines
from torchmove.evaluation import limits_holding
from torchmove.occupancy import generate_with_occupancy
from torchmove.data import Demonstrations, from_hand_path, from_markers, segment
from torchmove.prior import (TRAJECTORY_PRIOR_CANDIDATES, conditioned_weights, cross_validated_log_likelihood,
                             HMM_MIN_COVAR_CANDIDATES, leave_one_out_hmms, leave_one_out_primitives,
                             prediction_box_margin, retime_to_demonstrations, select_hmm_min_covar, select_trajectory_prior,
                             trajectory_prior)

REPO = pathlib.Path(__file__).resolve().parents[1]
DATA = pathlib.Path(os.environ["TORCHMOVE_DATA"]) if os.environ.get("TORCHMOVE_DATA") else REPO.parent / "shared" / "data"
HMM_KW = {"min_covar": 0.05}
FOLD_LOG = os.environ.get("PREDICT_HUMANS_FOLD_LOG")   # optional per-fold JSON lines
MAX_FOLDS = None   # --folds: only the first folds (development runs)
FOLD_START = 0   # --fold-start: skip the folds before this one (a run split over processes, one fold log)
CANDIDATES = TRAJECTORY_PRIOR_CANDIDATES   # ours' (weight, velocity, acceleration) options (chosen per fold)
COMMAND = "OMP_NUM_THREADS=1 python -m benchmarks.predict_humans --jobs 2 --case-studies docs/case_studies.md"
NESTED = False   # --nested: ours' selection fully nested (basis and HMM relearned per inner fold)
HMM_FLOOR = "0.05"   # --hmm-floor: ours' HMM min_covar, "cv" (torchmove.prior.select_hmm_min_covar) or a number
HMM_FLOORS = HMM_MIN_COVAR_CANDIDATES   # the floors --hmm-floor cv compares
HMM_FLOOR_SCALE = None   # --hmm-floor-scale: ours' HMM floor relative to each feature's variance (a number or "cv")
HMM_FLOOR_MIN = 1e-4   # --hmm-floor-min: the absolute lower bound that goes with --hmm-floor-scale
HMM_FLOOR_SCALES = (0.01, 0.02, 0.05, 0.1, 0.2)   # the scales --hmm-floor-scale cv compares
PACED = None   # --paced a: also "ours paced" (torchmove.occupancy, strength a, the benchmark's HMM, no prior)
OCCUPANCY = None   # --occupancy c: also "ours occ" (torchmove.occupancy, HMM floor relative c)
RETIME = None   # --retime: also the columns "ours rt" / "paper rt" (re-timed to the training takes' pace)
ALL_TAKES = False   # --all-takes: the letters with every pbdlib take (S 15, Z 11), not the first 10
BOX = "0.3"   # --box: ours' weight box, "loo" (torchmove.prior.prediction_box_margin) or a fixed delta ("0.3")


# ------------------------------------------------------------------------------------------- data sets
def dhp19(name: str) -> Demonstrations:
    from scipy.io import loadmat

    s = loadmat(DATA / "dhp19_vicon" / f"{name}.mat")["XYZPOS"][0, 0]
    s = {k: np.asarray(s[k], dtype=np.float64) for k in s.dtype.names}
    pelvis = 0.5 * (s["hipL"] + s["hipR"])
    ik = from_markers(s["shoulderR"], s["elbowR"], s["handR"], torso=(s["shoulderL"], s["shoulderR"], pelvis),
                      scale=1e-3)
    segs = segment(s["handR"][:, 2], "up", expected=10)
    return Demonstrations.from_segments(ik.q, segs, ik.joint_names, M=100, rate=100.0, quality=ik.quality,
                                        metadata={"source": f"DHP19 {name}"})


def letter(ch: str) -> Demonstrations:
    """A pbdlib letter drawn on a vertical plane 0.3 m in front of the shoulder (0.24 m tall), IK with the
    elbow placed by the default swivel."""
    from scipy.io import loadmat

    demos = loadmat(DATA / "pbdlib_2Dletters" / f"{ch}.mat")["demos"][0]
    pos = np.stack([demos[k]["pos"][0, 0].T for k in range(len(demos))])     # (N, 200, 2)
    lo, hi = pos.reshape(-1, 2).min(0), pos.reshape(-1, 2).max(0)
    u = (pos - 0.5 * (lo + hi)) / (0.5 * (hi - lo).max())                     # [-1, 1]
    hand = np.stack([np.full(u.shape[:2], 0.30), -0.15 - 0.12 * u[..., 0], -0.05 + 0.12 * u[..., 1]], -1)
    ik = from_hand_path(hand, 0.28, 0.29)
    return Demonstrations(ik.q, ik.joint_names, duration=1.0).resample(100)


def sets(quick: bool):
    out = {}
    if (DATA / "dhp19_vicon" / "S1_1_2.mat").is_file():
        out["DHP19 raises (S1_1_2)"] = (dhp19("S1_1_2"), 5)
        out["DHP19 curls (S1_1_6)"] = (dhp19("S1_1_6"), 5)
    if (DATA / "pbdlib_2Dletters" / "S.mat").is_file():
        n = None if ALL_TAKES else 10
        out["letter S"] = (letter("S")[:n], 7)
        out["letter Z"] = (letter("Z")[:n], 7)
    out["synthetic hand_raise"] = (tm.data.synthetic("hand_raise", n=10, seed=0), 5)
    out["synthetic figure3"] = (tm.data.synthetic("figure3", n=10, seed=0), 7)
    if quick:
        out = {k: (v[:6], s) for k, (v, s) in list(out.items())[:2]}
    return out


# ------------------------------------------------------------------------------------------- metrics
def dtw_mean(a: np.ndarray, b: np.ndarray) -> float:
    """Mean point distance along the best monotone alignment of two paths (T, D) (dynamic time warping)."""
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    T, U = d.shape
    cost = np.full((T + 1, U + 1), np.inf)
    steps = np.zeros((T + 1, U + 1))
    cost[0, 0] = 0.0
    for i in range(1, T + 1):
        for j in range(1, U + 1):
            c, n = cost[i - 1, j - 1], steps[i - 1, j - 1]
            if cost[i - 1, j] < c:
                c, n = cost[i - 1, j], steps[i - 1, j]
            if cost[i, j - 1] < c:
                c, n = cost[i, j - 1], steps[i, j - 1]
            cost[i, j] = c + d[i - 1, j - 1]
            steps[i, j] = n + 1
    return float(cost[T, U] / steps[T, U])


def errors(robot, q_pred: torch.Tensor, q_true: torch.Tensor) -> dict:
    with torch.no_grad():
        hp = robot.fk(q_pred).numpy() / robot.reach
        ht = robot.fk(q_true).numpy() / robot.reach
    qp, qt = q_pred.numpy(), q_true.numpy()
    return {"hand": float(np.linalg.norm(hp - ht, axis=-1).mean()), "hand_aligned": dtw_mean(hp, ht),
            "joint": float(np.linalg.norm(qp - qt, axis=-1).mean()), "joint_aligned": dtw_mean(qp, qt)}


# ------------------------------------------------------------------------------------------- one fold
def fold(train: Demonstrations, test: Demonstrations, robot, n_states: int, map_weights) -> tuple[dict, float, np.ndarray, float]:
    prim = tm.MovementPrimitive.learn(train, robot, n_states=n_states, n_components=4, hmm_kwargs=HMM_KW)
    qt = test.to_tensor()[0]
    qs, qg = qt[0][None], qt[-1][None]
    # the demonstrator's limits, widened to hold the demonstrations (real takes touch them)
    lim = limits_holding(robot.joint_limits, torch.cat([train.to_tensor().reshape(-1, 4), qt]))
    # the limits chosen inside the training set only (what the library's user has)
    lim_train = limits_holding(robot.joint_limits, train.to_tensor())
    prior = prim.weight_prior()
    # ours' HMM: the benchmark's (min_covar 0.05), a fixed other floor (--hmm-floor 0.01), or the floor chosen by
    # cross-validated log-likelihood of the training takes (--hmm-floor cv, torchmove.prior.select_hmm_min_covar)
    hmms, floor_scores = None, None
    if HMM_FLOOR_SCALE == "cv":   # the relative floor chosen by cross-validated log-likelihood
        mine, floor_scores, hmms = select_hmm_min_covar(
            prim, robot, [{"min_covar": HMM_FLOOR_MIN, "min_covar_scale": c} for c in HMM_FLOOR_SCALES])
    elif HMM_FLOOR_SCALE is not None:   # a fixed relative floor (GaussianHMM min_covar_scale)
        mine = tm.MovementPrimitive.learn(train, robot, n_states=n_states, n_components=4,
                                          hmm_kwargs={**HMM_KW, "min_covar": HMM_FLOOR_MIN,
                                                      "min_covar_scale": float(HMM_FLOOR_SCALE)})
    elif HMM_FLOOR == "cv":
        mine, floor_scores, hmms = select_hmm_min_covar(prim, robot, HMM_FLOORS)
    elif float(HMM_FLOOR) != HMM_KW["min_covar"]:
        mine = tm.MovementPrimitive.learn(train, robot, n_states=n_states, n_components=4,
                                          hmm_kwargs={**HMM_KW, "min_covar": float(HMM_FLOOR)})
    else:
        mine = prim
    floor = float(mine.hmm.min_covar)
    floor_scale = mine.hmm.min_covar_scale
    # ours: the trajectory prior chosen by leave-one-out inside the training set (HMM refitted per inner fold;
    # --nested: basis and HMM relearned per inner fold, the inner prediction made by tm.generate as the outer one)
    subs = leave_one_out_primitives(mine, robot) if NESTED else None
    if NESTED:
        hmms = [s.hmm for s in subs]
    elif hmms is None:
        hmms = leave_one_out_hmms(mine, robot)
    # ours' weight box: by default the margin that holds the training takes left out of the basis fit
    delta = prediction_box_margin(mine) if BOX == "loo" else float(BOX)
    sel, scores = select_trajectory_prior(mine, robot, CANDIDATES, joint_limits=lim_train, nested=NESTED,
                                          primitives=subs if NESTED else None, hmms=None if NESTED else hmms,
                                          delta=delta)
    preds = {}
    if any(sel):
        tp = trajectory_prior(mine.basis, mine.demonstrations, *sel, duration=mine.duration)
        preds["ours"] = tm.generate(mine, robot, qs, qg, joint_limits=lim, prior=tp, prior_weight=1.0, delta=delta).q[0]
    else:
        preds["ours"] = None
    preds["paper"] = tm.generate(prim, robot, qs, qg, joint_limits=lim).q[0]
    if preds["ours"] is None:   # the paper's objective was selected
        preds["ours"] = preds["paper"] if (delta == 0.3 and mine is prim) else \
            tm.generate(mine, robot, qs, qg, joint_limits=lim, delta=delta).q[0]
    if RETIME:   # the same paths at the training takes' average pace (torchmove.prior.retime_to_demonstrations)
        ref = train.to_tensor() if RETIME == "demos" else \
            prim.basis.trajectory(conditioned_weights(prim.basis, prior, qs, qg)).detach()   # "promp": its pace
        for k in ("ours", "paper"):
            preds[f"{k} rt"] = retime_to_demonstrations(robot, preds[k].detach()[None], ref)[0]
    if OCCUPANCY is not None:   # the duration-aware score (torchmove.occupancy) + the weight prior, relative HMM floor
        occ_prim = tm.MovementPrimitive.learn(train, robot, n_states=n_states, n_components=4,
                                              hmm_kwargs={**HMM_KW, "min_covar": HMM_FLOOR_MIN,
                                                          "min_covar_scale": float(OCCUPANCY)})
        preds["ours occ"] = generate_with_occupancy(occ_prim, robot, qs, qg, joint_limits=lim,
                                                    prior=occ_prim.weight_prior(), prior_weight=1.0).q[0]
    if PACED is not None:   # the paper's HMM with the demonstrations' occupancy as a state prior (torchmove.occupancy)
        preds["ours paced"] = generate_with_occupancy(prim, robot, qs, qg, joint_limits=lim, strength=PACED).q[0]
    preds["eq4"] = baselines.interpolate(prim, robot, qs, qg, joint_limits=lim).q[0]
    for name, fn in baselines.CRITERIA.items():
        preds[name] = fn(prim, robot, qs, qg, joint_limits=lim).q[0]
    preds["ProMP"] = prim.basis.trajectory(conditioned_weights(prim.basis, prior, qs, qg))[0]
    for w in map_weights:
        preds[f"MAP({w:g})"] = tm.generate(prim, robot, qs, qg, joint_limits=lim, prior=prior, prior_weight=w).q[0]
    with torch.no_grad():
        held = float(prim.log_likelihood(qt[None], robot)[0])
        train_ll = prim.training_log_likelihood.numpy()
        cv_ll = cross_validated_log_likelihood(prim, robot, hmms if mine is prim else None).numpy()
    extra = {"hmm_floor": floor, "floor_scores": None if floor_scores is None else [[c, v] for c, v in floor_scores.items()]}
    if floor_scale is not None:
        extra["hmm_floor_scale"] = floor_scale
    return {k: errors(robot, v.detach(), qt) for k, v in preds.items()}, held, (train_ll, cv_ll), list(sel), \
        [[list(c), v] for c, v in scores.items()], delta, extra


def one_fold(args) -> dict:
    """Fold i of a set: the errors of every method, the held-out log-likelihood checks, the chosen prior."""
    name, demos, n_states, map_weights, i = args
    torch.set_num_threads(1)
    robot = tm.robots.load("human_arm")
    t0 = time.perf_counter()
    keep = torch.ones(len(demos), dtype=torch.bool)
    keep[i] = False
    train, test = demos[keep], demos[[i]]   # as Demonstrations.leave_one_out
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        e, held, tr, sel, scores, delta, extra = fold(train, test, robot, n_states, map_weights)
    rec = {"set": name, "fold": i, "errors": e, "held_ok": bool(held >= np.quantile(tr[0], 0.05)),
           "held_cv": bool(held >= np.quantile(tr[1], 0.05)), "held_ll": held, "train_ll": tr[0].tolist(),
           "cv_ll": tr[1].tolist(), "prior_weight": sel, "inner_scores": scores, "box_delta": delta, **extra, "seconds": time.perf_counter() - t0}
    if FOLD_LOG:   # one JSON line per fold (partial results of a long run)
        with open(FOLD_LOG, "a") as fh:
            fh.write(json.dumps(rec) + "\n")
    print(f"{name} fold {i}: {rec['seconds']:.0f} s, chosen {_fmt(sel)}, floor {extra['hmm_floor']:g}"
          + (f" scale {extra['hmm_floor_scale']:g}" if "hmm_floor_scale" in extra else "") + f", delta {delta:.2f}, hand ours {e['ours']['hand']:.4f} "
          + (f"(re-timed {e['ours rt']['hand']:.4f}) " if "ours rt" in e else "")
          + f"best baseline {min(v['hand'] for k, v in e.items() if not k.startswith('ours') and not k.endswith(' rt')):.4f}",
          file=sys.stderr, flush=True)
    return rec


def summarise(name: str, folds: list, n_demos: int) -> dict:
    """Medians over the folds of one set (``partial`` when fewer folds than demonstrations finished)."""
    folds = sorted(folds, key=lambda f: f["fold"])
    methods = list(folds[0]["errors"])
    res = {m: {k: float(np.median([f["errors"][m][k] for f in folds])) for k in folds[0]["errors"][m]} for m in methods}
    return {"n": len(folds), "median": res, "held_out_above_q05": float(np.mean([f["held_ok"] for f in folds])),
            "held_out_above_cv_q05": float(np.mean([f.get("held_cv", np.nan) for f in folds])),
            "prior_weights": [f["prior_weight"] for f in folds], "box_deltas": [f.get("box_delta") for f in folds],
            "hmm_floors": [f.get("hmm_floor", HMM_KW["min_covar"]) for f in folds],
            "hmm_floor_scales": [f.get("hmm_floor_scale") for f in folds],
            "seconds": float(sum(f["seconds"] for f in folds)),
            "partial": len(folds) < n_demos}


def run(quick: bool, map_weights, jobs: int = 1, only: str | None = None) -> dict:
    """All folds of all sets, fold-major (fold 0 of every set first), so that a run stopped early has
    results for every set; ``jobs`` single-threaded processes."""
    torch.set_num_threads(1)
    keys = [k.strip() for k in only.split(",")] if only else None
    chosen = {name: v for name, v in sets(quick).items() if keys is None or any(k in name for k in keys)}
    n_folds = max(len(d) for d, _ in chosen.values())
    if MAX_FOLDS is not None:
        n_folds = min(n_folds, MAX_FOLDS)
    tasks = [(name, demos, n_states, map_weights, i) for i in range(FOLD_START, n_folds)
             for name, (demos, n_states) in chosen.items() if i < len(demos)]
    if jobs > 1:
        import multiprocessing as mp

        with mp.get_context("fork").Pool(min(jobs, len(tasks))) as pool:
            recs = list(pool.imap_unordered(one_fold, tasks, chunksize=1))
    else:
        recs = [one_fold(t) for t in tasks]
    return {name: summarise(name, [r for r in recs if r["set"] == name], len(demos)) for name, (demos, _) in chosen.items()}


def from_fold_log(path: pathlib.Path) -> dict:
    """Results (as :func:`run` returns) from the per-fold JSON lines of a run (the folds that finished)."""
    per: dict = {}
    for line in path.read_text().splitlines():
        if line.strip():
            d = json.loads(line)
            per.setdefault(d["set"], {})[d["fold"]] = d
    order = [n for n in SET_ORDER if n in per] + [n for n in per if n not in SET_ORDER]
    return {name: summarise(name, list(per[name].values()), SET_SIZE) for name in order}


SET_ORDER = ["DHP19 raises (S1_1_2)", "DHP19 curls (S1_1_6)", "letter S", "letter Z", "synthetic hand_raise",
             "synthetic figure3"]
SET_SIZE = 10


def _fmt(c) -> str:
    return "(" + ", ".join(f"{float(x):g}" for x in (c if isinstance(c, (list, tuple)) else (c, 0, 0))) + ")"


def markdown(results: dict) -> str:
    names = list(results)
    methods = list(results[names[0]]["median"])
    lines = ["# Predicting what people do (leave-one-out)", "",
             f"Produced by `{COMMAND}` (see its docstring for the "
             "protocol). Median over the held-out demonstrations of the normalised hand-path error (mean "
             "distance over time / reach); the best method per set in bold.", ""]
    if any(results[n].get("partial") for n in names):
        lines[1:1] = ["", "**Partial run**: N is the number of held-out folds that finished (of 10); medians are over "
                      "those folds only. Rerun the command below on a quiet machine for the full table."]
    for key, title in (("hand", "hand-path error, same normalised time"), ("hand_aligned", "hand-path error, time-aligned (DTW)"),
                       ("joint", "joint error (rad), same normalised time"), ("joint_aligned", "joint error (rad), time-aligned (DTW)")):
        lines += [f"## {title}", "", "| set | N | " + " | ".join(methods) + " |",
                  "|---|---|" + "---|" * len(methods)]
        for n in names:
            vals = [results[n]["median"][m][key] for m in methods]
            best = int(np.argmin(vals))
            cells = [(f"**{v:.4f}**" if i == best else f"{v:.4f}") for i, v in enumerate(vals)]
            lines.append(f"| {n} | {results[n]['n']} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["## Held-out log-likelihood", "", "Fraction of held-out demonstrations whose log-likelihood is at or "
              "above the 5 % quantile of the training demonstrations' (goal >= 90 %): in-sample (the training "
              "demonstrations scored by the HMM fitted to them, `prim.training_log_likelihood`) and cross-validated "
              "(each training demonstration scored by the HMM fitted without it, "
              "`torchmove.prior.cross_validated_log_likelihood`).", "",
              "| set | in-sample q05 | cross-validated q05 |", "|---|---|---|"]
    lines += [f"| {n} | {results[n]['held_out_above_q05']:.0%} | {results[n].get('held_out_above_cv_q05', float('nan')):.0%} |"
              for n in names]
    lines += ["", "Trajectory prior chosen for ours per fold, (weight, velocity, acceleration) of "
              "torchmove.prior.trajectory_prior (leave-one-out inside the training set, "
              + ("fully nested: basis and HMM relearned per inner fold; " if NESTED else "HMM refitted per inner fold; ")
              + "candidates " + ", ".join(_fmt(c) for c in CANDIDATES) + "; (0, 0, 0) is the paper's objective):", ""]
    lines += [f"- {n}: " + " ".join(_fmt(c) for c in results[n].get("prior_weights", [])) for n in names]
    if any(d is not None and abs(d - 0.3) > 1e-12 for n in names for d in results[n].get("box_deltas", [])):
        lines += ["", "Weight-box margin delta of ours per fold (`generate(delta=)`, |c_i| <= p_i,max (1 + delta); the "
                  "paper column and the baselines keep generate's 0.3; `torchmove.prior.prediction_box_margin`: the "
                  "margin that holds every training take left out of the basis fit, at least 0.3):", ""]
        lines += [f"- {n}: " + " ".join("-" if d is None else f"{d:.2f}" for d in results[n].get("box_deltas", []))
                  for n in names]
    if any(abs(float(f) - HMM_KW["min_covar"]) > 1e-15 for n in names for f in results[n].get("hmm_floors", [])):
        lines += ["", "HMM covariance floor (min_covar) of ours per fold (the paper column keeps "
                  f"{HMM_KW['min_covar']:g}; `--hmm-floor cv`: chosen by torchmove.prior.select_hmm_min_covar):", ""]
        lines += [f"- {n}: " + " ".join(f"{float(f):g}" for f in results[n].get("hmm_floors", [])) for n in names]
    if any(c is not None for n in names for c in results[n].get("hmm_floor_scales", [])):
        lines += ["", "HMM floor of ours relative to each feature's variance (min_covar_scale, with the absolute floor "
                  "above as its lower bound; `--hmm-floor-scale cv`: chosen by torchmove.prior.select_hmm_min_covar) "
                  "per fold:", ""]
        lines += [f"- {n}: " + " ".join("-" if c is None else f"{float(c):g}" for c in results[n].get("hmm_floor_scales", []))
                  for n in names]
    lines += ["", f"CPU time per set (s, 1 thread, sum over the folds): " + ", ".join(f"{n} {results[n]['seconds']:.0f}" for n in names), ""]
    return "\n".join(lines)


BASELINES = ("paper", "eq4", "MV", "MA", "MAV", "MAA", "ProMP")
MARK = ("<!-- predict_humans: written by benchmarks/predict_humans.py --case-studies -->",
        "<!-- /predict_humans -->")


def summary(results: dict) -> str:
    """The short table for docs/case_studies.md: ours against the paper's objective and the best other
    predictor per set (median normalised hand-path error, same time and DTW-aligned), the options chosen."""
    partial = any(results[n].get("partial") for n in results)
    lines = [MARK[0], "## Predicting what people do (leave-one-out, issue 13)", "",
             "Does a generated movement predict the held-out person's? Each held-out demonstration's own start and goal "
             "on the demonstrator (`human_arm`), the method learned from the other demonstrations; median over the "
             "held-out demonstrations of the normalised hand-path error (mean |hand - hand_person| / reach). ours = "
             "`tm.generate` with the trajectory prior that `torchmove.prior.select_trajectory_prior` chooses inside the "
             "training set; paper = the HMM objective alone. Full tables: [predict_humans.md](predict_humans.md).", ""]
    if partial:
        lines += ["**Partial run**: N folds of 10 per set finished on the loaded machine; see predict_humans.md.", ""]
    first = next(iter(results.values()))["median"]
    variants = [m for m in first if m.startswith("ours ") and not m.endswith(" rt")]   # --occupancy / --paced columns
    lines += ["| set | N | ours | paper | " + "".join(f"{v} | " for v in variants) + "best other (same time) | ours, DTW | "
              "paper, DTW | best other, DTW | ours chose |", "|---|---|---|---|" + "---|" * len(variants) + "---|---|---|---|---|"]
    for n, r in results.items():
        med = r["median"]
        others = [m for m in med if m not in ("ours", "paper") and not m.startswith(("MAP(", "ours ")) and not m.endswith(" rt")]
        bo = min(others, key=lambda m: med[m]["hand"])
        ba = min(others, key=lambda m: med[m]["hand_aligned"])
        chosen: dict = {}
        for c in r.get("prior_weights", []):
            chosen[_fmt(c)] = chosen.get(_fmt(c), 0) + 1
        lines.append(f"| {n} | {r['n']} | {med['ours']['hand']:.4f} | {med['paper']['hand']:.4f} | "
                     + "".join(f"{med[v]['hand']:.4f} | " for v in variants) + f"{bo} {med[bo]['hand']:.4f} | {med['ours']['hand_aligned']:.4f} | {med['paper']['hand_aligned']:.4f} | "
                     f"{ba} {med[ba]['hand_aligned']:.4f} | " + ", ".join(f"{k} x{v}" for k, v in chosen.items()) + " |")
    lines += ["", "(weight, velocity, acceleration) of `trajectory_prior`: (0, 0, 0) the paper's objective, (10, 0, 0) MAP, "
              "(1000, 0, 0) ~ the ProMP mean, (0, 1000, 0) ~ MAV, (0, 0, 1000) ~ MAA."]
    if variants:
        lines += ["", "ours occ: the duration-aware score (`torchmove.occupancy`, the training takes' state occupancy per instant) "
                  "+ the weight prior, HMM floor relative to each feature's variance; ours paced: the paper's HMM with that "
                  "occupancy as a state prior in the forward algorithm (`generate_with_occupancy(strength=...)`). Options, "
                  "not the default: [predict_humans_S.md](predict_humans_S.md) section 6."]
    lines += [MARK[1]]
    return "\n".join(lines)


def write_case_studies(results: dict, path: pathlib.Path) -> None:
    """Replace (or append) the marked prediction section of docs/case_studies.md."""
    text = path.read_text() if path.is_file() else ""
    block = summary(results)
    if MARK[0] in text and MARK[1] in text:
        i, j = text.index(MARK[0]), text.index(MARK[1]) + len(MARK[1])
        text = text[:i] + block + text[j:]
    else:
        text = text.rstrip("\n") + "\n\n" + block + "\n"
    path.write_text(text)


def figure(results: dict, path: pathlib.Path) -> None:
    """Grouped bars of the median hand-path error per set and method (unaligned and DTW-aligned)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results)
    methods = list(results[names[0]]["median"])
    fig, axes = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    width = 0.8 / len(methods)
    x = np.arange(len(names))
    for ax, key, title in ((axes[0], "hand", "same normalised time"), (axes[1], "hand_aligned", "time-aligned (DTW)")):
        for k, m in enumerate(methods):
            ax.bar(x + (k - (len(methods) - 1) / 2) * width, [results[n]["median"][m][key] for n in names], width,
                   label=m)
        ax.set_ylabel("median hand error / reach")
        ax.set_title(f"Leave-one-out prediction error, {title}")
        ax.grid(axis="y", alpha=0.3)
    axes[1].set_xticks(x)
    axes[1].set_xticklabels(names, rotation=15)
    axes[0].legend(ncol=len(methods), fontsize=8, loc="upper left", bbox_to_anchor=(0, -0.02, 1, 0), mode="expand")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two sets of 6 demonstrations (a smoke test)")
    ap.add_argument("--out", default=str(REPO / "docs" / "predict_humans.md"), help="markdown output path")
    ap.add_argument("--json", default=None, help="also write the raw results here")
    ap.add_argument("--map-weights", default="", help="comma-separated fixed prior weights (MAP columns)")
    ap.add_argument("--jobs", type=int, default=1, help="processes (one set each, 1 thread each)")
    ap.add_argument("--sets", default=None, help="comma-separated substrings: only the sets whose name has one")
    ap.add_argument("--folds", type=int, default=None, help="only the first N folds per set (development runs)")
    ap.add_argument("--fold-start", type=int, default=0, help="skip the folds before this one (split a run over "
                    "processes that append to one PREDICT_HUMANS_FOLD_LOG; render with --from-fold-log)")
    ap.add_argument("--case-studies", default=None, help="also write the summary section into this file "
                    "(docs/case_studies.md)")
    ap.add_argument("--nested", action="store_true", help="ours' selection fully nested: basis and HMM relearned "
                    "per inner fold (select_trajectory_prior(nested=True))")
    ap.add_argument("--candidates", default=None, help="ours' candidates, 'w,v,a;w,v,a;...' (default: "
                    "torchmove.prior.TRAJECTORY_PRIOR_CANDIDATES)")
    ap.add_argument("--box", default="0.3", help="ours' weight-box margin: 'loo' (torchmove.prior."
                    "prediction_box_margin) or a fixed delta (default 0.3, generate's default)")
    ap.add_argument("--hmm-floor", default="0.05", help="ours' HMM covariance floor min_covar: 'cv' (chosen per fold "
                    "by cross-validated log-likelihood of the training takes, torchmove.prior.select_hmm_min_covar) or "
                    "a number (default 0.05, the benchmark's HMM, as the paper column)")
    ap.add_argument("--hmm-floors", default=None, help="the floors --hmm-floor cv compares, comma-separated (default "
                    "torchmove.prior.HMM_MIN_COVAR_CANDIDATES)")
    ap.add_argument("--hmm-floor-scale", default=None, help="ours' HMM floor relative to each feature's variance over "
                    "the training frames (GaussianHMM min_covar_scale, the eigenvalue floor in the whitened space), with "
                    "the absolute lower bound --hmm-floor-min; 'cv': chosen per fold among --hmm-floor-scales by "
                    "cross-validated log-likelihood (torchmove.prior.select_hmm_min_covar). Overrides --hmm-floor")
    ap.add_argument("--hmm-floor-min", type=float, default=1e-4, help="the absolute floor under --hmm-floor-scale "
                    "(default 1e-4; it holds the features that are constant in the training takes)")
    ap.add_argument("--hmm-floor-scales", default=None, help="the scales --hmm-floor-scale cv compares, comma-separated "
                    "(default 0.01,0.02,0.05,0.1,0.2)")
    ap.add_argument("--retime", default=None, choices=("demos", "promp"), help="also 'ours rt' and 'paper rt': the same "
                    "movements re-timed (torchmove.prior.retime_to_demonstrations) to the training takes' average pace "
                    "('demos') or to the ProMP conditioned mean's ('promp')")
    ap.add_argument("--occupancy", default=None, help="also 'ours occ': the duration-aware score "
                    "(torchmove.occupancy.generate_with_occupancy, the demonstrations' state occupancy) + the weight "
                    "prior, with an HMM whose floor is this fraction of each feature's variance (e.g. 0.02)")
    ap.add_argument("--paced", default=None, help="also 'ours paced': the paper's HMM with the training takes' state "
                    "occupancy as a per-instant state prior of this strength (torchmove.occupancy, strength=a; e.g. 1), "
                    "no weight prior")
    ap.add_argument("--all-takes", action="store_true", help="the letters with every pbdlib take (S 15, Z 11) "
                    "instead of the first 10 (a sensitivity run; the headline uses 10 per set)")
    ap.add_argument("--from-fold-log", default=None, help="render from a PREDICT_HUMANS_FOLD_LOG file (partial runs)")
    ap.add_argument("--from-json", default=None, help="render the markdown / figure from saved results")
    a = ap.parse_args(argv)
    if a.from_json:
        res = json.loads(pathlib.Path(a.from_json).read_text())
    elif a.from_fold_log:
        res = from_fold_log(pathlib.Path(a.from_fold_log))
    else:
        global MAX_FOLDS, NESTED, CANDIDATES, COMMAND, BOX, FOLD_START, HMM_FLOOR, HMM_FLOORS, RETIME
        global HMM_FLOOR_SCALE, HMM_FLOOR_MIN, HMM_FLOOR_SCALES, OCCUPANCY, PACED, ALL_TAKES
        if argv is None and (a.nested or a.candidates or a.box != "0.3" or a.hmm_floor != "0.05" or a.hmm_floors or a.retime
                             or a.hmm_floor_scale or a.occupancy or a.paced or a.all_takes or a.out != str(REPO / "docs" / "predict_humans.md")):
            COMMAND = "OMP_NUM_THREADS=1 python -m benchmarks.predict_humans " + " ".join(
                f"'{x}'" if ";" in x or " " in x else x for x in sys.argv[1:])
        MAX_FOLDS = a.folds
        FOLD_START = a.fold_start
        NESTED = a.nested
        if a.box != "loo":
            try:
                if not float(a.box) >= 0:
                    raise ValueError
            except ValueError:
                ap.error(f"--box {a.box!r}: expected 'loo' or a number >= 0")
        BOX = a.box
        if a.hmm_floor != "cv":
            try:
                if not float(a.hmm_floor) > 0:
                    raise ValueError
            except ValueError:
                ap.error(f"--hmm-floor {a.hmm_floor!r}: expected 'cv' or a number > 0")
        HMM_FLOOR = a.hmm_floor
        if a.hmm_floor_scale is not None and a.hmm_floor_scale != "cv":
            try:
                if not float(a.hmm_floor_scale) > 0:
                    raise ValueError
            except ValueError:
                ap.error(f"--hmm-floor-scale {a.hmm_floor_scale!r}: expected 'cv' or a number > 0")
        if not (a.hmm_floor_min > 0 and np.isfinite(a.hmm_floor_min)):
            ap.error(f"--hmm-floor-min {a.hmm_floor_min!r}: expected a number > 0")
        HMM_FLOOR_SCALE, HMM_FLOOR_MIN = a.hmm_floor_scale, a.hmm_floor_min
        if a.hmm_floor_scales:
            try:
                HMM_FLOOR_SCALES = tuple(float(x) for x in a.hmm_floor_scales.split(",") if x.strip())
                if not HMM_FLOOR_SCALES or not all(x > 0 for x in HMM_FLOOR_SCALES):
                    raise ValueError
            except ValueError:
                ap.error(f"--hmm-floor-scales {a.hmm_floor_scales!r}: expected comma-separated numbers > 0")
        RETIME = a.retime
        ALL_TAKES = a.all_takes
        if a.occupancy is not None:
            try:
                if not float(a.occupancy) > 0:
                    raise ValueError
            except ValueError:
                ap.error(f"--occupancy {a.occupancy!r}: expected a number > 0 (the HMM floor relative to each feature's variance)")
            OCCUPANCY = float(a.occupancy)
        if a.paced is not None:
            try:
                if not (float(a.paced) > 0 and np.isfinite(float(a.paced))):
                    raise ValueError
            except ValueError:
                ap.error(f"--paced {a.paced!r}: expected a finite number > 0 (the occupancy prior's strength)")
            PACED = float(a.paced)
        if a.hmm_floors:
            try:
                HMM_FLOORS = tuple(float(x) for x in a.hmm_floors.split(",") if x.strip())
            except ValueError:
                ap.error(f"--hmm-floors {a.hmm_floors!r}: expected comma-separated numbers > 0")
        if a.candidates:
            CANDIDATES = tuple(tuple(float(x) for x in c.split(",")) for c in a.candidates.split(";") if c.strip())
        res = run(a.quick, [float(x) for x in a.map_weights.split(",") if x], a.jobs, a.sets)
    out = pathlib.Path(a.out)
    fig = out.with_suffix(".png")
    figure(res, fig)
    out.write_text(markdown(res) + f"\n![median hand error per set and method]({fig.name})\n")
    if a.json:
        pathlib.Path(a.json).write_text(json.dumps(res, indent=1))
    if a.case_studies:
        write_case_studies(res, pathlib.Path(a.case_studies))


if __name__ == "__main__":
    main()
