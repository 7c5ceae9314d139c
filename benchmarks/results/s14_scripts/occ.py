"""Prototype (run from the repository root): per-instant state-occupancy objectives on one set; argv: set, modes, weights, relative floor."""
import sys, warnings, time
import numpy as np, torch
sys.path.insert(0, ".")
import torchmove as tm
from torchmove.generation.api import solve
from torchmove.prior import conditioned_weights, trajectory_prior
from benchmarks import predict_humans as ph
torch.set_num_threads(1)
torch.set_default_dtype(torch.float64)
SET = sys.argv[1] if len(sys.argv) > 1 else "letter S"
MODES = sys.argv[2].split(",") if len(sys.argv) > 2 else ["moment"]
WS = [float(x) for x in (sys.argv[3].split(",") if len(sys.argv) > 3 else ["1", "0.1"])]
SCALE = float(sys.argv[4]) if len(sys.argv) > 4 else None
robot = tm.robots.load("human_arm")
demos, n_states = ph.sets(False)[[k for k in ph.sets(False) if SET in k][0]]

def occ_stats(prim, train):
    f = prim.features(train.to_tensor())            # (N, M, D)
    g = prim.hmm.posteriors(f)                       # (N, M, K)
    gb = g.mean(0)                                   # (M, K)
    mu = prim.hmm.means_.reshape(prim.hmm.n_states, -1, f.shape[-1])[:, 0]
    cov = prim.hmm.covars_
    cov = cov.reshape(prim.hmm.n_states, -1, *cov.shape[-2:])[:, 0] if cov.dim() >= 3 else torch.diag_embed(cov)
    if cov.dim() == 2: cov = torch.diag_embed(cov)
    m = gb @ mu
    S = torch.einsum("tk,kde->tde", gb, cov + mu[:, :, None] * mu[:, None, :]) - m[:, :, None] * m[:, None, :]
    return gb, mu, cov, m, S

def factory(stats, mode, lam, shift=None):
    gb, mu, cov, m, S = stats
    if shift is not None:
        m = m + shift
        mu = mu[None] + shift[:, None, :]    # (M, K, D)
    Sinv = torch.linalg.inv(S)
    L = torch.linalg.cholesky(cov)
    logdet = 2 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    def fac(prim, robot):
        def obj(q, idx):
            x = robot.task_features(q, prim.duration)          # (A, M, D)
            if mode == "moment":
                d = x - m
                return lam * 0.5 * torch.einsum("atd,tde,ate->a", d, Sinv, d) / q.shape[-2]
            d = x[:, :, None, :] - mu                          # (A, M, K, D)
            z = torch.linalg.solve_triangular(L, d.unsqueeze(-1), upper=False).squeeze(-1)
            lp = -0.5 * (z ** 2).sum(-1) - 0.5 * logdet + torch.log(gb.clamp_min(1e-300))
            return -lam * torch.logsumexp(lp, -1).sum(-1) / q.shape[-2]
        return obj
    return fac

rows = {}
for i in range(len(demos)):
    keep = torch.ones(len(demos), dtype=torch.bool); keep[i] = False
    train, test = demos[keep], demos[[i]]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        kw = dict(ph.HMM_KW)
        if SCALE is not None: kw = {"min_covar": 1e-4, "min_covar_scale": SCALE}
        prim = tm.MovementPrimitive.learn(train, robot, n_states=n_states, n_components=4, hmm_kwargs=kw)
        prim0 = tm.MovementPrimitive.learn(train, robot, n_states=n_states, n_components=4, hmm_kwargs=ph.HMM_KW)
        qt = test.to_tensor()[0]; qs, qg = qt[0][None], qt[-1][None]
        allq = torch.cat([train.to_tensor().reshape(-1, 4), qt]); lim = robot.joint_limits
        lim = torch.stack([torch.minimum(lim[:, 0], allq.min(0).values - 1e-3), torch.maximum(lim[:, 1], allq.max(0).values + 1e-3)], -1)
        prior = prim.weight_prior()
        r = {"ProMP": ph.errors(robot, prim.basis.trajectory(conditioned_weights(prim.basis, prior, qs, qg))[0].detach(), qt)}
        st = occ_stats(prim, train)
        qpm = prim.basis.trajectory(conditioned_weights(prim.basis, prior, qs, qg)).detach()
        gc = prim.hmm.posteriors(prim.features(qpm))[0]
        gb_, mu_, cov_, _, _ = st
        mc = gc @ mu_
        Sc = torch.einsum("tk,kde->tde", gc, cov_ + mu_[:, :, None] * mu_[:, None, :]) - mc[:, :, None] * mc[:, None, :]
        stc = (gc, mu_, cov_, mc, Sc)
        xs = prim.features(qt[None])[0]
        t = torch.linspace(0, 1, xs.shape[0])[:, None]
        Dp = 3
        fs = robot.task_features(torch.stack([qs.expand(prim.M, -1), qg.expand(prim.M, -1)]), prim.duration)
        qpap = tm.generate(prim0, robot, qs, qg, joint_limits=lim).q[0].detach()
        r["paper"] = ph.errors(robot, qpap, qt)
        r["avgpaper"] = ph.errors(robot, 0.5 * (qpap + qpm[0]), qt)
        for mode0 in MODES:
          shift = None
          if mode0.endswith("w"):
              mode0_ = mode0[:-1]
              _, _, _, mm, _ = (stc if mode0_.endswith("c") else st)
              ds = fs[0, 0, :3] - mm[0, :3]; dg = fs[1, -1, :3] - mm[-1, :3]
              shift = torch.zeros_like(mm); shift[:, :3] = (1 - t) * ds + t * dg
          else:
              mode0_ = mode0
          mode = mode0_.rstrip("c")
          for_st = stc if mode0_.endswith("c") else st
          for_st = stc if mode0.endswith("c") else st
          for _ in [0]:
            for lam in WS:
                res = solve(prim, robot, qs, qg, joint_limits=lim, objective_factory=factory(for_st, mode, lam, shift),
                            history="objective", prior=prior, prior_weight=1.0)
                r[f"{mode0}{lam:g}"] = ph.errors(robot, res.q[0].detach(), qt)
                r[f"avg{mode0}{lam:g}"] = ph.errors(robot, 0.5 * (res.q[0].detach() + qpm[0]), qt)
    for k, v in r.items(): rows.setdefault(k, []).append(v)
    print(i, " ".join(f"{k} {v['hand']:.4f}" for k, v in r.items()), flush=True)
print(SET, "scale", SCALE)
for k, v in rows.items():
    print(f"{k:12s} same {np.median([x['hand'] for x in v]):.5f}  dtw {np.median([x['hand_aligned'] for x in v]):.5f}")
