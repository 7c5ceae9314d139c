"""The fused C++ HMM kernel (torchmove.hmm._fused.cpp) against the eager PyTorch path: values and
gradients w.r.t. the observations, ragged lengths, sequences far from every state (flagged and redone
by the eager path), the internal layout used by generation, and the fallback when the kernel is
disabled or cannot be built."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from torchmove.errors import TorchmoveWarning
from torchmove.hmm import _ext, fused, inference
from test_hmm_common import hmmlearn, random_model

needs_ext = pytest.mark.skipif(_ext.get() is None, reason=f"fused kernel unavailable: {_ext.status()}")


def _frozen(m):
    for p in m.parameters():
        p.requires_grad_(False)
    return m


def _eager(m, x, lengths):
    """The eager path: emissions in the internal layout + the scaled recursion (differentiable)."""
    xt, L, _, _ = m._prepare(x, lengths)
    lp, lA = m.log_params()
    return inference.forward_time_major(lp, lA, m.emission_log_likelihood(xt), L)


def _batch(m, N, T, seed, far=True):
    g = torch.Generator().manual_seed(seed)
    x, _ = m.sample(N, T, generator=g)
    x = x.to(torch.float64)
    if far and N >= 4:
        x[1] += 40.0                                  # every frame far from every state
        x[2, T // 2] += 1e3                           # one frame very far
        x[3, :, 0] = torch.linspace(-30, 30, T, dtype=torch.float64)
    L = torch.randint(1, T + 1, (N,), generator=g)
    L[0] = T
    return x.to(m.dtype), L


def _rel(a, b):
    return float(((a - b).abs() / b.abs().clamp_min(1.0)).max())


def _check_against_eager(m, x, L, rtol_v, rtol_g):
    xa = x.clone().requires_grad_(True)
    xb = x.clone().requires_grad_(True)
    a = m.log_prob(xa, L)
    b = _eager(m, xb, L)
    assert a.dtype == m.dtype and torch.isfinite(a).all()
    assert _rel(a.detach(), b.detach()) <= rtol_v
    w = torch.linspace(-1.0, 2.0, x.shape[0], dtype=m.dtype)
    (ga,) = torch.autograd.grad((a * w).sum(), xa)
    (gb,) = torch.autograd.grad((b * w).sum(), xb)
    assert torch.isfinite(ga).all()
    assert float((ga - gb).abs().max()) <= rtol_g * max(float(gb.abs().max()), 1.0)
    # past each end the gradient is exactly 0
    T = x.shape[1]
    past = torch.arange(T)[None, :] >= L[:, None]
    assert float(ga[past].abs().max()) == 0.0 if bool(past.any()) else True
    with torch.no_grad():
        c = m.log_prob(x, L)
    assert _rel(c, b.detach()) <= rtol_v


@needs_ext
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("K", [1, 2, 4, 7])
@pytest.mark.parametrize("D,ctype,topology", [(6, "full", "left-right"), (3, "full", "ergodic"),
                                               (2, "diag", "left-right-skip"), (5, "full", "ergodic")])
def test_kernel_matches_eager(dtype, K, D, ctype, topology):
    m = _frozen(random_model(K, D, topology, ctype, seed=K + D, dtype=dtype))
    x, L = _batch(m, 21, 17, seed=K)
    if dtype == torch.float64:
        _check_against_eager(m, x, L, 1e-12, 1e-12)
    else:
        _check_against_eager(m, x, L, 1e-5, 1e-5)


@needs_ext
def test_kernel_gradcheck():
    """The kernel's own backward against central differences (float64)."""
    m = _frozen(random_model(3, 2, "left-right", "full", seed=1, spread=1.0))
    x = (torch.randn(5, 6, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
         * 1.5).requires_grad_(True)
    L = torch.tensor([6, 4, 1, 6, 2])
    assert torch.autograd.gradcheck(lambda a: m.log_prob(a, L), (x,))


@needs_ext
@pytest.mark.skipif(hmmlearn is None, reason="hmmlearn (test extra) not installed")
def test_kernel_underflow_and_far_sequences_match_hmmlearn():
    """Sequences whose scales underflow are flagged by the kernel and redone by the eager path's exact
    log-space recursion: values agree with hmmlearn, gradients with the eager path."""
    m = _frozen(random_model(5, 2, "left-right", "diag", seed=5))
    m.means_ = torch.tensor([[0.0, 0.0], [1, 1], [2, 2], [3, 3], [500.0, 500.0]])
    m.covars_ = torch.full((5, 2), 0.01)
    _frozen(m)
    h = m.to_hmmlearn()
    x = torch.full((4, 20, 2), 500.0, dtype=torch.float64)
    x[1] = torch.linspace(0, 3, 20)[:, None].expand(20, 2)
    x[2, :5] = 0.0
    x[3] = torch.linspace(0, 3, 20)[:, None].expand(20, 2) + 0.05
    L = torch.tensor([20, 20, 9, 13])
    raw = _ext.get().hmm_forward(x, L, m.means.detach(), *_factors(m), m.startprob_, m.transmat_,
                                 -700.0, 1e-60)
    assert bool(raw[1][0]) and bool(raw[1][2]) and not bool(raw[1][1])   # the kernel flags them
    ref = np.array([h.score(s.numpy()[:int(n)]) for s, n in zip(x, L)])
    with torch.no_grad():
        np.testing.assert_allclose(m.log_prob(x, L).numpy(), ref, rtol=1e-9)
    _check_against_eager(m, x, L, 1e-12, 1e-12)


def _factors(m):
    from torchmove.hmm.emissions import precision_cholesky
    return precision_cholesky(m.covars.detach(), m.covariance_type)


@needs_ext
def test_internal_layout_and_threads():
    """log_prob_time_major (what generation calls) on a (T, D, N) tensor: same values and gradients as
    the eager path; the result does not depend on the thread count."""
    m = _frozen(random_model(7, 6, "left-right", "full", seed=3))
    x, _ = _batch(m, 37, 12, seed=3)
    L = torch.full((37,), 12, dtype=torch.long)
    xt = inference.transpose_to_internal(x).requires_grad_(True)
    a = m.log_prob_time_major(xt, L)
    (ga,) = torch.autograd.grad(a.sum(), xt)
    assert ga.shape == xt.shape
    xe = inference.transpose_to_internal(x).requires_grad_(True)
    lp, lA = m.log_params()
    b = inference.forward_time_major(lp, lA, m.emission_log_likelihood(xe), L)
    (gb,) = torch.autograd.grad(b.sum(), xe)
    assert _rel(a.detach(), b.detach()) <= 1e-12
    assert float((ga - gb).abs().max()) <= 1e-12 * float(gb.abs().max())
    n = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        with torch.no_grad():
            c = m.log_prob(x, L)
    finally:
        torch.set_num_threads(n)
    with torch.no_grad():
        assert torch.equal(c, m.log_prob(x, L))


def test_parameter_gradients_use_the_eager_path():
    """With parameters that need gradients the eager path runs (the kernel differentiates x only)."""
    m = random_model(3, 2, "left-right", "full", seed=2)
    x, L = _batch(m, 5, 8, seed=2, far=False)
    lp = m.log_prob(x, L).sum()
    lp.backward()
    assert m.means.grad is not None and torch.isfinite(m.means.grad).all()
    assert float(m.means.grad.abs().sum()) > 0


@pytest.fixture
def fresh_ext():
    _ext.reset()
    yield
    _ext.reset()


def test_disabled_kernel_falls_back_silently(monkeypatch, fresh_ext):
    m = _frozen(random_model(4, 3, "left-right", "full", seed=4))
    x, L = _batch(m, 9, 10, seed=4)
    with torch.no_grad():
        want = _eager(m, x, L)
        on = m.log_prob(x, L) if _ext.get() is not None else want
    _ext.reset()
    monkeypatch.setenv("TORCHMOVE_NO_EXT", "1")
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")             # the user's own opt-out: no warning
        assert not fused.available(x, 4, 3)
        with torch.no_grad():
            off = m.log_prob(x, L)
        xg = x.clone().requires_grad_(True)
        m.log_prob(xg, L).sum().backward()
    assert _ext.status() == "disabled by TORCHMOVE_NO_EXT"
    assert _rel(off, want) <= 1e-12
    assert _rel(off, on) <= 1e-12
    assert torch.isfinite(xg.grad).all()


def test_build_failure_falls_back(monkeypatch, fresh_ext):
    def broken():
        raise RuntimeError("Ninja is required to load C++ extensions")
    monkeypatch.setattr(_ext, "_build", broken)
    with pytest.warns(TorchmoveWarning, match="Ninja is required"):
        assert _ext.get() is None
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")             # once per process
        assert _ext.get() is None
    m = _frozen(random_model(2, 2, "left-right", "diag", seed=6))
    x, L = _batch(m, 4, 5, seed=6)
    with torch.no_grad():
        assert _rel(m.log_prob(x, L), _eager(m, x, L)) <= 1e-12


def test_cuda_or_meta_tensors_keep_the_eager_path():
    assert not fused.available(torch.zeros(1, device="meta"), 2, 2)
    assert not fused.available(torch.zeros(1, dtype=torch.float16), 2, 2)
    assert not fused.available(torch.zeros(1), 40, 2)


@needs_ext
@settings(max_examples=25, deadline=None)
@given(K=st.integers(1, 6), D=st.integers(1, 4), T=st.integers(1, 9), N=st.integers(1, 11),
       seed=st.integers(0, 10_000), topology=st.sampled_from(["left-right", "ergodic"]),
       shift=st.floats(0.0, 60.0))
def test_property_kernel_equals_eager(K, D, T, N, seed, topology, shift):
    m = _frozen(random_model(K, D, topology, "full", seed=seed))
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(N, T, D, generator=g, dtype=torch.float64) * 2.0 + shift
    L = torch.randint(1, T + 1, (N,), generator=g)
    _check_against_eager(m, x, L, 1e-12, 1e-10)


@needs_ext
@pytest.mark.parametrize("layout", ["natural", "time-major", "strided"])
def test_large_gradient_buffer_is_reused_only_when_free(layout):
    """A gradient of >= 4 MiB comes from the kernel's one-block cache: the next call of the same size
    reuses the block once the previous gradient is freed, never while it is alive; the values are the
    eager path's, with an upstream weight, a retained graph run twice, and flagged (far) sequences."""
    m = _frozen(random_model(7, 6, "left-right", "full", seed=11))
    N, T = 900, 100                                   # 900 x 100 x 6 float64 = 4.3 MB
    x, L = _batch(m, N, T, seed=11)
    if layout == "time-major":
        x = inference.transpose_to_internal(x).permute(2, 0, 1)      # (N, T, D) view of (T, D, N)
    elif layout == "strided":
        x = torch.stack([x, x], -1)[..., 0]                              # not dense
    fused.release_cache()
    w = torch.linspace(-1.0, 2.0, N, dtype=m.dtype)
    xa = x.detach().clone() if layout == "natural" else x.detach()
    xa.requires_grad_(True)
    xb = x.detach().clone().requires_grad_(True)
    (gb,) = torch.autograd.grad((_eager(m, xb, L) * w).sum(), xb)
    a = m.log_prob(xa, L)
    g1 = torch.autograd.grad((a * w).sum(), xa, retain_graph=True)[0]
    g2 = torch.autograd.grad((a * w).sum(), xa)[0]                  # the retained graph again
    assert g1.data_ptr() != g2.data_ptr()
    keep = g1.clone()
    for g in (g1, g2):
        assert g.shape == x.shape and torch.isfinite(g).all()
        assert float((g - gb).abs().max()) <= 1e-12 * float(gb.abs().max())
    m.log_prob(xa, L).sum().backward()
    p = xa.grad.data_ptr()
    live = xa.grad
    xa.grad = None
    m.log_prob(xa, L).sum().backward()                               # `live` still holds the first block
    assert xa.grad.data_ptr() != p and torch.equal(live, xa.grad)
    assert torch.equal(g1, keep)                                     # no later call wrote into g1
    del live, g1
    xa.grad = None
    assert fused.release_cache() >= N * T * 6 * 8
    assert fused.release_cache() == 0


@needs_ext
def test_gradient_buffer_reuse_saves_the_copy():
    """x.grad is the kernel's own buffer (autograd steals it instead of copying), and a freed gradient's
    block serves the next call of the same size."""
    m = _frozen(random_model(7, 6, "left-right", "full", seed=12))
    x, _ = m.sample(1000, 100, generator=torch.Generator().manual_seed(12))
    x = x.to(torch.float64).requires_grad_(True)
    fused.release_cache()
    m.log_prob(x).sum().backward()
    p = x.grad.data_ptr()
    x.grad = None
    m.log_prob(x).sum().backward()
    assert x.grad.data_ptr() == p
    x.grad = None
    assert fused.release_cache() >= 1000 * 100 * 6 * 8


@needs_ext
def test_gradient_cache_keeps_the_most_recently_freed_block():
    """After one large batch, smaller batches' gradients (under half its size) are what the cache keeps,
    not the large block that they never reuse."""
    m = _frozen(random_model(7, 6, "left-right", "full", seed=13))
    big, _ = m.sample(4000, 100, generator=torch.Generator().manual_seed(13))
    fused.release_cache()
    for n in (4000, 1000, 1000):
        x = big[:n].to(torch.float64).clone().requires_grad_(True)
        m.log_prob(x).sum().backward()
        x.grad = None
        del x
    kept = fused.release_cache()
    assert 1000 * 100 * 6 * 8 <= kept < 2000 * 100 * 6 * 8


@needs_ext
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("D,T", [(6, 100), (3, 17), (5, 9)])
def test_tile_packing_equals_the_strided_path(dtype, D, T):
    """Blocks of full-length, contiguous sequences are packed and unpacked in vector tiles (with a
    scalar tail when T D is not a multiple of the lanes); the same data through the strided path (a
    non-contiguous view) gives bitwise the same log P and gradient, and both match the eager path."""
    m = _frozen(random_model(4, D, "left-right", "full", seed=D + T, dtype=dtype))
    N = 19                                              # 2 full blocks of 8 (float32) / 4 of 4, a ragged tail
    x, _ = m.sample(N, T, generator=torch.Generator().manual_seed(T))
    x = x.to(dtype)
    L = torch.full((N,), T, dtype=torch.long)
    L[5] = T - 1                                       # one block with a shorter sequence
    xa = x.clone().requires_grad_(True)                 # contiguous: tiles
    xs = torch.stack([x, x], -1)[..., 0].detach().requires_grad_(True)   # strided copy of x
    assert not xs.is_contiguous() and torch.equal(xs.detach(), x)
    a = m.log_prob(xa, L)
    s = m.log_prob(xs, L)
    w = torch.linspace(-1.0, 2.0, N, dtype=dtype)
    (ga,) = torch.autograd.grad((a * w).sum(), xa)
    (gs,) = torch.autograd.grad((s * w).sum(), xs)
    assert torch.equal(a, s) and torch.equal(ga, gs)
    xb = x.clone().requires_grad_(True)
    b = _eager(m, xb, L)
    (gb,) = torch.autograd.grad((b * w).sum(), xb)
    tol = 1e-12 if dtype == torch.float64 else 2e-4
    assert _rel(a.detach(), b.detach()) <= tol
    assert float((ga - gb).abs().max()) <= tol * max(float(gb.abs().max()), 1.0)


@needs_ext
def test_float32_sequences_flagged_by_the_kernel_are_retried_in_float64():
    """A float32 sequence whose scaled recursion leaves float32's range (but not float64's) is evaluated by
    the kernel again in float64, values and gradients, instead of by the eager path (whose per-step loop
    made a float32 generation objective 4x slower than float64); the eager path sees none of them."""
    from torchmove.hmm.emissions import precision_cholesky
    m = _frozen(random_model(5, 3, "left-right", "full", seed=3, dtype=torch.float32))
    x, _ = m.sample(8, 30, generator=torch.Generator().manual_seed(1))
    x = x.float()
    for i, off in enumerate([0, 2, 4, 6, 8, 12, 20, 1000]):
        x[i] += off
    L = torch.full((8,), 30)
    U, c = precision_cholesky(m.covars.detach(), "full")
    lp, lA = m.log_params()
    params = (m.means.detach(), U, c, lp.exp(), lA.exp())
    f32_flags = _ext.get().hmm_forward(x, L, *params, fused._exp_floor(torch.float32),
                                       fused._underflow_threshold(torch.float32))[1]
    assert int(f32_flags.sum()) >= 2                       # the case is not vacuous
    seen = []

    def eager(idx, xs=None):
        seen.append(idx.tolist())
        raise AssertionError("the eager path was not expected")
    xa = x.clone().requires_grad_(True)
    ll = fused.log_prob_fused(xa, L, *params, eager)
    (g,) = torch.autograd.grad(ll.sum(), xa)
    assert not seen
    # the reference: the float64 eager path of the same model
    m64 = _frozen(random_model(5, 3, "left-right", "full", seed=3, dtype=torch.float32)).to(torch.float64)
    xb = x.to(torch.float64).requires_grad_(True)
    ref = _eager(m64, xb, L)
    (gref,) = torch.autograd.grad(ref.sum(), xb)
    assert ll.dtype == torch.float32 and g.dtype == torch.float32
    assert _rel(ll.double(), ref.detach()) <= 1e-5
    assert float((g.double() - gref).abs().max()) <= 1e-5 * max(float(gref.abs().max()), 1.0)


@needs_ext
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("far", [False, True])
def test_value_and_grad_without_autograd_equals_log_prob_and_its_backward(dtype, far):
    """``GaussianHMM.value_and_grad_time_major`` (what the generation objective calls: one kernel pass, the
    model prepared once, no autograd graph) returns log_prob_time_major's values and its backward's gradient
    bitwise, also for the sequences the kernel flags (far from every state: float64 retry, eager path)."""
    m = _frozen(random_model(5, 6, "left-right", "full", seed=7, dtype=dtype))
    x, L = _batch(m, 9, 25, seed=3, far=far)
    if far:
        x[5] += 1e4 if dtype == torch.float32 else 1e6    # flagged in float64 too: the eager path
    xt = x.permute(1, 2, 0).contiguous()                 # (T, D, N) internal layout
    L = L.contiguous()
    params = m.kernel_params(dtype)
    if far:   # not vacuous: the kernel flags sequences, in float64 too (those take the eager path)
        p64 = tuple(t.double() for t in params)
        flags = _ext.get().hmm_forward(x.double(), L, *p64, fused._exp_floor(torch.float64),
                                       fused._underflow_threshold(torch.float64))[1]
        assert int(flags.sum()) >= 2
    ll, g = m.value_and_grad_time_major(xt, L, params)
    xa = xt.clone().requires_grad_(True)
    ref = m.log_prob_time_major(xa, L)
    (gref,) = torch.autograd.grad(ref.sum(), xa)
    assert g.shape == xt.shape and ll.dtype == dtype
    assert torch.equal(ll, ref.detach())
    T = xt.shape[0]
    valid = (torch.arange(T)[:, None] < L[None, :])[:, None, :].expand_as(g)   # written only up to each length
    assert torch.equal(g[valid], gref[valid])
    # the same with the model prepared inside, and None where the kernel does not serve the model
    ll2, g2 = m.value_and_grad_time_major(xt, L)
    assert torch.equal(ll2, ll) and torch.equal(g2[valid], g[valid])
    with fused.eager_only():
        assert m.value_and_grad_time_major(xt, L, params) is None
