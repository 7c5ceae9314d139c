import sys, warnings, torch
sys.path.insert(0,'.')
import torchmove as tm
from benchmarks import predict_humans as ph
warnings.simplefilter("ignore"); torch.set_num_threads(1)
robot = tm.robots.load("human_arm")
for name, (demos, ns) in ph.sets(False).items():
    q = demos.to_tensor()
    f = robot.task_features(q, 1.0)
    pv = f[..., :3].var(0).mean(0)   # per-instant across-take variance, mean over time
    vv = f[..., 3:].var(0).mean(0)
    for mc in (0.05, 0.002):
        prim = tm.MovementPrimitive.learn(demos, robot, n_states=ns, n_components=4, hmm_kwargs={"min_covar": mc})
        ev = torch.linalg.eigvalsh(prim.hmm.covars)
        at = float((ev <= mc * 1.0001).double().mean())
        print(f"{name:24s} floor {mc:<6g} eigenvalues at floor {at:.0%}; pos var across takes {pv.numpy().round(5)} vel var {vv.numpy().round(4)}")
