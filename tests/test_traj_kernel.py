"""Tests of the C++ trajectory passes of the fused generation objective (torchmove/hmm/_traj.cpp through
torchmove.kinematics.traj; issue 16 item 2).

References: the Python path (PositionKernel + fd_velocity_into and their backward, Problem.q_T / grad_u_T as
written in Python), the independent numpy FK of tests/test_kinematics.py, autograd of Robot.task_features,
central finite differences. Batch independence is checked bit for bit (a request alone, in a batch, at every
lane position and in the padded tail). float64 throughout unless noted; one thread.
"""
from __future__ import annotations

import math
import os
import pathlib
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

import torchmove as tm
from torchmove.generation.objective import FusedObjective, fused_objective
from torchmove.generation.problem import build_problem
from torchmove.kinematics import Robot, traj

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from test_kinematics import generic_robot, joint, random_q, ref_fk, urdf  # noqa: E402

torch.set_num_threads(1)
F64, F32 = torch.float64, torch.float32
REPO = pathlib.Path(__file__).resolve().parents[1]


def _ext():
    from torchmove.hmm import _ext as e
    return e.get()


needs_ext = pytest.mark.skipif(os.environ.get("TORCHMOVE_NO_EXT", "") not in ("", "0") or _ext() is None,
                               reason="the C++ extension is not available")


def random_chain(seed):
    """A random serial chain: 3-6 moving joints with random (mostly tilted) axes and origins, some prismatic,
    a mimic joint with a multiplier and an offset, a held joint, fixed joints in between."""
    g = np.random.default_rng(seed)
    n = int(g.integers(3, 7))
    xml, active, link = "", [], "base"

    def vec(scale):
        return " ".join(f"{x:.6f}" for x in g.normal(0, scale, 3))

    for i in range(n):
        kind = "prismatic" if g.random() < 0.25 else "revolute"
        axis = ["1 0 0", "0 -1 0", "0 0 1", vec(1.0)][int(g.integers(0, 4))]
        rpy = vec(0.5)
        if i == 0 and seed % 2 == 0:     # no rotation above it: an axis-aligned stage
            axis, rpy, kind = ["1 0 0", "0 -1 0", "0 0 1"][seed % 3], "0 0 0", "revolute"
        xml += joint(f"j{i}", kind, link, f"l{i}", xyz=vec(0.15), rpy=rpy, axis=axis, limit=(-2, 2))
        active.append(f"j{i}")
        link = f"l{i}"
        if i == 1:   # a mimic joint following j0 and a held joint
            xml += joint("mim", "revolute", link, "lm", xyz=vec(0.1), rpy=vec(0.3), axis=vec(1.0),
                         extra=f'<mimic joint="j0" multiplier="{g.uniform(-2, 2):.4f}" offset="{g.uniform(-1, 1):.4f}"/>')
            xml += joint("held", "revolute", "lm", "lh", xyz=vec(0.1), axis=vec(1.0))
            xml += joint("fx", "fixed", "lh", "lf", xyz=vec(0.1), rpy=vec(0.4))
            link = "lf"
    xml += joint("tip", "fixed", link, "tool", xyz=vec(0.1), rpy=vec(0.5))
    text = urdf(xml)
    return Robot.from_urdf(text, "tool", joints=active, fixed_values={"held": 0.3}), text, active


def robots():
    out = [("humanoid2", tm.robots.load("humanoid2")), ("generic", generic_robot())]
    out += [(f"random{s}", random_chain(s)[0]) for s in range(4)]
    return out


def python_features(robot, qT, h):
    """The Python path of FusedObjective's features: (M, 6, A)."""
    from torchmove.kinematics import fd_velocity_into
    J, M, A = qT.shape
    v, _ = robot.kernel.forward(qT.reshape(J, M * A))
    x = torch.empty(M, 6, A, dtype=qT.dtype)
    for c in range(3):
        x[:, c] = (v[c].view(M, A) if isinstance(v[c], torch.Tensor) else float(v[c])) * (1.0 / robot.reach)
    fd_velocity_into(x[:, :3], h, x[:, 3:])
    return x


def trajectories(robot, A, M, seed, dtype=F64):
    """Smooth random trajectories qT (J, M, A) inside the limits (plus a few values beyond +-2^19 rad)."""
    g = torch.Generator().manual_seed(seed)
    q0 = random_q(robot, A, seed=seed)
    q1 = random_q(robot, A, seed=seed + 1)
    t = torch.linspace(0, 1, M, dtype=F64)[:, None, None]
    q = q0 + (q1 - q0) * t + 0.1 * torch.sin(3 * t + torch.rand(A, robot.dof, generator=g, dtype=F64))
    return q.permute(2, 0, 1).contiguous().to(dtype)      # (J, M, A)


# ------------------------------------------------------------------------------------------- forward
@needs_ext
@pytest.mark.parametrize("name,robot", robots(), ids=lambda x: x if isinstance(x, str) else "")
def test_features_match_python_path_and_reference(name, robot):
    M, A, h = 9, 13, 4.0
    qT = trajectories(robot, A, M, seed=3)
    x, saved = traj.features(robot.kernel, qT, robot.reach, h)
    ref = python_features(robot, qT, h)
    assert x.shape == (M, 6, A) and x.dtype == F64
    assert float((x[:, :3] - ref[:, :3]).abs().max()) <= 1e-13
    assert float((x[:, 3:] - ref[:, 3:]).abs().max()) <= 1e-13 * h * 4
    # the independent numpy product of 4x4 transforms
    q = qT.permute(2, 1, 0).reshape(-1, robot.dof)
    p = ref_fk(robot.urdf, robot.base_link, robot.end_link, robot.joint_names, q.numpy(),
               fixed=robot.held_joints) - robot.shoulder_position.numpy()
    xp = x[:, :3].permute(2, 0, 1).reshape(-1, 3).numpy() * robot.reach
    assert np.abs(xp - p).max() <= 1e-12


def test_random_chains_cover_the_stage_kinds():
    st = [s for seed in range(4) for s in random_chain(seed)[0].kernel.stages]
    assert any(not s.revolute for s in st)                                  # prismatic
    assert any(s.revolute and s.aligned is not None for s in st)            # axis-aligned revolute
    assert any(s.revolute and s.aligned is None for s in st)                # tilted axis
    assert any(s.m != 1.0 and s.b != 0.0 for s in st)                       # mimic with multiplier and offset
    assert any(any(c != 0.0 for c in s.c) for s in st)


@needs_ext
def test_features_float32():
    robot = generic_robot()
    M, A, h = 8, 11, 3.5
    qT = trajectories(robot, A, M, seed=5)
    x32, _ = traj.features(robot.kernel, qT.to(F32), robot.reach, h)
    assert x32.dtype == F32
    ref = python_features(robot, qT.to(F32).to(F64), h)
    assert float((x32.double() - ref).abs().max()) <= 2e-6 * h


@needs_ext
def test_sincos_accuracy_and_special_values():
    g = torch.Generator().manual_seed(0)
    x = torch.cat([torch.randn(20000, generator=g, dtype=F64) * 5,
                   (torch.rand(20000, generator=g, dtype=F64) * 2 - 1) * 6e5,          # both sides of 2^19
                   torch.tensor([0.0, -0.0, math.pi / 4, math.pi / 2, math.pi, 1e-300, 5e-324, 1e300, -1e22,
                                 float("inf"), -float("inf"), float("nan")], dtype=F64)])
    sc = _ext().traj_sincos(x)
    with np.errstate(invalid="ignore"):
        s_ref, c_ref = np.sin(x.numpy()), np.cos(x.numpy())
    for got, ref in ((sc[0].numpy(), s_ref), (sc[1].numpy(), c_ref)):
        fin = np.isfinite(ref)
        assert np.array_equal(np.isnan(got), np.isnan(ref))
        ulp = np.spacing(np.abs(ref[fin]).clip(1e-300))
        err = np.abs(got[fin] - ref[fin])
        assert (err <= 2 * np.maximum(ulp, 1.2e-16 * (np.abs(ref[fin]) < 1e-3))).all()
    assert math.copysign(1.0, float(sc[0, -12 + 1])) == -1.0          # sin(-0) = -0
    assert float(sc[0, -7]) == 1e-300 and float(sc[0, -6]) == 5e-324  # tiny arguments: sin x = x


# ------------------------------------------------------------------------------------------ backward
@needs_ext
@pytest.mark.parametrize("name,robot", robots(), ids=lambda x: x if isinstance(x, str) else "")
def test_backward_matches_autograd(name, robot):
    M, A = 7, 9
    duration = 1.5
    h = 0.5 * (M - 1) / duration
    qT = trajectories(robot, A, M, seed=7)
    gx = torch.randn(M, 6, A, generator=torch.Generator().manual_seed(1), dtype=F64)
    _, saved = traj.features(robot.kernel, qT, robot.reach, h)
    scale = -1.0 / (robot.reach * M)
    dq = traj.features_backward(robot.kernel, gx, saved, robot.dof, h, scale)
    q = qT.permute(2, 1, 0).clone().requires_grad_(True)                # (A, M, J)
    f = robot.task_features(q, duration)                                   # (A, M, 6)
    (g,) = torch.autograd.grad((f.permute(1, 2, 0) * gx).sum() * (-1.0 / M), q)
    assert float((dq - g.permute(2, 1, 0)).abs().max()) <= 1e-12 * max(1.0, float(g.abs().max()))


@needs_ext
def test_backward_finite_differences_and_nonfinite_gradient():
    robot, _, _ = random_chain(11)
    M, A, h = 6, 3, 2.5
    qT = trajectories(robot, A, M, seed=2)
    gx = torch.randn(M, 6, A, generator=torch.Generator().manual_seed(2), dtype=F64)
    _, saved = traj.features(robot.kernel, qT, robot.reach, h)
    dq = traj.features_backward(robot.kernel, gx, saved, robot.dof, h, 1.0)

    def L(qq):
        x, _ = traj.features(robot.kernel, qq, robot.reach, h)
        return float((x * gx).sum()) * robot.reach

    eps = 1e-6
    for (j, m, a) in [(0, 0, 0), (robot.dof - 1, M - 1, 2), (1, 2, 1), (0, M - 2, 1)]:
        e = torch.zeros_like(qT)
        e[j, m, a] = eps
        fd = (L(qT + e) - L(qT - e)) / (2 * eps)
        assert abs(fd - float(dq[j, m, a])) <= 1e-7 * max(1.0, abs(fd))
    # non-finite entries of dL/dx count as 0 (the Python path's nan_to_num)
    bad = gx.clone()
    bad[2, 1, 0], bad[0, 4, 1], bad[M - 1, 5, 2] = float("nan"), float("inf"), -float("inf")
    clean = torch.nan_to_num(bad, nan=0.0, posinf=0.0, neginf=0.0)
    d1 = traj.features_backward(robot.kernel, bad, saved, robot.dof, h, 1.0)
    d2 = traj.features_backward(robot.kernel, clean, saved, robot.dof, h, 1.0)
    assert torch.isfinite(d1).all() and torch.equal(d1, d2)


@needs_ext
@pytest.mark.parametrize("dtype", [F64, F32])
def test_backward_recomputing_from_q_is_bitwise_the_kept_one(dtype):
    """``save=False``: no kept cosines and sines, the backward recomputes them from qT with the forward's code
    (less memory); the same bits."""
    robot, _, _ = random_chain(4)
    M, A, h = 6, 7, 2.0
    qT = trajectories(robot, A, M, seed=8, dtype=dtype)
    gx = torch.randn(M, 6, A, generator=torch.Generator().manual_seed(9), dtype=F64).to(dtype)
    tab = traj.stage_table(robot.kernel)
    x1, kept = _ext().traj_features(qT, tab, 1.0 / robot.reach, h)
    x2, q = _ext().traj_features(qT, tab, 1.0 / robot.reach, h, save=False)
    assert kept.dim() == 5 and q.shape == qT.shape and torch.equal(x1, x2)
    d1 = _ext().traj_backward(gx, kept, tab, robot.dof, h, 0.7)
    d2 = _ext().traj_backward(gx, q, tab, robot.dof, h, 0.7)
    assert torch.equal(d1, d2)


@needs_ext
def test_backward_float32():
    robot = generic_robot()
    M, A, h = 8, 10, 3.0
    qT = trajectories(robot, A, M, seed=9)
    gx = torch.randn(M, 6, A, generator=torch.Generator().manual_seed(3), dtype=F64)
    _, s64 = traj.features(robot.kernel, qT, robot.reach, h)
    _, s32 = traj.features(robot.kernel, qT.to(F32), robot.reach, h)
    d64 = traj.features_backward(robot.kernel, gx, s64, robot.dof, h, 0.1)
    d32 = traj.features_backward(robot.kernel, gx.to(F32), s32, robot.dof, h, 0.1)
    assert d32.dtype == F32
    assert float((d32.double() - d64).abs().max()) <= 1e-5 * float(d64.abs().max())


# ----------------------------------------------------------------------------------- q_T, grad_u_T
def _problem(B=13, dtype=F64, seed=0):
    from test_generation import FakePrimitive
    prim = FakePrimitive(J=3, p=4, M=11, dtype=dtype)
    g = torch.Generator().manual_seed(seed)
    qs = (torch.rand(B, 3, generator=g, dtype=F64) * 0.4 - 0.2).to(dtype)
    lim = torch.tensor([[-3.0, 3.0]] * 3, dtype=dtype)
    prob = build_problem(prim.basis, qs, qs + 0.3, lim[:, 0].expand(B, -1), lim[:, 1].expand(B, -1), 0.3)
    u = prob.project(0.5 * torch.randn(B, 3, 4, generator=g, dtype=F64).to(dtype)).x
    return prob, u


@needs_ext
@pytest.mark.parametrize("dtype", [F64, F32])
def test_q_T_and_grad_u_T_match_python(dtype):
    prob, u = _problem(dtype=dtype)
    B = u.shape[0]
    idx = torch.arange(B).flip(0)
    qT = prob.q_T(u, idx)
    gq = torch.randn(qT.shape, generator=torch.Generator().manual_seed(4), dtype=F64).to(dtype)
    gu = prob.grad_u_T(gq)
    with traj.python_only():
        qT_py = prob.q_T(u, idx)
        gu_py = prob.grad_u_T(gq)
    tol = 1e-14 if dtype == F64 else 1e-6
    assert qT.dtype == gu.dtype == dtype and qT.shape == qT_py.shape and gu.shape == gu_py.shape
    assert float((qT - qT_py).abs().max()) <= tol * 10
    assert float((gu - gu_py).abs().max()) <= tol * float(gu_py.abs().max()) * 10
    # and both are Problem.q / grad_u; q_T bit for bit (no FMA contraction in the kernel's q_T), so the limits
    # the optimiser checks on the C++ trajectories are those of Problem.q (penalty, outputs)
    assert torch.equal(qT.permute(2, 1, 0), prob.q(u, idx))
    assert torch.equal(qT, qT_py)


# ------------------------------------------------------------------------------- batch independence
@needs_ext
@pytest.mark.parametrize("dtype", [F64, F32])
def test_batch_independence_bitwise(dtype):
    """Each request's results are bit for bit the same alone, in the padded tail or in a full vector, at
    every lane position (13 requests: 3 vectors of 4 float64 lanes and a tail of 1)."""
    robot, _, _ = random_chain(2)
    M, A, h = 7, 13, 3.0
    qT = trajectories(robot, A, M, seed=4, dtype=dtype)
    gx = torch.randn(M, 6, A, generator=torch.Generator().manual_seed(5), dtype=F64).to(dtype)
    x, sv = traj.features(robot.kernel, qT, robot.reach, h)
    dq = traj.features_backward(robot.kernel, gx, sv, robot.dof, h, -0.3)
    prob, u = _problem(B=A, dtype=dtype)
    idx = torch.arange(A)
    qq = prob.q_T(u, idx)
    gg = torch.randn(qq.shape, generator=torch.Generator().manual_seed(6), dtype=F64).to(dtype)
    gu = prob.grad_u_T(gg)
    for sl in [slice(b, b + 1) for b in range(A)] + [slice(1, 6), slice(3, 12), slice(8, 13)]:
        x1, s1 = traj.features(robot.kernel, qT[:, :, sl].contiguous(), robot.reach, h)
        assert torch.equal(x1, x[:, :, sl]), sl
        d1 = traj.features_backward(robot.kernel, gx[:, :, sl].contiguous(), s1, robot.dof, h, -0.3)
        assert torch.equal(d1, dq[:, :, sl]), sl
        assert torch.equal(prob.q_T(u[sl], idx[sl]), qq[:, :, sl]), sl
        assert torch.equal(prob.grad_u_T(gg[:, :, sl].contiguous()), gu[sl]), sl


# ------------------------------------------------------------------------------------ the objective
@pytest.fixture(scope="module")
def primitive():
    demos = tm.data.synthetic("hand_raise", M=30)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return tm.MovementPrimitive.learn(demos, tm.robots.load("human_arm"), n_states=3, n_components=4, M=30)


@needs_ext
def test_fused_objective_cpp_vs_python(primitive):
    robot = tm.robots.load("humanoid2")
    fo = fused_objective(primitive, robot)
    assert isinstance(fo, FusedObjective)
    A = 9
    demo = tm.data.synthetic("hand_raise", M=30).to_tensor()[:A]          # (A, M, J) human movements
    qT = demo.permute(2, 1, 0).contiguous().to(F64)
    f, g = fo.value_and_grad(qT)
    with traj.python_only():
        fp, gp = fo.value_and_grad(qT)
    assert torch.isfinite(f).all() and float((f - fp).abs().max()) <= 1e-12 * max(1.0, float(fp.abs().max()))
    assert float((g - gp).abs().max()) <= 1e-11 * max(1.0, float(gp.abs().max()))
    # the full objective: -log P / M of the generic (autograd) path
    q = qT.permute(2, 1, 0).clone().requires_grad_(True)
    from torchmove.generation.objective import log_likelihood_objective
    fo_ref = log_likelihood_objective(primitive, robot)(q, torch.arange(A))
    (g_ref,) = torch.autograd.grad(fo_ref.sum(), q)
    torch.testing.assert_close(f, fo_ref.detach(), atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(g, g_ref.permute(2, 1, 0), atol=1e-9, rtol=1e-8)


@needs_ext
def test_generate_same_with_and_without_the_cpp_passes(primitive):
    robot = tm.robots.load("humanoid2")
    demo = tm.data.synthetic("hand_raise", M=30).to_tensor()
    g = torch.Generator().manual_seed(0)
    B = 6
    n = torch.randint(0, demo.shape[0], (B,), generator=g)
    qs = demo[n, 0] + 0.03 * torch.randn(B, demo.shape[-1], generator=g, dtype=demo.dtype)
    qg = demo[n, -1] + 0.03 * torch.randn(B, demo.shape[-1], generator=g, dtype=demo.dtype)
    lim = robot.joint_limits.clone()
    lim[3, 1] = 2 * math.pi / 3                 # generate_bench's elbow limit
    qs = torch.minimum(torch.maximum(qs, lim[:, 0]), lim[:, 1])
    qg = torch.minimum(torch.maximum(qg, lim[:, 0]), lim[:, 1])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a = tm.generate(primitive, robot, qs, qg, joint_limits=lim)
        with traj.python_only():
            b = tm.generate(primitive, robot, qs, qg, joint_limits=lim)
        one = tm.generate(primitive, robot, qs[2:3], qg[2:3], joint_limits=lim)
    assert list(a.status) == list(b.status)
    ok = torch.tensor([s == "ok" for s in a.status])
    assert int(ok.sum()) >= 4
    torch.testing.assert_close(a.log_likelihood[ok], b.log_likelihood[ok], atol=1e-9, rtol=0)
    # the fused path in a batch and alone: the same steps, bit for bit
    assert int(one.request_steps[0]) == int(a.request_steps[2])
    assert torch.equal(one.weights[0], a.weights[2])


# ------------------------------------------------------------------------------------------- fallback
def test_available_rules():
    x = torch.zeros(2, 3, 4, dtype=F64)
    built = _ext() is not None and os.environ.get("TORCHMOVE_NO_EXT", "") in ("", "0")
    assert traj.available(x) == built
    assert traj.available(x.to(F32)) == built
    assert not traj.available(x.to(torch.float16))
    assert not traj.available(x.to(torch.bfloat16))
    assert not traj.available(torch.zeros(3, dtype=torch.int64))
    with traj.python_only():
        assert not traj.available(x)
    assert traj.available(x) == built
    y = x.clone().requires_grad_(True)
    assert not traj.available(y)                  # an autograd graph is wanted
    with torch.no_grad():
        assert traj.available(y) == built


@needs_ext
def test_kept_blocks_reused_and_released():
    """Outputs of >= 1 MiB come from kept blocks: a second evaluation of the same size reuses them with the
    same results, and torchmove.hmm.fused.release_cache() frees them (then nothing is left to free)."""
    from torchmove.hmm.fused import release_cache
    robot = tm.robots.load("humanoid2")
    M, A, h = 40, 1500, 2.0                                  # x: 40 x 6 x 1500 float64 = 2.9 MB
    qT = trajectories(robot, A, M, seed=3)
    gx = torch.randn(M, 6, A, generator=torch.Generator().manual_seed(4), dtype=F64)
    release_cache()
    x1, s1 = traj.features(robot.kernel, qT, robot.reach, h)
    d1 = traj.features_backward(robot.kernel, gx, s1, robot.dof, h, -0.5)
    ref = (x1.clone(), d1.clone())
    del x1, s1, d1
    x2, s2 = traj.features(robot.kernel, qT, robot.reach, h)     # from the blocks just given back
    d2 = traj.features_backward(robot.kernel, gx, s2, robot.dof, h, -0.5)
    assert torch.equal(x2, ref[0]) and torch.equal(d2, ref[1])
    del x2, s2, d2
    freed = release_cache()
    assert freed >= 3 * M * 6 * A * 8                        # at least x, the kept sines/cosines and dL/dqT
    assert release_cache() == 0


@needs_ext
def test_backward_refuses_saved_state_of_another_batch():
    robot = tm.robots.load("humanoid2")
    M, h = 5, 2.0
    _, saved = traj.features(robot.kernel, trajectories(robot, 13, M, seed=1), robot.reach, h)
    gx = torch.zeros(M, 6, 15, dtype=F64)                    # 15 requests: the same number of 4-lane vectors
    with pytest.raises(ValueError, match="expected 13"):
        traj.features_backward(robot.kernel, gx, saved, robot.dof, h, 1.0)


def test_fallback_without_the_extension():
    """TORCHMOVE_NO_EXT=1: nothing is built, the Python path runs and gives the same objective."""
    code = (
        "import torch, torchmove as tm, torchmove.generation.objective\n"
        "from test_traj_kernel import _fallback_primitive\n"
        "PRIM = _fallback_primitive()\n"
        "from torchmove.kinematics import traj\n"
        "from torchmove.hmm import _ext\n"
        "from test_traj_kernel import trajectories, python_features\n"
        "r = tm.robots.load('humanoid2')\n"
        "qT = trajectories(r, 5, 6, seed=1)\n"
        "assert not traj.available(qT) and _ext.status() == 'disabled by TORCHMOVE_NO_EXT'\n"
        "from torchmove.generation.problem import build_problem\n"
        "from test_traj_kernel import _problem\n"
        "prob, u = _problem()\n"
        "f, g = torchmove.generation.objective.fused_objective(PRIM, r).value_and_grad(qT)\n"
        "torch.save({'qT': prob.q_T(u, torch.arange(u.shape[0])), 'f': f, 'g': g}, 'OUT')\n")
    out = REPO / "tests" / ".traj_fallback.pt"
    env = dict(os.environ, TORCHMOVE_NO_EXT="1", PYTHONPATH=f"{REPO}{os.pathsep}{REPO / 'tests'}",
               OMP_NUM_THREADS="1")
    try:
        r = subprocess.run([sys.executable, "-c", code.replace("OUT", str(out))], env=env, capture_output=True,
                           text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        got = torch.load(out)
    finally:
        if out.exists():
            out.unlink()
    prob, u = _problem()
    with traj.python_only():
        assert torch.equal(got["qT"], prob.q_T(u, torch.arange(u.shape[0])))
    # the objective of the fallback (no extension at all) is this process's (the C++ passes where built)
    r = tm.robots.load('humanoid2')
    f, g = fused_objective(_fallback_primitive(), r).value_and_grad(trajectories(r, 5, 6, seed=1))
    assert got["f"].shape == f.shape and got["g"].shape == g.shape
    assert float((got["f"] - f).abs().max()) <= 1e-12 * max(1.0, float(f.abs().max()))
    assert float((got["g"] - g).abs().max()) <= 1e-11 * max(1.0, float(g.abs().max()))


def _fallback_primitive():
    """A small hand-raise primitive at M = 6 (the fallback test's trajectories), the same in any process."""
    demos = tm.data.synthetic("hand_raise", n=8, M=6)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return tm.MovementPrimitive.learn(demos, tm.robots.load("human_arm"), n_states=2, n_components=2, M=6)


@needs_ext
def test_bad_inputs_to_the_bindings():
    m = _ext()
    robot = tm.robots.load("humanoid2")
    tab = traj.stage_table(robot.kernel)
    qT = torch.zeros(4, 5, 3, dtype=F64)
    with pytest.raises(RuntimeError, match="float32 or float64"):
        m.traj_features(qT.to(torch.int64), tab, 1.0, 1.0)
    with pytest.raises(RuntimeError, match=r"\(J, M >= 3, A\)"):
        m.traj_features(qT[:, :2], tab, 1.0, 1.0)
    with pytest.raises(RuntimeError, match=r"\(K, 14\) float64"):
        m.traj_features(qT, tab[:, :10], 1.0, 1.0)
    with pytest.raises(RuntimeError, match="source joint out of range"):
        m.traj_features(qT[:2], tab, 1.0, 1.0)
    x, saved = m.traj_features(qT, tab, 1.0, 1.0)
    with pytest.raises(RuntimeError, match=r"\(M >= 3, 6, A\)"):
        m.traj_backward(x[:, :5], saved, tab, 4, 1.0, 1.0)
    with pytest.raises(RuntimeError, match="saved does not match"):
        m.traj_backward(torch.zeros(5, 6, 9, dtype=F64), saved, tab, 4, 1.0, 1.0)
    with pytest.raises(RuntimeError, match="saved does not match"):       # qT of another dtype / shape
        m.traj_backward(x, qT.to(F32), tab, 4, 1.0, 1.0)
    with pytest.raises(RuntimeError, match="saved does not match"):
        m.traj_backward(x, qT[:, :, :2], tab, 4, 1.0, 1.0)
    with pytest.raises(RuntimeError, match="dtypes differ"):
        m.traj_q(torch.zeros(3, 4, 2, dtype=F64), torch.zeros(4, 5, 2, dtype=F32), torch.zeros(4, 5, dtype=F64),
                 torch.zeros(3, 4, dtype=F64))
    with pytest.raises(RuntimeError, match="shapes do not match"):
        m.traj_q(torch.zeros(3, 4, 2, dtype=F64), torch.zeros(4, 5, 3, dtype=F64), torch.zeros(4, 5, dtype=F64),
                 torch.zeros(3, 4, dtype=F64))
    with pytest.raises(RuntimeError, match="shapes do not match"):
        m.traj_grad_u(torch.zeros(4, 5, 3, dtype=F64), torch.zeros(4, 6, 2, dtype=F64))
    assert m.traj_release_cache() >= 0


@needs_ext
def test_threads_give_the_same_bits():
    """at::parallel_for splits the blocks between threads; each block's arithmetic is the same."""
    robot, _, _ = random_chain(3)
    M, A, h = 20, 37, 3.0
    qT = trajectories(robot, A, M, seed=12)
    gx = torch.randn(M, 6, A, generator=torch.Generator().manual_seed(13), dtype=F64)
    prob, u = _problem(B=A)
    idx = torch.arange(A)

    def run():
        x, sv = traj.features(robot.kernel, qT, robot.reach, h)
        q = prob.q_T(u, idx)
        return x, traj.features_backward(robot.kernel, gx, sv, robot.dof, h, 0.5), q, prob.grad_u_T(q)

    one = run()
    prev = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        two = run()
    finally:
        torch.set_num_threads(prev)
    for a, b in zip(one, two):
        assert torch.equal(a, b)
