"""A human-trained primitive on real humanoid arms (issue 14): retarget, generate, report.

For each movement (synthetic hand raising and figure "3" on ``human_arm``; the DHP19 Vicon raises) a
primitive is learned with the library defaults, retargeted (:meth:`MovementPrimitive.retarget`) to the
right arms of Unitree G1, iCub, Romeo and the LAAS human model from ``../shared/robots``, and
``tm.generate`` is run on requests made of the retargeted demonstrations' start/goal. Writes
docs/real_robots.md (one table per robot) and one figure per robot (docs/real_robots_<robot>.png).

Usage::

    python benchmarks/real_robots.py [--n 20] [--requests 1000] [--threads 1] [--write docs/real_robots.md]

Requests: the retargeted demonstrations' own (start, goal) pairs first, then convex combinations
``a s_i + (1 - a) s_j`` of two demonstrations' starts and, independently drawn, of two goals (inside the
limits, since the limits are a box), up to ``--requests`` per robot and movement, in one batched call.
"""
from __future__ import annotations

import argparse
import os
import re
import sys
import time
from pathlib import Path

ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
ap.add_argument("--n", type=int, default=20, help="synthetic demonstrations per movement (requests = n)")
ap.add_argument("--requests", type=int, default=1000, help="generate requests per robot and movement")
ap.add_argument("--threads", type=int, default=1)
ap.add_argument("--write", default="docs/real_robots.md")
ap.add_argument("--robots", default=os.environ.get("TORCHMOVE_ROBOTS", "../shared/robots"))
ap.add_argument("--data", default=os.environ.get("TORCHMOVE_DATA", "../shared/data"))
ap.add_argument("--only", default=None, help="comma-separated robot names (default all)")
ARGS = ap.parse_args() if __name__ == "__main__" else None
if ARGS is not None:
    os.environ["OMP_NUM_THREADS"] = str(ARGS.threads)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # this checkout's torchmove first

import numpy as np  # noqa: E402
import torch  # noqa: E402

import torchmove as tm  # noqa: E402
from torchmove import retarget as rt  # noqa: E402
from torchmove.kinematics import Robot  # noqa: E402

ISB = rt.base_rotation(forward="x", left="-z", up="y")   # iCub chest and the LAAS model: y up, z right


def robots(root: Path):
    t = (root / "icub.urdf").read_text()
    for tag in ("visual", "collision"):
        t = re.sub(rf"<{tag}>.*?</{tag}>", "", t, flags=re.S)   # pytorch-kinematics trips on their <texture/>
    t = re.sub(r"<material.*?</material>", "", t, flags=re.S)
    return {
        "g1": (Robot.from_urdf(root / "g1_29dof_rev_1_0.urdf", end_link="right_wrist_pitch_link",
                               base_link="torso_link"), None),
        "icub": (Robot.from_urdf(t, end_link="r_hand", base_link="chest"), ISB),
        "romeo": (Robot.from_urdf(root / "romeo_small.urdf", end_link="r_wrist", base_link="torso"), None),
        "human": (Robot.from_urdf(root / "human.urdf", end_link="right_hand_virtual", base_link="right_clavicle"),
                  ISB),
    }


def dhp_raises(data: Path):
    from scipy.io import loadmat

    from torchmove.data import Demonstrations, from_markers, segment

    s = loadmat(data / "dhp19_vicon" / "S1_1_2.mat")["XYZPOS"][0, 0]
    s = {k: np.asarray(s[k], dtype=np.float64) for k in s.dtype.names}
    pelvis = 0.5 * (s["hipL"] + s["hipR"])
    ik = from_markers(s["shoulderR"], s["elbowR"], s["handR"], torso=(s["shoulderL"], s["shoulderR"], pelvis),
                      scale=1e-3)
    segs = segment(s["handR"][:, 2], "up", expected=10)
    return Demonstrations.from_segments(ik.q, segs, ik.joint_names, M=100, rate=100.0)


def requests(q: torch.Tensor, B: int, limits: torch.Tensor, seed: int = 0):
    """(B, J) starts and goals from the demonstrations q (N, M, J): their own pairs, then convex mixtures
    (clamped into the limits (J, 2): a mixture of two values on a limit can round one ulp past it)."""
    N = q.shape[0]
    g = torch.Generator().manual_seed(seed)
    extra = max(B - N, 0)
    i, j, k, m = (torch.randint(N, (extra,), generator=g) for _ in range(4))
    a, c = (torch.rand(extra, 1, generator=g, dtype=q.dtype) for _ in range(2))
    qs = torch.cat([q[:, 0], a * q[i, 0] + (1 - a) * q[j, 0]])[:B]
    qg = torch.cat([q[:, -1], c * q[k, -1] + (1 - c) * q[m, -1]])[:B]
    lo, hi = limits[:, 0].to(q.dtype), limits[:, 1].to(q.dtype)
    return torch.minimum(torch.maximum(qs, lo), hi), torch.minimum(torch.maximum(qg, lo), hi)


def figure(path, name, robot, R, prim, rets):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(rets), 3, figsize=(13, 3.6 * len(rets)), squeeze=False)
    for row, (mv, (src, r, res)) in enumerate(rets.items()):
        h_src = (src.demonstrator.fk(src.demonstrations) / src.demonstrator.reach).numpy()
        h_ret = ((robot.fk(r.demonstrations) / robot.reach) @ R.T).numpy()
        h_gen = ((robot.fk(res.q.detach().double()) / robot.reach) @ R.T).numpy()
        for k, (a, b, lab) in enumerate(((1, 2, "y (left)"), (0, 2, "x (forward)"))):
            ax = axes[row, k]
            for i in range(h_src.shape[0]):
                ax.plot(h_src[i, :, a], h_src[i, :, b], color="0.75", lw=0.8, label="human" if i == 0 else None)
                ax.plot(h_ret[i, :, a], h_ret[i, :, b], color="C0", lw=0.8, alpha=0.7,
                        label="retargeted" if i == 0 else None)
                ax.plot(h_gen[i, :, a], h_gen[i, :, b], color="C3", lw=0.8, ls="--", alpha=0.7,
                        label="generated" if i == 0 else None)
            ax.set_xlabel(f"{lab} / reach")
            ax.set_ylabel("z (up) / reach")
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(f"{mv}: normalised hand path")
            ax.legend(fontsize=7, loc="best")
        ax = axes[row, 2]
        t = np.linspace(0, 1, r.M)
        lim = robot.joint_limits.numpy()
        for j, jn in enumerate(rt.arm_joints(robot)):
            c = robot.joint_names.index(jn)
            for i in range(r.demonstrations.shape[0]):   # the demonstrations' own requests
                ax.plot(t, res.q[i, :, c].detach().numpy(), color=f"C{j}", lw=0.7, alpha=0.6,
                        label=jn if i == 0 else None)
            for v in lim[c]:
                if np.isfinite(v):
                    ax.axhline(v, color=f"C{j}", lw=0.6, ls=":")
        ax.set_xlabel("normalised time")
        ax.set_ylabel("rad (dotted: limits)")
        ax.set_title(f"{mv}: generated joint trajectories")
        ax.legend(fontsize=6, loc="best")
    fig.suptitle(f"{name}: human-trained primitive retargeted and generated")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(a):
    torch.set_num_threads(a.threads)
    root, data = Path(a.robots), Path(a.data)
    arms = robots(root)
    if a.only:
        arms = {k: v for k, v in arms.items() if k in a.only.split(",")}
    human = tm.robots.load("human_arm")
    movements = {"hand_raise": (tm.data.synthetic("hand_raise", n=a.n, seed=0), {}),
                 "figure3": (tm.data.synthetic("figure3", n=a.n, seed=0), {})}
    if (data / "dhp19_vicon" / "S1_1_2.mat").is_file():
        movements["dhp19_raise"] = (dhp_raises(data), {"hmm_kwargs": {"min_covar": 0.05}, "n_states": 5})
    prims = {}
    for mv, (demos, kw) in movements.items():
        prims[mv] = tm.MovementPrimitive.learn(demos, human, **kw)
        print(f"learned {mv}: {len(demos)} demonstrations", flush=True)
    out = ["# A human-trained primitive on real humanoid arms", "",
           f"Produced by `OMP_NUM_THREADS={a.threads} python benchmarks/real_robots.py --n {a.n} --requests {a.requests}` "
           f"(torch {torch.__version__}, CPU, float64, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}). "
           "Each primitive is learned on `human_arm` with the library defaults and retargeted with "
           "`prim.retarget(robot, base_rotation=R)` (posture matching with the default smoothness "
           "`continuity=0.1`, wrists held at 0; while a demonstration's own request has no weights meeting the "
           "limits (exact LP) or the projected demonstrations overshoot a limit by more than `limit_tol=0.02` "
           "rad, the overshooting joint sides are held a margin inside their limits and the demonstrations "
           "solved again, up to 6 rounds; only then are components added). "
           f"Requests: B = {a.requests} per robot and movement in one batched `tm.generate` call (default "
           "settings): the retargeted demonstrations' own start/goal pairs, then convex combinations of two "
           "demonstrations' starts and (independently) of two goals. The figures show the demonstrations' own "
           "requests.", "",
           "Columns: hand error = median over instants of the distance between the robot's and the human's "
           "normalised hand (fraction of the reach); floor = the same for the closest the arm can get within "
           "its limits (per-instant hand least squares); excess = median of (error - floor), the acceptance "
           "quantity (<= 0.02); LL = log-likelihood under the (unchanged) HMM, training range = the human "
           "demonstrations'; p = components per moving joint; overshoot = the largest limit violation of "
           "the demonstrations projected onto the retargeted basis (rad); margin = the largest margin a joint side "
           "was held inside its limit (rad); not ok = the statuses of the "
           "infeasible or widened requests (count); above replay = the fraction of the demonstrations' own "
           "requests whose generated LL exceeds that demonstration's retargeted replay (paired).", "",
           "Joint limits are exact: a request that ends past a limit is moved to the nearest point (per joint, "
           "in the normalised weights) meeting the limits with the box, boundary values and offset bound (a "
           "small QP, `torchmove.generation.limit_repair`), and optimised on from there inside that set.", "",
           "Where the human's hand path lies outside what the arm can reach within its limits (floor > 0: "
           "G1 and iCub hand raise, iCub DHP19), even the retargeted replay scores far below the training "
           "range under the human's (unchanged) HMM, and no generator can put the median inside it; there "
           "the bar is the generated LL above the replay.", ""]
    for name, (robot, R) in arms.items():
        Rm = torch.eye(3, dtype=torch.float64) if R is None else R
        rows, rets = [], {}
        for mv, prim in prims.items():
            t0 = time.perf_counter()
            r = prim.retarget(robot, base_rotation=R)
            t_ret = time.perf_counter() - t0
            q = r.demonstrations.double()
            err = rt.hand_error(q, robot, prim.demonstrations, human, base_rotation=R)
            floor = rt.hand_floor(prim.demonstrations, human, robot, base_rotation=R, start=q)
            replay = torch.tensor(r.info["retarget"]["replay_log_likelihood"])
            qs, qg = requests(q, a.requests, robot.joint_limits)
            t0 = time.perf_counter()
            res = tm.generate(r, robot, qs, qg)
            t_gen = time.perf_counter() - t0
            bad = {}
            for st in res.status:
                if st != "ok":
                    bad[st] = bad.get(st, 0) + 1
            ll = res.log_likelihood.detach()
            tl = prim.training_log_likelihood
            n_own = min(replay.numel(), ll.numel())
            above = (ll[:n_own].double() > replay[:n_own].double()).double().mean()
            rets[mv] = (prim, r, res)
            info = r.info["retarget"]
            rows.append([mv, f"{float(res.feasible.double().mean()) * 100:.1f} %",
                         ", ".join(f"{k_} {v_}" for k_, v_ in bad.items()) or "-",
                         str(info["n_components"]), f"{info['projected_limit_overshoot']:.3f}",
                         f"{max(max(m_) for m_ in info['limit_margin']):.3f}",
                         f"{float(res.boundary_error.max()):.1e}", f"{float(res.limit_violation.max()):.1e}",
                         f"{float(err.median()):.4f}", f"{float(floor.median()):.4f}",
                         f"{float((err - floor).median()):.4f}",
                         f"{float(tl.min()):.1f} .. {float(tl.max()):.1f}", f"{float(replay.median()):.1f}",
                         f"{float(ll.median()):.1f}", f"{float(above) * 100:.0f} %",
                         f"{t_ret:.1f}", f"{1000 * t_gen / qs.shape[0]:.1f}"])
            print(name, rows[-1], flush=True)
        out += [f"## {name}: `{robot.name}`, {robot.dof} joints, reach {robot.reach:.3f} m", "",
                f"Arm joints (matched): {rt.arm_joints(robot)}; held: "
                f"{[n for n in robot.joint_names if n not in rt.arm_joints(robot)]}.", "",
                "| movement | feasible | not ok | p | overshoot (rad) | margin (rad) | max boundary err (rad) | max limit viol. (rad) | "
                "hand error | floor | excess (median) | training LL range | retargeted replay LL (median) | "
                "generated LL (median) | above replay | retarget s | ms / request |", "|" + "---|" * 17]
        out += ["| " + " | ".join(r_) + " |" for r_ in rows]
        fig_path = Path(a.write).parent / f"real_robots_{name}.png"
        fig_path.parent.mkdir(parents=True, exist_ok=True)
        figure(fig_path, name, robot, Rm, None, rets)
        out += ["", f"![{name}](real_robots_{name}.png)", ""]
        Path(a.write).parent.mkdir(parents=True, exist_ok=True)
        Path(a.write).write_text("\n".join(out) + "\n")     # after every robot: a long run keeps its part
        print(f"written {a.write} ({name})", flush=True)


if __name__ == "__main__":
    main(ARGS)
