"""Nested leave-one-out selection among paper / priors / MAV / MAA / occupancy / paced (run from the repository root); argv: sets, output jsonl."""
import sys, warnings, time, json
import numpy as np, torch
sys.path.insert(0, ".")
import torchmove as tm
from torchmove.generation.api import solve
from torchmove.prior import conditioned_weights, trajectory_prior
from benchmarks import predict_humans as ph
torch.set_default_dtype(torch.float64)
robot = tm.robots.load("human_arm")
SCALE = 0.02

def occ_stats(prim, train):
    f = prim.features(train.to_tensor()); g = prim.hmm.posteriors(f).mean(0)
    return g, prim.hmm.means_, prim.hmm.covars_

def occ_factory(stats, lam=1.0):
    gb, mu, cov = stats
    L = torch.linalg.cholesky(cov); logdet = 2 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    lg = torch.log(gb.clamp_min(1e-300))
    def fac(prim, robot):
        def obj(q, idx):
            x = robot.task_features(q, prim.duration)
            z = torch.linalg.solve_triangular(L, (x[:, :, None, :] - mu).unsqueeze(-1), upper=False).squeeze(-1)
            return -lam * torch.logsumexp(-0.5 * (z ** 2).sum(-1) - 0.5 * logdet + lg, -1).sum(-1) / q.shape[-2]
        return obj
    return fac

CANDS = ["paper", "P10", "P1000", "MAV", "MAA", "occ", "paced"]
def predict_all(train, n_states, qs, qg, lim):
    prim0 = tm.MovementPrimitive.learn(train, robot, n_states=n_states, n_components=4, hmm_kwargs=ph.HMM_KW)
    out = {"paper": tm.generate(prim0, robot, qs, qg, joint_limits=lim).q}
    for k, w in (("P10", (10., 0, 0)), ("P1000", (1000., 0, 0)), ("MAV", (0, 1000., 0)), ("MAA", (0, 0, 1000.))):
        tp = trajectory_prior(prim0.basis, prim0.demonstrations, *w, duration=prim0.duration)
        out[k] = tm.generate(prim0, robot, qs, qg, joint_limits=lim, prior=tp, prior_weight=1.0).q
    from torchmove.occupancy import generate_with_occupancy
    out["paced"] = generate_with_occupancy(prim0, robot, qs, qg, joint_limits=lim, strength=1.0).q
    prim = tm.MovementPrimitive.learn(train, robot, n_states=n_states, n_components=4,
                                      hmm_kwargs={"min_covar": 1e-4, "min_covar_scale": SCALE})
    out["occ"] = solve(prim, robot, qs, qg, joint_limits=lim, objective_factory=occ_factory(occ_stats(prim, train)),
                       history="objective", prior=prim.weight_prior(), prior_weight=1.0).q
    out["ProMP"] = prim0.basis.trajectory(conditioned_weights(prim0.basis, prim0.weight_prior(), qs, qg))
    return {k: v.detach() for k, v in out.items()}

def hand_err(q, qt):
    with torch.no_grad():
        return float((robot.fk(q) - robot.fk(qt)).norm(dim=-1).mean() / robot.reach)

def limits(train_q, extra=None):
    allq = train_q.reshape(-1, 4) if extra is None else torch.cat([train_q.reshape(-1, 4), extra])
    lim = robot.joint_limits
    return torch.stack([torch.minimum(lim[:, 0], allq.min(0).values - 1e-3), torch.maximum(lim[:, 1], allq.max(0).values + 1e-3)], -1)

def fold(args):
    name, i = args
    torch.set_num_threads(1)
    demos, n_states = ph.sets(False)[name]
    keep = torch.ones(len(demos), dtype=torch.bool); keep[i] = False
    train, test = demos[keep], demos[[i]]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        qt = test.to_tensor()[0]
        outer = predict_all(train, n_states, qt[0][None], qt[-1][None], limits(train.to_tensor(), qt))
        inner = {k: [] for k in CANDS}
        tq = train.to_tensor()
        for j in range(len(train)):
            kk = torch.ones(len(train), dtype=torch.bool); kk[j] = False
            qj = tq[j]
            p = predict_all(train[kk], n_states, qj[0][None], qj[-1][None], limits(tq))
            for k in CANDS:
                inner[k].append(hand_err(p[k][0], qj))
    rec = {"set": name, "fold": i, "outer": {k: hand_err(v[0], qt) for k, v in outer.items()},
           "inner": {k: float(np.median(v)) for k, v in inner.items()}, "inner_all": inner}
    print(name, i, json.dumps(rec["outer"]), flush=True)
    return rec

if __name__ == "__main__":
    import multiprocessing as mp
    names = [n for n in ph.sets(False) if any(s in n for s in sys.argv[1].split(","))]
    tasks = [(n, i) for i in range(10) for n in names]
    with mp.get_context("fork").Pool(2) as pool:
        recs = list(pool.imap_unordered(fold, tasks))
    with open(sys.argv[2], "a") as fh:
        for r in recs: fh.write(json.dumps(r) + "\n")
