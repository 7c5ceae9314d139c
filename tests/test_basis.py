"""Tests of torchmove.basis.PCABasis and torchmove.polynomials (float64, numpy references)."""
import math
import warnings

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from torchmove.basis import PCABasis
from torchmove.errors import (DataFormatError, NonFiniteError, ParameterError, ShapeError,
                              TorchmoveError)
from torchmove.polynomials import legendre_eval, legendre_fit, legendre_vander

torch.set_num_threads(1)
F64 = torch.float64


def smooth_demos(n=30, m=60, j=3, k=4, seed=0, noise=0.0, scales=(1.0, 0.5, 0.2, 0.05)):
    """Demonstrations from a known smooth basis: q = mean + sum_i c_i b_i (+ noise)."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, m, dtype=F64)
    mean = torch.stack([torch.sin(math.pi * t * (jj + 1) / 2) * (jj + 1) for jj in range(j)], -1)
    comps = torch.stack([torch.sin(math.pi * t * (i + 1)) for i in range(k)], -1)  # (M, k)
    c = torch.randn(n, j, k, generator=g, dtype=F64) * torch.tensor(scales[:k], dtype=F64)
    q = mean + torch.einsum("tk,njk->ntj", comps, c)
    if noise:
        q = q + noise * torch.randn(q.shape, generator=g, dtype=F64)
    return q, mean, comps


def numpy_pca(q):
    """Reference: eq. (1) with numpy; returns per joint (eigenvalues desc, eigenvectors columns)."""
    x = q.numpy()
    out = []
    for jj in range(x.shape[2]):
        xm = x[:, :, jj].T                     # (M, N): one column per execution
        c = np.cov(xm, bias=True)              # 1/N
        w, v = np.linalg.eigh(c)
        out.append((w[::-1], v[:, ::-1]))
    return out


# ------------------------------------------------------------------ polynomials
def test_legendre_vander_matches_numpy():
    t = torch.linspace(0, 1, 37, dtype=F64)
    for d in range(3):
        v = legendre_vander(t, 9, d)
        for k in range(10):
            c = np.zeros(10)
            c[k] = 1
            cd = np.polynomial.legendre.legder(c, d) if d else c
            ref = np.polynomial.legendre.legval(2 * t.numpy() - 1, cd) * 2.0 ** d
            np.testing.assert_allclose(v[:, k].numpy(), ref, atol=1e-10)


def test_legendre_fit_exact_for_polynomials_and_conditioning():
    t = torch.linspace(0, 1, 100, dtype=F64)
    y = torch.stack([1 + 2 * t - 3 * t ** 5, t ** 12], -1)
    coef = legendre_fit(t, y, 12)
    assert torch.allclose(legendre_eval(t, coef), y, atol=1e-12)
    assert torch.linalg.cond(legendre_vander(t, 30)) < 100


# ------------------------------------------------------------------ PCA
def test_pca_matches_numpy_eigendecomposition():
    g = torch.Generator().manual_seed(1)
    q = torch.randn(12, 15, 3, generator=g, dtype=F64).cumsum(1)
    b = PCABasis.fit(q, n_components=5)
    ref = numpy_pca(q)
    for jj, (w, v) in enumerate(ref):
        np.testing.assert_allclose(b.eigenvalues_[jj].numpy(), np.clip(w, 0, None), atol=1e-10)
        for i in range(5):
            dot = float(np.dot(b.eigenvectors_[jj, :, i].numpy(), v[:, i]))
            assert abs(abs(dot) - 1) < 1e-8
        np.testing.assert_allclose(b.explained_variance_ratio_[jj].numpy(), w[:5] / w.sum(), atol=1e-12)
    np.testing.assert_allclose(b.mean_.numpy(), q.mean(0).numpy(), atol=1e-14)
    # unit-RMS components at the training instants (up to the polynomial fit)
    assert torch.allclose(b.eigenvectors_.pow(2).sum(1), torch.ones(3, 5, dtype=F64), atol=1e-12)


def test_sign_convention_is_deterministic():
    q, _, _ = smooth_demos(seed=3)
    b = PCABasis.fit(q, n_components=3)
    v = b.eigenvectors_
    near = v.abs() >= v.abs().amax(1, keepdim=True) * (1 - 1e-6)
    idx = near.to(torch.int8).argmax(1, keepdim=True)
    assert bool((torch.gather(v, 1, idx) > 0).all())
    # negating the deviations leaves the (sign-normalised) eigenvectors unchanged
    b2 = PCABasis.fit(2 * q.mean(0) - q, n_components=3)
    assert torch.allclose(b2.eigenvectors_, v, atol=1e-8)


@settings(max_examples=25, deadline=None)
@given(variance=st.floats(min_value=0.05, max_value=1.0), seed=st.integers(0, 10))
def test_threshold_picks_smallest_p(variance, seed):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(9, 12, 2, generator=g, dtype=F64) * torch.linspace(0.2, 2, 12, dtype=F64)[:, None]
    b = PCABasis.fit(q, variance=variance)
    for jj, (w, _) in enumerate(numpy_pca(q)):
        ratio = np.cumsum(np.clip(w, 0, None)) / w.sum()
        expect = int(np.argmax(ratio >= variance - 1e-10)) + 1
        expect = min(expect, 8)  # rank <= N - 1
        assert int(b.n_components_per_joint_[jj]) == expect
        assert int(b.component_mask[jj].sum()) == expect
    assert b.n_components == int(b.n_components_per_joint_.max())


def test_variance_one_uses_full_rank():
    g = torch.Generator().manual_seed(0)
    q = torch.randn(6, 10, 2, generator=g, dtype=F64)
    b = PCABasis.fit(q, variance=1.0)
    assert b.n_components == 5  # rank N - 1


def test_reconstruction_with_all_components_is_exact():
    g = torch.Generator().manual_seed(2)
    n, m = 6, 8
    q = torch.randn(n, m, 2, generator=g, dtype=F64)
    b = PCABasis.fit(q, n_components=n - 1, degree=m - 1)   # interpolating polynomials
    w = b.project(q)
    assert w.shape == (n, 2, n)
    assert torch.allclose(b.trajectory(w), q, atol=1e-10)
    # discrete form: mean + V V^T (q - mean)
    dev = (q - b.mean_).permute(2, 0, 1)                            # (J, N, M)
    rec = torch.einsum("jmp,jnp->nmj", b.eigenvectors_, torch.einsum("jnm,jmp->jnp", dev, b.eigenvectors_))
    assert torch.allclose(rec + b.mean_, q, atol=1e-12)


def test_known_basis_subspace_recovered():
    q, mean, comps = smooth_demos(n=200, m=80, k=2, scales=(1.0, 0.4), noise=1e-3)
    b = PCABasis.fit(q, variance=0.95)
    assert b.n_components == 2
    qt, _ = torch.linalg.qr(comps)
    for jj in range(3):
        v = b.eigenvectors_[jj]
        s = torch.linalg.svdvals(qt.T @ v)      # cosines of the principal angles
        assert float(s.min()) > 0.999
    assert torch.allclose(b.mean_, mean, atol=0.1)


def test_polynomial_fits_reach_reported_tolerance():
    q, _, _ = smooth_demos(m=100, noise=0.0)
    tol = 1e-4
    b = PCABasis.fit(q, n_components=3, fit_tol=tol)
    m = b.M
    mu, comp = b.evaluate()
    # independent recomputation of the documented errors
    err_c = (comp - math.sqrt(m) * b.eigenvectors_.transpose(0, 1)).pow(2).mean(0).sqrt()
    mean_scale = torch.maximum((b.mean_ - b.mean_.mean(0)).pow(2).mean(0).sqrt(),
                               math.sqrt(2.2e-16) * b.mean_.abs().amax(0).clamp_min(1))
    err_m = (mu - b.mean_).pow(2).mean(0).sqrt() / mean_scale
    assert torch.allclose(err_c, b.fit_error_[:, 1:], atol=1e-12)
    assert torch.allclose(err_m, b.fit_error_[:, 0], atol=1e-12)
    assert float(b.fit_error_.max()) <= tol
    # the degree is the smallest that reaches the tolerance
    lower = PCABasis.fit(q, n_components=3, degree=b.degree - 1)
    assert float(lower.fit_error_.max()) > tol


def test_auto_degree_warns_when_cap_reached():
    g = torch.Generator().manual_seed(0)
    q = torch.randn(10, 50, 1, generator=g, dtype=F64)   # white noise: not polynomial
    with pytest.warns(RuntimeWarning, match="tolerance"):
        b = PCABasis.fit(q, n_components=2, max_degree=5)
    assert b.degree == 5
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        b = PCABasis.fit(q, n_components=2, max_degree=5, warn_tol=10.0)   # no warning below warn_tol
    assert float(b.fit_error_.max()) > 1e-3


def test_derivatives_match_finite_differences():
    q, _, _ = smooth_demos()
    b = PCABasis.fit(q, n_components=3)
    t = torch.linspace(0.05, 0.95, 11, dtype=F64)
    h = 1e-5
    for d in (1, 2):
        mu_d, comp_d = b.evaluate(t, derivative=d)
        mp, cp = b.evaluate(t + h, derivative=d - 1)
        mm, cm = b.evaluate(t - h, derivative=d - 1)
        assert torch.allclose(mu_d, (mp - mm) / (2 * h), rtol=1e-6, atol=1e-5)
        assert torch.allclose(comp_d, (cp - cm) / (2 * h), rtol=1e-6, atol=1e-5)
    w = torch.randn(4, 3, 4, dtype=F64)
    dq = b.trajectory(w, t, derivative=1)
    fd = (b.trajectory(w, t + h) - b.trajectory(w, t - h)) / (2 * h)
    assert torch.allclose(dq, fd, rtol=1e-6, atol=1e-5)


def test_trajectory_is_differentiable_and_shapes():
    q, _, _ = smooth_demos()
    b = PCABasis.fit(q, n_components=2)
    w = torch.randn(2, 5, 3, 3, dtype=F64, requires_grad=True)
    assert b.trajectory(w).shape == (2, 5, b.M, 3)
    assert b.trajectory(w, torch.linspace(0, 1, 7, dtype=F64), derivative=2).shape == (2, 5, 7, 3)
    assert torch.autograd.gradcheck(lambda x: b.trajectory(x, torch.tensor([0.0, 0.3, 1.0], dtype=F64)),
                                    (w[0, :2].detach().clone().requires_grad_(),))
    # the offset's derivative is zero
    w2 = w.detach().clone()
    w2[..., -1] += 1.0
    assert torch.allclose(b.trajectory(w2, derivative=1), b.trajectory(w.detach(), derivative=1))


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 1000))
def test_interpolate_p3_meets_boundaries_exactly(seed):
    q, _, _ = smooth_demos(n=20, seed=1)
    b = PCABasis.fit(q, n_components=3)
    g = torch.Generator().manual_seed(seed)
    qs, qg, vs, vg = (torch.randn(7, 3, generator=g, dtype=F64) for _ in range(4))
    w = b.interpolate(qs, qg, vs, vg)
    assert w.shape == (7, 3, 4)
    ends = torch.tensor([0.0, 1.0], dtype=F64)
    x = b.trajectory(w, ends)
    dx = b.trajectory(w, ends, derivative=1)
    # exact up to the rounding of evaluating the weights (ill-conditioned boundary matrices give weights
    # up to ~1e5 for random boundary values): measured <= 1.4e-15 (1 + max |w|) over seeds 0..1000
    tol = 1e-13 * (1.0 + float(w.abs().max()))
    for got, want in ((x[:, 0], qs), (x[:, 1], qg), (dx[:, 0], vs), (dx[:, 1], vg)):
        assert float((got - want).abs().max()) < tol


@pytest.mark.parametrize("p", [1, 2, 5])
def test_interpolate_is_minimum_norm_least_squares(p):
    q, _, _ = smooth_demos(n=20, k=4, scales=(1, 0.6, 0.4, 0.3), noise=1e-2)
    b = PCABasis.fit(q, n_components=p, degree=12)   # noisy components: fixed degree, no warning
    g = torch.Generator().manual_seed(5)
    qs, qg = torch.randn(4, 3, generator=g, dtype=F64), torch.randn(4, 3, generator=g, dtype=F64)
    w = b.interpolate(qs, qg).numpy()
    ends = torch.tensor([0.0, 1.0], dtype=F64)
    mu0, c0 = (x.numpy() for x in b.evaluate(ends, 0))
    mu1, c1 = (x.numpy() for x in b.evaluate(ends, 1))
    for jj in range(3):
        a = np.zeros((4, p + 1))
        a[0, :p], a[1, :p], a[2, :p], a[3, :p] = c0[0, jj], c0[1, jj], c1[0, jj], c1[1, jj]
        a[0, p] = a[1, p] = 1
        for bb in range(4):
            r = np.array([qs[bb, jj] - mu0[0, jj], qg[bb, jj] - mu0[1, jj], -mu1[0, jj], -mu1[1, jj]])
            np.testing.assert_allclose(w[bb, jj], np.linalg.pinv(a) @ r, atol=1e-9)


def test_interpolate_broadcasts_scalars_and_single_request():
    q, _, _ = smooth_demos()
    b = PCABasis.fit(q, n_components=3)
    w = b.interpolate(torch.zeros(3, dtype=F64), torch.ones(3, dtype=F64))
    assert w.shape == (3, 4)
    with pytest.raises(ShapeError):
        b.interpolate(torch.zeros(2, 4, dtype=F64), torch.ones(2, 3, dtype=F64))
    with pytest.raises(NonFiniteError):
        b.interpolate(torch.full((3,), float("nan"), dtype=F64), torch.ones(3, dtype=F64))


def test_bounds_from_projections():
    q, _, _ = smooth_demos()
    b = PCABasis.fit(q, n_components=2)
    low, high = b.bounds(delta=0.3, offset_bound=1.0)
    dev = (q - b.mean_).permute(2, 0, 1)
    pm = torch.einsum("jnm,jmp->jnp", dev, b.eigenvectors_).abs().amax(1) / math.sqrt(b.M)
    assert torch.allclose(high[:, :2], pm * 1.3)
    assert torch.all(high[:, 2] == 1.0) and torch.equal(low, -high)
    # the demonstrations' orthogonal projections lie inside the (delta = 0) box
    proj = torch.einsum("jnm,jmp->njp", dev, b.eigenvectors_) / math.sqrt(b.M)
    assert bool((proj.abs() <= b.bounds(delta=0)[1][:, :2] + 1e-12).all())
    with pytest.raises(ParameterError):
        b.bounds(delta=-0.1)


def test_constant_joint_keeps_mean_without_components():
    q, _, _ = smooth_demos(j=3)
    q[:, :, 1] = 0.7
    b = PCABasis.fit(q, variance=0.9)
    assert int(b.n_components_per_joint_[1]) == 0
    assert not bool(b.component_mask[1].any())
    low, high = b.bounds()
    assert torch.all(high[1, :-1] == 0) and torch.all(low[1, :-1] == 0)
    mu, comp = b.evaluate()
    assert torch.allclose(mu[:, 1], torch.full((b.M,), 0.7, dtype=F64), atol=1e-12)
    assert torch.all(comp[:, 1] == 0)
    w = b.project(q)
    assert torch.isfinite(w).all() and torch.all(w[:, 1, :-1] == 0)
    assert torch.isfinite(b.interpolate(torch.zeros(3, dtype=F64), torch.ones(3, dtype=F64))).all()
    # all joints constant (identical or all-zero demonstrations): refused, not a basis of 0 components
    for const in (torch.ones(5, 10, 2, dtype=F64), torch.zeros(5, 10, 2, dtype=F64)):
        for kw in ({"variance": 0.8}, {"n_components": 2}):
            with pytest.raises(DataFormatError, match="no variance"):
                PCABasis.fit(const, **kw)
    # a fixed n_components on a constant joint is masked, not an error
    b1 = PCABasis.fit(q, n_components=3)
    assert int(b1.n_components_per_joint_[1]) == 0 and int(b1.n_components_per_joint_[0]) == 3


def test_float32_follows_input_and_to():
    q, _, _ = smooth_demos()
    b64 = PCABasis.fit(q, n_components=2)
    b32 = PCABasis.fit(q.float(), n_components=2)
    assert b32.dtype == torch.float32 and b32.mean_coef_.dtype == torch.float32
    w = b64.project(q)
    assert torch.allclose(b32.trajectory(w.float()), b64.trajectory(w).float(), atol=1e-4)
    moved = b64.to(torch.float32)
    assert moved.dtype == torch.float32 and moved._interp_pinv.dtype == torch.float32
    assert moved.trajectory(w.float()).dtype == torch.float32


def test_to_dict_round_trip_and_rejections():
    q, _, _ = smooth_demos()
    b = PCABasis.fit(q, variance=0.9)
    d = b.to_dict()
    b2 = PCABasis.from_dict(d)
    for k, v in d["tensors"].items():
        assert torch.equal(getattr(b2, k), v)
    assert b2.metadata == b.metadata
    w = torch.randn(3, 3, b.n_components + 1, dtype=F64)
    assert torch.equal(b.trajectory(w), b2.trajectory(w))
    assert torch.equal(b.interpolate(q[:, 0], q[:, -1]), b2.interpolate(q[:, 0], q[:, -1]))
    # load_state_dict into a basis of the same shapes refreshes the derived caches
    b3 = PCABasis.fit(q * 0.5, variance=0.9)
    if b3.n_components == b.n_components and b3.degree == b.degree:
        b3.load_state_dict(b.state_dict())
        assert torch.allclose(b3.interpolate(q[:, 0], q[:, -1]), b.interpolate(q[:, 0], q[:, -1]))
        assert torch.equal(b3.trajectory(w), b.trajectory(w))
    newer = dict(d, format_version=99)
    with pytest.raises(DataFormatError, match="newer"):
        PCABasis.from_dict(newer)
    with pytest.raises(DataFormatError):
        PCABasis.from_dict({"format": "something else"})
    bad = {**d, "tensors": {**d["tensors"], "mean_": torch.zeros(3, 3, dtype=F64)}}
    with pytest.raises(DataFormatError):
        PCABasis.from_dict(bad)


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize("variance", [0.0, -0.2, 1.5, float("nan"), float("inf"), "0.8", True])
def test_variance_out_of_range(variance):
    q, _, _ = smooth_demos()
    with pytest.raises(ParameterError, match="variance"):
        PCABasis.fit(q, variance=variance)


def test_fewer_demonstrations_than_components():
    q, _, _ = smooth_demos(n=4)
    with pytest.raises(ShapeError, match="demonstrations"):
        PCABasis.fit(q, n_components=4)
    PCABasis.fit(q, n_components=3)   # N - 1 is fine
    with pytest.raises(ShapeError, match="at least 2"):
        PCABasis.fit(q[:1], variance=0.8)


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_demonstrations(value):
    q, _, _ = smooth_demos()
    q[3, 7, 1] = value
    with pytest.raises(NonFiniteError, match="q"):
        PCABasis.fit(q)


def test_bad_shapes_and_parameters():
    q, _, _ = smooth_demos()
    with pytest.raises(ShapeError):
        PCABasis.fit(q[0])
    with pytest.raises(ShapeError):
        PCABasis.fit(q[:, :1])
    with pytest.raises(ParameterError, match="degree"):
        PCABasis.fit(q, degree=q.shape[1])
    with pytest.raises(ParameterError, match="degree"):
        PCABasis.fit(q, degree="high")
    with pytest.raises(ParameterError, match="n_components"):
        PCABasis.fit(q, n_components=0)
    with pytest.raises(ParameterError, match="fit_tol"):
        PCABasis.fit(q, fit_tol=0)
    b = PCABasis.fit(q, n_components=2)
    for shape in [(3, 2), (3, 4), (4, 3), (3,)]:
        with pytest.raises(ShapeError, match="weights"):
            b.trajectory(torch.zeros(shape, dtype=F64))
    with pytest.raises(ShapeError, match="q"):
        b.project(torch.zeros(5, b.M + 1, 3, dtype=F64))
    with pytest.raises(NonFiniteError):
        b.project(torch.full((b.M, 3), float("nan"), dtype=F64))
    with pytest.raises(ParameterError, match=r"\[0, 1\]"):
        b.evaluate(torch.tensor([0.5, 1.2], dtype=F64))
    with pytest.raises(ParameterError, match="derivative"):
        b.evaluate(None, derivative=3)
    assert issubclass(ShapeError, TorchmoveError)


def test_training_demonstrations_project_inside_the_weight_box():
    """project() and bounds() use the same projection: the demonstrations lie in bounds(delta=0)."""
    from torchmove.data import synthetic

    q = synthetic("hand_raise", n=30, seed=1).to_tensor()
    basis = PCABasis.fit(q, n_components=4)
    w = basis.project(q)
    low, high = basis.bounds(0.0)
    assert (w[..., :-1] <= high[:, :-1] * (1 + 1e-6) + 1e-12).all()
    assert (w[..., :-1] >= low[:, :-1] * (1 + 1e-6) - 1e-12).all()
    # the offset is the small mean residual, not a large value cancelling a component
    assert w[..., -1].abs().max() < 0.05


def test_noisy_curves_get_a_smoothing_fit_without_warning():
    # smooth demonstrations plus white noise of 0.05 rad (IK noise of real takes): no degree <= 30 fits
    # the noisy components; the fit smooths them (GCV degree), reports the error, and does not warn
    g = torch.Generator().manual_seed(1)
    t = torch.linspace(0, 1, 100, dtype=F64)
    amp = torch.randn(12, 1, 1, generator=g, dtype=F64)
    clean = (amp * torch.sin(torch.pi * t)[None, :, None] + 0.5 * t[None, :, None]).expand(12, 100, 2).clone()
    q = clean + 0.05 * torch.randn(12, 100, 2, generator=g, dtype=F64)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        b = PCABasis.fit(q, n_components=4)
    assert b.metadata["smoothing_fit"] and b.metadata["smoothing_degrees"]
    assert b.metadata["fit_error_max"] == pytest.approx(float(b.fit_error_.max()))
    assert all(d < 30 for d in b.metadata["smoothing_degrees"].values())
    # the first component (the sine) is kept: fitted well; noise components are smoothed (large error)
    assert float(b.fit_error_[:, 1].max()) < 0.2 and float(b.fit_error_.max()) > 0.05
    # the smoothed mean is closer to the noise-free mean than the noisy sample mean
    mean_fit, _ = b.evaluate()
    assert float((mean_fit - clean.mean(0)).abs().max()) < float((q.mean(0) - clean.mean(0)).abs().max())
