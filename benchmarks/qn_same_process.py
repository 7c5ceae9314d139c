"""Same process, alternating: the optimiser of this checkout vs a baseline checkout's (e.g. main), B = 1000
generate_bench requests: wall time of ``generate``, its time outside ``_evaluate`` (the optimiser's own
work: generate minus the objective evaluations), evaluations per request, statuses, LL agreement.

The baseline's ``torchmove`` package is copied to a temporary folder as ``torchmove_base`` (imports
rewritten) so both run in one process. Usage (1 thread)::

    OMP_NUM_THREADS=1 PYTHONPATH=$PWD python benchmarks/qn_same_process.py --baseline /work/main --reps 4

Caveat (measured 2026-12-22): with the C++ trajectory passes of the HMM extension (evalc), the copied
baseline's *evaluation* runs slower than the same code imported normally (same code on both sides: whole
generate 1.83 vs 1.07 s, time outside _evaluate 0.60 vs 0.52 s), so compare only the time outside
``_evaluate`` here (about +-15 % noise), and whole-generate times in separate processes.
"""
import argparse, os, re, shutil, tempfile
import sys, time, warnings, collections, importlib, torch
warnings.filterwarnings("ignore")
ap = argparse.ArgumentParser()
ap.add_argument("--baseline", default="/work/main", help="checkout holding the baseline torchmove/ (and robots/)")
ap.add_argument("--reps", type=int, default=4)
ap.add_argument("--B", type=int, default=1000)
args = ap.parse_args()
tmp = tempfile.mkdtemp(prefix="qn_base_")
dst = os.path.join(tmp, "torchmove_base")
shutil.copytree(os.path.join(args.baseline, "torchmove"), dst)
if os.path.isdir(os.path.join(args.baseline, "robots")) and not os.path.isdir(os.path.join(dst, "robots")):
    shutil.copytree(os.path.join(args.baseline, "robots"), os.path.join(dst, "robots"))
for root, _, files in os.walk(dst):
    for f in files:
        if f.endswith(".py"):
            p = os.path.join(root, f)
            t = open(p).read()
            t = re.sub(r"\bfrom torchmove\b", "from torchmove_base", t)
            t = re.sub(r"\bimport torchmove\b", "import torchmove_base", t)
            t = re.sub(r"torchmove\.([a-z_])", r"torchmove_base.\1", t)
            open(p, "w").write(t)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__))); sys.path.insert(0, tmp)
torch.set_num_threads(1)
import generate_bench as gb
import torchmove as tm
import torchmove_base as tmm
reps, B = args.reps, args.B
mods = {"main": tmm, "qnc": tm}   # main: the baseline checkout; qnc: this one
setups = {}
ev = collections.defaultdict(float)
def wrap(mod, key):
    qn = importlib.import_module(mod.__name__ + ".generation.optim.quasi_newton")
    orig = qn._evaluate
    def timed_eval(*a, **k):
        t0 = time.perf_counter(); out = orig(*a, **k); ev[key] += time.perf_counter() - t0; return out
    qn._evaluate = timed_eval
wrap(tmm, "main"); wrap(tm, "qnc")
for k, m in mods.items():
    demos = m.data.synthetic("hand_raise", M=100)
    prim = m.MovementPrimitive.learn(demos, m.robots.load("human_arm"), n_states=5, n_components=4, M=100)
    robot = m.robots.load("humanoid2")
    lim = robot.joint_limits.clone(); lim[3, 1] = 2 * 3.141592653589793 / 3
    q = demos.to_tensor()
    qs, qg = gb.requests(q, lim, B, seed=1000)
    m.generate(prim, robot, qs[:1], qg[:1], joint_limits=lim, steps=5)
    setups[k] = (prim, robot, lim, qs, qg)
ts = collections.defaultdict(list); cs = collections.defaultdict(list); res = {}; own = collections.defaultdict(list)
for i in range(reps):
    for k in (("main", "qnc") if i % 2 == 0 else ("qnc", "main")):
        prim, robot, lim, qs, qg = setups[k]
        ev[k] = 0.0
        t0 = time.perf_counter(); c0 = time.process_time()
        r = mods[k].generate(prim, robot, qs, qg, joint_limits=lim)
        ts[k].append(time.perf_counter() - t0); own[k].append(ts[k][-1] - ev[k]); cs[k].append(time.process_time() - c0); res[k] = r
import os
print("uptime", os.getloadavg())
for k in mods:
    r = res[k]
    print(k, "wall", " ".join(f"{t:.3f}" for t in ts[k]), "| min %.3f median %.3f | cpu min %.3f" % (min(ts[k]), sorted(ts[k])[len(ts[k])//2], min(cs[k])),
          "| evals/req %.2f" % r.request_steps.float().mean(), dict(collections.Counter(r.status)), "maxbe %.2e" % r.boundary_error.max())
for k in mods:
    print(k, "generate minus _evaluate (s):", " ".join(f"{t:.3f}" for t in own[k]), "| min %.3f median %.3f" % (min(own[k]), sorted(own[k])[len(own[k])//2]))
print("own-time ratio qnc/main: min %.3f, median %.3f" % (min(own["qnc"]) / min(own["main"]), sorted(own["qnc"])[reps//2] / sorted(own["main"])[reps//2]))
print("ratio qnc/main: min %.3f, median %.3f" % (min(ts["qnc"]) / min(ts["main"]), sorted(ts["qnc"])[reps//2] / sorted(ts["main"])[reps//2]))
a, b = res["main"], res["qnc"]
d = b.log_likelihood - a.log_likelihood
print("LL qnc-main: max|d| %.3e, worse>0.5: %d, worse>1e-6: %d, better>1e-6: %d; median LL %.6f vs %.6f; status diffs %d" % (
    d.abs().max(), (d < -0.5).sum(), (d < -1e-6).sum(), (d > 1e-6).sum(), a.log_likelihood.median(), b.log_likelihood.median(),
    sum(x != y for x, y in zip(a.status, b.status))))
ch = (d.abs() > 1e-6).nonzero().flatten()
print("changed:", [(int(i), round(float(a.log_likelihood[i]), 2), round(float(b.log_likelihood[i]), 2), a.status[i], int(a.request_steps[i]), int(b.request_steps[i])) for i in ch])
