"""Tests of torchmove.kinematics.Robot (issue 3).

References: an independent float64 homogeneous-transform product written here from the URDF XML (its own
parser, rpy and axis-angle), the contract's closed form of the 4-DOF arm, pytorch-kinematics (whose constants
are float32, so it agrees to ~1e-7 m only), finite differences / gradcheck. float64 throughout unless noted.
Real URDFs are read from ../shared/robots (skipped when absent). Single-threaded (OMP_NUM_THREADS=1).
"""
from __future__ import annotations

import json
import math
import os
import pathlib
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

import torchmove as tm
from torchmove.errors import (DataFormatError, IncompatibleError, ModelFormatError, NonFiniteError,
                              ParameterError, ShapeError, TorchmoveError, TorchmoveWarning)
from torchmove.kinematics import Robot

torch.set_num_threads(1)

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED_ROBOTS = REPO.parent / "shared" / "robots"

REAL = {
    "human": ("human.urdf", "right_clavicle", "right_hand_virtual",
              ["right_shoulder_Z", "right_shoulder_X", "right_shoulder_Y", "right_elbow_Z"]),
    "icub": ("icub.urdf", "chest", "r_hand", ["r_shoulder_pitch", "r_shoulder_roll", "r_shoulder_yaw", "r_elbow"]),
    "g1": ("g1_29dof_rev_1_0.urdf", "torso_link", "right_wrist_pitch_link",
           ["right_shoulder_pitch_joint", "right_shoulder_roll_joint", "right_shoulder_yaw_joint",
            "right_elbow_joint"]),
    "romeo": ("romeo_small.urdf", "torso", "r_wrist", ["RShoulderPitch", "RShoulderYaw", "RElbowRoll", "RElbowYaw"]),
}


# ------------------------------------------------------------------ independent float64 reference (numpy)
def _vec(s, default):
    return np.array([float(x) for x in s.split()]) if s is not None else np.array(default, dtype=float)


def _rot(axis, ang):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    x, y, z = a
    c, s, C = math.cos(ang), math.sin(ang), 1 - math.cos(ang)
    return np.array([[c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                     [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                     [z * x * C - y * s, z * y * C + x * s, c + z * z * C]])


def _rpy(r, p, y):
    return _rot([0, 0, 1], y) @ _rot([0, 1, 0], p) @ _rot([1, 0, 0], r)


def ref_fk(text, base, end, active, q, fixed=None):
    """End-link position (base frame, metres) by a product of 4x4 transforms, one configuration at a time.
    Joints: origin then motion; no <axis> -> x; mimic joints follow their master; others held (default 0)."""
    root = ET.fromstring(text.encode() if isinstance(text, str) else text)
    joints = {j.get("name"): j for j in root.findall("joint")}
    by_child = {j.find("child").get("link"): j for j in joints.values()}
    path = []
    link = end
    while link != base:
        j = by_child[link]
        path.append(j)
        link = j.find("parent").get("link")
    path.reverse()
    fixed = fixed or {}
    q = np.atleast_2d(np.asarray(q, dtype=float))
    out = np.empty((q.shape[0], 3))
    for n in range(q.shape[0]):
        vals = {name: q[n, i] for i, name in enumerate(active)}

        def value(name):
            if name in vals:
                return vals[name]
            if name in fixed:
                return fixed[name]
            m = joints[name].find("mimic")
            if m is not None:
                return float(m.get("multiplier", 1)) * value(m.get("joint")) + float(m.get("offset", 0))
            return 0.0

        T = np.eye(4)
        for j in path:
            o = j.find("origin")
            A = np.eye(4)
            if o is not None:
                A[:3, :3] = _rpy(*_vec(o.get("rpy"), [0, 0, 0]))
                A[:3, 3] = _vec(o.get("xyz"), [0, 0, 0])
            T = T @ A
            if j.get("type") in ("revolute", "continuous", "prismatic"):
                ax = j.find("axis")
                axis = _vec(ax.get("xyz") if ax is not None else None, [1, 0, 0])
                M = np.eye(4)
                if j.get("type") == "prismatic":
                    M[:3, 3] = axis / np.linalg.norm(axis) * value(j.get("name"))
                else:
                    M[:3, :3] = _rot(axis, value(j.get("name")))
                T = T @ M
        out[n] = T[:3, 3]
    return out


def random_q(robot, n, seed=0, default=math.pi):
    g = torch.Generator().manual_seed(seed)
    lim = robot.joint_limits.clone()
    lim[:, 0] = torch.where(torch.isfinite(lim[:, 0]), lim[:, 0], torch.full_like(lim[:, 0], -default))
    lim[:, 1] = torch.where(torch.isfinite(lim[:, 1]), lim[:, 1], torch.full_like(lim[:, 1], default))
    u = torch.rand(n, robot.dof, generator=g, dtype=torch.float64)
    return lim[:, 0] + u * (lim[:, 1] - lim[:, 0])


def closed_form(q, Lu, Lf):
    """The contract's closed form: elbow = R1 R2 (0,0,-Lu); hand = elbow + R1 R2 R3 R4 (0,0,-Lf)."""
    out = []
    for a, f, r, e in np.asarray(q, float).reshape(-1, 4):
        R1, R2, R3, R4 = _rot([-1, 0, 0], a), _rot([0, -1, 0], f), _rot([0, 0, 1], r), _rot([0, -1, 0], e)
        out.append(R1 @ R2 @ [0, 0, -Lu] + R1 @ R2 @ R3 @ R4 @ [0, 0, -Lf])
    return np.array(out)


def pk_positions(robot, q):
    """End positions relative to the shoulder from the robot's pytorch-kinematics chain (float64 dtype, but pk's
    float32-parsed constants), held joints at their held values."""
    chain = robot.pk_chain
    names = chain.get_joint_parameter_names()
    full = torch.zeros(q.shape[0], len(names), dtype=torch.float64)
    for n, v in robot.held_joints.items():
        full[:, names.index(n)] = v
    for i, n in enumerate(robot.joint_names):
        full[:, names.index(n)] = q[:, i]
    return chain.forward_kinematics(full).get_matrix()[:, :3, 3] - robot.shoulder_position, chain, full


def real(name):
    f, base, end, joints = REAL[name]
    p = SHARED_ROBOTS / f
    if not p.is_file():
        pytest.skip(f"real URDF {p} not found (needs ../shared/robots beside the repository)")
    return p, base, end, joints


# ------------------------------------------------------------------------------------- synthetic URDFs
def urdf(joints_xml, links=None, name="t"):
    links = links or sorted({l for l in __import__("re").findall(r'link="([^"]+)"', joints_xml)})
    return (f'<robot name="{name}">' + "".join(f'<link name="{l}"/>' for l in links) + joints_xml + "</robot>")


def joint(name, type_, parent, child, xyz="0 0 0", rpy="0 0 0", axis="0 0 1", limit=(-2, 2), extra=""):
    ax = f'<axis xyz="{axis}"/>' if axis is not None else ""
    lim = f'<limit lower="{limit[0]}" upper="{limit[1]}" effort="1" velocity="1"/>' if limit is not None else ""
    return (f'<joint name="{name}" type="{type_}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{xyz}" rpy="{rpy}"/>{ax}{lim}{extra}</joint>')


# Tilted axes, rpy origins, a prismatic joint, a held joint, a mimic joint and a continuous joint:
# exercises the general (non axis-aligned) kernel paths.
GENERIC = urdf(
    joint("j0", "fixed", "base", "l0", xyz="0.1 -0.2 0.3", rpy="0.3 -0.2 0.7")
    + joint("j1", "revolute", "l0", "l1", xyz="0.01 0.02 0.03", rpy="0.1 0.2 0.3", axis="0.3 -0.5 0.8")
    + joint("j2", "continuous", "l1", "l2", xyz="0 0.05 -0.3", rpy="-0.4 0.1 0.2", axis="1 1 0", limit=None)
    + joint("j3", "revolute", "l2", "l3", xyz="0.02 0 -0.25", rpy="0 0 0", axis="0 -1 0")
    + joint("held", "revolute", "l3", "l4", xyz="0 0.01 -0.1", rpy="0.2 0 0", axis="0 0 1")
    + joint("mim", "revolute", "l4", "l5", xyz="0.03 0 -0.05", rpy="0 0.3 0", axis="1 0 0",
            extra='<mimic joint="j3" multiplier="-0.7" offset="0.2"/>')
    + joint("slide", "prismatic", "l5", "l6", xyz="0 0 -0.02", rpy="0.1 0.1 0.1", axis="0.2 0.1 -1",
            limit=(-0.1, 0.1))
    + joint("tip", "fixed", "l6", "tool", xyz="0.01 0.02 -0.08", rpy="0.5 0.5 0.5"))
GENERIC_ACTIVE = ["j1", "j2", "j3", "slide"]


def generic_robot(**kw):
    return Robot.from_urdf(GENERIC, "tool", joints=GENERIC_ACTIVE, fixed_values={"held": 0.4}, **kw)


# ================================================================================ FK correctness
@pytest.mark.parametrize("name", tm.robots.names())
def test_bundled_fk_matches_reference_and_pk(name):
    r = tm.robots.load(name)
    q = random_q(r, 300, seed=1)
    p = r.fk(q)
    ref = ref_fk(r.urdf, r.base_link, r.end_link, r.joint_names, q.numpy()) - r.shoulder_position.numpy()
    assert np.abs(p.numpy() - ref).max() <= 1e-12
    pk_p, _, _ = pk_positions(r, q)
    assert (p - pk_p).abs().max() <= 1e-6  # pk's float32 constants


@pytest.mark.parametrize("name", ["human_arm", "humanoid1", "humanoid2", "humanoid3", "kibo"])
def test_bundled_closed_form(name):
    r = tm.robots.load(name)
    Lu, Lf = float(r.link_lengths[2]), float(r.link_lengths[3])
    q = random_q(r, 200, seed=2)
    assert np.abs(r.fk(q).numpy() - closed_form(q.numpy(), Lu, Lf)).max() <= 1e-14
    # the upper-arm direction formula of the contract
    elbow = r.joint_positions(q)[:, 3]
    a, f = q[:, 0], q[:, 1]
    d = torch.stack([torch.sin(f), -torch.sin(a) * torch.cos(f), -torch.cos(a) * torch.cos(f)], -1)
    assert (elbow - Lu * d).abs().max() <= 1e-14


def test_human_arm_convention_poses():
    r = tm.robots.load("human_arm")
    pi = math.pi
    cases = {(0, 0, 0, 0): (0, 0, -0.57), (pi / 2, 0, 0, 0): (0, -0.57, 0), (pi, 0, 0, 0): (0, 0, 0.57),
             (0, pi / 2, 0, 0): (0.57, 0, 0), (0, 0, 0, pi / 2): (0.29, 0, -0.28),
             (0, 0, pi / 2, pi / 2): (0, 0.29, -0.28)}
    for q, p in cases.items():
        torch.testing.assert_close(r.fk(torch.tensor(q, dtype=torch.float64)),
                                   torch.tensor(p, dtype=torch.float64), atol=1e-15, rtol=0)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-4, 4), min_size=4, max_size=4))
def test_human_arm_closed_form_hypothesis(q):
    r = tm.robots.load("human_arm")
    qt = torch.tensor(q, dtype=torch.float64)
    assert np.abs(r.fk(qt).numpy() - closed_form(q, 0.28, 0.29)[0]).max() <= 1e-14


@pytest.mark.parametrize("name", list(REAL))
def test_real_urdf_fk(name):
    path, base, end, joints = real(name)
    r = Robot.from_urdf(path, end, base, joints)
    assert r.joint_names == joints and r.dof == 4
    q = random_q(r, 200, seed=3)
    p = r.fk(q)
    ref = ref_fk(path.read_text(), base, end, joints, q.numpy())
    ref_rel = ref - r.shoulder_position.numpy()
    assert np.abs(p.numpy() - ref_rel).max() <= 1e-12
    pk_p, chain, full = pk_positions(r, q)
    assert (p - pk_p).abs().max() <= 1e-6
    # gradients vs pk's Jacobian (position rows, base frame)
    qg = q[:20].clone().requires_grad_(True)
    Jt = torch.stack([torch.autograd.grad(r.fk(qg)[:, k].sum(), qg)[0] for k in range(3)], 1)  # (20, 3, 4)
    names = chain.get_joint_parameter_names()
    Jpk = chain.jacobian(full[:20])[:, :3, :]
    Jpk = Jpk[:, :, [names.index(n) for n in joints]]
    assert (Jt - Jpk).abs().max() <= 1e-6


def test_real_human_holds_other_joints():
    path, base, end, joints = real("human")
    r = Robot.from_urdf(path, end, base, joints, fixed_values={"right_elbow_Y": 0.6, "right_wrist_Z": -0.3})
    assert r.held_joints == {"right_elbow_Y": 0.6, "right_wrist_Z": -0.3}
    q = random_q(r, 50, seed=4)
    ref = ref_fk(path.read_text(), base, end, joints, q.numpy(),
                 fixed={"right_elbow_Y": 0.6, "right_wrist_Z": -0.3}) - r.shoulder_position.numpy()
    assert np.abs(r.fk(q).numpy() - ref).max() <= 1e-12
    full = Robot.from_urdf(path, end, base)  # all six movable joints active
    assert full.dof == 6 and full.joint_names[:4] == joints


def test_generic_chain_matches_reference():
    r = generic_robot()
    assert r.joint_names == GENERIC_ACTIVE
    assert r.held_joints == {"held": 0.4}
    q = random_q(r, 200, seed=5)
    ref = ref_fk(GENERIC, "base", "tool", GENERIC_ACTIVE, q.numpy(), fixed={"held": 0.4})
    assert np.abs(r.fk(q).numpy() - (ref - r.shoulder_position.numpy())).max() <= 1e-12
    # joints in another order than the chain's
    r2 = Robot.from_urdf(GENERIC, "tool", joints=["slide", "j3", "j1", "j2"], fixed_values={"held": 0.4})
    assert torch.allclose(r2.fk(q[:, [3, 2, 0, 1]]), r.fk(q), atol=1e-15, rtol=0)


def test_joint_positions_consistent():
    for r in (tm.robots.load("humanoid2"), generic_robot()):
        q = random_q(r, 30, seed=6)
        jp = r.joint_positions(q)
        assert jp.shape == (30, r.dof + 1, 3)
        torch.testing.assert_close(jp[:, -1], r.fk(q), atol=1e-14, rtol=0)
        assert jp[:, 0].abs().max() == 0
    r = tm.robots.load("humanoid2")
    jp = r.joint_positions(random_q(r, 30, seed=7))
    torch.testing.assert_close((jp[:, 3] - jp[:, 2]).norm(dim=-1), torch.full((30,), 0.34, dtype=torch.float64))
    torch.testing.assert_close((jp[:, 4] - jp[:, 3]).norm(dim=-1), torch.full((30,), 0.22, dtype=torch.float64))


# ===================================================================================== gradients
@pytest.mark.parametrize("which", ["human_arm", "generic"])
def test_gradcheck_and_gradgradcheck(which):
    r = tm.robots.load("human_arm") if which == "human_arm" else generic_robot()
    q = random_q(r, 7, seed=8).reshape(7, r.dof).requires_grad_(True)
    assert torch.autograd.gradcheck(r.fk, (q,), eps=1e-6, atol=1e-9)
    assert torch.autograd.gradgradcheck(r.fk, (q,), eps=1e-6, atol=1e-8)
    # analytic backward == plain autograd through the same kernel
    w = torch.randn(7, 3, dtype=torch.float64)
    (g1,) = torch.autograd.grad((r.fk(q) * w).sum(), q)
    (g2,) = torch.autograd.grad((r.fk(q, analytic_grad=False) * w).sum(), q)
    torch.testing.assert_close(g1, g2, atol=1e-14, rtol=0)


def test_torch_func_jacobian():
    r = generic_robot()
    q = random_q(r, 6, seed=20)
    J = torch.func.vmap(torch.func.jacrev(r.fk))(q)
    assert J.shape == (6, 3, 4)
    qg = q.clone().requires_grad_(True)
    Jt = torch.stack([torch.autograd.grad(r.fk(qg)[:, k].sum(), qg)[0] for k in range(3)], 1)
    torch.testing.assert_close(J, Jt, atol=1e-14, rtol=0)


def test_gradient_vs_finite_differences_real():
    path, base, end, joints = real("g1")
    r = Robot.from_urdf(path, end, base, joints)
    q = random_q(r, 5, seed=9).requires_grad_(True)
    assert torch.autograd.gradcheck(r.fk, (q,), eps=1e-6, atol=1e-9)


def test_gradient_leading_dims_and_mimic():
    r = generic_robot()
    q = random_q(r, 24, seed=10).reshape(2, 3, 4, 4).requires_grad_(True)
    assert torch.autograd.gradcheck(r.fk, (q,), eps=1e-6, atol=1e-9)


# ========================================================================================= shapes
def test_shapes():
    r = tm.robots.load("human_arm")
    assert r.fk(torch.zeros(4, dtype=torch.float64)).shape == (3,)
    assert r.fk(torch.zeros(5, 4, dtype=torch.float64)).shape == (5, 3)
    assert r.fk(torch.zeros(2, 3, 5, 4, dtype=torch.float64)).shape == (2, 3, 5, 3)
    assert r.fk(torch.zeros(0, 4, dtype=torch.float64)).shape == (0, 3)
    assert r.fk([0.0, 0.0, 0.0, 0.0]).dtype == torch.float64  # list input -> robot dtype
    assert r.fk(torch.zeros(4, dtype=torch.long)).dtype == torch.float64
    q = random_q(r, 12, seed=11).reshape(3, 4, 4)
    torch.testing.assert_close(r.fk(q).reshape(12, 3), r.fk(q.reshape(12, 4)), atol=0, rtol=0)
    # non-contiguous input
    qn = random_q(r, 10, seed=12).t().contiguous().t()
    assert not qn.is_contiguous()
    torch.testing.assert_close(r.fk(qn), r.fk(qn.contiguous()), atol=0, rtol=0)


def test_float32_matches_float64():
    for r in (tm.robots.load("kibo"), generic_robot()):
        q = random_q(r, 500, seed=13)
        p64 = r.fk(q)
        p32 = r.fk(q.float())
        assert p32.dtype == torch.float32
        assert (p32.double() - p64).abs().max() <= 2e-6 * r.reach
        q32 = q.float().requires_grad_(True)
        q64 = q.clone().requires_grad_(True)
        (g32,) = torch.autograd.grad(r.fk(q32).sum(), q32)
        (g64,) = torch.autograd.grad(r.fk(q64).sum(), q64)
        assert (g32.double() - g64).abs().max() <= 5e-6 * r.reach
    r32 = tm.robots.load("human_arm", dtype=torch.float32)
    assert r32.dtype == torch.float32 and r32.joint_limits.dtype == torch.float32
    assert r32.fk([0.1, 0.2, 0.3, 0.4]).dtype == torch.float32
    f = r32.task_features(torch.zeros(10, 4))
    assert f.dtype == torch.float32


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_cuda_matches_cpu():
    r = tm.robots.load("human_arm")
    q = random_q(r, 1000, seed=14)
    for dt, tol in ((torch.float64, 1e-12), (torch.float32, 2e-6)):
        qc = q.to("cuda", dt).requires_grad_(True)
        p = r.fk(qc)
        assert p.device.type == "cuda"
        assert (p.double().cpu() - r.fk(q)).abs().max() <= tol
        (g,) = torch.autograd.grad(p.sum(), qc)
        qq = q.clone().requires_grad_(True)
        (gc,) = torch.autograd.grad(r.fk(qq).sum(), qq)
        assert (g.double().cpu() - gc).abs().max() <= 5 * tol
    rc = r.to("cuda")
    assert rc.joint_limits.device.type == "cuda"
    assert rc.task_features(q.reshape(10, 100, 4).cuda()).device.type == "cuda"


# =============================================================================== task features
def test_task_features_definition():
    r = tm.robots.load("human_arm")
    q = random_q(r, 3 * 50, seed=15).reshape(3, 50, 4) * 0.1 + torch.linspace(0, 1, 50)[:, None]
    for duration in (1.0, 2.5):
        f = r.task_features(q, duration=duration)
        assert f.shape == (3, 50, 6)
        p = r.fk(q) / r.reach
        torch.testing.assert_close(f[..., :3], p, atol=0, rtol=0)
        (v,) = torch.gradient(p, spacing=duration / 49, dim=-2, edge_order=2)
        torch.testing.assert_close(f[..., 3:], v, atol=1e-12, rtol=1e-12)
    assert r.reach == pytest.approx(0.57, abs=1e-15)
    # T == 2: first-order difference at both samples
    f2 = r.task_features(q[:, :2], duration=0.5)
    p2 = r.fk(q[:, :2]) / r.reach
    torch.testing.assert_close(f2[:, 0, 3:], (p2[:, 1] - p2[:, 0]) / 0.5)
    torch.testing.assert_close(f2[:, 1, 3:], (p2[:, 1] - p2[:, 0]) / 0.5)


def test_task_features_exact_for_quadratic_paths():
    # a prismatic "arm" makes the hand position linear in q: a quadratic q(t) gives exact 2nd-order velocities
    text = urdf(joint("px", "prismatic", "b", "l1", axis="1 0 0", limit=(-9, 9))
                + joint("py", "prismatic", "l1", "h", xyz="0 0 -0.5", axis="0 1 0", limit=(-9, 9)))
    r = Robot.from_urdf(text, "h")
    t = torch.linspace(0, 2.0, 11, dtype=torch.float64)
    q = torch.stack([3 * t ** 2 - t, 0.5 * t ** 2 + 2 * t], -1)
    f = r.task_features(q, duration=2.0)
    v = torch.stack([6 * t - 1, t + 2, torch.zeros_like(t)], -1) / r.reach
    torch.testing.assert_close(f[:, 3:], v, atol=1e-12, rtol=0)


def test_task_features_gradcheck():
    r = tm.robots.load("humanoid3")
    q = random_q(r, 2 * 6, seed=16).reshape(2, 6, 4).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: r.task_features(x, duration=1.5), (q,), eps=1e-6, atol=1e-8)


# ================================================================================== URDF quirks
def test_missing_axis_defaults_to_x():
    text = urdf(joint("j", "revolute", "b", "l", axis=None) + joint("f", "fixed", "l", "h", xyz="0 0.3 0"))
    r = Robot.from_urdf(text, "h")
    q = torch.tensor([[0.7]], dtype=torch.float64)
    torch.testing.assert_close(r.fk(q), torch.tensor([[0.0, 0.3 * math.cos(0.7), 0.3 * math.sin(0.7)]],
                                                     dtype=torch.float64), atol=1e-15, rtol=0)
    ref = ref_fk(text, "b", "h", ["j"], q.numpy())
    assert np.abs(r.fk(q).numpy() - ref).max() <= 1e-15
    pk_p, _, _ = pk_positions(r, q)  # pk silently rotates about z instead
    assert (pk_p - r.fk(q)).abs().max() > 0.1


def test_continuous_joint_limits_infinite():
    text = urdf(joint("c", "continuous", "b", "l", limit=(0, 0))
                + joint("r", "revolute", "l", "h", xyz="0 0 -0.2", axis="0 1 0", limit=(-1, 1)))
    r = Robot.from_urdf(text, "h")
    lim = r.joint_limits
    assert lim[0, 0] == -math.inf and lim[0, 1] == math.inf
    assert lim[1].tolist() == [-1.0, 1.0]
    assert r.fk(torch.tensor([12.0, 0.3], dtype=torch.float64)).isfinite().all()


def test_texture_urdf_loaded_after_stripping():
    text = ('<?xml version="1.0" ?><robot name="tex"><material name="m"><texture/></material>'
            '<link name="b"><visual><geometry><box size="1 1 1"/></geometry><material name="m"><texture/>'
            '</material></visual><collision><geometry><mesh filename="nothere.stl"/></geometry></collision></link>'
            '<link name="h"/>' + joint("j", "revolute", "b", "h", xyz="0 0 0.1", axis="0 1 0") + "</robot>")
    import pytorch_kinematics as pk
    with pytest.raises(Exception):
        pk.build_serial_chain_from_urdf(text.encode(), "h")
    r = Robot.from_urdf(text, "h")
    assert r._pk_stripped is True and r.dof == 1


def test_real_icub_needs_stripping():
    path, base, end, joints = real("icub")
    r = Robot.from_urdf(str(path), end, base, joints)
    assert r._pk_stripped is True


def test_mimic_follows_active_master_and_held_master():
    text = urdf(joint("a", "revolute", "b", "l1", axis="0 0 1")
                + joint("m", "revolute", "l1", "l2", xyz="0.2 0 0", axis="0 0 1",
                        extra='<mimic joint="a" multiplier="2.0" offset="0.1"/>')
                + joint("e", "revolute", "l2", "l3", xyz="0.2 0 0", axis="0 1 0")
                + joint("m2", "revolute", "l3", "h", xyz="0 0 -0.1", axis="1 0 0",
                        extra='<mimic joint="other" multiplier="-1.5" offset="0.05"/>')
                + joint("other", "revolute", "b", "side", axis="1 0 0"))
    r = Robot.from_urdf(text, "h")
    assert r.joint_names == ["a", "e"]  # mimic joints are not active
    a, e = 0.3, -0.4
    q = torch.tensor([a, e], dtype=torch.float64)
    p = r.fk(q)
    ref = ref_fk(text, "b", "h", ["a", "e"], q[None].numpy())[0] - r.shoulder_position.numpy()
    assert np.abs(p.numpy() - ref).max() <= 1e-15
    # by hand: the elbow sits at angle a + (2a + 0.1) in the xy plane; joint e (about y) swings the last 0.1 m
    t2 = a + 2 * a + 0.1
    elbow = np.array([0.2 * math.cos(a) + 0.2 * math.cos(t2), 0.2 * math.sin(a) + 0.2 * math.sin(t2), 0.0])
    Rz = _rot([0, 0, 1], t2)
    hand = elbow + Rz @ _rot([0, 1, 0], e) @ [0, 0, -0.1]
    assert np.abs(p.numpy() - hand).max() <= 1e-15
    assert r.held_joints == {"m2": pytest.approx(0.05)}
    r2 = Robot.from_urdf(text, "h", fixed_values={"m2": 0.0})
    assert r2.held_joints == {"m2": 0.0}
    qq = torch.rand(20, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(r.fk, (qq,))


def test_source_forms(tmp_path):
    text = tm.robots.path("human_arm").read_text()
    assert text.startswith("<?xml")  # the bundled files have an XML declaration with encoding
    p = tmp_path / "a.urdf"
    p.write_text(text)
    q = random_q(tm.robots.load("human_arm"), 10, seed=17)
    ref = tm.robots.load("human_arm").fk(q)
    for src in (text, text.encode("utf-8"), p, str(p)):
        r = Robot.from_urdf(src, "hand")
        assert r.name == "human_arm"
        torch.testing.assert_close(r.fk(q), ref, atol=0, rtol=0)


def test_base_link_below_root():
    r = Robot.from_urdf(tm.robots.path("human_arm"), "hand", base_link="shoulder_base")
    q = random_q(r, 10, seed=18)
    torch.testing.assert_close(r.fk(q), tm.robots.load("human_arm").fk(q), atol=0, rtol=0)
    assert r.shoulder_position.abs().max() == 0
    r2 = Robot.from_urdf(tm.robots.path("human_arm"), "hand", base_link="shoulder_link2")
    assert r2.joint_names == ["shoulder_rotation", "elbow_flexion"]


# =============================================================================== limits / save / copies
def test_with_limits_and_copies():
    r = tm.robots.load("human_arm")
    r2 = r.with_limits(elbow_flexion=(0.0, 2 * math.pi / 3))
    assert r2.joint_limits[3].tolist() == [0.0, 2 * math.pi / 3]
    assert r.joint_limits[3].tolist() == [-0.05, 2.6]  # original unchanged
    r3 = r.with_limits(torch.zeros(4, 2, dtype=torch.float64))
    assert r3.joint_limits.abs().max() == 0
    r4 = r.with_limits({"shoulder_rotation": (-1.0, 1.0)})
    assert r4.joint_limits[2].tolist() == [-1.0, 1.0]
    assert r4.urdf_joint_limits[2].tolist() == [-1.5, 1.5]
    c = r.clamp(torch.tensor([5.0, -5.0, 0.0, 3.0], dtype=torch.float64))
    assert c.tolist() == [3.1, -0.9, 0.0, 2.6]
    r32 = r.to(torch.float32)
    assert r32.dtype == torch.float32 and r.dtype == torch.float64
    assert r32.link_lengths.dtype == torch.float32
    assert r.to(device="cpu", dtype=torch.float64).device.type == "cpu"
    assert "human_arm" in repr(r)


def test_to_dict_round_trip_json():
    r = generic_robot().with_limits(j2=(-1.0, 1.0))
    d = json.loads(json.dumps(r.to_dict(), allow_nan=False))
    r2 = Robot.from_dict(d)
    assert r2.joint_names == r.joint_names and r2.held_joints == r.held_joints
    torch.testing.assert_close(r2.joint_limits, r.joint_limits)
    q = random_q(r, 20, seed=19)
    torch.testing.assert_close(r2.fk(q), r.fk(q), atol=0, rtol=0)
    h = tm.robots.load("kibo").to(torch.float32)
    d = json.loads(json.dumps(h.to_dict(), allow_nan=False))
    h2 = Robot.from_dict(d)
    assert h2.dtype == torch.float32 and h2.name == "kibo"
    c = Robot.from_dict(json.loads(json.dumps(Robot.from_urdf(
        urdf(joint("c", "continuous", "b", "h", limit=None)), "h").to_dict(), allow_nan=False)))
    assert c.joint_limits[0, 1] == math.inf
    with pytest.raises(DataFormatError, match="format"):
        Robot.from_dict({"format": "other"})
    bad = dict(r.to_dict(), version=99)
    with pytest.raises(DataFormatError, match="version"):
        Robot.from_dict(bad)
    bad = r.to_dict()
    del bad["urdf"]
    with pytest.raises(DataFormatError, match="urdf"):
        Robot.from_dict(bad)


# ================================================================================ bad input
def arm_text():
    return tm.robots.path("human_arm").read_text()


def test_error_classes_are_valueerrors():
    for cls in (DataFormatError, ModelFormatError, IncompatibleError, ParameterError, ShapeError, NonFiniteError):
        assert issubclass(cls, TorchmoveError) and issubclass(cls, ValueError)


def test_missing_file(tmp_path):
    with pytest.raises(DataFormatError, match="does not exist"):
        Robot.from_urdf(tmp_path / "nope.urdf", "hand")
    with pytest.raises(DataFormatError, match="does not exist"):
        Robot.from_urdf("no/such/file.urdf", "hand")


def test_malformed_xml():
    with pytest.raises(ModelFormatError, match="malformed URDF XML"):
        Robot.from_urdf("<robot name='x'><link name='a'></robot>", "a")
    with pytest.raises(ModelFormatError, match="expected <robot>"):
        Robot.from_urdf("<sdf><link name='a'/></sdf>", "a")
    with pytest.raises(ModelFormatError, match="origin xyz"):
        Robot.from_urdf(urdf(joint("j", "revolute", "b", "h", xyz="0 zero 1")), "h")
    with pytest.raises(ModelFormatError, match="not defined"):
        Robot.from_urdf('<robot name="x"><link name="b"/>' + joint("j", "revolute", "b", "h") + "</robot>", "h")
    with pytest.raises(ModelFormatError, match="type"):
        Robot.from_urdf(urdf(joint("j", "hinge", "b", "h")), "h")


def test_missing_links():
    with pytest.raises(ModelFormatError, match="end_link 'hnd' is not a link"):
        Robot.from_urdf(arm_text(), "hnd")
    with pytest.raises(ModelFormatError, match="base_link 'trso' is not a link"):
        Robot.from_urdf(arm_text(), "hand", base_link="trso")


def test_end_not_below_base():
    with pytest.raises(ModelFormatError, match="not below base_link"):
        Robot.from_urdf(arm_text(), "upper_arm", base_link="forearm")
    text = urdf(joint("j1", "revolute", "b", "l") + joint("j2", "revolute", "b", "r"))
    with pytest.raises(ModelFormatError, match="not below"):
        Robot.from_urdf(text, "r", base_link="l")


def test_no_movable_joint():
    with pytest.raises(ModelFormatError, match="no movable joint"):
        Robot.from_urdf(arm_text(), "shoulder_base")
    with pytest.raises(ModelFormatError, match="no movable joint"):
        Robot.from_urdf(arm_text(), "hand", base_link="forearm")


@pytest.mark.parametrize("kind", ["floating", "planar"])
def test_floating_or_planar_on_chain(kind):
    """A multi-axis joint on the chain cannot be a column of q: it is held at its zero pose (warned), which
    is what pytorch-kinematics computes for the same file with it fixed (pk 0.10 cannot move it either)."""
    text = urdf(joint("free", kind, "world", "b", xyz="0.1 -0.2 0.3", rpy="0.3 0.2 0.1", limit=None)
                + joint("j", "revolute", "b", "l", xyz="0 0 0.1", axis="0 1 0")
                + joint("e", "revolute", "l", "h", xyz="0.2 0 -0.25", axis="1 0 0"))
    with pytest.warns(TorchmoveWarning, match=f"{kind} joint 'free'.*held at its zero pose"):
        r = Robot.from_urdf(text, "h")
    assert r.joint_names == ["j", "e"] and not r.uses_pk and r.base_link == "world"
    q = random_q(r, 50, seed=30)
    pk_p, _, _ = pk_positions(r, q)
    assert (r.fk(q) - pk_p).abs().max() <= 1e-6  # pk's float32 constants
    with pytest.warns(TorchmoveWarning):
        rp = Robot.from_urdf(text, "h", kernel="pk")
    assert rp.uses_pk
    torch.testing.assert_close(rp.fk(q), r.fk(q), atol=1e-14, rtol=0)
    ref = ref_fk(text.replace(f'type="{kind}"', 'type="fixed"'), "world", "h", ["j", "e"], q.numpy())
    assert np.abs(r.fk(q).numpy() - (ref - r.shoulder_position.numpy())).max() <= 1e-14
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # off the chain: no warning
        r2 = Robot.from_urdf(text, "h", base_link="b")
    assert r2.joint_names == ["j", "e"]


def _contract(robot, q, w):
    """fk, grad of (fk * w).sum() through Robot.kernel's forward(save)/backward contract (the fused path)."""
    qT = q.t().contiguous()
    v, saved = robot.kernel.forward(qT, save=True)
    p = torch.stack([x if isinstance(x, torch.Tensor) else torch.full((q.shape[0],), float(x), dtype=q.dtype)
                     for x in v], -1)
    g = robot.kernel.backward(saved, [w[:, 0].contiguous(), w[:, 1].contiguous(), w[:, 2].contiguous()])
    return p, g.t()


def test_pk_fallback_for_a_chain_the_fast_kernel_refuses():
    """A mimic joint moving before the first active joint moves the shoulder: the fast kernel refuses the
    chain, auto falls back to pytorch-kinematics (warned); values, gradients and the kernel contract hold."""
    text = urdf(joint("m", "revolute", "b", "l1", xyz="0 0 0.05", axis="0 0 1",
                      extra='<mimic joint="a" multiplier="0.5" offset="0.2"/>')
                + joint("a", "revolute", "l1", "l2", xyz="0.1 0 0", axis="0 1 0")
                + joint("e", "prismatic", "l2", "l3", xyz="0 0 -0.3", axis="0 0.6 -0.8", limit=(-0.1, 0.1))
                + joint("f", "fixed", "l3", "h", xyz="0.02 0.01 -0.1", rpy="0.1 0.2 0.3"))
    with pytest.raises(ModelFormatError, match="before the first active joint"):
        Robot.from_urdf(text, "h", kernel="fast")
    with pytest.warns(TorchmoveWarning, match="pytorch-kinematics"):
        r = Robot.from_urdf(text, "h")
    assert r.uses_pk and r.joint_names == ["a", "e"] and "kernel=pk" in repr(r)
    q = random_q(r, 40, seed=31)
    ref = ref_fk(text, "b", "h", ["a", "e"], q.numpy())
    # the shoulder: the first active joint's origin at q = 0 (m sits at its offset 0.2 there)
    sh = ref_fk(text, "b", "l1", [], np.zeros((1, 0)))[0] + _rot([0, 0, 1], 0.2) @ [0.1, 0, 0]
    np.testing.assert_allclose(r.shoulder_position.numpy(), sh, atol=1e-15, rtol=0)
    assert np.abs(r.fk(q).numpy() - (ref - sh)).max() <= 1e-14
    qg = q[:8].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(r.fk, (qg,), eps=1e-6, atol=1e-9)
    assert torch.autograd.gradgradcheck(r.fk, (qg,), eps=1e-6, atol=1e-8)
    w = torch.randn(40, 2 + 1, dtype=torch.float64)
    p, g = _contract(r, q, w)
    qg = q.clone().requires_grad_(True)
    (g_ref,) = torch.autograd.grad((r.fk(qg, analytic_grad=False) * w).sum(), qg)
    torch.testing.assert_close(p, r.fk(q), atol=0, rtol=0)
    torch.testing.assert_close(g, g_ref, atol=1e-14, rtol=0)
    f = r.task_features(q.reshape(4, 10, 2), 2.0)
    torch.testing.assert_close(f[..., :3], r.fk(q).reshape(4, 10, 3) / r.reach, atol=0, rtol=0)
    jp = r.joint_positions(q)
    torch.testing.assert_close(jp[:, -1], r.fk(q), atol=1e-14, rtol=0)
    q_e0 = q.clone()
    q_e0[:, 1] = 0.0  # the prismatic joint's origin: its child frame at zero slide
    e_origin = ref_fk(text, "b", "l3", ["a", "e"], q_e0.numpy()) - sh
    assert np.abs(jp[:, 1].numpy() - e_origin).max() <= 1e-14
    torch.testing.assert_close(jp[:, 0], torch.zeros(40, 3, dtype=torch.float64) + (
        torch.as_tensor(ref_fk(text, "b", "l1", [], np.zeros((1, 0)))[0]) - r.shoulder_position)
        + torch.stack([0.1 * torch.cos(0.5 * q[:, 0] + 0.2), 0.1 * torch.sin(0.5 * q[:, 0] + 0.2),
                       torch.zeros(40, dtype=torch.float64)], -1), atol=1e-14, rtol=0)
    d = json.loads(json.dumps(r.to_dict(), allow_nan=False))
    with pytest.warns(TorchmoveWarning):
        r2 = Robot.from_dict(d)
    torch.testing.assert_close(r2.fk(q), r.fk(q), atol=0, rtol=0)
    r32 = r.fk(q.float())
    assert r32.dtype == torch.float32 and (r32.double() - r.fk(q)).abs().max() <= 1e-6


def _fast_and_pk(name):
    if name in REAL:
        path, base, end, joints = real(name)
        return (Robot.from_urdf(path, end, base, joints), Robot.from_urdf(path, end, base, joints, kernel="pk"))
    return tm.robots.load(name), tm.robots.load(name, kernel="pk")


@pytest.mark.parametrize("name", tm.robots.names() + list(REAL))
def test_fast_kernel_agrees_with_pk_kernel(name):
    """The fast kernel against pytorch-kinematics' own FK as the oracle (float64 constants from the same
    reading): positions, gradients through the kernel contract, joint positions."""
    fast, pkr = _fast_and_pk(name)
    assert not fast.uses_pk and pkr.uses_pk
    q = random_q(fast, 300, seed=32)
    w = torch.randn(300, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    pf, gf = _contract(fast, q, w)
    pp, gp = _contract(pkr, q, w)
    assert (pf - pp).abs().max() <= 1e-13
    assert (gf - gp).abs().max() <= 1e-13
    torch.testing.assert_close(fast.joint_positions(q[:20]), pkr.joint_positions(q[:20]), atol=1e-13, rtol=0)


def test_bad_q():
    r = tm.robots.load("human_arm")
    with pytest.raises(ShapeError, match="last dimension to be 4"):
        r.fk(torch.zeros(5, 3, dtype=torch.float64))
    with pytest.raises(ShapeError):
        r.fk(torch.tensor(0.0, dtype=torch.float64))
    q = torch.zeros(5, 4, dtype=torch.float64)
    q[2, 1] = float("nan")
    with pytest.raises(NonFiniteError, match=r"\(2, 1\)"):
        r.fk(q)
    q[2, 1] = float("inf")
    with pytest.raises(NonFiniteError):
        r.fk(q)
    with pytest.raises(NonFiniteError):
        r.task_features(q[None])
    huge = torch.full((3, 4), 1e308, dtype=torch.float64)  # finite values whose sum overflows: accepted
    assert r.fk(huge).isfinite().all()
    qg = torch.zeros(2, 4, dtype=torch.float64, requires_grad=True)
    with pytest.raises(NonFiniteError):
        r.fk(qg * float("nan"))
    with pytest.raises(ShapeError, match="T >= 2"):
        r.task_features(torch.zeros(3, 1, 4, dtype=torch.float64))
    with pytest.raises(ShapeError):
        r.task_features(torch.zeros(4, dtype=torch.float64))
    with pytest.raises(ShapeError):
        r.task_features(torch.zeros(3, 10, 5, dtype=torch.float64))
    for bad in (0.0, -1.0, float("nan"), float("inf"), "x"):
        with pytest.raises(ParameterError, match="duration"):
            r.task_features(torch.zeros(3, 10, 4, dtype=torch.float64), duration=bad)


def test_bad_joints_argument():
    text = arm_text()
    with pytest.raises(IncompatibleError, match="not a joint of URDF robot"):
        Robot.from_urdf(text, "hand", joints=["shoulder_abduction", "wrist"])
    with pytest.raises(IncompatibleError, match="fixed joint"):
        Robot.from_urdf(text, "hand", joints=["forearm_to_hand"])
    with pytest.raises(IncompatibleError, match="not on the chain"):
        Robot.from_urdf(text, "upper_arm", joints=["shoulder_abduction", "elbow_flexion"])
    with pytest.raises(ParameterError, match="more than once"):
        Robot.from_urdf(text, "hand", joints=["elbow_flexion", "elbow_flexion"])
    with pytest.raises(ParameterError, match="empty"):
        Robot.from_urdf(text, "hand", joints=[])
    with pytest.raises(ParameterError, match="mimics"):
        Robot.from_urdf(GENERIC, "tool", joints=["j1", "mim"])
    with pytest.raises(IncompatibleError, match="fixed_values"):
        Robot.from_urdf(text, "hand", joints=["elbow_flexion"], fixed_values={"wrist": 1.0})
    with pytest.raises(ParameterError, match="active joint"):
        Robot.from_urdf(text, "hand", joints=["elbow_flexion"], fixed_values={"elbow_flexion": 1.0})
    with pytest.raises(ParameterError, match="finite"):
        Robot.from_urdf(text, "hand", joints=["elbow_flexion"], fixed_values={"shoulder_flexion": float("nan")})
    with pytest.raises(ParameterError, match="dtype"):
        Robot.from_urdf(text, "hand", dtype=torch.int64)


def test_bad_limits():
    r = tm.robots.load("human_arm")
    with pytest.raises(IncompatibleError, match="not an active joint"):
        r.with_limits(wrist=(0, 1))
    with pytest.raises(ParameterError, match="low <= high"):
        r.with_limits(elbow_flexion=(1.0, 0.0))
    with pytest.raises(ShapeError, match=r"\(4, 2\)"):
        r.with_limits(torch.zeros(3, 2))
    with pytest.raises(ParameterError, match="pair"):
        r.with_limits(elbow_flexion=1.0)


def test_unknown_bundled_robot():
    with pytest.raises(ParameterError, match="human_arm"):
        tm.robots.load("r2d2")


def test_zero_reach_rejected_by_task_features():
    r = Robot.from_urdf(urdf(joint("j", "revolute", "b", "h")), "h")
    assert r.reach == 0.0 and r.fk(torch.ones(1, dtype=torch.float64)).abs().max() == 0
    with pytest.raises(ModelFormatError, match="reach"):
        r.task_features(torch.zeros(5, 1, dtype=torch.float64))


def test_mimic_chains_and_errors():
    # m2 mimics m1 mimics a: m2 = 0.5 * (2 a + 0.1) - 0.2 = a - 0.15
    text = urdf(joint("a", "revolute", "b", "l1", axis="0 0 1")
                + joint("m1", "revolute", "l1", "l2", xyz="0.2 0 0", axis="0 0 1",
                        extra='<mimic joint="a" multiplier="2.0" offset="0.1"/>')
                + joint("m2", "revolute", "l2", "h", xyz="0.2 0 0", axis="0 1 0",
                        extra='<mimic joint="m1" multiplier="0.5" offset="-0.2"/>')
                + joint("f", "fixed", "h", "tip", xyz="0 0 -0.1"))
    r = Robot.from_urdf(text, "tip")
    assert r.joint_names == ["a"] and r.held_joints == {}
    q = torch.tensor([[0.3], [-1.1]], dtype=torch.float64)
    ref = ref_fk(text, "b", "tip", ["a"], q.numpy()) - r.shoulder_position.numpy()
    assert np.abs(r.fk(q).numpy() - ref).max() <= 1e-15
    qq = q.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(r.fk, (qq,))
    with pytest.raises(ParameterError, match="mimics the active joint"):
        Robot.from_urdf(text, "tip", fixed_values={"m1": 0.2})
    # mimic loop
    loop = urdf(joint("a", "revolute", "b", "l1", extra='<mimic joint="c"/>')
                + joint("c", "revolute", "l1", "h", xyz="0 0 -0.1", extra='<mimic joint="a"/>')
                + joint("d", "revolute", "h", "t", xyz="0 0 -0.1"))
    with pytest.raises(ModelFormatError, match="loop"):
        Robot.from_urdf(loop, "t")
    # a mimic joint that moves with q before the first active joint
    early = urdf(joint("m", "revolute", "b", "l1", extra='<mimic joint="a"/>')
                 + joint("a", "revolute", "l1", "h", xyz="0 0 -0.1"))
    with pytest.raises(ModelFormatError, match="before the first active joint"):
        Robot.from_urdf(early, "h", kernel="fast")
    with pytest.raises(ModelFormatError, match="not defined"):
        Robot.from_urdf(urdf(joint("a", "revolute", "b", "h", extra='<mimic joint="zz"/>')), "h")


@pytest.mark.parametrize("T", [2, 3, 7])
def test_fd_velocity_stencil_and_its_transpose(T):
    """The one finite-difference stencil (task features, fused objective, Gauss-Newton model): forward as
    torch.gradient(edge_order=2) (first order for T = 2), and fd_velocity_grad_add is its exact transpose."""
    from torchmove.kinematics import fd_velocity_grad_add, fd_velocity_into
    g = torch.Generator().manual_seed(T)
    dt = 0.37
    p = torch.randn(T, 4, 3, generator=g, dtype=torch.float64, requires_grad=True)
    v = fd_velocity_into(p.detach(), 0.5 / dt, torch.empty(T, 4, 3, dtype=torch.float64))
    ref = (p[1:] - p[:1]).expand(2, 4, 3) / dt if T == 2 else torch.gradient(p, spacing=dt, dim=0, edge_order=2)[0]
    torch.testing.assert_close(v, ref, atol=1e-12, rtol=0)
    w = torch.randn(T, 4, 3, generator=g, dtype=torch.float64)
    (auto,) = torch.autograd.grad((ref * w).sum(), p)
    got = fd_velocity_grad_add(w, 0.5 / dt, torch.zeros(T, 4, 3, dtype=torch.float64))
    torch.testing.assert_close(got, auto, atol=1e-12, rtol=0)


@pytest.mark.slow
def test_generation_through_the_pk_kernel():
    """The fused generation objective reaches FK only through Robot.kernel: with the pk-backed kernel it
    gives what the fast kernel gives (slower)."""
    demos = tm.data.synthetic("hand_raise", n=12, seed=3)
    prim = tm.MovementPrimitive.learn(demos, tm.robots.load("human_arm"), n_states=3, n_components=3,
                                      progress=False)
    q = demos.resample(prim.M).to_tensor(dtype=prim.dtype)
    qs, qg = q[:3, 0], q[:3, -1]
    out = [tm.generate(prim, tm.robots.load("humanoid2", kernel=k), qs, qg,
                       generator=torch.Generator().manual_seed(0)) for k in ("fast", "pk")]
    assert out[0].feasible.all() and out[1].feasible.all()
    torch.testing.assert_close(out[1].log_likelihood, out[0].log_likelihood, atol=1e-7, rtol=0)
    torch.testing.assert_close(out[1].q, out[0].q, atol=1e-7, rtol=0)


@pytest.mark.parametrize("name", list(REAL))
def test_fast_kernel_on_the_whole_real_arm_agrees_with_pk(name):
    """The real arms as benchmarks/real_robots.py builds them (every joint to the end link, wrists included:
    6-7 joints): they take the fast kernel (no pk fallback), and it agrees with pytorch-kinematics' FK to
    1e-12 m in float64, gradients through the kernel contract included."""
    import re
    path, base, end, _ = real(name)
    text = path.read_text()
    if name == "icub":   # pytorch-kinematics trips on its <texture/> (as the benchmark, which strips them)
        for tag in ("visual", "collision"):
            text = re.sub(rf"<{tag}>.*?</{tag}>", "", text, flags=re.S)
        text = re.sub(r"<material.*?</material>", "", text, flags=re.S)
    fast, pkr = Robot.from_urdf(text, end, base), Robot.from_urdf(text, end, base, kernel="pk")
    assert not fast.uses_pk and pkr.uses_pk and fast.dof >= 6 and fast.joint_names == pkr.joint_names
    q = random_q(fast, 200, seed=5)
    w = torch.randn(200, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    pf, gf = _contract(fast, q, w)
    pp, gp = _contract(pkr, q, w)
    assert (pf - pp).abs().max() <= 1e-12
    assert (gf - gp).abs().max() <= 1e-12
