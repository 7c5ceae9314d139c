"""Per set: the relative floor's per-feature values and the share of whitened eigenvalues at it (all 10 takes,
4 components, the set's states). Run from the repository root with PYTHONPATH=. OMP_NUM_THREADS=1."""
import sys, warnings, torch
import torchmove as tm
from benchmarks import predict_humans as ph
warnings.simplefilter("ignore"); torch.set_num_threads(1)
robot = tm.robots.load("human_arm")
only = sys.argv[1] if len(sys.argv) > 1 else ""
for name, (demos, ns) in ph.sets(False).items():
    if only not in name:
        continue
    for c in (0.01, 0.05, 0.2):
        prim = tm.MovementPrimitive.learn(demos, robot, n_states=ns, n_components=4,
                                          hmm_kwargs={"min_covar": 1e-4, "min_covar_scale": c})
        f = prim.hmm.covar_floor_
        r = f.sqrt()
        ev = torch.linalg.eigvalsh(prim.hmm.covars.detach() / (r[:, None] * r[None, :]))
        at = float((ev <= 1.0001).double().mean())
        print(f"{name:24s} scale {c:<5g} floor {[float(f'{v:.2g}') for v in f.tolist()]} whitened eigenvalues at it {at:.0%}", flush=True)
