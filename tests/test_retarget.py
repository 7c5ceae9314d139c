"""Retargeting (issue 14) and boundary matching between arms (issue 11 item 4).

Real humanoid arms come from ``../shared/robots`` (or $TORCHMOVE_ROBOTS); those tests skip without them.
"""
from __future__ import annotations

import os
import pathlib
import re

import pytest
import torch

import torchmove as tm
from torchmove import retarget as rt
from torchmove.errors import IncompatibleError, NonFiniteError, ParameterError, ShapeError
from torchmove.primitive import MovementPrimitive

torch.set_num_threads(1)
F64 = torch.float64
REPO = pathlib.Path(__file__).resolve().parents[1]
ROBOTS = pathlib.Path(os.environ.get("TORCHMOVE_ROBOTS", REPO.parent / "shared" / "robots"))
needs_robots = pytest.mark.skipif(not (ROBOTS / "human.urdf").is_file(),
                                  reason=f"real robot URDFs not found at {ROBOTS} (set TORCHMOVE_ROBOTS)")
ISB = rt.base_rotation(forward="x", left="-z", up="y")


def real_robot(name):
    from torchmove.kinematics import Robot

    if name == "human":
        return Robot.from_urdf(ROBOTS / "human.urdf", end_link="right_hand_virtual", base_link="right_clavicle"), ISB
    if name == "g1":
        return Robot.from_urdf(ROBOTS / "g1_29dof_rev_1_0.urdf", end_link="right_wrist_pitch_link",
                               base_link="torso_link"), None
    if name == "romeo":
        return Robot.from_urdf(ROBOTS / "romeo_small.urdf", end_link="r_wrist", base_link="torso"), None
    t = (ROBOTS / "icub.urdf").read_text()
    for tag in ("visual", "collision"):
        t = re.sub(rf"<{tag}>.*?</{tag}>", "", t, flags=re.S)
    t = re.sub(r"<material.*?</material>", "", t, flags=re.S)
    return Robot.from_urdf(t, end_link="r_hand", base_link="chest"), ISB


@pytest.fixture(scope="module")
def human():
    return tm.robots.load("human_arm")


# ------------------------------------------------------------------------------------------- frames
def test_base_rotation():
    assert torch.equal(rt.base_rotation(), torch.eye(3, dtype=F64))
    R = rt.base_rotation(forward="x", left="-z", up="y")
    # the robot's y axis (up) maps to the ROS z axis; its z axis (right) to -y
    assert torch.equal(R @ torch.tensor([0.0, 1, 0], dtype=F64), torch.tensor([0.0, 0, 1], dtype=F64))
    assert torch.equal(R @ torch.tensor([0.0, 0, 1], dtype=F64), torch.tensor([0.0, -1, 0], dtype=F64))
    with pytest.raises(ParameterError, match="right-handed"):
        rt.base_rotation(forward="x", left="z", up="y")
    with pytest.raises(ParameterError, match="forward"):
        rt.base_rotation(forward="w")


def test_arm_joints_bundled(human):
    assert rt.arm_joints(human) == list(human.joint_names)


# ------------------------------------------------------------------------------------ match_boundary
def test_match_boundary_same_convention_reaches_the_hand_and_is_batch_independent(human):
    h2 = tm.robots.load("humanoid3")
    q = tm.data.synthetic("figure3", n=6, seed=3).to_tensor()[:, [0, -1]].reshape(-1, 4)
    m = tm.match_boundary(q, "humanoid1", h2)
    assert m.q.shape == (12, 4) and m.residual.shape == (12,)
    assert float(m.residual.max()) < 1e-6
    ref = tm.robots.load("humanoid1").fk(q) / tm.robots.load("humanoid1").reach
    assert torch.allclose(h2.fk(m.q) / h2.reach, ref, atol=1e-6)
    lim = h2.joint_limits
    assert bool(((m.q >= lim[:, 0]) & (m.q <= lim[:, 1])).all())
    one = tm.match_boundary(q[3], "humanoid1", h2)
    assert one.q.shape == (4,) and torch.allclose(one.q, m.q[3], atol=1e-9)
    # humanoid3 with a tight elbow limit: the result stays within it
    tight = h2.with_limits(elbow_flexion=(0.0, 0.5))
    mt = tm.match_boundary(q, "humanoid1", tight)
    assert float(mt.q[:, 3].max()) <= 0.5 + 1e-12


def test_match_boundary_errors(human):
    with pytest.raises(ShapeError, match="q"):
        tm.match_boundary(torch.zeros(3, 5), human, "humanoid2")
    with pytest.raises(ParameterError, match="match"):
        tm.match_boundary(torch.zeros(4), human, "humanoid2", match="closest")
    with pytest.raises(ParameterError, match="lam"):
        tm.match_boundary(torch.zeros(4), human, "humanoid2", lam=-1.0)


def test_retarget_trajectories_identity_and_correspondence(human):
    q = tm.data.synthetic("hand_raise", n=4, seed=5).to_tensor()[:, :40]
    same = rt.retarget_trajectories(q, human, human, continuity=1e-6)
    # posture matching onto itself gives the same angles (the humeral rotation of a nearly straight arm is
    # weakly determined, hence the looser angle tolerance) and the same hand path, as the smoothness weight
    # goes to 0; the default smoothness (0.1) trades a little of both for smaller joint steps
    assert torch.allclose(same, q, atol=1e-3)
    assert float(rt.hand_error(same, human, q, human).max()) < 1e-6
    smooth = rt.retarget_trajectories(q, human, human)
    assert float(rt.hand_error(smooth, human, q, human).median()) < 0.01
    assert float(smooth.diff(dim=1).abs().max()) <= float(q.diff(dim=1).abs().max()) + 1e-9
    corr = {n: (n, 1.0, 0.0) for n in human.joint_names}
    assert torch.equal(rt.retarget_trajectories(q, human, human, correspondence=corr), q)
    flipped = rt.retarget_trajectories(q, human, human, correspondence={"elbow_flexion": ("elbow_flexion", -1, 0.5)})
    assert torch.allclose(flipped[..., 3], (0.5 - q[..., 3]).clamp(*human.joint_limits[3].tolist()))
    assert bool((flipped[..., :3] == 0).all())          # joints left out are held at 0
    with pytest.raises(IncompatibleError, match="wrist"):
        rt.retarget_trajectories(q, human, human, correspondence={"wrist": "elbow_flexion"})


# ---------------------------------------------------------------------------------- the primitive
@pytest.fixture(scope="module")
def prim(human):
    return MovementPrimitive.learn(tm.data.synthetic("hand_raise", n=20, seed=0), human)


def test_primitive_keeps_its_demonstrations_and_old_files_load(prim, tmp_path):
    assert prim.demonstrations.shape == (20, 100, 4)
    p = prim.save(tmp_path / "v2.pt")
    back = MovementPrimitive.load(p)
    assert torch.equal(back.demonstrations, prim.demonstrations)
    # a format-1 file (written with the old layout by this code) still loads, without demonstrations
    old = tmp_path / "v1.pt"
    torch.save(prim._payload(format_version=1), old)
    assert torch.load(old, weights_only=True)["format_version"] == 1
    p1 = MovementPrimitive.load(old)
    assert p1.demonstrations is None
    assert torch.equal(p1.log_likelihood(prim.demonstrations[:2]), prim.log_likelihood(prim.demonstrations[:2]))
    with pytest.raises(IncompatibleError, match="demonstrations"):
        p1.retarget("humanoid2")


def test_retarget_to_a_bundled_arm_and_rotation_invariance(prim, human):
    h3 = tm.robots.load("humanoid3")
    r = prim.retarget(h3)
    assert r.joint_names == list(h3.joint_names) and r.demonstrator is h3
    assert r.info["retarget"]["hand_error_median"] < 0.02
    assert torch.equal(r.training_log_likelihood, prim.training_log_likelihood)
    # the HMM in a rotated frame scores the rotated features identically
    from torchmove.primitive import _rotated_hmm

    R = rt.base_rotation(forward="x", left="-z", up="y")
    hm = _rotated_hmm(prim.hmm, R)
    f = human.task_features(prim.demonstrations[:3], prim.duration)
    Rb = torch.block_diag(R, R)
    f_robot = f @ Rb            # x_robot = R^T x_source
    assert torch.allclose(hm.log_prob(f_robot), prim.hmm.log_prob(f), atol=1e-8)


@needs_robots
def test_retarget_human_model_generates(prim):
    robot, R = real_robot("human")
    r = prim.retarget(robot, base_rotation=R)
    q = r.demonstrations
    assert q.shape == (20, 100, 6) and bool((q[..., 4:] == 0).all())     # wrists held
    lim = robot.joint_limits
    assert bool(((q >= lim[:, 0] - 1e-12) & (q <= lim[:, 1] + 1e-12)).all())
    assert float(q.diff(dim=1).abs().max()) < 0.5                        # continuous
    err = rt.hand_error(q, robot, prim.demonstrations, prim.demonstrator, base_rotation=R)
    assert float(err.median()) < 3e-3     # 1.1e-3: the price of the default smoothness (continuity=0.1)
    res = tm.generate(r, robot, q[:10, 0], q[:10, -1])
    assert float(res.feasible.double().mean()) >= 0.9
    lo, hi = float(prim.training_log_likelihood.min()), float(prim.training_log_likelihood.max())
    med = float(res.log_likelihood.median())
    assert lo <= med <= hi + 0.5 * (hi - lo)


@needs_robots
@pytest.mark.slow
@pytest.mark.parametrize("name", ["g1", "icub", "romeo"])
def test_retarget_real_arm_hand_path_near_its_floor(prim, name):
    robot, R = real_robot(name)
    q_src = prim.demonstrations[:8]
    q = rt.retarget_trajectories(q_src, prim.demonstrator, robot, base_rotation=R)
    err = rt.hand_error(q, robot, q_src, prim.demonstrator, base_rotation=R)
    floor = rt.hand_floor(q_src, prim.demonstrator, robot, base_rotation=R, start=q)
    assert bool((floor <= err + 1e-9).all())
    assert float((err - floor).median()) <= 0.02, (float(err.median()), float(floor.median()))
    held = [i for i, n in enumerate(robot.joint_names) if n not in rt.arm_joints(robot)]
    assert bool((q[..., held] == q[:1, :1, held]).all())
    m = tm.match_boundary(q_src[:, 0], prim.demonstrator, robot, base_rotation=R)
    f0 = rt.hand_floor(q_src[:, 0], prim.demonstrator, robot, base_rotation=R, start=m.q)
    assert float((m.residual - f0).max()) < 0.02


# ---------------------------------------------------------------------- smooth trajectory matching
def test_lm_smooth_is_the_closed_form_of_a_quadratic_and_respects_the_box():
    # min sum_t ||x_t - y_t||^2 + s sum_t ||x_{t+1} - x_t||^2 has the solution (I + s D^T D)^-1 y per joint
    g = torch.Generator().manual_seed(3)
    N, M, n, s = 3, 12, 2, 0.7
    y = torch.randn(N, M, n, generator=g, dtype=F64)
    big = torch.full((n,), 1e3, dtype=F64)
    X, cost = rt._lm_smooth(lambda x: x - y, torch.zeros_like(y), -big, big, s, 50)
    D = torch.diff(torch.eye(M, dtype=F64), dim=0)
    ref = torch.linalg.solve(torch.eye(M, dtype=F64) + s * D.T @ D, y)
    assert torch.allclose(X, ref, atol=1e-7)
    assert torch.allclose(cost, ((ref - y) ** 2).sum((1, 2)) + s * (torch.diff(ref, dim=1) ** 2).sum((1, 2)),
                          rtol=1e-9)
    # a box that binds: the result stays inside and no worse than the clipped closed form
    lo, hi = -0.3 * torch.ones(n, dtype=F64), 0.3 * torch.ones(n, dtype=F64)
    Xb, cb = rt._lm_smooth(lambda x: x - y, torch.zeros_like(y), lo, hi, s, 50)
    assert bool(((Xb >= lo) & (Xb <= hi)).all())
    clipped = ref.clamp(-0.3, 0.3)
    c_clip = ((clipped - y) ** 2).sum((1, 2)) + s * (torch.diff(clipped, dim=1) ** 2).sum((1, 2))
    assert bool((cb <= c_clip + 1e-12).all())
    # s = 0: every instant on its own (here: y clipped into the box)
    X0, _ = rt._lm_smooth(lambda x: x - y, torch.zeros_like(y), lo, hi, 0.0, 50)
    assert torch.allclose(X0, y.clamp(-0.3, 0.3), atol=1e-9)


@needs_robots
@pytest.mark.slow
def test_retarget_romeo_hand_raise_is_smooth_within_limits_and_generates(prim):
    # Romeo's shoulder singularities and binding limits asked the instant-by-instant matching for joint flips
    # (steps up to 0.9 rad between instants) that the 4-component basis overshot by 0.43 rad: 15 % feasible
    robot, R = real_robot("romeo")
    r = prim.retarget(robot, base_rotation=R)
    q = r.demonstrations.double()
    info = r.info["retarget"]
    assert float(q.diff(dim=1).abs().max()) < 0.3
    assert info["projected_limit_overshoot"] <= 0.02 and info["n_components"] >= 4
    qp = r.basis.double().trajectory(r.basis.double().project(q))
    lim = robot.joint_limits.double()
    assert float(torch.maximum(qp - lim[:, 1], lim[:, 0] - qp).clamp_min(0).max()) <= 0.02 + 1e-12
    err = rt.hand_error(q, robot, prim.demonstrations, prim.demonstrator, base_rotation=R)
    floor = rt.hand_floor(prim.demonstrations, prim.demonstrator, robot, base_rotation=R, start=q)
    assert float((err - floor).median()) <= 0.02
    res = tm.generate(r, robot, q[:, 0], q[:, -1])
    # limits that bind over most of the movement: the penalty alone left 4 / 20 requests 1e-4..1e-2 rad past
    # a limit; the exact repair (limit_repair) meets them all
    assert float(res.feasible.double().mean()) == 1.0, res.status
    assert float(res.limit_violation.max()) <= 1e-4
    assert float(res.boundary_error.max()) <= 1e-9
    lo_ll = float(prim.training_log_likelihood.min())
    assert float(res.log_likelihood.median()) >= max(lo_ll, float(torch.tensor(info["replay_log_likelihood"]).median()))


# ------------------------------------------------------------------------ basis within the limits
def test_limit_margin_keeps_the_matched_joints_inside_and_bad_margins_are_rejected(human):
    h3 = tm.robots.load("humanoid3").with_limits(shoulder_abduction=(-0.5, 2.5))
    q = tm.data.synthetic("hand_raise", n=2, seed=1).to_tensor()
    base = rt.retarget_trajectories(q, human, h3, n_starts=4, iterations=10)
    hi = float(h3.joint_limits[0, 1])
    assert float(base[..., 0].max()) >= hi - 1e-9          # the limit binds
    m = torch.zeros(4, 2, dtype=F64)
    m[0, 1] = 0.05
    again = rt.retarget_trajectories(q, human, h3, iterations=10, limit_margin=m, init=base)
    assert float(again[..., 0].max()) <= hi - 0.05 + 1e-12
    lim = h3.joint_limits
    assert bool(((again >= lim[:, 0]) & (again <= lim[:, 1])).all())
    # where the margin does not bind the posture is the same solve
    assert float((again - base)[:, :, 3].abs().median()) < 0.05
    # a margin larger than a quarter of the range is capped there
    big = rt.retarget_trajectories(q, human, h3, iterations=2, limit_margin=torch.full((4,), 10.0, dtype=F64),
                                   init=base)
    span = lim[:, 1] - lim[:, 0]
    assert bool((big <= lim[:, 1] - 0.25 * span + 1e-12).all()) and bool((big >= lim[:, 0] + 0.25 * span - 1e-12).all())
    with pytest.raises(ShapeError, match="limit_margin"):
        rt.retarget_trajectories(q, human, h3, limit_margin=torch.zeros(3, 2), init=base)
    with pytest.raises(ParameterError, match="limit_margin"):
        rt.retarget_trajectories(q, human, h3, limit_margin=-m, init=base)
    with pytest.raises(NonFiniteError, match="limit_margin"):
        rt.retarget_trajectories(q, human, h3, limit_margin=m * float("nan"), init=base)
    with pytest.raises(ShapeError, match="init"):
        rt.retarget_trajectories(q, human, h3, init=base[:, :50])


def test_retarget_holds_binding_limits_off_so_every_demonstrations_request_is_feasible(human, monkeypatch):
    # humanoid3 with its abduction capped below the raise's top: the clipped demonstrations have a kink that
    # the 4-component basis overshoots, and one demonstration's own request then has no weights meeting the
    # limits (12.5 % infeasible); held a margin inside that limit, all are feasible with the same basis size
    p = MovementPrimitive.learn(tm.data.synthetic("hand_raise", n=8, seed=0), human)
    h3 = tm.robots.load("humanoid3").with_limits(shoulder_abduction=(-0.5, 2.5))
    lim = h3.joint_limits.double()
    with monkeypatch.context() as mp:
        mp.setattr(rt, "MARGIN_ROUNDS", 0)
        with pytest.warns(tm.errors.TorchmoveWarning, match="no weights in the box meeting the limits"):
            r0 = p.retarget(h3)                # without margins: said, not silent
    q0 = r0.demonstrations.double()
    assert bool(rt.own_requests_infeasible(r0.basis, q0, lim).any())
    r = p.retarget(h3)
    info = r.info["retarget"]
    q = r.demonstrations.double()
    assert info["margin_rounds"] >= 1 and info["limit_margin"][0][1] > 0 and info["limit_margin"][3] == [0.0, 0.0]
    assert info["n_components"] == r0.info["retarget"]["n_components"]
    assert not bool(rt.own_requests_infeasible(r.basis, q, lim).any())
    assert info["projected_limit_overshoot"] <= 0.02
    assert float(q[..., 0].max()) <= float(lim[0, 1]) - info["limit_margin"][0][1] + 1e-12
    res = tm.generate(r, h3, q[:, 0], q[:, -1])
    assert bool(res.feasible.all()), res.status
    assert float(res.limit_violation.max()) <= 1e-4 and float(res.boundary_error.max()) <= 1e-9
    assert info["hand_error_median"] < 0.02
