"""Matplotlib figures for primitives and generated movements.

All functions take plain tensors/arrays and return the matplotlib ``Figure`` (or draw into given
``Axes``); nothing is shown, so they work headless (Agg backend). Axes are linear; legends sit outside
the data; the demonstrations are drawn as a grey band (range over the demonstrations) or thin grey lines.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import torch

DEMO_COLOUR = "0.55"
BAND_COLOUR = "0.85"


def _np(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().double().numpy()
    return np.asarray(x, dtype=float)


def _pyplot():
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg", "pdf", "svg", "ps", "cairo") and not _has_display():
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _has_display() -> bool:
    import os

    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _handles(axes) -> tuple[list, list]:
    handles, labels = [], []
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    return handles, labels


def _place_legend(legend, axes, fig):
    """``legend``: False (none), True (below the figure, outside every axes) or an Axes to hold it (turned off)."""
    if legend is False or legend is None:
        return None
    handles, labels = _handles(axes)
    if not handles:
        return None
    if legend is True:
        return fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 4), fontsize=8,
                          frameon=False)
    legend.axis("off")
    return legend.legend(handles, labels, loc="center left", fontsize=8, frameon=False, borderaxespad=0.0)


# ------------------------------------------------------------------------------------------ hand paths
def plot_hand_paths(paths: Mapping[str, object], training: object | None = None, axes=None,
                    training_label: str = "demonstrations", legend=True):
    """Normalised hand paths seen from the front (y-z plane) and from the side (x-z plane).

    Args:
        paths: name -> task features ``(M, 6)`` or positions ``(M, 3)`` (hand / reach, dimensionless).
        training: optional ``(N, M, 3+)`` features of the demonstrations (or ``(M, 3+)`` for one movement),
            drawn thin and grey behind the paths.
        axes: optional pair of matplotlib axes (front, side).
        training_label: legend entry of ``training``.
        legend: True (a legend below the figure), False, or an Axes to hold the legend.
    Returns:
        the figure.
    """
    plt = _pyplot()
    if axes is None:
        fig, axes = plt.subplots(1, 2, figsize=(9, 4.6), layout="constrained")
    else:
        fig = axes[0].figure
    front, side = axes
    if training is not None:
        tr = _np(training)
        if tr.ndim == 2:
            tr = tr[None]
        for k, seq in enumerate(tr):
            lab = training_label if k == 0 else None
            front.plot(seq[:, 1], seq[:, 2], color=DEMO_COLOUR, lw=0.6, alpha=0.6, zorder=1, label=lab)
            side.plot(seq[:, 0], seq[:, 2], color=DEMO_COLOUR, lw=0.6, alpha=0.6, zorder=1)
    for name, feat in paths.items():
        p = _np(feat)
        (line,) = front.plot(p[:, 1], p[:, 2], lw=2, label=name, zorder=3)
        side.plot(p[:, 0], p[:, 2], lw=2, color=line.get_color(), zorder=3)
        front.plot(p[0, 1], p[0, 2], "o", color=line.get_color(), ms=4, zorder=4)
        side.plot(p[0, 0], p[0, 2], "o", color=line.get_color(), ms=4, zorder=4)
    front.set_title("hand path, front view (start: dot)")
    front.set_xlabel("y / reach (left +)")
    front.set_ylabel("z / reach (up +)")
    side.set_title("hand path, side view")
    side.set_xlabel("x / reach (forward +)")
    side.set_ylabel("z / reach (up +)")
    for ax in axes:
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    _place_legend(legend, axes, fig)
    return fig


# ------------------------------------------------------------------------------------ joint trajectories
def plot_joint_trajectories(trajectories: Mapping[str, object], joint_names: Sequence[str],
                            limits: object | None = None, axes=None, training: object | None = None,
                            legend=True, training_label: str = "demonstrations", marks: Mapping[str, Sequence[tuple[float, Sequence[float]]]] | None = None):
    """Joint angles over normalised time, one panel per joint.

    Args:
        trajectories: name -> ``(M, J)`` joint angles in radians.
        joint_names: the J names, used as panel titles.
        limits: optional ``(J, 2)`` limits (rad), drawn as labelled dashed lines when they are near the
            data; every panel's title states them.
        training: optional ``(N, M, J)`` demonstrations, drawn as a grey band (their range at each instant);
            one ``(M, J)`` movement (e.g. a primitive's mean) is drawn as a grey line.
        training_label: legend entry of ``training``.
        legend: True (a legend below the figure), False, or an Axes to hold the legend.
        marks: optional name -> [(t, (J,) values)] points to mark (via-points; NaN entries skipped).
    """
    plt = _pyplot()
    J = len(joint_names)
    if axes is None:
        fig, axes = plt.subplots(1, J, figsize=(3.0 * J, 3.4), squeeze=False, layout="constrained")
        axes = axes[0]
    else:
        fig = axes[0].figure
    lim = None if limits is None else _np(limits)
    if training is not None:
        tr = _np(training)
        if tr.ndim == 2:
            tr = tr[None]
        t = np.linspace(0.0, 1.0, tr.shape[1])
        for j in range(J):
            if tr.shape[0] == 1:
                axes[j].plot(t, tr[0, :, j], color=DEMO_COLOUR, lw=1.2, zorder=1,
                             label=training_label if j == 0 else None)
            else:
                axes[j].fill_between(t, tr[:, :, j].min(0), tr[:, :, j].max(0), color=BAND_COLOUR, lw=0, zorder=1,
                                     label=f"{training_label} (range)" if j == 0 else None)
    colours = {}
    for name, q in trajectories.items():
        q = _np(q)
        t = np.linspace(0.0, 1.0, q.shape[0])
        for j in range(J):
            (line,) = axes[j].plot(t, q[:, j], lw=1.6, label=name if j == 0 else None, zorder=3,
                                   color=colours.get(name))
            colours[name] = line.get_color()
    for name, pts in (marks or {}).items():
        label = f"via-point ({name})"
        for tv, vals in pts:
            vals = _np(vals)
            for j in range(J):
                if np.isfinite(vals[j]):
                    axes[j].plot(tv, vals[j], "D", ms=6, mfc="none", mew=1.5, color=colours.get(name, "k"),
                                 zorder=5, label=label)
                    label = None
    for j in range(J):
        ax = axes[j]
        title = joint_names[j]
        if lim is not None:
            lo, hi = lim[j]
            title += f"\nlimits [{lo:.2f}, {hi:.2f}] rad"
            y0, y1 = ax.get_ylim()
            span = max(y1 - y0, 1e-6)
            for v, which in ((lo, "lower"), (hi, "upper")):
                # a limit far from the data would squash it: drawn only when near, always in the title
                if np.isfinite(v) and y0 - 0.5 * span <= v <= y1 + 0.5 * span:
                    ax.axhline(v, color="k", ls="--", lw=0.9, zorder=2)
                    ax.annotate(f"{which} limit", (0.99, v), xycoords=("axes fraction", "data"), ha="right",
                                va="bottom" if which == "lower" else "top", fontsize=7)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("normalised time")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("angle (rad)")
    if lim is not None:
        axes[0].plot([], [], color="k", ls="--", lw=0.9, label="joint limit")
    _place_legend(legend, axes, fig)
    return fig


# ------------------------------------------------------------------------------------- log-likelihoods
def plot_log_likelihoods(rows: Mapping[str, Mapping[str, float]], ax=None, training: object | None = None,
                         legend=True):
    """Log-likelihood per robot (rows) and method (markers) on a linear axis, the training range as a band.

    Args:
        rows: robot -> {method: log-likelihood}.
        training: optional training log-likelihoods (N,) (or a (min, max) pair): their range is drawn as a
            grey band and their median as a line.
        legend: True (a legend below the figure), False, or an Axes to hold the legend.
    """
    plt = _pyplot()
    robots = list(rows)
    if ax is None:
        fig, ax = plt.subplots(figsize=(8, 1.0 + 0.45 * len(robots)), layout="constrained")
    else:
        fig = ax.figure
    methods: list[str] = []
    for r in robots:
        for m in rows[r]:
            if m not in methods:
                methods.append(m)
    if training is not None:
        tr = _np(training).ravel()
        ax.axvspan(float(tr.min()), float(tr.max()), color=BAND_COLOUR, zorder=0,
                   label=f"training demonstrations ({tr.min():.0f} .. {tr.max():.0f})")
        if tr.size > 2:
            ax.axvline(float(np.median(tr)), color=DEMO_COLOUR, lw=1, zorder=1, label="training median")
    y = np.arange(len(robots))[::-1]
    markers = "osD^vP*X"
    offsets = np.linspace(-0.2, 0.2, len(methods)) if len(methods) > 1 else [0.0]
    for i, m in enumerate(methods):
        vals = np.array([rows[r].get(m, np.nan) for r in robots], dtype=float)
        ax.plot(vals, y + offsets[i], markers[i % len(markers)], ms=7, label=m, zorder=3, ls="none")
    ax.set_yticks(y)
    ax.set_yticklabels(robots, fontsize=8)
    ax.set_ylim(-0.6, len(robots) - 0.4)
    ax.set_xlabel("log-likelihood under the HMM (higher = more humanlike)")
    ax.grid(alpha=0.3, axis="x")
    ax.margins(x=0.05)
    _place_legend(legend, [ax], fig)
    return fig


# --------------------------------------------------------------------------------- generate --plot
def _demonstration_features(primitive):
    """Task features of the demonstrations the primitive holds, else of its mean movement, on its demonstrator.

    Returns (features (N, M, 6) or None, joint trajectories (N, M, J) or None, label).
    """
    robot = getattr(primitive, "demonstrator", None)
    if robot is None:
        return None, None, ""
    demos = getattr(primitive, "demonstrations", None)
    q, label = None, ""
    if demos is not None:
        try:
            q = demos.to_tensor(torch.float64) if hasattr(demos, "to_tensor") else torch.as_tensor(demos)
            if q.dim() != 3 or q.shape[-1] != len(primitive.joint_names):
                q = None
            label = f"demonstrations on {getattr(robot, 'name', 'the demonstrator')}"
        except Exception:  # noqa: BLE001 - a figure's background is optional: fall back to the mean
            q = None
    if q is None:
        q = primitive.basis.mean_.detach().to(torch.float64)[None]
        label = f"the primitive's mean movement on {getattr(robot, 'name', 'the demonstrator')}"
    with torch.no_grad():
        feats = robot.task_features(q.to(robot.joint_limits.dtype), primitive.duration)
    return feats, q, label


def plot_generation(primitive, robot, result, title: str | None = None, max_requests: int = 5,
                    via: Sequence[tuple[float, Sequence[float]]] | None = None):
    """The figure of ``torchmove generate --plot``: what was generated, against what was learned.

    Rows: the normalised hand paths of the first ``max_requests`` movements over the demonstrations (or,
    when the primitive does not hold them, over its mean movement), front and side views; the joint
    trajectories with the robot's limits; the log-likelihood of every request against the training range.

    Args:
        primitive: the MovementPrimitive. robot: the Robot the movements are for.
        result: the GenerationResult (``q`` (B, M, J), ``log_likelihood`` (B,), ``feasible`` (B,)).
        via: optional joint-space via-points [(t, (J,) rad)] to mark.
    """
    plt = _pyplot()
    J = len(primitive.joint_names)
    B = int(result.q.shape[0])
    k = min(B, max_requests)
    cols = max(J, 4)
    fig = plt.figure(figsize=(3.1 * cols + 2.6, 11.5), layout="constrained")
    grid = fig.add_gridspec(3, cols + 1, height_ratios=[1.25, 1.0, 0.8], width_ratios=[1.0] * cols + [0.75])
    half = cols // 2
    path_axes = [fig.add_subplot(grid[0, :half]), fig.add_subplot(grid[0, half:cols])]
    feats, demo_q, demo_label = _demonstration_features(primitive)
    names = [f"request {i}" for i in range(k)]
    with torch.no_grad():
        gen = robot.task_features(result.q[:k].to(robot.joint_limits.dtype), primitive.duration)
    plot_hand_paths(dict(zip(names, gen)), training=feats, axes=path_axes, training_label=demo_label,
                    legend=fig.add_subplot(grid[0, cols]))
    joint_axes = [fig.add_subplot(grid[1, j]) for j in range(J)]
    plot_joint_trajectories(dict(zip(names, result.q[:k])), primitive.joint_names, limits=robot.joint_limits,
                            axes=joint_axes, training=demo_q, training_label=demo_label, marks={names[0]: list(via)} if via else None,
                            legend=fig.add_subplot(grid[1, cols]))
    ll_ax = fig.add_subplot(grid[2, :cols])
    ll = _np(result.log_likelihood)
    feasible = _np(result.feasible).astype(bool)
    tr = _np(primitive.training_log_likelihood)
    if tr.size:
        ll_ax.axhspan(float(tr.min()), float(tr.max()), color=BAND_COLOUR, zorder=0,
                      label=f"training demonstrations\n({tr.min():.0f} .. {tr.max():.0f})")
        ll_ax.axhline(float(np.median(tr)), color=DEMO_COLOUR, lw=1, zorder=1, label="training median")
    idx = np.arange(B)
    ll_ax.plot(idx[feasible], ll[feasible], "o", ms=5, zorder=3, label="generated (feasible)", ls="none")
    if (~feasible).any():
        ll_ax.plot(idx[~feasible], ll[~feasible], "x", ms=7, color="tab:red", zorder=3, ls="none",
                   label="generated (infeasible:\nbest effort)")
    ll_ax.set_xlabel("request")
    ll_ax.set_ylabel("log-likelihood")
    ll_ax.set_title("log-likelihood under the HMM against the training range (higher = more humanlike)",
                    fontsize=10)
    if B <= 20:
        ll_ax.set_xticks(idx)
    ll_ax.margins(x=0.05 if B > 1 else 0.5, y=0.15)
    ll_ax.grid(alpha=0.3)
    _place_legend(fig.add_subplot(grid[2, cols]), [ll_ax], fig)
    fig.suptitle(title or f"generated movements for {getattr(robot, 'name', 'the robot')}")
    return fig
