"""The ``torchmove`` command: a thin layer over the Python API.

    torchmove demo                      the whole pipeline on the embedded synthetic demonstrator
    torchmove robots                    the bundled robots and their numbers
    torchmove learn  --out prim.pt ...  learn a primitive from demonstrations (synthetic, NPZ or CSV)
    torchmove info   prim.pt            what a saved primitive holds
    torchmove generate prim.pt ...      natural movements for a robot, saved as NPZ (+ a figure)
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from .errors import TorchmoveError


def _floats(text: str) -> list[float]:
    try:
        return [float(v) for v in text.replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers (radians), got {text!r}")


def _set_threads(n: int | None) -> None:
    import torch

    if n:
        torch.set_num_threads(n)


def cmd_demo(args) -> int:
    from .demo import run_demo

    report = run_demo(kind=args.kind, out_dir=args.out, n_demos=args.demos, n_requests=args.requests,
                      seed=args.seed, progress=not args.no_progress, plot=not args.no_plot)
    print(report.render())
    return 0


def cmd_robots(args) -> int:
    from . import robots

    print(f"{'name':<11} {'dof':>3} {'links (m)':<22} {'reach (m)':>9}  limits (rad)")
    for name in robots.names():
        r = robots.load(name)
        links = ", ".join(f"{v:.3f}" for v in r.link_lengths.tolist() if v > 0)
        lim = "  ".join(f"[{lo:+.2f},{hi:+.2f}]" for lo, hi in r.joint_limits.tolist())
        print(f"{name:<11} {r.dof:>3} {links:<22} {r.reach:>9.3f}  {lim}")
    print("joints:", ", ".join(robots.load(robots.names()[0]).joint_names))
    return 0


def _robot(spec: str, end_link: str):
    """A bundled robot by name, or a URDF file."""
    from . import robots
    from .kinematics import Robot

    if spec in robots.names():
        return robots.load(spec)
    if not Path(spec).is_file():
        raise TorchmoveError(f"robot {spec!r} is neither a bundled robot ({', '.join(robots.names())}) nor a URDF file")
    return Robot.from_urdf(spec, end_link=end_link)


def _writable(path: str) -> None:
    parent = Path(path).resolve().parent
    if not parent.is_dir():
        raise TorchmoveError(f"cannot write {path!r}: the folder {str(parent)!r} does not exist")


def _load_demos(args):
    from . import data

    if args.synthetic:
        return data.synthetic(args.synthetic, n=args.demos, seed=args.seed)
    if args.data:
        return data.load(args.data)
    raise TorchmoveError("give the demonstrations: --synthetic hand_raise|figure3, or --data FILE (.npz/.csv)")


def cmd_learn(args) -> int:
    from .demo import N_STATES
    from .primitive import MovementPrimitive

    _writable(args.out)
    demos = _load_demos(args)
    demonstrator = _robot(args.demonstrator, args.end_link)
    n_states = args.states or N_STATES.get(args.synthetic or "", 5)
    components = None if args.components == 0 else args.components
    prim = MovementPrimitive.learn(demos, demonstrator, n_states=n_states, variance=args.variance,
                                   n_components=components, M=args.M, progress=not args.no_progress)
    prim.save(args.out)
    print(f"learned from {len(demos)} demonstrations: {prim.hmm.n_states} states, "
          f"up to {prim.basis.n_components} components per joint; saved {args.out}")
    _print_summary(prim)
    return 0


def _print_summary(prim) -> None:
    ll = prim.training_log_likelihood
    print(f"joints: {', '.join(prim.joint_names)}; M = {prim.M}")
    print(f"log-likelihood: mean joint trajectory {float(prim.mean_log_likelihood):.1f}; training "
          f"demonstrations from {float(ll.min()):.1f} (least likely) to {float(ll.max()):.1f} (most likely)")
    evr = prim.basis.explained_variance_ratio_
    for j, name in enumerate(prim.joint_names):
        k = int(prim.basis.component_mask[j].sum())
        print(f"  {name:<20} {k} component{'s' if k != 1 else ''} explain {100 * float(evr[j].sum()):.1f} % "
              f"of the variance")


def cmd_info(args) -> int:
    from .primitive import MovementPrimitive

    prim = MovementPrimitive.load(args.primitive)
    print(f"{args.primitive}: {prim.hmm.n_states}-state HMM, {prim.basis.n_components} components per joint")
    _print_summary(prim)
    return 0


def cmd_generate(args) -> int:
    import numpy as np
    import torch

    from . import robots
    from .generation import generate
    from .primitive import MovementPrimitive

    _writable(args.out)
    prim = MovementPrimitive.load(args.primitive)
    robot = _robot(args.robot, args.end_link)
    if args.elbow_limit is not None:
        lo = float(robot.joint_limits[-1, 0])
        robot = robot.with_limits({robot.joint_names[-1]: (lo, math.radians(args.elbow_limit))})
    if args.requests:
        req = np.load(args.requests)
        missing = [k for k in ("q_start", "q_goal") if k not in req.files]
        if missing:
            raise TorchmoveError(f"{args.requests!r} lacks {', '.join(missing)}; expected an NPZ with arrays "
                                 f"q_start and q_goal of shape (B, J) in radians (it has: {', '.join(req.files)})")
        q_start, q_goal = torch.as_tensor(req["q_start"]), torch.as_tensor(req["q_goal"])
    else:
        if args.start is None or args.goal is None:
            raise TorchmoveError("give --start and --goal (comma-separated radians, one per joint), "
                                 "or --requests FILE.npz with arrays q_start and q_goal of shape (B, J)")
        q_start, q_goal = torch.tensor(args.start), torch.tensor(args.goal)
    q_start, q_goal = q_start.to(prim.dtype), q_goal.to(prim.dtype)
    res = generate(prim, robot, q_start, q_goal, progress=not args.no_progress)
    out = res.to_numpy()
    np.savez(args.out, **out)
    ll = res.log_likelihood
    print(f"{ll.numel()} movement(s) for {args.robot}: log-likelihood median {float(ll.median()):.1f}, "
          f"feasible {int(res.feasible.sum())}/{ll.numel()}, boundary error max {float(res.boundary_error.max()):.1e} rad, "
          f"limit violation max {float(res.limit_violation.max()):.1e} rad; saved {args.out}")
    if args.plot:
        from .plotting import plot_joint_trajectories

        fig = plot_joint_trajectories({f"request {i}": res.q[i] for i in range(min(5, res.q.shape[0]))},
                                      prim.joint_names, limits=robot.joint_limits)
        fig.savefig(args.plot, dpi=120)
        print(f"figure: {args.plot}")
    n_bad = int((~res.feasible).sum())
    if n_bad:
        print(f"torchmove: warning: {n_bad} of {ll.numel()} request(s) are infeasible (boundary values outside "
              f"the limits, or not reachable inside the weight box: learn with more components, e.g. "
              f"--components 4); their best effort is saved", file=sys.stderr)
        return 3
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="torchmove", description="Natural robot movements from human demonstrations.")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own choice)")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="learn hand raising from the synthetic demonstrator and generate for the bundled robots")
    d.add_argument("--kind", default="hand_raise", choices=["hand_raise", "figure3"])
    d.add_argument("--out", default="torchmove-demo", help="folder for the figure and the saved primitive")
    d.add_argument("--demos", type=int, default=50, help="number of synthetic demonstrations")
    d.add_argument("--requests", type=int, default=100, help="random requests per robot in the batched run")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--no-progress", action="store_true")
    d.add_argument("--no-plot", action="store_true")
    d.set_defaults(func=cmd_demo)

    r = sub.add_parser("robots", help="list the bundled robots")
    r.set_defaults(func=cmd_robots)

    le = sub.add_parser("learn", help="learn a movement primitive")
    src = le.add_mutually_exclusive_group()
    src.add_argument("--synthetic", choices=["hand_raise", "figure3"])
    src.add_argument("--data", help="demonstrations file (.npz or .csv, see torchmove.data.save)")
    le.add_argument("--demonstrator", default="human_arm", help="bundled robot name or URDF path")
    le.add_argument("--end-link", default="hand", help="end link when --demonstrator is a URDF path")
    le.add_argument("--states", type=int, default=None,
                    help="HMM states (default: 5 for hand_raise, 7 for figure3, else 5)")
    le.add_argument("--variance", type=float, default=0.8, help="PCA threshold, used with --components 0")
    le.add_argument("--components", type=int, default=4,
                    help="components per joint (default 4, as in the paper; 0 = choose by --variance)")
    le.add_argument("--M", type=int, default=100)
    le.add_argument("--demos", type=int, default=50)
    le.add_argument("--seed", type=int, default=0)
    le.add_argument("--out", required=True)
    le.add_argument("--no-progress", action="store_true")
    le.set_defaults(func=cmd_learn)

    i = sub.add_parser("info", help="describe a saved primitive")
    i.add_argument("primitive")
    i.set_defaults(func=cmd_info)

    g = sub.add_parser("generate", help="generate natural movements for a robot")
    g.add_argument("primitive")
    g.add_argument("--robot", default="humanoid1", help="bundled robot name or URDF path")
    g.add_argument("--end-link", default="hand")
    g.add_argument("--start", type=_floats)
    g.add_argument("--goal", type=_floats)
    g.add_argument("--requests", help="NPZ with q_start, q_goal (B, J)")
    g.add_argument("--elbow-limit", type=float, default=None, help="upper elbow limit in degrees (e.g. 120)")
    g.add_argument("--out", default="movements.npz")
    g.add_argument("--plot", default=None, help="save a figure of the first movements here")
    g.add_argument("--no-progress", action="store_true")
    g.set_defaults(func=cmd_generate)
    return p


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    parser = build_parser()
    args = parser.parse_args(argv)
    _set_threads(args.threads)
    try:
        return args.func(args)
    except (TorchmoveError, OSError) as exc:
        print(f"torchmove: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
