"""paced (occupancy state prior) + trajectory priors, outer LOO only, all sets."""
import sys, warnings, json
import numpy as np, torch
sys.path.insert(0, ".")
import torchmove as tm
from torchmove.prior import trajectory_prior
from torchmove.occupancy import generate_with_occupancy
from benchmarks import predict_humans as ph
torch.set_default_dtype(torch.float64)
robot = tm.robots.load("human_arm")
VARS = {"pacedP10": (1.0, (10., 0, 0)), "pacedP1": (1.0, (1., 0, 0)), "pacedMAV": (1.0, (0, 1000., 0)),
        "pacedMAA": (1.0, (0, 0, 1000.)), "paced.5P10": (0.5, (10., 0, 0)), "paced2P10": (2.0, (10., 0, 0)),
        "paced": (1.0, None)}
def hand_err(q, qt):
    with torch.no_grad():
        return float((robot.fk(q) - robot.fk(qt)).norm(dim=-1).mean() / robot.reach)
def fold(args):
    name, i = args
    torch.set_num_threads(1)
    demos, n_states = ph.sets(False)[name]
    keep = torch.ones(len(demos), dtype=torch.bool); keep[i] = False
    train, test = demos[keep], demos[[i]]
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        qt = test.to_tensor()[0]
        prim = tm.MovementPrimitive.learn(train, robot, n_states=n_states, n_components=4, hmm_kwargs=ph.HMM_KW)
        allq = torch.cat([train.to_tensor().reshape(-1, 4), qt]); lim = robot.joint_limits
        lim = torch.stack([torch.minimum(lim[:, 0], allq.min(0).values - 1e-3), torch.maximum(lim[:, 1], allq.max(0).values + 1e-3)], -1)
        for k, (a, w) in VARS.items():
            tp = None if w is None else trajectory_prior(prim.basis, prim.demonstrations, *w, duration=prim.duration)
            q = generate_with_occupancy(prim, robot, qt[0][None], qt[-1][None], joint_limits=lim, strength=a,
                                        prior=tp, prior_weight=1.0).q[0]
            out[k] = hand_err(q.detach(), qt)
    print(name, i, json.dumps(out), flush=True)
    return {"set": name, "fold": i, "outer": out}
if __name__ == "__main__":
    import multiprocessing as mp
    names = list(ph.sets(False))
    tasks = [(n, i) for i in range(10) for n in names]
    with mp.get_context("fork").Pool(2) as pool:
        recs = list(pool.imap_unordered(fold, tasks))
    with open(sys.argv[1], "w") as fh:
        for r in recs: fh.write(json.dumps(r) + "\n")
