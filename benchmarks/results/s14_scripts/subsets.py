"""Every subset of the seven candidates of a sel.py output, chosen per fold by the nested inner median (argv: the jsonl):
how many of the six sets fall below the best baseline (the full run's medians, hard-coded)."""
import json, sys, itertools
import numpy as np
recs = [json.loads(l) for l in open(sys.argv[1])]
sets = sorted({r["set"] for r in recs})
best = {"DHP19 raises (S1_1_2)": 0.0417, "DHP19 curls (S1_1_6)": 0.0192, "letter S": 0.0199, "letter Z": 0.0436,
        "synthetic hand_raise": 0.1488, "synthetic figure3": 0.0531}
C = ["paper", "P10", "P1000", "MAV", "MAA", "occ", "paced"]
rows = []
for n in range(1, len(C) + 1):
    for cands in itertools.combinations(C, n):
        med = {s: np.median([r["outer"][min(cands, key=lambda k: r["inner"][k])] for r in recs if r["set"] == s])
               for s in sets}
        rows.append((sum(med[s] < best[s] for s in sets), -max(med[s] / best[s] for s in sets), cands, med))
rows.sort(key=lambda r: (r[0], r[1]), reverse=True)
print(sets)
for w, m, c, med in rows[:12]:
    print(w, f"{-m:.3f}", c, " ".join(f"{med[s]:.4f}" for s in sets))
