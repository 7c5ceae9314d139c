"""Box widening with via rows: the exact batched LP (torchmove.generation.box_scale) against the per-(request,
joint) scipy HiGHS loop it replaced, on the same problems, in one process.

``OMP_NUM_THREADS=1 python benchmarks/box_scale_bench.py [B]`` (default B = 1000): hand-raising primitive,
humanoid2, elbow <= 2pi/3, B requests near the demonstrations with a joint-space via-point at t = 0.5 moved
0.3 rad off the mean movement (most need a wider box) and, for a second set, zero end velocities. Prints
the time of ``minimal_box_scale`` (batched) and of the scipy loop on the (request, joint) pairs that need
the LP, their ratio and the largest relative difference of the factors. About 1-2 min at B = 1000 on a
quiet machine (the scipy loop dominates).
"""
from __future__ import annotations

import math
import sys
import time

import torch


def _scipy_lp(E, e, g, s_lo, s_hi, lo, hi) -> float:
    import numpy as np
    from scipy.optimize import linprog

    E, e, g, lo, hi = (x.detach().double().cpu().numpy() for x in (E, e, g, lo, hi))
    p = lo.shape[0]
    keep = np.abs(E).sum(-1) > 0
    A_eq = np.hstack([E[keep], np.zeros((int(keep.sum()), 1))])
    rows = [np.append(np.eye(p)[i], -hi[i]) for i in range(p)] + [np.append(-np.eye(p)[i], lo[i]) for i in range(p)]
    rhs = [0.0] * (2 * p)
    if math.isfinite(float(s_hi)):
        rows.append(np.append(g, 0.0))
        rhs.append(float(s_hi))
    if math.isfinite(float(s_lo)):
        rows.append(np.append(-g, 0.0))
        rhs.append(-float(s_lo))
    c = np.zeros(p + 1)
    c[-1] = 1.0
    res = linprog(c, A_ub=np.array(rows), b_ub=np.array(rhs), A_eq=A_eq, b_eq=e[keep],
                  bounds=[(None, None)] * p + [(1.0, None)], method="highs")
    return float(res.x[-1]) if res.status == 0 else math.inf


def main(B: int = 1000) -> None:
    import torchmove as tm
    from torchmove.generation import build_problem
    from torchmove.generation.box_scale import min_box_scale
    from torchmove.generation.problem import minimal_box_scale

    torch.set_num_threads(1)
    demos = tm.data.synthetic("hand_raise", M=100)
    prim = tm.MovementPrimitive.learn(demos, tm.robots.load("human_arm"), n_states=5, n_components=4, M=100)
    robot = tm.robots.load("humanoid2")
    lim = robot.joint_limits.clone()
    lim[3, 1] = 2 * math.pi / 3
    q = demos.to_tensor()
    g = torch.Generator().manual_seed(0)
    n = torch.randint(0, q.shape[0], (B,), generator=g)
    qs = q[n, 0] + 0.03 * torch.randn(B, 4, generator=g, dtype=q.dtype)
    qg = q[n, -1] + 0.03 * torch.randn(B, 4, generator=g, dtype=q.dtype)
    mean_mid = prim.basis.evaluate(torch.tensor([0.5], dtype=q.dtype))[0][0]
    vq = (mean_mid + 0.3 * torch.randn(B, 4, generator=g, dtype=q.dtype))[:, None]
    sets = {"via": dict(via_t=torch.tensor([0.5], dtype=q.dtype), via_q=vq),
            "velocities": dict(dq_start=torch.zeros(B, 4, dtype=q.dtype), dq_goal=torch.zeros(B, 4, dtype=q.dtype))}
    for name, kw in sets.items():
        prob = build_problem(prim.basis, qs, qg, lim[:, 0].expand(B, 4), lim[:, 1].expand(B, 4), 0.3, **kw)
        t0 = time.perf_counter()
        s = minimal_box_scale(prob)
        t_all = time.perf_counter() - t0
        E, e = prob.rows()
        lo, hi = prob.lo_u, prob.hi_u
        # the (request, joint) pairs that need the LP: the box does not meet the rows (the closed form of
        # the goal row alone is not enough either; minimal_box_scale decides, here every widened pair)
        b, j = (s > 1).nonzero().unbind(-1)
        t0 = time.perf_counter()
        ours = min_box_scale(E[b, j], e[b, j], prob.g_u[j], prob.s_lo[b, j], prob.s_hi[b, j], lo[j], hi[j])
        t_ours = time.perf_counter() - t0
        t0 = time.perf_counter()
        ref = torch.tensor([_scipy_lp(E[bb, jj], e[bb, jj], prob.g_u[jj], prob.s_lo[bb, jj], prob.s_hi[bb, jj],
                                      lo[jj], hi[jj]) for bb, jj in zip(b.tolist(), j.tolist())], dtype=q.dtype)
        t_ref = time.perf_counter() - t0
        both = torch.isfinite(ref) & torch.isfinite(ours)
        rel = float(((ours.clamp(min=1) - ref) / ref).abs()[both].max()) if bool(both.any()) else 0.0
        same_inf = bool(torch.equal(torch.isinf(ref), torch.isinf(ours)))
        print(f"{name}: B = {B}, {b.numel()} (request, joint) pairs widened; minimal_box_scale (whole call) "
              f"{t_all * 1e3:.1f} ms; LP on those pairs: batched {t_ours * 1e3:.1f} ms, scipy loop "
              f"{t_ref * 1e3:.1f} ms, ratio {t_ref / max(t_ours, 1e-9):.1f}x; max rel. difference {rel:.2e}, "
              f"same infeasible set {same_inf}", flush=True)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 1000)
