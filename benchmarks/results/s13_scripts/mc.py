import sys, time, warnings, json, numpy as np, torch
sys.path.insert(0, '.')
import torchmove as tm
from benchmarks import predict_humans as ph
from torchmove.prior import trajectory_prior, cross_validated_log_likelihood
warnings.simplefilter("ignore")
torch.set_num_threads(1)
robot = tm.robots.load("human_arm")
setname = sys.argv[1]; folds = [int(x) for x in sys.argv[2].split(",")]
grid = [float(x) for x in sys.argv[3].split(",")]
allsets = ph.sets(False)
demos, ns = next(v for k, v in allsets.items() if setname in k)
out = []
for i in folds:
    keep = torch.ones(len(demos), dtype=torch.bool); keep[i]=False
    train, test = demos[keep], demos[[i]]
    qt = test.to_tensor()[0]; qs, qg = qt[0][None], qt[-1][None]
    allq = torch.cat([train.to_tensor().reshape(-1, 4), qt]); lim = robot.joint_limits
    lim = torch.stack([torch.minimum(lim[:, 0], allq.min(0).values - 1e-3), torch.maximum(lim[:, 1], allq.max(0).values + 1e-3)], -1)
    ht = robot.fk(qt)/robot.reach
    row = {}
    for mc in grid:
        t0=time.time()
        prim = tm.MovementPrimitive.learn(train, robot, n_states=ns, n_components=4, hmm_kwargs={"min_covar": mc})
        cv = cross_validated_log_likelihood(prim, robot)
        t1=time.time()
        r = {"cv_sum": float(cv.sum()), "cv_med": float(cv.median())}
        with torch.no_grad():
            r["heldLL"] = float(prim.log_likelihood(qt[None], robot)[0])
        preds = {"paper": tm.generate(prim, robot, qs, qg, joint_limits=lim).q[0]}
        for w in (10., 1000.):
            tp = trajectory_prior(prim.basis, prim.demonstrations, w, duration=prim.duration)
            preds[w] = tm.generate(prim, robot, qs, qg, joint_limits=lim, prior=tp, prior_weight=1.0).q[0]
        with torch.no_grad():
            for k,v in preds.items():
                r[str(k)] = float((robot.fk(v.detach())/robot.reach-ht).norm(dim=-1).mean())
        r["t_cv"]=t1-t0; r["t_gen"]=time.time()-t1
        row[mc]=r
        print(setname, i, mc, {k:(round(v,4) if abs(v)<10 else round(v,1)) for k,v in r.items()}, flush=True)
    best = max(grid, key=lambda m: row[m]["cv_sum"])
    print(f"FOLD {i} cv-best min_covar {best}", flush=True)
