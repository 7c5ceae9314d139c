"""How far can a per-fold choice among ours' candidates go? (issue 13 item 4, letter S)

Reads a fold log of ``benchmarks.predict_humans`` (``PREDICT_HUMANS_FOLD_LOG``: per fold the outer errors of
ours, the paper's objective, the baselines, and the inner leave-one-out scores of the candidates) and a JSON of
the outer errors of fixed trajectory-prior weights per fold (``{set: [{"(10, 0, 0)": err, ...}, ...]}``,
fold order), and prints per set:

* the median of the per-fold *best* of the candidates (an oracle that knows the held-out take: no selection
  rule can do better with these candidates), against ProMP and ours;
* how often the inner leave-one-out ranks (10, 0, 0) ahead of (1000, 0, 0), how often the outer folds do, and
  how often the two agree.

Run: ``python -m benchmarks.predict_humans_oracle benchmarks/results/predict_humans_folds_exact_prior.jsonl
benchmarks/results/predict_humans_fixed_weights.json``.
"""
from __future__ import annotations

import json
import sys

import numpy as np


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        raise SystemExit("usage: python -m benchmarks.predict_humans_oracle FOLD_LOG.jsonl FIXED_WEIGHTS.json")
    folds = {}
    for line in open(argv[0]):
        if line.strip():
            d = json.loads(line)
            folds[(d["set"], d["fold"])] = d
    fixed = json.load(open(argv[1]))
    print("| set | oracle over paper, (10..1e5, 0, 0) | oracle, + MAV and MAA | ProMP | ours | best of the rest "
          "| inner prefers (10) to (1000) | outer does | agree |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, per in fixed.items():
        o1, o2, pm, ours, rest, inner, outer, agree = [], [], [], [], {}, 0, 0, 0
        for i, r in enumerate(per):
            e = folds[(name, i)]["errors"]
            cand = {"paper": e["paper"]["hand"], **{k: v for k, v in r.items() if k != "ProMP"}}
            o1.append(min(cand.values()))
            o2.append(min(min(cand.values()), e["MAV"]["hand"], e["MAA"]["hand"]))
            pm.append(e["ProMP"]["hand"])
            ours.append(e["ours"]["hand"])
            for m, v in e.items():
                if m not in ("ours",):
                    rest.setdefault(m, []).append(v["hand"])
            sc = {tuple(c): v for c, v in folds[(name, i)]["inner_scores"]}
            a, b = sc[(10.0, 0.0, 0.0)] < sc[(1000.0, 0.0, 0.0)], r["(10, 0, 0)"] < r["(1000, 0, 0)"]
            inner, outer, agree = inner + a, outer + b, agree + (a == b)
        best = min(rest, key=lambda m: np.median(rest[m]))
        n = len(per)
        print(f"| {name} | {np.median(o1):.4f} | {np.median(o2):.4f} | {np.median(pm):.4f} | {np.median(ours):.4f} | "
              f"{best} {np.median(rest[best]):.4f} | {inner}/{n} | {outer}/{n} | {agree}/{n} |")


if __name__ == "__main__":
    main()
