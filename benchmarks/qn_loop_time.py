"""Where optimise_qn's time goes at B = 1,000 (the generate_bench requests): the objective evaluations vs the
loop body between two evaluations, per iteration (full batch: >= 900 requests running; the tail: fewer).

    OMP_NUM_THREADS=1 python benchmarks/qn_loop_time.py REPO [--per-iteration]

REPO: the repository whose torchmove is timed (e.g. /work/main or this worktree), so that two checkouts can
be alternated in one shell loop. Prints the total, the evaluation time, the loop body in total and per
iteration (the second of two runs)."""
import sys
import time
import warnings

import torch

repo = sys.argv[1]
sys.path.insert(0, repo + "/benchmarks")
sys.path.insert(0, repo)
from generate_bench import requests, setup  # noqa: E402

import torchmove as tm  # noqa: E402
import torchmove.generation.optim.quasi_newton as qn  # noqa: E402

assert tm.__file__.startswith(repo), tm.__file__
torch.set_num_threads(1)
warnings.simplefilter("ignore")
prim, robot, lim, q = setup()
qs, qg = requests(q, lim, 1000, seed=1000)
tm.generate(prim, robot, qs[:50], qg[:50], joint_limits=lim)
orig = qn._evaluate
log = []


def ev(*a):
    t0 = time.perf_counter()
    r = orig(*a)
    log.append((time.perf_counter(), t0, a[4].shape[0]))
    return r


qn._evaluate = ev
for rep in range(2):
    log.clear()
    t = time.perf_counter()
    r = tm.generate(prim, robot, qs, qg, joint_limits=lim)
    T = time.perf_counter() - t
rows = [(log[i - 1][2], log[i][1] - log[i - 1][0], log[i - 1][0] - log[i - 1][1]) for i in range(1, len(log))]
if "--per-iteration" in sys.argv:
    for i, (A, loop, e) in enumerate(rows):
        print(i, A, f"eval {e * 1e3:.2f} ms  loop {loop * 1e3:.2f} ms")
full = [x for x in rows if x[0] >= 900]
tail = [x for x in rows if x[0] < 900]
print(f"{repo}: total {T:.3f} s, {len(log)} evaluation calls, evaluations {sum(b - a for a, b, _ in ((x[1], x[0], 0) for x in log)):.3f} s, "
      f"loop body {sum(x[1] for x in rows):.3f} s ({len(full)} full-batch iterations {1e3 * sum(x[1] for x in full) / max(1, len(full)):.2f} ms each, "
      f"{len(tail)} tail iterations {1e3 * sum(x[1] for x in tail) / max(1, len(tail)):.2f} ms each), "
      f"after the last evaluation {t + T - log[-1][0]:.3f} s")
