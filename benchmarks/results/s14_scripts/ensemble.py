"""Ensembles (the mean joint trajectory of 2 or 3 predictions) from an ensemble_predictions.py output (argv: the jsonl)."""
import json, itertools, numpy as np, torch, sys
sys.path.insert(0, ".")
import torchmove as tm
torch.set_default_dtype(torch.float64)
robot = tm.robots.load("human_arm")
recs=[json.loads(l) for l in open(sys.argv[1])]
sets=sorted({r["set"] for r in recs})
def he(q, qt):
    with torch.no_grad():
        return float((robot.fk(q) - robot.fk(qt)).norm(dim=-1).mean() / robot.reach)
for r in recs:
    r["true"]=torch.tensor(r["true"]); r["pred"]={k:torch.tensor(v) for k,v in r["pred"].items()}
base=["eq4","MV","MA","MAV","MAA","ProMP"]
ks=list(recs[0]["pred"])
print(ks)
def med(s, combo):
    rs=[r for r in recs if r["set"]==s]
    return np.median([he(sum(r["pred"][k] for k in combo)/len(combo), r["true"]) for r in rs])
single={s:{k:med(s,(k,)) for k in ks} for s in sets}
bestb={s:min(single[s][k] for k in ks if k in base) for s in sets}
for s in sets: print(s, " ".join(f"{k} {v:.4f}" for k,v in single[s].items()))
ours=["paper","P10","P1000","paced","occ"]
rows=[]
for n in (2,3):
  for c in itertools.combinations(ours+["ProMP","MAV","MAA"], n):
    if not any(k in ours for k in c): continue
    m={s:med(s,c) for s in sets}
    rows.append((sum(m[s]<bestb[s] for s in sets), -max(m[s]/bestb[s] for s in sets), c, m))
rows.sort(key=lambda r:(r[0],r[1]),reverse=True)
print({s:round(v,4) for s,v in bestb.items()})
for w,x,c,m in rows[:15]: print(w, f"{-x:.3f}", c, " ".join(f"{m[s]:.4f}" for s in sets))
