"""A human-trained primitive on real humanoid arms (issue 14): retarget, generate, report.

For each movement (synthetic hand raising and figure "3" on ``human_arm``; the DHP19 Vicon raises) a
primitive is learned with the library defaults, retargeted (:meth:`MovementPrimitive.retarget`) to the
right arms of Unitree G1, iCub, Romeo and the LAAS human model from ``../shared/robots``, and
``tm.generate`` is run on requests made of the retargeted demonstrations' start/goal. Writes
docs/real_robots.md (one table per robot) and one figure per robot (docs/real_robots_<robot>.png).

Usage::

    python benchmarks/real_robots.py [--n 20] [--threads 1] [--write docs/real_robots.md]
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
ap.add_argument("--threads", type=int, default=1)
ap.add_argument("--write", default="docs/real_robots.md")
ap.add_argument("--robots", default=os.environ.get("TORCHMOVE_ROBOTS", "../shared/robots"))
ap.add_argument("--data", default=os.environ.get("TORCHMOVE_DATA", "../shared/data"))
ap.add_argument("--only", default=None, help="comma-separated robot names (default all)")
ARGS = ap.parse_args() if __name__ == "__main__" else None
if ARGS is not None:
    os.environ["OMP_NUM_THREADS"] = str(ARGS.threads)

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
            for i in range(res.q.shape[0]):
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
           f"Produced by `OMP_NUM_THREADS={a.threads} python benchmarks/real_robots.py --n {a.n}` "
           f"(torch {torch.__version__}, CPU, float64, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}). "
           "Each primitive is learned on `human_arm` with the library defaults and retargeted with "
           "`prim.retarget(robot, base_rotation=R)` (posture matching, wrists held at 0); requests: the "
           "retarget demonstrations' own start/goal, one batched `tm.generate` call per robot and movement "
           f"(B = the number of demonstrations: {a.n} synthetic, 10 DHP19; not 1,000, for time).", "",
           "Columns: hand error = median over instants of the distance between the robot's and the human's "
           "normalised hand (fraction of the reach); floor = the same for the closest the arm can get within "
           "its limits (per-instant hand least squares); excess = median of (error - floor), the acceptance "
           "quantity (<= 0.02); LL = log-likelihood under the (unchanged) HMM, training range = the human "
           "demonstrations'.", ""]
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
            t0 = time.perf_counter()
            res = tm.generate(r, robot, q[:, 0], q[:, -1])
            t_gen = time.perf_counter() - t0
            ll = res.log_likelihood.detach()
            tl = prim.training_log_likelihood
            rets[mv] = (prim, r, res)
            rows.append([mv, f"{float(res.feasible.double().mean()) * 100:.0f} %",
                         f"{float(res.boundary_error.max()):.1e}", f"{float(res.limit_violation.max()):.1e}",
                         f"{float(err.median()):.4f}", f"{float(floor.median()):.4f}",
                         f"{float((err - floor).median()):.4f}",
                         f"{float(tl.min()):.1f} .. {float(tl.max()):.1f}", f"{float(replay.median()):.1f}",
                         f"{float(ll.median()):.1f}", f"{t_ret:.1f}", f"{1000 * t_gen / q.shape[0]:.0f}"])
            print(name, rows[-1], flush=True)
        out += [f"## {name}: `{robot.name}`, {robot.dof} joints, reach {robot.reach:.3f} m", "",
                f"Arm joints (matched): {rt.arm_joints(robot)}; held: "
                f"{[n for n in robot.joint_names if n not in rt.arm_joints(robot)]}.", "",
                "| movement | feasible | max boundary err (rad) | max limit viol. (rad) | hand error | floor | "
                "excess (median) | training LL range | retargeted replay LL (median) | generated LL (median) | "
                "retarget s | ms / request |", "|" + "---|" * 12]
        out += ["| " + " | ".join(r_) + " |" for r_ in rows]
        fig_path = Path(a.write).parent / f"real_robots_{name}.png"
        figure(fig_path, name, robot, Rm, None, rets)
        out += ["", f"![{name}](real_robots_{name}.png)", ""]
    Path(a.write).parent.mkdir(parents=True, exist_ok=True)
    Path(a.write).write_text("\n".join(out) + "\n")
    print(f"written {a.write}")


if __name__ == "__main__":
    main(ARGS)
