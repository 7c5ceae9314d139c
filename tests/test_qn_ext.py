"""The quasi-Newton optimiser's C++ kernel (torchmove/generation/optim/_qn.cpp): the same binding set, KKT
step and BFGS update as the PyTorch reference (kkt.py, quasi_newton._bfgs_update) to rounding, in float64
and float32; a request gets the same bits alone as in any batch; generate falls back to the PyTorch code
when the kernel is disabled or fails to build, and ``ext=True`` without it says so."""
from __future__ import annotations

import math
import pathlib
import sys
import warnings

import pytest
import torch

from torchmove.errors import TorchmoveWarning
from torchmove.generation import generate
from torchmove.generation.optim import _qn_ext, kkt
from torchmove.generation.optim.quasi_newton import _bfgs_update
from torchmove.generation.problem import build_problem

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from test_generation import FakePrimitive, FakeRobot  # noqa: E402
from test_generation_batch import _batch  # noqa: E402

F64 = torch.float64
needs_ext = pytest.mark.skipif(_qn_ext.get() is None, reason=f"quasi-Newton kernel unavailable: {_qn_ext.status()}")


def _case(seed, A=40, dtype=F64, widen=False, masked=False):
    """A problem of A requests (3 joints), points in the set, random gradients, SPD models; some slabs forced
    to bind; optionally a per-request (widened) box, and a masked slot (lo = hi)."""
    prim = FakePrimitive()
    qs, qg, lim = _batch(seed, A)
    prob = build_problem(prim.basis, qs, qg, lim[..., 0], lim[..., 1], 0.3)
    if widen:
        prob.box_scale = 1.0 + torch.rand(A, generator=torch.Generator().manual_seed(seed), dtype=F64)
    if masked:
        prob.lo_u = prob.lo_u.clone()
        prob.hi_u = prob.hi_u.clone()
        prob.lo_u[1, 2] = prob.hi_u[1, 2] = 0.0
    M, J, p = prob.D.shape
    n = J * p
    gen = torch.Generator().manual_seed(seed + 1)
    u = prob.project(torch.randn(A, J, p, generator=gen, dtype=F64)).x
    g = torch.randn(A, n, generator=gen, dtype=F64)
    X = torch.randn(A, n, n, generator=gen, dtype=F64)
    H = X @ X.transpose(1, 2) + 0.1 * n * torch.eye(n, dtype=F64)
    H[3] = -torch.eye(n, dtype=F64)                    # not positive definite: the reduced-gradient step
    idx = torch.arange(A)
    eps = torch.full((A,), 1e-1, dtype=F64)
    cast = lambda t: t.to(dtype)  # noqa: E731
    if dtype != F64:
        for name in ("a_u", "g_u", "r", "s_lo", "s_hi", "lo_u", "hi_u"):
            setattr(prob, name, cast(getattr(prob, name)))
        if prob.box_scale is not None:
            prob.box_scale = cast(prob.box_scale)
    return prob, cast(u), cast(g), cast(H), idx, cast(eps)


def _tol(dtype):
    return 1e-12 if dtype == F64 else 2e-4


@needs_ext
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("widen,masked", [(False, False), (True, False), (False, True)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kernel_matches_pytorch_reference(dtype, widen, masked, seed):
    prob, u, g, H, idx, eps = _case(seed, dtype=dtype, widen=widen, masked=masked)
    A, J, p = u.shape
    n = J * p
    a1 = kkt.active_set(prob, u, g.reshape(A, J, p), idx, eps, ext=False)
    a2 = kkt.active_set(prob, u, g.reshape(A, J, p), idx, eps, ext=True)
    for name, x1, x2 in zip(a1._fields, a1, a2):
        assert x1.dtype == x2.dtype and x1.shape == x2.shape, name
        if x1.dtype == torch.bool:
            assert torch.equal(x1, x2), name
        else:
            torch.testing.assert_close(x2, x1, rtol=_tol(dtype), atol=_tol(dtype), msg=name)
    # not vacuous: some bounds and slabs bind, some weights are fixed
    bs = a1.bind_s.clone()
    bs[::3, 0] = True
    act = a1._replace(bind_s=bs)
    assert bool((~act.free).any()) and bool(bs.any()) and bool((~bs).any())
    d1 = kkt.newton_step(prob, u, g, H, act, idx, ext=False)
    d2 = kkt.newton_step(prob, u, g, H, act, idx, ext=True)
    assert d2.dtype == dtype
    torch.testing.assert_close(d2, d1, rtol=_tol(dtype), atol=_tol(dtype))
    assert float(d1.abs().max()) > 1e-3
    pg3 = kkt.reduce(g[3:4].reshape(1, J, p), act.free[3:4], prob.a_u, prob.g_u, bs[3:4])[0].reshape(n)
    assert float((g[3] * d2[3]).sum()) < 0                         # H not positive definite: a descent
    if not bool(((act.at_lo[3] | act.at_hi[3]) & act.free[3]).any()):   # step, -pg if no bound re-binds
        torch.testing.assert_close(d2[3], -pg3)
    # the KKT conditions hold: rows, slabs held, fixed weights unmoved
    dj = d2.reshape(A, J, p)
    assert float((prob.a_u * dj).sum(-1).abs().max()) < 1e3 * _tol(dtype)
    s = torch.randn(A, n, dtype=F64, generator=torch.Generator().manual_seed(seed)).to(dtype)
    y = (H @ s[..., None])[..., 0] + 0.1 * torch.randn(A, n, dtype=F64).to(dtype)
    y[5] = -y[5]                                                   # sᵀy < 0: Powell damping
    upd = torch.rand(A, generator=torch.Generator().manual_seed(seed)) < 0.8
    res = upd & (torch.arange(A) % 4 == 0)
    eye = torch.eye(n, dtype=dtype)
    b1 = _bfgs_update(H, s, y, upd, res, eye, ext=False)
    b2 = _bfgs_update(H, s, y, upd, res, eye, ext=True)
    torch.testing.assert_close(b2, b1, rtol=10 * _tol(dtype), atol=10 * _tol(dtype))
    assert torch.equal(b2[~upd], H[~upd]) and not torch.equal(b2[upd], H[upd])


@needs_ext
def test_kernel_is_row_independent():
    """A request gets the same bits alone as in the batch from each kernel entry point."""
    prob, u, g, H, idx, eps = _case(5, A=12)
    A, J, p = u.shape
    n = J * p
    act = kkt.active_set(prob, u, g.reshape(A, J, p), idx, eps, ext=True)
    bs = act.bind_s.clone()
    bs[0, 0] = True
    act = act._replace(bind_s=bs)
    fns = {
        "active_set": lambda s: kkt.active_set(prob, u[s], g[s].reshape(-1, J, p), idx[s], eps[s], ext=True).pg,
        "newton_step": lambda s: kkt.newton_step(prob, u[s], g[s], H[s], kkt.ActiveSet(*(t[s] for t in act)),
                                                 idx[s], ext=True),
        "bfgs": lambda s: _bfgs_update(H[s], u.reshape(A, n)[s], g[s], torch.ones(A, dtype=torch.bool)[s],
                                       torch.zeros(A, dtype=torch.bool)[s], torch.eye(n, dtype=F64), ext=True),
    }
    for name, f in fns.items():
        big = f(slice(None))
        for b in range(A):
            assert torch.equal(f(slice(b, b + 1))[0], big[b]), (name, b)


@pytest.fixture
def fresh_qn_ext():
    _qn_ext.reset()
    yield
    _qn_ext.reset()


def _generate_small():
    prim, robot = FakePrimitive(), FakeRobot()
    qs, qg, lim = _batch(3, 10)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", category=UserWarning)
        return generate(prim, robot, qs, qg, joint_limits=lim)


@needs_ext
def test_disabled_kernel_falls_back_to_pytorch(monkeypatch, fresh_qn_ext):
    with_ext = _generate_small()
    _qn_ext.reset()
    monkeypatch.setenv("TORCHMOVE_NO_EXT", "1")
    with warnings.catch_warnings():
        warnings.simplefilter("error", category=TorchmoveWarning)   # the explicit opt-out does not warn
        without = _generate_small()
    assert _qn_ext.status() == "disabled by TORCHMOVE_NO_EXT"
    assert without.status == with_ext.status
    torch.testing.assert_close(without.log_likelihood, with_ext.log_likelihood, rtol=1e-6, atol=1e-6)
    assert float(without.boundary_error.max()) <= 1e-9
    prob, u, g, H, idx, eps = _case(0)
    A, J, p = u.shape
    act = kkt.active_set(prob, u, g.reshape(A, J, p), idx, eps)
    with pytest.raises(RuntimeError, match="kernel is not available .*TORCHMOVE_NO_EXT"):
        kkt.newton_step(prob, u, g, H, act, idx, ext=True)


def test_build_failure_falls_back_with_one_warning(monkeypatch, fresh_qn_ext):
    def broken():
        raise RuntimeError("no compiler here")
    monkeypatch.setattr(_qn_ext, "_build", broken)
    monkeypatch.delenv("TORCHMOVE_NO_EXT", raising=False)
    with pytest.warns(TorchmoveWarning, match="quasi-Newton C\\+\\+ kernel is not available \\(no compiler here\\)"):
        assert _qn_ext.get() is None
    with warnings.catch_warnings():
        warnings.simplefilter("error", category=TorchmoveWarning)   # once per process
        assert _qn_ext.get() is None
    res = _generate_small()
    assert float(res.boundary_error.max()) <= 1e-9
    assert _qn_ext.status() == "no compiler here"


@needs_ext
def test_kernel_not_used_where_it_does_not_apply():
    """Tensors that need autograd or another dtype keep the PyTorch path (no error)."""
    prob, u, g, H, idx, eps = _case(1, A=6)
    assert _qn_ext.usable(H, g)
    assert not _qn_ext.usable(H.requires_grad_(True), g)
    assert not _qn_ext.usable(H.detach().to(torch.float16), g)


@needs_ext
def test_kernel_caps_the_step_like_pytorch():
    prob, u, g, H, idx, eps = _case(2)
    A, J, p = u.shape
    act = kkt.active_set(prob, u, g.reshape(A, J, p), idx, eps)
    rad = torch.rand(A, generator=torch.Generator().manual_seed(0), dtype=F64) * 0.3
    d1 = kkt.newton_step(prob, u, g, H, act, idx, ext=False, rad=rad)
    d2 = kkt.newton_step(prob, u, g, H, act, idx, ext=True, rad=rad)
    torch.testing.assert_close(d2, d1, rtol=1e-12, atol=1e-12)
    assert bool((d2.abs().amax(-1) <= rad * (1 + 1e-12)).all())
    assert bool((d2.abs().amax(-1) >= rad * (1 - 1e-12)).any())     # some steps were cut


@needs_ext
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_trial_projection_kernel_matches_projection_py(dtype, monkeypatch):
    """_project_trial with the kernel (box ∩ hyperplane per pair, the slab cases by projection.py) gives the
    projection of projection.py: in the set, and the same point to rounding."""
    from torchmove.generation.optim import quasi_newton as qn
    prob, u, g, H, idx, eps = _case(4, A=60, dtype=dtype, widen=True)
    A, J, p = u.shape
    slab = True   # (float32 met a singular two-row system in projection.py before its ridge followed the dtype)
    gen = torch.Generator().manual_seed(7)                        # an offset slab that binds (the stand-in's is 0)
    prob.g_u = torch.randn(J, p, generator=gen, dtype=F64).to(dtype) * slab
    c = (prob.g_u * u).sum(-1)
    prob.s_lo, prob.s_hi = c - 0.05, c + 0.05
    prob.s_hi[::7] = math.inf
    u = prob.project(u, idx).x
    y = u + 0.8 * torch.randn(A, J, p, generator=torch.Generator().manual_seed(3), dtype=F64).to(dtype)
    y[:10] = u[:10]                                               # some already feasible: kept as they are
    on = qn._project_trial(prob, y, idx)
    monkeypatch.setattr(qn, "_ext_module", lambda *a, **k: None)
    off = qn._project_trial(prob, y, idx)
    torch.testing.assert_close(on, off, rtol=_tol(dtype), atol=10 * _tol(dtype))
    assert torch.equal(on[:10], y[:10])
    ref = prob.project(y, idx)
    lo, hi = prob.box(idx)
    assert bool(((on >= lo) & (on <= hi)).all())
    ok = ~ref.empty
    assert float(((prob.a_u * on).sum(-1) - prob.r[idx])[ok].abs().max()) < 1e3 * _tol(dtype)
    gx = (prob.g_u * on).sum(-1)
    assert float((gx - prob.s_hi[idx]).clamp(min=0)[ok].max()) < 1e3 * _tol(dtype)
    assert float((prob.s_lo[idx] - gx).clamp(min=0)[ok].max()) < 1e3 * _tol(dtype)
    # not vacuous: the slab bound some projections
    assert not slab or bool(((gx - prob.s_hi[idx]).abs() < 1e-5).any() | ((gx - prob.s_lo[idx]).abs() < 1e-5).any())


def _qp_case(R=30, p=4, k=3, m=40, seed=0, dtype=F64):
    """Random QPs min ½‖x − x0‖², E x = e, G x <= h: feasible (h from a feasible point plus slack) except the
    last two (contradictory rows); an unused all-zero equality row."""
    gen = torch.Generator().manual_seed(seed)
    xf = torch.randn(R, p, generator=gen, dtype=F64)
    E = torch.randn(R, k, p, generator=gen, dtype=F64)
    E[:, -1] = 0.0                                               # unused row
    e = (E @ xf[..., None])[..., 0]
    G = torch.randn(R, m, p, generator=gen, dtype=F64)
    h = (G @ xf[..., None])[..., 0] + torch.rand(R, m, generator=gen, dtype=F64)
    G[-2:, 1] = -G[-2:, 0]
    h[-2:, 1] = -h[-2:, 0] - 1.0                                 # g·x <= h0 and g·x >= h0 + 1
    x0 = xf + 3 * torch.randn(R, p, generator=gen, dtype=F64)
    return [t.to(dtype) for t in (x0, E, e, G, h)]


@needs_ext
@pytest.mark.parametrize("seed", [0, 1])
def test_repair_qp_kernel_matches_pytorch(seed):
    from torchmove.generation.limit_repair import qp_box_rows_ineq
    args = _qp_case(seed=seed)
    x1, c1 = qp_box_rows_ineq(*args, ext=False)
    x2, c2 = qp_box_rows_ineq(*args, ext=True)
    # (a problem at the edge of the iteration cap may converge in one and not the other)
    assert int((c1 != c2).sum()) <= 1
    assert float(c1[:-2].double().mean()) > 0.8 and not bool(c1[-2:].any() | c2[-2:].any())   # both kinds
    both = c1 & c2
    torch.testing.assert_close(x2[both], x1[both], rtol=1e-9, atol=1e-9)
    x0, E, e, G, h = args
    assert float(((G @ x2[..., None])[..., 0] - h)[c2].max()) <= 1e-9
    # each problem alone gets the same bits as in the batch
    for b in (0, 7, len(x0) - 1):
        xb, cb = qp_box_rows_ineq(*(t[b:b + 1] for t in args), ext=True)
        assert torch.equal(xb[0], x2[b]) and bool(cb[0] == c2[b])
    xf32, cf32 = qp_box_rows_ineq(*(t.float() for t in args), tol=1e-5, ext=True)
    assert xf32.dtype == torch.float32
    torch.testing.assert_close(xf32[c1 & cf32].double(), x1[c1 & cf32], rtol=1e-2, atol=1e-2)
    # the default tolerance follows the dtype: float32 problems converge (1e-12 was never met in float32)
    for ext in (True, False):
        xd, cd = qp_box_rows_ineq(*(t.float() for t in args), ext=ext)
        assert float(cd[:-2].double().mean()) > 0.8 and not bool(cd[-2:].any())
        torch.testing.assert_close(xd[c1 & cd].double(), x1[c1 & cd], rtol=1e-2, atol=1e-2)


def _binding_slab_case(seed=0):
    """_case with a random offset-slab normal g_u (the stand-in primitive's is 0, so the kernel's slab code
    would not run) and each request's slabs at one of their bounds; with 3 joints of 4 weights, some joints
    keep a single free weight, where the slab normal lies in the span of the hyperplane's."""
    prob, u, g, H, idx, eps = _case(seed)
    A, J, p = u.shape
    gen = torch.Generator().manual_seed(7 + seed)
    prob.g_u = torch.randn(J, p, generator=gen, dtype=F64)
    su = (prob.g_u * u).sum(-1)
    odd = (torch.arange(A)[:, None] % 2).to(F64)
    prob.s_lo = su - torch.rand(A, J, generator=gen, dtype=F64) * odd
    prob.s_hi = su + torch.rand(A, J, generator=gen, dtype=F64) * (1.0 - odd)
    return prob, u, g, H, idx, eps


@needs_ext
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_binding_slab_steps_match_and_descend(seed):
    """With binding slabs (incl. a slab normal dependent on the hyperplane's on the free weights, which leaves
    only rounding noise after Gram-Schmidt and is no constraint): the kernel's active set and Newton step
    are the PyTorch code's, and every step is a descent step of the model (d = 0 is always allowed)."""
    prob, u, g, H, idx, eps = _binding_slab_case(seed)
    A, J, p = u.shape
    a1 = kkt.active_set(prob, u, g.reshape(A, J, p), idx, eps, ext=False)
    a2 = kkt.active_set(prob, u, g.reshape(A, J, p), idx, eps, ext=True)
    assert torch.equal(a1.free, a2.free) and torch.equal(a1.bind_s, a2.bind_s)
    assert bool(a1.bind_s.any())                              # not vacuous: slabs bind
    d1 = kkt.newton_step(prob, u, g, H, a1, idx, ext=False)
    d2 = kkt.newton_step(prob, u, g, H, a1, idx, ext=True)
    torch.testing.assert_close(d2, d1, rtol=1e-9, atol=1e-9)
    for d in (d1, d2):
        model = (g * d).sum(-1) + 0.5 * (d[:, None, :] @ H @ d[:, :, None])[:, 0, 0]
        assert float(model.max()) <= 1e-12
        assert float((prob.g_u * d.reshape(A, J, p)).sum(-1)[a1.bind_s].abs().max()) <= 1e-9


@needs_ext
def test_more_joints_than_the_kernel_covers_take_the_pytorch_code():
    """The C++ step keeps per-joint flags in fixed arrays (KERNEL_MAX_JOINTS): a larger arm is generated
    by the PyTorch code instead of failing, with the same result as with the kernel switched off."""
    J = kkt.KERNEL_MAX_JOINTS + 1
    prim, robot = FakePrimitive(J=J, p=2, M=20), FakeRobot(J=J)
    qs = torch.zeros(2, J, dtype=F64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r1 = generate(prim, robot, qs, qs + 0.2, steps=5)
        assert r1.q.shape == (2, 20, J)
    prob = build_problem(prim.basis, qs, qs + 0.2, torch.full((2, J), -3.0, dtype=F64),
                         torch.full((2, J), 3.0, dtype=F64), 0.3)
    assert not kkt._kernel_applies(prob)


def test_bfgs_update_keeps_the_matrix_exactly_symmetric():
    """The kernel's BFGS update (by reciprocals) keeps H symmetric bit for bit over many updates: the Cholesky
    reads its lower triangle and H s its rows, which must be the same matrix."""
    from torchmove.generation.optim import _qn_ext
    mod = _qn_ext.get()
    if mod is None:
        pytest.skip("quasi-Newton kernel unavailable")
    g = torch.Generator().manual_seed(5)
    A, n = 64, 16
    X = torch.randn(A, n, n, generator=g, dtype=torch.float64)
    H = X @ X.transpose(1, 2) + n * torch.eye(n, dtype=torch.float64)
    upd = torch.ones(A, dtype=torch.bool)
    for k in range(30):
        s = torch.randn(A, n, generator=g, dtype=torch.float64)
        y = (H @ s[..., None])[..., 0] * 0.7 + 0.3 * torch.randn(A, n, generator=g, dtype=torch.float64)
        H = mod.qn_bfgs_update(H, s, y, upd, torch.zeros(A, dtype=torch.bool) if k else upd)
        assert torch.equal(H, H.transpose(1, 2)), k
    assert bool(torch.isfinite(H).all())
