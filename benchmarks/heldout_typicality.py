"""Held-out log-likelihoods against the training range (issue 13 item 5), HMM fits only (no generation).

For each set of ``benchmarks/predict_humans.py`` (DHP19 raises and curls, pbdlib letters S and Z, synthetic
hand_raise and figure3; 10 takes each, its number of states), leave one out: the HMM fitted on 9 takes
scores the held-out take. Reported per set and ``min_covar``:

- in-sample: the fraction of held-out scores >= the 5 % quantile of the 9 training takes' in-sample scores;
- cross-validated: the same against the 9 training takes' cross-validated scores (each under the HMM
  fitted without it and without the held-out take);
- typical (p > 0.1): the fraction whose conformal p-value against those cross-validated scores
  (``torchmove.typicality.conformal_p_value``, what ``MovementPrimitive.typicality`` computes) is > 0.1.

``--simulate``: the same fractions for exchangeable random scores (what a perfect model would give).

Usage: ``OMP_NUM_THREADS=1 python benchmarks/heldout_typicality.py [--min-covar 0.05,0.1] [--simulate]``
(about 3 minutes per ``min_covar`` value at 1 thread).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
import warnings

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torchmove as tm  # noqa: E402
from torchmove.hmm import GaussianHMM  # noqa: E402
from torchmove.typicality import conformal_p_value  # noqa: E402


def simulate(draws: int = 20000, n: int = 10, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    for name, sample in (("normal", lambda: rng.standard_normal(n)), ("skewed (-Gumbel)", lambda: -rng.gumbel(size=n))):
        frac, frac_p = [], []
        for _ in range(draws):
            x = sample()
            others = [np.delete(x, i) for i in range(n)]
            frac.append(np.mean([x[i] >= np.quantile(others[i], 0.05) for i in range(n)]))
            frac_p.append(np.mean([float(conformal_p_value(torch.tensor(x[i]), torch.tensor(others[i]))) > 0.1
                                   for i in range(n)]))
        frac = np.array(frac)
        print(f"simulated {name}, {draws} sets of {n}: mean fraction >= 5 % quantile {frac.mean():.3f}, "
              f"P(set >= 90 %) {(frac >= 0.9).mean():.3f}, P(6 sets >= 90 %) {(frac >= 0.9).mean() ** 6:.3f}; "
              f"typical (p > 0.1) {np.mean(frac_p):.3f}")


def one_set(name, demos, n_states, min_covar, robot) -> dict:
    q = demos.to_tensor().to(torch.float64)
    feats = robot.task_features(q, float(demos.duration)).to(torch.float64)
    N = feats.shape[0]

    def fit(keep):
        return GaussianHMM(n_states, feats.shape[-1], dtype=torch.float64, min_covar=min_covar).fit(feats[keep])

    held, insample = np.zeros(N), []
    for i in range(N):
        keep = [k for k in range(N) if k != i]
        h = fit(keep)
        with torch.no_grad():
            held[i] = float(h.log_prob(feats[i]))
            insample.append(h.log_prob(feats[keep]).numpy())
    pair = np.zeros((N, N))          # pair[i, j]: take j under the HMM fitted without takes i and j
    for i in range(N):
        for j in range(i + 1, N):
            h = fit([k for k in range(N) if k not in (i, j)])
            with torch.no_grad():
                pair[i, j] = float(h.log_prob(feats[j]))
                pair[j, i] = float(h.log_prob(feats[i]))
    cv = [np.array([pair[i, j] for j in range(N) if j != i]) for i in range(N)]
    p = np.array([float(conformal_p_value(torch.tensor(held[i]), torch.tensor(cv[i]))) for i in range(N)])
    return {"in": np.mean([held[i] >= np.quantile(insample[i], 0.05) for i in range(N)]),
            "cv": np.mean([held[i] >= np.quantile(cv[i], 0.05) for i in range(N)]),
            "typical": float(np.mean(p > 0.1 + 1e-12)), "spread": float(held.std())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--min-covar", default="0.05", help="comma-separated HMM min_covar values (benchmark: 0.05)")
    ap.add_argument("--simulate", action="store_true", help="also the fractions for exchangeable random scores")
    args = ap.parse_args(argv)
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    from benchmarks.predict_humans import sets

    if args.simulate:
        simulate()
    robot = tm.robots.load("human_arm")
    print("| set | min_covar | in-sample >= q05 | cross-validated >= q05 | typical (p > 0.1) | held-out sd |")
    print("|---|---|---|---|---|---|")
    for name, (demos, n_states) in sets(False).items():
        for mc in (float(x) for x in args.min_covar.split(",")):
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                r = one_set(name, demos, n_states, mc, robot)
            print(f"| {name} | {mc:g} | {r['in']:.0%} | {r['cv']:.0%} | {r['typical']:.0%} | {r['spread']:.1f} |"
                  f"  <!-- {time.perf_counter() - t0:.0f} s -->", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
