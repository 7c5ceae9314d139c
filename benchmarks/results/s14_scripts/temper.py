"""Paced HMM (forward algorithm with the occupancy as a state prior) on some sets; argv: sets, strengths, relative floor or none, prior weights."""
import sys, warnings, json
import numpy as np, torch
sys.path.insert(0, ".")
import torchmove as tm
from torchmove.generation.api import solve
from torchmove.hmm import inference as inf
from torchmove.occupancy import state_occupancy
from torchmove.prior import conditioned_weights
from benchmarks import predict_humans as ph
torch.set_default_dtype(torch.float64)
robot = tm.robots.load("human_arm")
ALPHAS = [float(a) for a in sys.argv[2].split(",")]
SCALE = None if sys.argv[3] == "none" else float(sys.argv[3])
PW = [float(a) for a in sys.argv[4].split(",")]

def factory(occ, alpha):
    lg = torch.log(occ.clamp_min(1e-300))
    def fac(prim, robot):
        hmm = prim.hmm
        def obj(q, idx):
            x = robot.task_features(q, prim.duration)
            A, M, D = x.shape
            logB = hmm.emission_log_likelihood(x.reshape(-1, D).unsqueeze(-1)).squeeze(-1).reshape(A, M, -1)
            lp, lA = hmm.log_params()
            return -inf.forward(lp.detach(), lA.detach(), logB + alpha * lg) / M
        return obj
    return fac

def fold(args):
    name, i = args
    torch.set_num_threads(1)
    demos, n_states = ph.sets(False)[name]
    keep = torch.ones(len(demos), dtype=torch.bool); keep[i] = False
    train, test = demos[keep], demos[[i]]
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        kw = dict(ph.HMM_KW) if SCALE is None else {"min_covar": 1e-4, "min_covar_scale": SCALE}
        prim = tm.MovementPrimitive.learn(train, robot, n_states=n_states, n_components=4, hmm_kwargs=kw)
        qt = test.to_tensor()[0]; qs, qg = qt[0][None], qt[-1][None]
        allq = torch.cat([train.to_tensor().reshape(-1, 4), qt]); lim = robot.joint_limits
        lim = torch.stack([torch.minimum(lim[:, 0], allq.min(0).values - 1e-3), torch.maximum(lim[:, 1], allq.max(0).values + 1e-3)], -1)
        occ = state_occupancy(prim)
        for a in ALPHAS:
            for pw in PW:
                res = solve(prim, robot, qs, qg, joint_limits=lim, objective_factory=factory(occ, a), history="objective",
                            prior=prim.weight_prior() if pw > 0 else None, prior_weight=pw if pw > 0 else 1.0)
                out[f"a{a:g}p{pw:g}"] = ph.errors(robot, res.q[0].detach(), qt)["hand"]
    return name, i, out

if __name__ == "__main__":
    import multiprocessing as mp
    names = [n for n in ph.sets(False) if any(s in n for s in sys.argv[1].split(","))]
    tasks = [(n, i) for i in range(10) for n in names]
    with mp.get_context("fork").Pool(2) as pool:
        recs = list(pool.imap_unordered(fold, tasks))
    for n in names:
        rs = [r[2] for r in recs if r[0] == n]
        print(n, SCALE, " ".join(f"{k} {np.median([r[k] for r in rs]):.4f}" for k in rs[0]), flush=True)
