import sys, warnings, numpy as np, torch
sys.path.insert(0,'.')
import torchmove as tm
from benchmarks import predict_humans as ph
from torchmove.prior import weight_prior, conditioned_weights
warnings.simplefilter("ignore"); torch.set_num_threads(1)
robot = tm.robots.load("human_arm")
SH = [0.0, 0.05, 0.1, 0.2, 0.4, 0.7, 1.0]
def err(basis, w, q):
    with torch.no_grad():
        return (robot.fk(basis.trajectory(w))/robot.reach - robot.fk(q)/robot.reach).norm(dim=-1).mean(-1)
for name, (demos, ns) in ph.sets(False).items():
    Q = demos.to_tensor()
    N = Q.shape[0]
    outer = np.zeros((N, len(SH))); chosen = []; cvll_choice = []
    for i in range(N):
        tr = [k for k in range(N) if k != i]
        prim = tm.MovementPrimitive.learn(demos[tr], robot, n_states=ns, n_components=4, hmm_kwargs=ph.HMM_KW)
        b = prim.basis; q = prim.demonstrations
        for j, s in enumerate(SH):
            pr = weight_prior(b, q, shrinkage=s)
            outer[i, j] = float(err(b, conditioned_weights(b, pr, Q[i, 0], Q[i, -1]), Q[i][None])[0])
        inner = np.zeros((len(tr), len(SH)))
        for n in range(len(tr)):
            keep = [k for k in range(len(tr)) if k != n]
            for j, s in enumerate(SH):
                pr = weight_prior(b, q[keep], shrinkage=s)
                inner[n, j] = float(err(b, conditioned_weights(b, pr, q[n, 0], q[n, -1]), q[n][None])[0])
        chosen.append(int(np.argmin(np.median(inner, 0))))
    med = np.median(outer, 0)
    sel = np.median([outer[i, chosen[i]] for i in range(N)])
    print(f"{name:24s} conditioned mean by shrinkage " + " ".join(f"{s:g}:{m:.4f}" for s, m in zip(SH, med)) +
          f" | inner-LOO chosen {[SH[c] for c in chosen]} -> {sel:.4f}", flush=True)
