"""Micro-benchmark of the quasi-Newton C++ kernel vs the PyTorch reference, same process, alternating:
active set, projected-Newton KKT step, BFGS update, trial projection at A requests of the generate_bench
problem (J = 4 joints, p = 4). Usage: ``OMP_NUM_THREADS=1 PYTHONPATH=$PWD python benchmarks/qn_kernel_micro.py``."""
import math, sys, time, os
import torch
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
torch.set_num_threads(1)
from generate_bench import setup, requests
from torchmove.generation.problem import build_problem
from torchmove.generation.optim import kkt, quasi_newton as qn
prim, robot, lim, q = setup()
A = int(sys.argv[1]) if len(sys.argv) > 1 else 1000
qs, qg = requests(q, lim, A, seed=A)
prob = build_problem(prim.basis, qs, qg, lim[:, 0].expand(A, -1), lim[:, 1].expand(A, -1), 0.3)
M, J, p = prob.D.shape
n = J * p
gen = torch.Generator().manual_seed(0)
u = prob.project(0.5 * torch.randn(A, J, p, generator=gen, dtype=torch.float64)).x
g = torch.randn(A, n, generator=gen, dtype=torch.float64)
X = torch.randn(A, n, n, generator=gen, dtype=torch.float64)
H = X @ X.transpose(1, 2) + n * torch.eye(n, dtype=torch.float64)
idx = torch.arange(A)
eps = torch.full((A,), 1e-3, dtype=torch.float64)
act = kkt.active_set(prob, u, g.reshape(A, J, p), idx, eps)
rad = torch.full((A,), 0.5, dtype=torch.float64)
s = 0.1 * torch.randn(A, n, generator=gen, dtype=torch.float64)
y = (H @ s[..., None])[..., 0]
upd = torch.ones(A, dtype=torch.bool)
eye = torch.eye(n, dtype=torch.float64)
yt = u + 0.3 * torch.randn(A, J, p, generator=gen, dtype=torch.float64)
real_ext = qn._ext_module
cases = {
    "active_set": lambda e: kkt.active_set(prob, u, g.reshape(A, J, p), idx, eps, ext=e),
    "newton_step (+cap)": lambda e: kkt.newton_step(prob, u, g, H, act, idx, ext=e, rad=rad),
    "bfgs_update": lambda e: qn._bfgs_update(H, s, y, upd, ~upd, eye, ext=e),
}
def proj(e):
    qn._ext_module = real_ext if e else (lambda *a, **k: None)
    try:
        return qn._project_trial(prob, yt, idx)
    finally:
        qn._ext_module = real_ext
cases["trial projection"] = proj
print(f"A = {A}, n = {n}, load {os.getloadavg()}")
print("| piece | PyTorch ms | C++ ms | ratio |")
print("|---|---|---|---|")
for name, f in cases.items():
    t = {False: [], True: []}
    for _ in range(7):
        for e in (False, True):
            t0 = time.perf_counter(); f(e); t[e].append(time.perf_counter() - t0)
    a, b = min(t[False]) * 1e3, min(t[True]) * 1e3
    print(f"| {name} | {a:.2f} | {b:.2f} | {a / b:.1f}x |")
