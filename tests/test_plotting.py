"""Every figure renders headless (Agg) with its labelled elements, linear axes, no overlapping or clipped
text, and no legend over the data."""
from __future__ import annotations

import itertools
import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

import torchmove as tm  # noqa: E402
from torchmove import demo, plotting  # noqa: E402


@pytest.fixture(scope="module")
def learned():
    demos = tm.data.synthetic("hand_raise", n=12, seed=0)
    human = tm.robots.load("human_arm")
    prim = tm.MovementPrimitive.learn(demos, human, n_states=5, n_components=4)
    q = demos.resample(prim.M).to_tensor(dtype=prim.dtype)
    return prim, human, q


def _texts(fig):
    """Every drawn, non-empty text of the figure with its window extent (tick labels only inside the view)."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    tick_texts, drawn = set(), []
    for ax in fig.axes:
        for axis, (v0, v1) in ((ax.xaxis, ax.get_xlim()), (ax.yaxis, ax.get_ylim())):
            lo, hi = min(v0, v1), max(v0, v1)
            for tick in axis.get_major_ticks() + axis.get_minor_ticks():
                for lab in (tick.label1, tick.label2):
                    tick_texts.add(id(lab))
                    if ax.axison and lo - 1e-9 * (hi - lo) <= tick.get_loc() <= hi + 1e-9 * (hi - lo):
                        drawn.append(lab)
    others = [t for t in fig.findobj(matplotlib.text.Text) if id(t) not in tick_texts]
    out = []
    for t in drawn + others:
        if t.get_visible() and t.get_text().strip():
            out.append((t, t.get_window_extent(renderer)))
    return out


def _check_layout(fig):
    texts = _texts(fig)
    fig_box = fig.bbox
    for t, box in texts:
        # nothing clipped by the figure's edge
        assert box.x0 >= fig_box.x0 - 1 and box.x1 <= fig_box.x1 + 1, t.get_text()
        assert box.y0 >= fig_box.y0 - 1 and box.y1 <= fig_box.y1 + 1, t.get_text()
    for (a, ba), (b, bb) in itertools.combinations(texts, 2):
        overlap_w = min(ba.x1, bb.x1) - max(ba.x0, bb.x0)
        overlap_h = min(ba.y1, bb.y1) - max(ba.y0, bb.y0)
        assert overlap_w <= 1 or overlap_h <= 1, f"{a.get_text()!r} overlaps {b.get_text()!r}"
    renderer = fig.canvas.get_renderer()
    data_axes = [ax for ax in fig.axes if ax.axison]
    legends = [lg for lg in fig.findobj(matplotlib.legend.Legend)]
    assert legends, "no legend"
    for lg in legends:
        lb = lg.get_window_extent(renderer)
        for ax in data_axes:
            ab = ax.get_window_extent(renderer)
            inter_w = min(lb.x1, ab.x1) - max(lb.x0, ab.x0)
            inter_h = min(lb.y1, ab.y1) - max(lb.y0, ab.y0)
            assert inter_w <= 1 or inter_h <= 1, "a legend lies over the data of an axes"
    for ax in data_axes:
        assert ax.get_xscale() == "linear" and ax.get_yscale() == "linear"
        assert ax.get_xlabel() and (ax.get_ylabel() or ax.get_title() or ax.get_yticklabels())


def _legend_labels(fig):
    return [t.get_text() for lg in fig.findobj(matplotlib.legend.Legend) for t in lg.get_texts()]


def test_hand_paths_figure(learned):
    prim, human, q = learned
    feats = human.task_features(q, prim.duration)
    fig = plotting.plot_hand_paths({"mean": feats.mean(0), "first": feats[0]}, training=feats)
    front, side = fig.axes
    assert "front" in front.get_title() and "side" in side.get_title()
    assert front.get_xlabel().startswith("y") and side.get_xlabel().startswith("x")
    assert "reach" in front.get_ylabel()
    assert {"mean", "first", "demonstrations"} <= set(_legend_labels(fig))
    _check_layout(fig)
    plt.close(fig)


def test_joint_figure_labels_its_limits(learned):
    prim, human, q = learned
    limits = torch.tensor([[-0.5, 3.1], [-0.9, 0.6], [-1.5, 1.5], [-0.05, 2.09]])
    fig = plotting.plot_joint_trajectories({"mean": q.mean(0)}, prim.joint_names, limits=limits, training=q)
    axes = [ax for ax in fig.axes if ax.axison]
    assert len(axes) == 4
    for ax, name, (lo, hi) in zip(axes, prim.joint_names, limits.tolist()):
        assert name in ax.get_title() and f"[{lo:.2f}, {hi:.2f}] rad" in ax.get_title()
        assert ax.get_xlabel() == "normalised time"
    assert axes[0].get_ylabel() == "angle (rad)"
    labels = _legend_labels(fig)
    assert "joint limit" in labels and "mean" in labels and any("demonstrations" in s for s in labels)
    notes = [t.get_text() for ax in axes for t in ax.texts]
    assert "upper limit" in notes and "lower limit" in notes   # shoulder_abduction's are near its data
    # the band spans the demonstrations' range at every instant
    band = [c for c in axes[1].collections][0]
    ys = band.get_paths()[0].vertices[:, 1]
    assert ys.min() == pytest.approx(float(q[:, :, 1].min())) and ys.max() == pytest.approx(float(q[:, :, 1].max()))
    _check_layout(fig)
    plt.close(fig)


def test_log_likelihood_figure_is_linear_with_the_training_band():
    rows = {"humanoid1": {"replay": 405.2, "optimised": 617.9}, "humanoid3": {"replay": 365.0, "optimised": 616.2},
            "a rather long robot name": {"replay": -1593.0, "optimised": 1290.0}}
    training = np.array([-121.7, 300.0, 564.9])
    fig = plotting.plot_log_likelihoods(rows, training=training)
    ax = [a for a in fig.axes if a.axison][0]
    assert ax.get_xscale() == "linear" and "log-likelihood" in ax.get_xlabel()
    assert [t.get_text() for t in ax.get_yticklabels()] == list(rows)
    labels = _legend_labels(fig)
    assert {"replay", "optimised", "training median"} <= set(labels)
    assert any(s.startswith("training demonstrations (-122 .. 565)") for s in labels)
    # linear: equal differences are equal distances (365 vs 618 no longer look alike; -1593 vs 1290 differ)
    to_px = ax.transData.transform
    d = lambda a, b: abs(to_px((a, 0))[0] - to_px((b, 0))[0])  # noqa: E731
    assert d(365.0, 618.0) == pytest.approx(d(0.0, 253.0), rel=1e-9)
    assert d(-1593.0, 0.0) > 1.2 * d(0.0, 1290.0)
    _check_layout(fig)
    plt.close(fig)


def _interp_result(prim, robot, q_start, q_goal, feasible=None):
    res = tm.baselines.interpolate(prim, robot, q_start, q_goal)
    if feasible is not None:
        res.feasible = torch.as_tensor(feasible)
    return res


def test_generate_plot_figure(learned):
    prim, human, q = learned
    robot = tm.robots.load("humanoid2")
    res = _interp_result(prim, robot, q[:3, 0], q[:3, -1], feasible=[True, False, True])
    fig = plotting.plot_generation(prim, robot, res, title="torchmove generate: test", via=[(0.5, [math.nan, 0.3,
                                                                                                    math.nan, math.nan])])
    assert fig._suptitle.get_text() == "torchmove generate: test"
    axes = [ax for ax in fig.axes if ax.axison]
    assert len(axes) == 2 + 4 + 1
    labels = _legend_labels(fig)
    for want in ("request 0", "request 2", "joint limit", "generated (feasible)", "training median"):
        assert want in labels, (want, labels)
    assert any("infeasible" in s for s in labels)
    assert any("mean movement" in s or "demonstrations on" in s for s in labels)  # the hand paths' background
    assert any(s.startswith("via-point") for s in labels)
    ll_ax = axes[-1]
    assert ll_ax.get_ylabel() == "log-likelihood" and ll_ax.get_xlabel() == "request"
    assert "training range" in ll_ax.get_title()
    _check_layout(fig)
    plt.close(fig)


def test_demo_figure(learned, tmp_path):
    prim, human, q = learned
    s, g = q[:, 0].mean(0), q[:, -1].mean(0)
    optimised, rows = {}, []
    for name in ("humanoid1", "humanoid2", "humanoid3 with a long label"):
        robot = tm.robots.load(name.split()[0])
        res = _interp_result(prim, robot, s, g)
        rep = tm.baselines.replay(prim, robot, q)
        optimised[name] = (robot, res, [(0.5, torch.tensor([math.nan, 0.3, math.nan, math.nan]))]
                           if name == "humanoid1" else None)
        rows.append(demo._row(name, "joint", rep, res, res))
    ll = prim.training_log_likelihood
    report = demo.DemoReport(kind="hand_raise", n_demos=12, n_states=5, n_components=4,
                             training={"mean": 0.0, "min": float(ll.min()), "max": float(ll.max())}, robots=rows)
    path = demo._figure(prim, q, optimised, report, tmp_path / "demo.png")
    assert path.stat().st_size > 20_000
    # the figure object is closed after saving: rebuild it the same way and inspect it
    closed = plt.close
    kept = {}
    try:
        plt.close = lambda fig=None: kept.setdefault("fig", fig)
        demo._figure(prim, q, optimised, report, tmp_path / "demo2.png")
    finally:
        plt.close = closed
    fig = kept["fig"]
    assert "torchmove demo" in fig._suptitle.get_text()
    labels = _legend_labels(fig)
    for want in ("humanoid1", "humanoid3 with a long label", "replay (mean)", "interpolation (eq. 4)", "optimised",
                 "training median"):
        assert want in labels, (want, labels)
    assert any("demonstrations on human_arm" in s for s in labels)
    _check_layout(fig)
    plt.close(fig)
