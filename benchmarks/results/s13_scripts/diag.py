import sys, time, warnings, numpy as np, torch
sys.path.insert(0, '.')
import torchmove as tm
from benchmarks import predict_humans as ph
from torchmove.prior import trajectory_prior, conditioned_weights
warnings.simplefilter("ignore")
torch.set_num_threads(1)
robot = tm.robots.load("human_arm")
demos = ph.letter("S")[:10]
q = demos.to_tensor()
f = robot.task_features(q, 1.0)
print("feature std over all frames:", f.reshape(-1,6).std(0).numpy().round(3))
print("feature range:", (f.reshape(-1,6).max(0).values-f.reshape(-1,6).min(0).values).numpy().round(3))
print("across-take std per frame (mean over t):", f.std(0).mean(0).numpy().round(4))
for i in [0,1,3,5,9]:
    keep = torch.ones(10, dtype=torch.bool); keep[i]=False
    train, test = demos[keep], demos[[i]]
    prim = tm.MovementPrimitive.learn(train, robot, n_states=7, n_components=4, hmm_kwargs=ph.HMM_KW)
    qt = test.to_tensor()[0]; qs, qg = qt[0][None], qt[-1][None]
    allq = torch.cat([train.to_tensor().reshape(-1, 4), qt]); lim = robot.joint_limits
    lim = torch.stack([torch.minimum(lim[:, 0], allq.min(0).values - 1e-3), torch.maximum(lim[:, 1], allq.max(0).values + 1e-3)], -1)
    h = prim.hmm
    cov = h.covars if hasattr(h,'covars') else None
    ev = torch.linalg.eigvalsh(cov)
    print(f"fold {i}: state cov eigenvalues min/max per state:", [(round(float(e.min()),3), round(float(e.max()),3)) for e in ev])
    preds = {}
    preds["paper"] = tm.generate(prim, robot, qs, qg, joint_limits=lim).q[0]
    for w in (10., 1000.):
        tp = trajectory_prior(prim.basis, prim.demonstrations, w, duration=prim.duration)
        preds[w] = tm.generate(prim, robot, qs, qg, joint_limits=lim, prior=tp, prior_weight=1.0).q[0]
    preds["promp"] = prim.basis.trajectory(conditioned_weights(prim.basis, prim.weight_prior(), qs, qg))[0]
    ht = robot.fk(qt)/robot.reach
    ft = robot.task_features(qt[None],1.0)
    with torch.no_grad():
        for k,v in preds.items():
            v=v.detach()
            e = (robot.fk(v)/robot.reach-ht).norm(dim=-1)
            ll = float(prim.log_likelihood(v[None], robot)[0])
            # viterbi
            fv = robot.task_features(v[None],1.0).to(torch.float64)
            st = h.decode(fv[0])[1] if hasattr(h,'decode') else None
            segs = e.reshape(10,10).mean(1).numpy()
            print(f"  {str(k):6s} hand {float(e.mean()):.4f} LL {ll:8.1f} err by decile", segs.round(3))
        llt = float(prim.log_likelihood(qt[None], robot)[0])
        print("  held-out LL", round(llt,1), "train LL", prim.training_log_likelihood.numpy().round(0))
