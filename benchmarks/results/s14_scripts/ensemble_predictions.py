"""Outer LOO predictions (trajectories) of several of ours' variants and baselines, saved for ensemble analysis."""
import sys, warnings, json
import numpy as np, torch
sys.path.insert(0, ".")
import torchmove as tm
from torchmove import baselines
from torchmove.prior import trajectory_prior, conditioned_weights
from torchmove.occupancy import generate_with_occupancy
from benchmarks import predict_humans as ph
torch.set_default_dtype(torch.float64)
robot = tm.robots.load("human_arm")
def fold(args):
    name, i = args
    torch.set_num_threads(1)
    demos, n_states = ph.sets(False)[name]
    keep = torch.ones(len(demos), dtype=torch.bool); keep[i] = False
    train, test = demos[keep], demos[[i]]
    P = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        qt = test.to_tensor()[0]; qs, qg = qt[0][None], qt[-1][None]
        prim = tm.MovementPrimitive.learn(train, robot, n_states=n_states, n_components=4, hmm_kwargs=ph.HMM_KW)
        allq = torch.cat([train.to_tensor().reshape(-1, 4), qt]); lim = robot.joint_limits
        lim = torch.stack([torch.minimum(lim[:, 0], allq.min(0).values - 1e-3), torch.maximum(lim[:, 1], allq.max(0).values + 1e-3)], -1)
        P["paper"] = tm.generate(prim, robot, qs, qg, joint_limits=lim).q[0]
        for k, w in (("P10", (10., 0, 0)), ("P1000", (1000., 0, 0))):
            tp = trajectory_prior(prim.basis, prim.demonstrations, *w, duration=prim.duration)
            P[k] = tm.generate(prim, robot, qs, qg, joint_limits=lim, prior=tp, prior_weight=1.0).q[0]
        P["paced"] = generate_with_occupancy(prim, robot, qs, qg, joint_limits=lim, strength=1.0).q[0]
        op = tm.MovementPrimitive.learn(train, robot, n_states=n_states, n_components=4,
                                        hmm_kwargs={**ph.HMM_KW, "min_covar": 1e-4, "min_covar_scale": 0.02})
        P["occ"] = generate_with_occupancy(op, robot, qs, qg, joint_limits=lim, prior=op.weight_prior()).q[0]
        P["ProMP"] = prim.basis.trajectory(conditioned_weights(prim.basis, prim.weight_prior(), qs, qg))[0]
        for k, fn in baselines.CRITERIA.items():
            P[k] = fn(prim, robot, qs, qg, joint_limits=lim).q[0]
    P = {k: v.detach().numpy().tolist() for k, v in P.items()}
    print(name, i, flush=True)
    return {"set": name, "fold": i, "true": qt.numpy().tolist(), "pred": P}
if __name__ == "__main__":
    import multiprocessing as mp
    names = list(ph.sets(False))
    tasks = [(n, i) for i in range(10) for n in names]
    with mp.get_context("fork").Pool(2) as pool:
        recs = list(pool.imap_unordered(fold, tasks))
    with open(sys.argv[1], "w") as fh:
        for r in recs: fh.write(json.dumps(r) + "\n")
