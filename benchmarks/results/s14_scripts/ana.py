"""Selection analysis of a sel.py output (argv: the jsonl)."""
import json, sys, numpy as np, itertools
recs = [json.loads(l) for l in open(sys.argv[1])]
sets = sorted({r["set"] for r in recs})
def evaluate(cands):
    out = {}
    for s in sets:
        rs = [r for r in recs if r["set"] == s]
        sel = [min(cands, key=lambda k: r["inner"][k]) for r in rs]
        out[s] = (np.median([r["outer"][k] for r, k in zip(rs, sel)]), sel)
    return out
base = ["paper", "P10", "P1000", "MAV", "MAA"]
for s in sets:
    rs = [r for r in recs if r["set"] == s]
    print(s, " ".join(f"{k} {np.median([r['outer'][k] for r in rs]):.4f}" for k in rs[0]["outer"]))
for cands in (base, base + ["occ", "paced"], ["paper", "paced"], ["paper", "occ", "paced"], ["P10", "occ", "paced"], ["paced", "occ"], ["P10", "paced"]):
    e = evaluate(cands)
    print(cands); [print(f"   {s:25s} {v[0]:.4f} {' '.join(x[:4] for x in v[1])}") for s, v in e.items()]
