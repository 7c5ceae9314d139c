"""Matplotlib figures for primitives and generated movements.

All functions take plain tensors/arrays and return the matplotlib ``Figure`` (or draw into a given
``Axes``); nothing is shown, so they work headless (Agg backend).
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import torch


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


def plot_hand_paths(paths: Mapping[str, object], training: object | None = None, axes=None):
    """Normalized hand paths seen from the front (y-z plane) and from the side (x-z plane).

    Args:
        paths: name -> task features ``(M, 6)`` or positions ``(M, 3)`` (normalized by the reach).
        training: optional ``(N, M, 3+)`` training features drawn thin and grey behind the paths.
        axes: optional pair of matplotlib axes.
    Returns:
        the figure.
    """
    plt = _pyplot()
    if axes is None:
        fig, axes = plt.subplots(1, 2, figsize=(9, 4.2))
    else:
        fig = axes[0].figure
    front, side = axes
    if training is not None:
        tr = _np(training)
        for seq in tr:
            front.plot(seq[:, 1], seq[:, 2], color="0.8", lw=0.6, zorder=1)
            side.plot(seq[:, 0], seq[:, 2], color="0.8", lw=0.6, zorder=1)
    for name, feat in paths.items():
        p = _np(feat)
        (line,) = front.plot(p[:, 1], p[:, 2], lw=2, label=name, zorder=3)
        side.plot(p[:, 0], p[:, 2], lw=2, color=line.get_color(), zorder=3)
        front.plot(p[0, 1], p[0, 2], "o", color=line.get_color(), ms=4, zorder=4)
        side.plot(p[0, 0], p[0, 2], "o", color=line.get_color(), ms=4, zorder=4)
    front.set_title("front view (hand / reach)")
    front.set_xlabel("y (left +)")
    front.set_ylabel("z (up +)")
    side.set_title("side view (hand / reach)")
    side.set_xlabel("x (forward +)")
    side.set_ylabel("z (up +)")
    for ax in axes:
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    front.legend(fontsize=8, loc="best")
    fig.tight_layout()
    return fig


def plot_joint_trajectories(trajectories: Mapping[str, object], joint_names: Sequence[str],
                            limits: object | None = None, axes=None):
    """Joint angles over normalized time, one panel per joint.

    Args:
        trajectories: name -> ``(M, J)`` joint angles in radians.
        joint_names: the J names, used as panel titles.
        limits: optional ``(J, 2)`` limits drawn as dashed lines.
    """
    plt = _pyplot()
    J = len(joint_names)
    if axes is None:
        fig, axes = plt.subplots(1, J, figsize=(3.0 * J, 2.8), squeeze=False)
        axes = axes[0]
    else:
        fig = axes[0].figure
    lim = None if limits is None else _np(limits)
    for name, q in trajectories.items():
        q = _np(q)
        t = np.linspace(0.0, 1.0, q.shape[0])
        for j in range(J):
            axes[j].plot(t, q[:, j], lw=1.6, label=name)
    for j in range(J):
        axes[j].set_title(joint_names[j], fontsize=9)
        axes[j].set_xlabel("normalized time")
        axes[j].grid(alpha=0.3)
        if lim is not None:
            for v in lim[j]:
                if np.isfinite(v):
                    axes[j].axhline(v, color="k", ls="--", lw=0.8)
    axes[0].set_ylabel("angle (rad)")
    axes[-1].legend(fontsize=7)
    fig.tight_layout()
    return fig


def plot_log_likelihoods(rows: Mapping[str, Mapping[str, float]], ax=None):
    """Grouped bars of log-likelihood per robot (groups) and method (bars).

    Args:
        rows: robot -> {method: log-likelihood}.
    """
    plt = _pyplot()
    if ax is None:
        fig, ax = plt.subplots(figsize=(8, 3.5))
    else:
        fig = ax.figure
    robots = list(rows)
    methods: list[str] = []
    for r in robots:
        for m in rows[r]:
            if m not in methods:
                methods.append(m)
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(robots))
    for i, m in enumerate(methods):
        vals = [rows[r].get(m, np.nan) for r in robots]
        ax.bar(x + i * width - 0.4 + width / 2, vals, width, label=m)
    ax.set_xticks(x)
    ax.set_xticklabels(robots)
    ax.set_ylabel("log-likelihood under the HMM")
    ax.set_yscale("symlog")
    ax.legend(fontsize=7, ncol=min(len(methods), 4))
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return fig
