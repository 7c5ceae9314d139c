"""``torchmove demo``: the whole pipeline on the embedded synthetic demonstrator.

1. draw N synthetic demonstrations of one movement on the ``human_arm`` demonstrator;
2. learn a MovementPrimitive (per-joint PCA basis + left-right HMM of the normalized hand path);
3. for the bundled robots (humanoid models 1-3, KIBO, model 1 with the elbow limited to 2pi/3), compare
   the demonstrations replayed on the robot, linear interpolation (paper eq. 4) and the optimised
   movement (paper Sec. III-B) for the mean demonstration's start/goal -- carried to each robot by
   matching the normalised hand position (the paper's request for models 2 and 3) when this build has
   ``torchmove.match_boundary``, else the same joint values -- and, when ``generate`` takes ``via=``, one
   request with a joint-space via-point: one training demonstration's own start, goal and the shoulder
   flexion it passed through at mid-movement (a via-point belongs with the boundary values of the movement
   it was taken from: in the figure "3" the mid-movement shoulder flexion is almost fixed by the start and
   goal, so with the mean start/goal the weight box cannot reach one person's value; the report shows the
   range it can reach);
4. compare the optimised movement with the minimum hand/joint velocity/acceleration criteria (Sec. IV-D);
5. solve a batch of random requests for all robots in one call and time it;
6. predict new people: for ``N_NEW`` fresh synthetic demonstrators (the next seed), each one's own start and
   goal on ``human_arm``, the median normalised hand-path error (mean |hand - hand_person| / reach) of the
   paper's objective, the same + the demonstrations' weight prior (MAP), the paced HMM
   (:mod:`torchmove.occupancy`), eq. 4 interpolation, MV, MA and the ProMP conditioned mean (the prediction
   benchmark's question, ``benchmarks/predict_humans.py``, on the demo's data);
7. save the primitive and a figure.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from . import defaults

ROBOTS = ("humanoid1", "humanoid2", "humanoid3", "kibo")
DEMONSTRATOR = "human_arm"
N_STATES = defaults.N_STATES_BY_MOVEMENT
N_COMPONENTS = defaults.N_COMPONENTS
TIGHT_ELBOW = 0.35  # rad: an elbow limit that binds for the synthetic raises (their elbow peaks near 0.75 rad)
VIA_TIME = 0.5      # normalised time of the demo's via-point request
VIA_DEMO = 1        # the via-point request: this training demonstration's start, goal and its shoulder flexion
                    # at VIA_TIME (a movement a person did make, away from the mean)
VIA_JOINT = 1       # the via-point's joint (shoulder flexion on the bundled arms)
N_NEW = 10          # new synthetic people whose movements the demo predicts (step 6)


@dataclass
class DemoReport:
    """What ``torchmove demo`` measured (log-likelihoods under the learned HMM; times in seconds)."""

    kind: str
    n_demos: int
    n_states: int
    n_components: int
    training: dict
    robots: list = field(default_factory=list)      # rows: robot, request, replay, interpolate, optimised, ...
    criteria: dict = field(default_factory=dict)    # method -> log-likelihood on humanoid1
    batch: dict = field(default_factory=dict)       # requests, seconds, median LL, feasible
    learn_seconds: float = 0.0
    figure: str | None = None
    primitive_path: str | None = None
    notes: list = field(default_factory=list)       # what this build could not show (no via=, no matching)
    via: dict = field(default_factory=dict)         # the via-point request: demo, joint, t, value, reachable ranges
    prediction: dict = field(default_factory=dict)  # new people: n, seed, seconds, errors (method -> median)

    def render(self) -> str:
        t = self.training
        lines = [
            f"torchmove demo: {self.kind}, {self.n_demos} synthetic demonstrations on {DEMONSTRATOR}",
            f"learned in {self.learn_seconds:.1f} s: {self.n_states}-state left-right HMM, "
            f"{self.n_components} PCA components per joint",
            f"log-likelihood of the mean joint trajectory {t['mean']:.1f}; training demonstrations from "
            f"{t['min']:.1f} (least likely) to {t['max']:.1f} (most likely)",
            "",
            f"{'robot':<24} {'request':<13} {'replay':>8} {'interp.':>8} {'optimised':>9} {'bound. err':>10} "
            f"{'limit viol.':>11} {'status':<12}",
        ]
        for r in self.robots:
            lines.append(f"{r['robot']:<24} {r['request']:<13} {r['replay']:>8.1f} {r['interpolate']:>8.1f} "
                         f"{r['optimised']:>9.1f} {r['boundary_error']:>10.1e} {r['limit_violation']:>11.1e} "
                         f"{r['status']:<12}")
        lines += ["request: joint = the mean demonstration's start/goal joint values; hand-matched = carried to the "
                  "robot by matching the normalised hand position; via = with a joint-space via-point"]
        if self.via:
            v = self.via
            lines.append(f"via: demonstration {v['demo']}'s own start/goal ({v['how']}) and the {v['joint']} it passed "
                         f"through at t = {v['t']:g}, {v['value']:.4f} rad")
            if "range" in v:
                (a, b), (c, d) = v["range"], v["range_mean"]
                lines.append(f"     the weight box reaches {v['joint']} in [{a:.4f}, {b:.4f}] rad at t = {v['t']:g} "
                             f"with these boundary values, [{c:.4f}, {d:.4f}] rad with the mean start/goal")
        if self.criteria:
            lines += ["", "other criteria on humanoid1 (log-likelihood of the resulting hand path):",
                      "  " + "  ".join(f"{k} {v:.1f}" for k, v in self.criteria.items())]
        if self.batch:
            b = self.batch
            lines += ["", f"batched: {b['requests']} random requests for {len(ROBOTS)} robots in one call: "
                          f"{b['seconds']:.2f} s ({1e3 * b['seconds'] / b['requests']:.2f} ms per request), "
                          f"median log-likelihood {b['median_ll']:.1f}, feasible {b['feasible']}/{b['requests']}"]
        if self.prediction:
            pr = self.prediction
            ranked = sorted(pr["errors"].items(), key=lambda kv: kv[1])
            lines += ["", f"predicting {pr['n']} new people (synthetic seed {pr['seed']}) from their own start/goal on "
                          f"{DEMONSTRATOR}, median hand-path error / reach, lowest first ({pr['seconds']:.1f} s):",
                      "  " + "  ".join(f"{k} {v:.4f}" for k, v in ranked),
                      "  (ours: the paper's objective; + prior: MAP with the demonstrations' weight distribution; "
                      "paced: the HMM at the demonstrators' pace, torchmove.occupancy)"]
        lines += [f"note: {n}" for n in self.notes]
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


def _matcher():
    """``torchmove.match_boundary(q, from_robot, to_robot)`` when this build has it, else None."""
    import torchmove

    try:
        fn = torchmove.match_boundary
    except AttributeError:
        return None
    return fn if callable(fn) else None


def _supports(fn, name: str) -> bool:
    import inspect

    return name in inspect.signature(fn).parameters


def _status(res, b: int = 0) -> str:
    status = getattr(res, "status", None)
    if status is not None:
        return str(status[b])
    return "ok" if bool(res.feasible[b]) else "infeasible"


def run_demo(kind: str = "hand_raise", out_dir: str | Path = "torchmove-demo", n_demos: int = 50,
             n_requests: int = 200, seed: int = 0, progress: bool = True, plot: bool = True) -> DemoReport:
    """Run the demo pipeline and return its :class:`DemoReport` (see the module docstring)."""
    from . import baselines, data, robots
    from .generation import generate
    from .primitive import MovementPrimitive

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    demos = data.synthetic(kind, n=n_demos, seed=seed)
    human = robots.load(DEMONSTRATOR)
    n_states = N_STATES[kind]
    t0 = time.perf_counter()
    prim = MovementPrimitive.learn(demos, human, n_states=n_states, n_components=N_COMPONENTS,
                                   variance=defaults.VARIANCE, progress=progress)
    learn_s = time.perf_counter() - t0
    prim_path = prim.save(out / f"{kind}.pt")

    ll = prim.training_log_likelihood
    report = DemoReport(kind=kind, n_demos=n_demos, n_states=n_states, n_components=int(prim.basis.n_components),
                        training={"mean": float(prim.mean_log_likelihood), "max": float(ll.max()),
                                  "min": float(ll.min())},
                        learn_seconds=learn_s, primitive_path=str(prim_path))

    q = demos.resample(prim.M).to_tensor(dtype=prim.dtype)
    q_start, q_goal = q[:, 0].mean(0), q[:, -1].mean(0)
    match = _matcher()
    if match is None:
        report.notes.append("this build has no torchmove.match_boundary: every robot gets the demonstrator's "
                            "joint values as start/goal")

    def boundary(robot):
        """The request for ``robot``: the mean demonstration's start/goal, hand-matched when possible."""
        return _boundary_of(match, human, robot, q_start, q_goal)

    targets = [(name, robots.load(name)) for name in ROBOTS]
    model1 = robots.load("humanoid1")
    elbow = model1.joint_names[-1]
    elbow_low = float(model1.joint_limits[-1, 0])
    targets.append(("humanoid1 elbow<=2pi/3", model1.with_limits({elbow: (elbow_low, 2 * math.pi / 3)})))
    s1, g1, _ = boundary(model1)
    if float(torch.maximum(s1[-1], g1[-1])) < TIGHT_ELBOW:  # else the boundary values break it
        targets.append((f"humanoid1 elbow<={TIGHT_ELBOW}", model1.with_limits({elbow: (elbow_low, TIGHT_ELBOW)})))
    optimised = {}
    for name, robot in targets:
        s, g, how = boundary(robot)
        rep = baselines.replay(prim, robot, q)
        interp = baselines.interpolate(prim, robot, s, g)
        res = generate(prim, robot, s, g, generator=torch.Generator().manual_seed(seed))
        optimised[name] = (robot, res, None)
        report.robots.append(_row(name, how, rep, interp, res))

    if _supports(generate, "via"):
        # one demonstration's own start/goal and its shoulder flexion at mid-movement; other joints free
        d_via = VIA_DEMO % q.shape[0]
        j = VIA_JOINT if q.shape[-1] > VIA_JOINT else 0
        s, g, how = _boundary_of(match, human, model1, q[d_via, 0], q[d_via, -1])
        via_q = torch.full_like(q_start, float("nan"))
        via_q[j] = _at_time(q[d_via, :, j], VIA_TIME)
        res = generate(prim, model1, s, g, via=[(VIA_TIME, via_q)], generator=torch.Generator().manual_seed(seed))
        name = f"humanoid1 via t={VIA_TIME:g}"
        optimised[name] = (model1, res, [(VIA_TIME, via_q)])
        rep = baselines.replay(prim, model1, q)
        interp = baselines.interpolate(prim, model1, s, g)
        report.robots.append(_row(name, "via", rep, interp, res))
        report.via = {"demo": d_via, "joint": prim.joint_names[j], "t": VIA_TIME, "value": float(via_q[j]),
                      "how": how}
        report.via.update(_via_ranges(prim, model1, torch.stack([s, s1]), torch.stack([g, g1]), j))
    else:
        report.notes.append("this build's generate has no via= argument: the via-point request is not shown")

    crit = baselines.compare(prim, model1, *boundary(model1)[:2])
    report.criteria = {"ours": float(crit["ours"].log_likelihood[0])}
    report.criteria.update({k: float(crit[k].log_likelihood[0]) for k in ("MV", "MA", "MAV", "MAA")})

    if n_requests > 0:
        g = torch.Generator().manual_seed(seed)
        starts, goals, robot_list = [], [], []
        for name in ROBOTS:
            robot = robots.load(name)
            s, gl = _random_requests(q, n_requests, g, human.joint_limits.to(q.dtype))
            if match is not None:
                with torch.no_grad():
                    m = match(torch.cat([s, gl]), human, robot)
                    m = torch.as_tensor(getattr(m, "q", m), dtype=q.dtype)
                s, gl = m[:n_requests], m[n_requests:]
            else:
                lim = robot.joint_limits.to(q.dtype)
                s = torch.minimum(torch.maximum(s, lim[:, 0] + 1e-3), lim[:, 1] - 1e-3)
                gl = torch.minimum(torch.maximum(gl, lim[:, 0] + 1e-3), lim[:, 1] - 1e-3)
            starts.append(s)
            goals.append(gl)
            robot_list += [robot] * n_requests
        t0 = time.perf_counter()
        res = generate(prim, robot_list, torch.cat(starts), torch.cat(goals), progress=progress,
                       generator=torch.Generator().manual_seed(seed))
        secs = time.perf_counter() - t0
        report.batch = {"requests": len(robot_list), "seconds": secs,
                        "median_ll": float(res.log_likelihood.median()), "feasible": int(res.feasible.sum())}

    if N_NEW > 0:
        report.prediction = _predict_new_people(prim, human, kind, seed + 1, N_NEW)
    if plot:
        report.figure = str(_figure(prim, q, optimised, report, out / f"{kind}.png"))
    return report


def _predict_new_people(prim, human, kind: str, seed: int, n: int) -> dict:
    """Median normalised hand-path error of each method's prediction of n fresh synthetic people's movements
    (their own start and goal; the demonstrator's limits widened to hold their takes, as the benchmark does)."""
    import warnings

    from . import baselines, data
    from .errors import TorchmoveWarning
    from .evaluation import hand_path_error, limits_holding
    from .generation import generate
    from .occupancy import generate_with_occupancy
    from .prior import conditioned_weights

    t0 = time.perf_counter()
    people = data.synthetic(kind, n=n, seed=seed).resample(prim.M).to_tensor(dtype=prim.dtype)
    qs, qg = people[:, 0], people[:, -1]
    lim = limits_holding(human.joint_limits.to(prim.dtype), people)
    prior = prim.weight_prior()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TorchmoveWarning)
        preds = {"ours": generate(prim, human, qs, qg, joint_limits=lim).q,
                 "ours + prior": generate(prim, human, qs, qg, joint_limits=lim, prior=prior).q,
                 "paced": generate_with_occupancy(prim, human, qs, qg, joint_limits=lim, strength=1.0).q,
                 "eq4": baselines.interpolate(prim, human, qs, qg, joint_limits=lim).q,
                 "MV": baselines.CRITERIA["MV"](prim, human, qs, qg, joint_limits=lim).q,
                 "MA": baselines.CRITERIA["MA"](prim, human, qs, qg, joint_limits=lim).q}
    with torch.no_grad():
        preds["ProMP"] = prim.basis.trajectory(conditioned_weights(prim.basis, prior, qs, qg))
    errors = {k: float(hand_path_error(human, v.to(prim.dtype), people).median()) for k, v in preds.items()}
    return {"n": n, "seed": seed, "seconds": time.perf_counter() - t0, "errors": errors}


def _boundary_of(match, human, robot, q_s, q_g):
    """(start, goal, how) of the demonstrator's joint values q_s, q_g carried to ``robot``."""
    if match is None or robot.name == DEMONSTRATOR:
        return q_s, q_g, "joint"
    with torch.no_grad():
        m = match(torch.stack([q_s, q_g]), human, robot)
        m = torch.as_tensor(getattr(m, "q", m), dtype=q_s.dtype)
    return m[0], m[1], "hand-matched"


def _at_time(x: torch.Tensor, t: float) -> torch.Tensor:
    """The value at normalised time t of a trajectory x (M,) sampled at t_k = k / (M - 1) (linear
    interpolation)."""
    pos = t * (x.shape[0] - 1)
    k = min(int(math.floor(pos)), x.shape[0] - 2)
    w = pos - k
    return (1 - w) * x[k] + w * x[k + 1]


def _via_ranges(prim, robot, q_s, q_g, j) -> dict:
    """The values joint j can take at VIA_TIME inside the weight box for the boundary values q_s, q_g (2, J)
    (the via request's and the mean's): {"range": (lo, hi), "range_mean": (lo, hi)} (rad); {} when this
    build cannot compute them."""
    try:
        from .generation.feasible import reachable_range
        from .generation.problem import build_problem
    except ImportError:
        return {}
    lim = robot.joint_limits.to(q_s.dtype)
    prob = build_problem(prim.basis, q_s, q_g, lim[:, 0].expand(2, -1), lim[:, 1].expand(2, -1), defaults.DELTA)
    rr = reachable_range(prob, prim.basis, VIA_TIME)[:, j]
    return {"range": tuple(rr[0].tolist()), "range_mean": tuple(rr[1].tolist())}


def _row(name, how, rep, interp, res) -> dict:
    return {"robot": name, "request": how, "replay": float(rep.log_likelihood.mean()),
            "interpolate": float(interp.log_likelihood[0]), "optimised": float(res.log_likelihood[0]),
            "boundary_error": float(res.boundary_error[0]), "limit_violation": float(res.limit_violation[0]),
            "feasible": bool(res.feasible[0]), "status": _status(res)}


def _figure(prim, q, optimised, report, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from . import robots
    from .plotting import plot_hand_paths, plot_joint_trajectories, plot_log_likelihoods

    J = len(prim.joint_names)
    cols = max(J, 4)
    n_rows = len(report.robots)
    fig = plt.figure(figsize=(3.1 * cols + 2.8, 11.0 + 0.25 * n_rows), layout="constrained")
    grid = fig.add_gridspec(3, cols + 1, height_ratios=[1.2, 0.95, 0.45 + 0.1 * n_rows],
                            width_ratios=[1.0] * cols + [0.8])
    half = cols // 2
    path_axes = [fig.add_subplot(grid[0, :half]), fig.add_subplot(grid[0, half:cols])]
    human = robots.load(DEMONSTRATOR)
    with torch.no_grad():
        training = human.task_features(q, prim.duration)
        paths = {name: robot.task_features(res.q[0], prim.duration) for name, (robot, res, _) in optimised.items()}
    plot_hand_paths(paths, training=training, axes=path_axes, training_label=f"demonstrations on {DEMONSTRATOR}",
                    legend=fig.add_subplot(grid[0, cols]))
    joint_axes = [fig.add_subplot(grid[1, j]) for j in range(J)]
    marks = {name: via for name, (_, _, via) in optimised.items() if via}
    plot_joint_trajectories({name: res.q[0] for name, (robot, res, _) in optimised.items()}, prim.joint_names,
                            axes=joint_axes, training=q, marks=marks, legend=fig.add_subplot(grid[1, cols]))
    ll_ax = fig.add_subplot(grid[2, :cols])
    rows = {r["robot"]: {"replay (mean)": r["replay"], "interpolation (eq. 4)": r["interpolate"],
                         "optimised": r["optimised"]} for r in report.robots}
    plot_log_likelihoods(rows, ax=ll_ax, training=prim.training_log_likelihood,
                         legend=fig.add_subplot(grid[2, cols]))
    ll_ax.set_title("log-likelihood of each robot's movement against the training range", fontsize=10)
    fig.suptitle(f"torchmove demo: {report.kind}, {report.n_demos} demonstrations on {DEMONSTRATOR} (grey) and the "
                 f"optimised movement for each robot")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
