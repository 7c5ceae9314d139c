"""``torchmove demo``: the whole pipeline on the embedded synthetic demonstrator.

1. draw N synthetic demonstrations of one movement on the ``human_arm`` demonstrator;
2. learn a MovementPrimitive (per-joint PCA basis + left-right HMM of the normalized hand path);
3. for the bundled robots (humanoid models 1-3, KIBO, model 1 with the elbow limited to 2pi/3), compare
   the demonstrations replayed on the robot, linear interpolation (paper eq. 4) and the optimised
   movement (paper Sec. III-B) for the mean demonstration's start/goal;
4. compare the optimised movement with the minimum hand/joint velocity/acceleration criteria (Sec. IV-D);
5. solve a batch of random requests for all robots in one call and time it;
6. save the primitive and a figure.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

ROBOTS = ("humanoid1", "humanoid2", "humanoid3", "kibo")
N_STATES = {"hand_raise": 5, "figure3": 7}
# The paper's case studies use four components per joint. With the 80 % variance threshold the synthetic
# demonstrations need only 1-2, and a box of 1-2 weights per joint rarely meets new start/goal values.
N_COMPONENTS = 4
TIGHT_ELBOW = 0.35  # rad: an elbow limit that binds for the synthetic raises (their elbow peaks near 0.75 rad)


@dataclass
class DemoReport:
    """What ``torchmove demo`` measured (log-likelihoods under the learned HMM; times in seconds)."""

    kind: str
    n_demos: int
    n_states: int
    n_components: int
    training: dict
    robots: list = field(default_factory=list)      # rows: robot, replay, interpolate, optimised, boundary, violation
    criteria: dict = field(default_factory=dict)    # method -> log-likelihood on humanoid1
    batch: dict = field(default_factory=dict)       # requests, seconds, median LL, feasible
    learn_seconds: float = 0.0
    figure: str | None = None
    primitive_path: str | None = None

    def render(self) -> str:
        t = self.training
        lines = [
            f"torchmove demo: {self.kind}, {self.n_demos} synthetic demonstrations on human_arm",
            f"learned in {self.learn_seconds:.1f} s: {self.n_states}-state left-right HMM, "
            f"{self.n_components} PCA components per joint",
            f"log-likelihood of the mean joint trajectory {t['mean']:.1f}; training demonstrations from "
            f"{t['min']:.1f} (least likely) to {t['max']:.1f} (most likely)",
            "",
            f"{'robot':<22} {'replay':>9} {'interp.':>9} {'optimised':>10} {'bound. err':>10} {'limit viol.':>11}"
            f" {'feasible':>8}",
        ]
        for r in self.robots:
            lines.append(f"{r['robot']:<22} {r['replay']:>9.1f} {r['interpolate']:>9.1f} {r['optimised']:>10.1f} "
                         f"{r['boundary_error']:>10.1e} {r['limit_violation']:>11.1e} "
                         f"{'yes' if r['feasible'] else 'NO':>8}")
        if self.criteria:
            lines += ["", "other criteria on humanoid1 (log-likelihood of the resulting hand path):",
                      "  " + "  ".join(f"{k} {v:.1f}" for k, v in self.criteria.items())]
        if self.batch:
            b = self.batch
            lines += ["", f"batched: {b['requests']} random requests for {len(ROBOTS)} robots in one call: "
                          f"{b['seconds']:.2f} s ({1e3 * b['seconds'] / b['requests']:.2f} ms per request), "
                          f"median log-likelihood {b['median_ll']:.1f}, feasible {b['feasible']}/{b['requests']}"]
        if self.primitive_path:
            lines.append(f"primitive saved: {self.primitive_path}")
        if self.figure:
            lines.append(f"figure saved:    {self.figure}")
        return "\n".join(lines)


def _random_requests(demos_q: torch.Tensor, n: int, generator: torch.Generator, limits: torch.Tensor,
                     noise_rad: float = 0.02):
    """Start/goal pairs near the demonstrations' own start/goal values (rad), inside ``limits``."""
    idx = torch.randint(0, demos_q.shape[0], (n,), generator=generator)
    noise = noise_rad * torch.randn(n, 2, demos_q.shape[-1], generator=generator, dtype=demos_q.dtype)
    lo = limits[:, 0] + 1e-3
    hi = limits[:, 1] - 1e-3
    q_start = torch.minimum(torch.maximum(demos_q[idx, 0] + noise[:, 0], lo), hi)
    q_goal = torch.minimum(torch.maximum(demos_q[idx, -1] + noise[:, 1], lo), hi)
    return q_start, q_goal


def run_demo(kind: str = "hand_raise", out_dir: str | Path = "torchmove-demo", n_demos: int = 50,
             n_requests: int = 200, seed: int = 0, progress: bool = True, plot: bool = True) -> DemoReport:
    """Run the demo pipeline and return its :class:`DemoReport` (see the module docstring)."""
    from . import baselines, data, robots
    from .generation import generate
    from .primitive import MovementPrimitive

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    demos = data.synthetic(kind, n=n_demos, seed=seed)
    human = robots.load("human_arm")
    n_states = N_STATES[kind]
    t0 = time.perf_counter()
    prim = MovementPrimitive.learn(demos, human, n_states=n_states, n_components=N_COMPONENTS, progress=progress)
    learn_s = time.perf_counter() - t0
    prim_path = prim.save(out / f"{kind}.pt")

    ll = prim.training_log_likelihood
    report = DemoReport(kind=kind, n_demos=n_demos, n_states=n_states, n_components=int(prim.basis.n_components),
                        training={"mean": float(prim.mean_log_likelihood), "max": float(ll.max()),
                                  "min": float(ll.min())},
                        learn_seconds=learn_s, primitive_path=str(prim_path))

    q = demos.resample(prim.M).to_tensor(dtype=prim.dtype)
    q_start, q_goal = q[:, 0].mean(0), q[:, -1].mean(0)
    targets = [(name, robots.load(name)) for name in ROBOTS]
    model1 = robots.load("humanoid1")
    elbow = model1.joint_names[-1]
    elbow_low = float(model1.joint_limits[-1, 0])
    targets.append(("humanoid1 elbow<=2pi/3", model1.with_limits({elbow: (elbow_low, 2 * math.pi / 3)})))
    if float(torch.maximum(q_start[-1], q_goal[-1])) < TIGHT_ELBOW:  # else the boundary values break it
        targets.append((f"humanoid1 elbow<={TIGHT_ELBOW}", model1.with_limits({elbow: (elbow_low, TIGHT_ELBOW)})))
    optimised = {}
    for name, robot in targets:
        rep = baselines.replay(prim, robot, q)
        interp = baselines.interpolate(prim, robot, q_start, q_goal)
        res = generate(prim, robot, q_start, q_goal, generator=torch.Generator().manual_seed(seed))
        optimised[name] = (robot, res)
        report.robots.append({"robot": name, "replay": float(rep.log_likelihood.mean()),
                              "interpolate": float(interp.log_likelihood[0]),
                              "optimised": float(res.log_likelihood[0]),
                              "boundary_error": float(res.boundary_error[0]),
                              "limit_violation": float(res.limit_violation[0]),
                              "feasible": bool(res.feasible[0])})

    crit = baselines.compare(prim, model1, q_start, q_goal)
    report.criteria = {"ours": float(crit["ours"].log_likelihood[0])}
    report.criteria.update({k: float(crit[k].log_likelihood[0]) for k in ("MV", "MA", "MAV", "MAA")})

    if n_requests > 0:
        g = torch.Generator().manual_seed(seed)
        starts, goals, robot_list = [], [], []
        for name in ROBOTS:
            robot = robots.load(name)
            s, gl = _random_requests(q, n_requests, g, robot.joint_limits.to(q.dtype))
            starts.append(s)
            goals.append(gl)
            robot_list += [robot] * n_requests
        t0 = time.perf_counter()
        res = generate(prim, robot_list, torch.cat(starts), torch.cat(goals), progress=progress,
                       generator=torch.Generator().manual_seed(seed))
        secs = time.perf_counter() - t0
        report.batch = {"requests": len(robot_list), "seconds": secs,
                        "median_ll": float(res.log_likelihood.median()), "feasible": int(res.feasible.sum())}

    if plot:
        report.figure = str(_figure(prim, demos, q, optimised, report, out / f"{kind}.png"))
    return report


def _figure(prim, demos, q, optimised, report, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .plotting import plot_hand_paths, plot_joint_trajectories, plot_log_likelihoods
    from . import robots

    J = len(prim.joint_names)
    fig = plt.figure(figsize=(3.2 * max(J, 4), 10))
    grid = fig.add_gridspec(3, max(J, 4))
    path_axes = [fig.add_subplot(grid[0, : max(J, 4) // 2]), fig.add_subplot(grid[0, max(J, 4) // 2:])]
    human = robots.load("human_arm")
    with torch.no_grad():
        training = human.task_features(q, prim.duration)
        paths = {name: robot.task_features(res.q[0], prim.duration) for name, (robot, res) in optimised.items()}
    plot_hand_paths(paths, training=training, axes=path_axes)
    joint_axes = [fig.add_subplot(grid[1, j]) for j in range(J)]
    plot_joint_trajectories({name: res.q[0] for name, (robot, res) in optimised.items()},
                            prim.joint_names, axes=joint_axes)
    bar_ax = fig.add_subplot(grid[2, :])
    rows = {r["robot"]: {"replay": r["replay"], "interpolation": r["interpolate"], "optimised": r["optimised"]}
            for r in report.robots}
    plot_log_likelihoods(rows, ax=bar_ax)
    fig.suptitle(f"torchmove demo: {report.kind} — grey: demonstrations on human_arm; colours: optimised movements")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
