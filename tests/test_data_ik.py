"""Tests of torchmove.data.from_markers (closed-form IK of the 4-DOF arm) and arm_fk."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchmove.data import from_markers
from torchmove.data.ik import FRAMES, arm_fk, body_frame, fill_gaps
from torchmove.errors import DataFormatError, IncompatibleError, ParameterError, ShapeError

LIMITS = np.array([[-0.5, 3.1], [-0.9, 3.1], [-1.5, 1.5], [-0.05, 2.6]])


# ---- independent reference: the contract's closed form written with explicit rotation matrices
def rot(axis, ang):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K  # Rodrigues


def ref_fk(q, Lu=0.28, Lf=0.29):
    """q (T, 4) -> elbow, hand (T, 3) by R1 = rot(-x, a), R2 = rot(-y, f), R3 = rot(z, r), R4 = rot(-y, e)."""
    el, ha = [], []
    for a, f, r, e in np.asarray(q, float):
        R12 = rot([-1, 0, 0], a) @ rot([0, -1, 0], f)
        R1234 = R12 @ rot([0, 0, 1], r) @ rot([0, -1, 0], e)
        elbow = R12 @ [0, 0, -Lu]
        el.append(elbow)
        ha.append(elbow + R1234 @ [0, 0, -Lf])
    return np.array(el), np.array(ha)


def smooth_q(T=150, N=6, seed=0, margin=0.05):
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, T)
    lo, hi = LIMITS[:, 0] + margin, LIMITS[:, 1] - margin
    lo[3] = 0.1  # keep the elbow bent (a straight arm leaves the humeral rotation undefined)
    amp = rng.uniform(0.5, 2.0, (N, 1, 4))
    ph = rng.uniform(0, 2 * np.pi, (N, 1, 4))
    return lo + (hi - lo) * (0.5 + 0.5 * np.sin(2 * np.pi * amp * t[None, :, None] + ph))


def test_arm_fk_matches_reference_and_urdf_convention():
    q = smooth_q(T=40, N=1)[0]
    el, ha = arm_fk(torch.tensor(q))
    rel, rha = ref_fk(q)
    np.testing.assert_allclose(el.numpy(), rel, atol=1e-14)
    np.testing.assert_allclose(ha.numpy(), rha, atol=1e-14)
    # zero pose hangs straight down; positive abduction raises sideways to -y; flexion forward (+x)
    e0, h0 = arm_fk(torch.zeros(4, dtype=torch.float64))
    np.testing.assert_allclose(h0.numpy(), [0, 0, -0.57], atol=1e-15)
    _, h = arm_fk([np.pi / 2, 0, 0, 0])
    np.testing.assert_allclose(h.numpy(), [0, -0.57, 0], atol=1e-12)
    _, h = arm_fk([0, np.pi / 2, 0, 0])
    np.testing.assert_allclose(h.numpy(), [0.57, 0, 0], atol=1e-12)
    _, h = arm_fk([0, 0, 0, np.pi / 2])  # elbow bends the forearm forward
    np.testing.assert_allclose(h.numpy(), [0.29, 0, -0.28], atol=1e-12)


def test_arm_fk_matches_robot_fk_when_available():
    from torchmove import robots

    robot = robots.load("human_arm")
    q = torch.tensor(smooth_q(T=30, N=2), dtype=torch.float64)
    el, hand = arm_fk(q, 0.28, 0.29)
    torch.testing.assert_close(robot.fk(q), hand, atol=1e-9, rtol=0)
    # IK with the robot (its limits guide the branch choice) recovers the angles; FK by the robot matches
    res = from_markers(torch.zeros_like(el), el, hand, robot=robot)
    torch.testing.assert_close(res.q, q, atol=1e-9, rtol=0)
    torch.testing.assert_close(robot.fk(res.q), hand, atol=1e-9, rtol=0)


def test_round_trip_exact_and_recovers_angles():
    q = smooth_q()
    el, ha = ref_fk(q.reshape(-1, 4))
    el, ha = el.reshape(q.shape[:-1] + (3,)), ha.reshape(q.shape[:-1] + (3,))
    res = from_markers(np.zeros_like(el), el, ha)
    assert res.q.shape == q.shape and res.q.dtype == torch.float64
    rel, rha = ref_fk(res.q.numpy().reshape(-1, 4))
    np.testing.assert_allclose(rel.reshape(el.shape), el, atol=1e-9)
    np.testing.assert_allclose(rha.reshape(ha.shape), ha, atol=1e-9)
    # trajectories inside the limits are recovered exactly (the branch choice is the natural one)
    np.testing.assert_allclose(res.q.numpy(), q, atol=1e-9)
    np.testing.assert_allclose(res.upper_arm.numpy(), 0.28, atol=1e-12)
    np.testing.assert_allclose(res.forearm.numpy(), 0.29, atol=1e-12)
    qq, (lu, lf) = res  # unpacking
    assert qq is res.q and res.joint_names[0] == "shoulder_abduction"


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.1, 1.0), st.floats(0.1, 1.0))
def test_round_trip_directions_property(seed, Lu, Lf):
    q = smooth_q(T=60, N=1, seed=seed)[0]
    el, ha = ref_fk(q, Lu, Lf)
    sh = np.array([0.3, -0.2, 1.4])
    res = from_markers(sh + 0 * el, el + sh, ha + sh)
    rel, rha = ref_fk(res.q.numpy(), Lu, Lf)
    d_meas = el / np.linalg.norm(el, axis=1, keepdims=True)
    u_meas = (ha - el) / np.linalg.norm(ha - el, axis=1, keepdims=True)
    np.testing.assert_allclose(rel / Lu, d_meas, atol=1e-9)
    np.testing.assert_allclose((rha - rel) / Lf, u_meas, atol=1e-9)
    assert res.upper_arm == pytest.approx(Lu, abs=1e-12) and res.forearm == pytest.approx(Lf, abs=1e-12)


def test_continuity_across_wrap_and_branches():
    # overhead by abduction beyond pi/2 and forward raise through f = pi/2 (a flexion raise to overhead)
    T = 200
    s = np.linspace(0, 1, T)
    q = np.stack([0.2 * np.sin(np.pi * s), 3.0 * s, 0.4 * s - 0.2, 0.5 + 0.3 * np.sin(2 * np.pi * s)], -1)
    el, ha = ref_fk(q)
    res = from_markers(np.zeros_like(el), el, ha)
    np.testing.assert_allclose(res.q.numpy(), q, atol=1e-9)
    # an abduction raise that goes past a = pi (hand over to the other side)
    q2 = np.stack([3.1 * s, 0.1 + 0 * s, -0.3 * s, 0.3 + 0 * s], -1)
    el, ha = ref_fk(q2)
    res = from_markers(np.zeros_like(el), el, ha)
    np.testing.assert_allclose(res.q.numpy(), q2, atol=1e-9)
    assert np.abs(np.diff(res.q.numpy(), axis=0)).max() < 0.05


def test_singular_straight_forward_arm():
    # upper arm passes exactly through straight forward (f = pi/2): a is undefined there
    T = 101
    s = np.linspace(0, 1, T)
    q = np.stack([0.3 + 0 * s, np.pi / 2 * 2 * s, 0.2 + 0 * s, 0.8 + 0 * s], -1)  # f from 0 to pi
    el, ha = ref_fk(q)
    el[50] = [0.28, 0.0, 0.0]  # exactly forward
    res = from_markers(np.zeros_like(el), el, ha)
    out = res.q.numpy()
    assert np.isfinite(out).all()
    assert np.abs(np.diff(out, axis=0)).max() < 0.1  # no jump at the singularity
    rel, rha = ref_fk(out)
    np.testing.assert_allclose(rel, el, atol=1e-9)
    np.testing.assert_allclose(rha, ha, atol=1e-9)


def test_straight_arm_holds_rotation():
    # the elbow is exactly straight for a stretch: r is undefined there and is interpolated
    T = 100
    s = np.linspace(0, 1, T)
    e = np.clip(np.abs(s - 0.5) * 2 - 0.3, 0, None)  # zero in the middle 30 %
    q = np.stack([1.0 * s, 0.2 + 0 * s, -0.4 + 0.8 * s, e], -1)
    el, ha = ref_fk(q)
    res = from_markers(np.zeros_like(el), el, ha)
    out = res.q.numpy()
    assert np.isfinite(out).all() and np.abs(np.diff(out, axis=0)).max() < 0.05
    rel, rha = ref_fk(out)
    np.testing.assert_allclose(rha, ha, atol=1e-6)
    # in the straight stretch r is the linear interpolation between its defined neighbours
    straight = e < 1e-3
    idx = np.flatnonzero(straight)
    r = out[:, 2]
    np.testing.assert_allclose(r[idx], np.interp(idx, [idx[0] - 1, idx[-1] + 1], [r[idx[0] - 1], r[idx[-1] + 1]]),
                               atol=1e-9)
    # a whole take with a straight arm: r = 0, finite
    q0 = np.stack([s, 0 * s, 0 * s, 0 * s], -1)
    el, ha = ref_fk(q0)
    out = from_markers(np.zeros_like(el), el, ha).q.numpy()
    np.testing.assert_allclose(out, q0, atol=1e-9)


def test_batched_equals_single_and_dtype():
    q = smooth_q(N=3)
    el, ha = ref_fk(q.reshape(-1, 4))
    el, ha = el.reshape(3, -1, 3), ha.reshape(3, -1, 3)
    rb = from_markers(np.zeros_like(el), el, ha)
    for i in range(3):
        r1 = from_markers(np.zeros_like(el[i]), el[i], ha[i])
        torch.testing.assert_close(rb.q[i], r1.q)
    r32 = from_markers(torch.zeros(el.shape[1:], dtype=torch.float32), torch.tensor(el[0], dtype=torch.float32),
                       torch.tensor(ha[0], dtype=torch.float32))
    assert r32.q.dtype == torch.float32
    np.testing.assert_allclose(r32.q.numpy(), q[0], atol=2e-3)


def test_frames_presets_and_matrix():
    q = smooth_q(N=1)[0]
    el, ha = ref_fk(q)
    for name, R in FRAMES.items():
        # recording coordinates: p_rec = R^T p_robot
        res = from_markers(np.zeros_like(el), el @ R, ha @ R, frame=name)
        np.testing.assert_allclose(res.q.numpy(), q, atol=1e-9, err_msg=name)
        res = from_markers(np.zeros_like(el), el @ R, ha @ R, frame=torch.tensor(R))
        np.testing.assert_allclose(res.q.numpy(), q, atol=1e-9)
    # y-up: y is up, z forward, x left
    assert np.allclose(FRAMES["y-up"] @ [0, 1, 0], [0, 0, 1]) and np.allclose(FRAMES["y-up"] @ [0, 0, 1], [1, 0, 0])
    with pytest.raises(ParameterError, match="y-up"):
        from_markers(np.zeros_like(el), el, ha, frame="x-down")
    with pytest.raises(ParameterError, match="rotation"):
        from_markers(np.zeros_like(el), el, ha, frame=np.diag([1.0, 1.0, -1.0]))


def test_torso_frame_makes_angles_independent_of_pose_in_the_room():
    q = smooth_q(N=1)[0]
    el, ha = ref_fk(q)
    T = len(q)
    sh = np.array([0.0, -0.18, 0.45])
    lsh, rsh, pel = np.array([0.0, 0.18, 0.45]), sh, np.array([0.0, 0.0, 0.0])
    # subject turned by yaw(t), leaning, and walking around; markers in a z-up room frame
    yaw = np.linspace(0.3, 2.5, T)
    lean = np.linspace(0.0, 0.2, T)
    Rs = np.array([rot([0, 0, 1], y) @ rot([0, 1, 0], l) for y, l in zip(yaw, lean)])
    off = np.stack([np.linspace(0, 2, T), np.linspace(1, -1, T), np.full(T, 0.9)], -1)
    w = lambda p: np.einsum("tij,tj->ti", Rs, p) + off  # noqa: E731
    P = lambda v: np.broadcast_to(v, (T, 3))  # noqa: E731
    res = from_markers(w(P(sh)), w(sh + el), w(sh + ha), torso=(w(P(lsh)), w(P(rsh)), w(P(pel))))
    np.testing.assert_allclose(res.q.numpy(), q, atol=1e-9)
    B = body_frame(w(P(lsh)), w(P(rsh)), w(P(pel)))
    np.testing.assert_allclose(np.einsum("tij,tkj->tik", B, B), np.broadcast_to(np.eye(3), (T, 3, 3)), atol=1e-12)


def test_scale_mm():
    q = smooth_q(N=1)[0]
    el, ha = ref_fk(q)
    res = from_markers(np.zeros_like(el), el * 1000, ha * 1000, scale=1e-3)
    np.testing.assert_allclose(res.q.numpy(), q, atol=1e-9)
    assert res.upper_arm == pytest.approx(0.28)


def test_robot_limits_and_names():
    class R:
        joint_names = ["shoulder_abduction", "shoulder_flexion", "shoulder_rotation", "elbow_flexion"]
        joint_limits = torch.tensor(LIMITS)

    q = smooth_q(N=1)[0]
    el, ha = ref_fk(q)
    np.testing.assert_allclose(from_markers(np.zeros_like(el), el, ha, robot=R()).q.numpy(), q, atol=1e-9)

    class Bad:
        joint_names = ["j1", "j2", "j3", "j4"]

    with pytest.raises(IncompatibleError):
        from_markers(np.zeros_like(el), el, ha, robot=Bad())


# ------------------------------------------------------------------ bad input
def _markers(T=100):
    q = smooth_q(T=T, N=1)[0]
    el, ha = ref_fk(q)
    return np.zeros_like(el), el, ha, q


def test_short_nan_gap_is_filled():
    sh, el, ha, q = _markers()
    el = el.copy()
    el[40:45] = np.nan
    res = from_markers(sh, el, ha, max_gap=10)
    assert np.isfinite(res.q.numpy()).all()
    assert res.filled["elbow"].tolist() == [40, 41, 42, 43, 44]
    np.testing.assert_allclose(res.q.numpy()[:40], q[:40], atol=1e-9)
    assert np.abs(res.q.numpy()[40:45] - q[40:45]).max() < 0.1


def test_long_nan_gap_is_refused_naming_frames():
    sh, el, ha, _ = _markers()
    ha = ha.copy()
    ha[20:60, 1] = np.nan
    with pytest.raises(DataFormatError, match="frames 20-59 \\(40 frames\\)"):
        from_markers(sh, el, ha, max_gap=10)


def test_fill_gaps_edges_and_all_nan():
    x = np.arange(30, dtype=float)[:, None].repeat(3, 1)
    x[:3] = np.nan
    y, idx = fill_gaps(x, max_gap=5)
    assert idx.tolist() == [0, 1, 2] and (y[:3] == 3).all()
    with pytest.raises(DataFormatError, match="no valid frame"):
        fill_gaps(np.full((5, 3), np.nan))


def test_wrong_units_are_refused_with_hint():
    sh, el, ha, _ = _markers()
    with pytest.raises(DataFormatError, match="mm vs m"):
        from_markers(sh, el * 1000 / 17, ha * 1000 / 17)  # a ~33 m arm: centimetres?
    with pytest.raises(DataFormatError, match="millimetres"):
        from_markers(sh, el * 1000, ha * 1000)
    from_markers(sh, el * 50, ha * 50, check_units=False)  # allowed on request


def test_shape_errors():
    sh, el, ha, _ = _markers()
    with pytest.raises(ShapeError):
        from_markers(sh[:, :2], el, ha)
    with pytest.raises(ShapeError, match="differ"):
        from_markers(sh[:50], el, ha)
    with pytest.raises(DataFormatError, match="zero"):
        from_markers(sh, sh, ha)
    with pytest.raises(ShapeError):
        from_markers(sh, el, ha, torso=(sh, sh))


def test_from_hand_path_round_trip_and_swivel():
    from torchmove.data.ik import elbow_from_swivel, from_hand_path

    T = 80
    s = np.linspace(0, 1, T)
    hand = np.stack([0.35 + 0 * s, -0.05 - 0.1 * np.cos(2 * np.pi * s), -0.1 + 0.1 * np.sin(2 * np.pi * s)], -1)
    for phi in (0.0, 0.45, 0.9):
        res = from_hand_path(hand, swivel=phi)
        el, ha = ref_fk(res.q.numpy())
        np.testing.assert_allclose(ha, hand, atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(el, axis=1), 0.28, atol=1e-12)
    # a larger swivel moves the elbow out to the right (-y)
    e0, _ = elbow_from_swivel(hand, 0.28, 0.29, 0.0)
    e1, _ = elbow_from_swivel(hand, 0.28, 0.29, 0.8)
    assert (e1[:, 1] < e0[:, 1]).all()
    # batched and per-frame swivel
    res = from_hand_path(np.stack([hand, hand]), swivel=np.stack([np.full(T, 0.2), np.linspace(0.2, 0.6, T)]))
    assert res.q.shape == (2, T, 4)
    torch.testing.assert_close(res.q[0, 0], res.q[1, 0])


def test_from_hand_path_unreachable():
    from torchmove.data.ik import from_hand_path

    hand = np.array([[0.3, 0.0, -0.2], [0.9, 0.0, 0.0], [0.35, 0.0, 0.1]])
    with pytest.raises(DataFormatError, match="out of reach"):
        from_hand_path(hand)
    res = from_hand_path(hand, clip=True)
    _, ha = ref_fk(res.q.numpy())
    assert np.linalg.norm(ha[1]) == pytest.approx(0.57, abs=1e-6)
    with pytest.raises(ShapeError):
        from_hand_path(hand[:, :2])


def test_package_exports():
    import torchmove.data as D

    for name in ("Demonstrations", "from_markers", "segment", "read_amc", "read_bvh", "load", "save", "synthetic",
                 "IKResult", "arm_fk", "fill_gaps", "FRAMES", "MocapArm", "from_hand_path"):
        assert name in dir(D) and getattr(D, name) is not None
    with pytest.raises(AttributeError):
        D.nonexistent_name  # noqa: B018


def test_long_take_through_forward_singularity_stays_continuous():
    # 5000 frames: the arm rises forward to overhead (flexion through pi/2) and stays up; starts in the
    # secondary branch region (f > pi/2) for most of the take — the branch choice must not drift
    T = 5000
    s = np.clip(np.linspace(0, 5, T), 0, 1)
    q = np.stack([0.2 + 0 * s, 2.8 * s, 0.3 * s, 0.6 + 0 * s], -1)
    el, ha = ref_fk(q)
    res = from_markers(np.zeros_like(el), el, ha)
    np.testing.assert_allclose(res.q.numpy(), q, atol=1e-9)
    # starting overhead (secondary branch from the first frame)
    q2 = q[::-1].copy()
    el, ha = ref_fk(q2)
    np.testing.assert_allclose(from_markers(np.zeros_like(el), el, ha).q.numpy(), q2, atol=1e-9)
