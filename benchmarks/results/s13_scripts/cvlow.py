import sys, warnings, torch
sys.path.insert(0,'.')
import torchmove as tm
from benchmarks import predict_humans as ph
from torchmove.prior import select_hmm_min_covar
warnings.simplefilter("ignore"); torch.set_num_threads(1)
robot = tm.robots.load("human_arm")
S = ph.sets(False)
for name in sys.argv[1].split(","):
    demos, ns = next(v for k, v in S.items() if name in k)
    prim = tm.MovementPrimitive.learn(demos[1:], robot, n_states=ns, n_components=4, hmm_kwargs=ph.HMM_KW)
    _, sc, _ = select_hmm_min_covar(prim, robot, (1e-4, 5e-4, 0.002, 0.01, 0.05))
    print(name, {k: round(v, 1) for k, v in sc.items()}, flush=True)
