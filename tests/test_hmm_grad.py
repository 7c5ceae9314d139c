"""Gradients of GaussianHMM.log_prob: gradcheck (central differences) and finiteness."""
from __future__ import annotations

import pytest
import torch
from torch.func import functional_call

from torchmove.hmm import emissions, inference
from test_hmm_common import random_model


@pytest.fixture(params=["per-step", "batched"])
def chunking(request, monkeypatch):
    if request.param == "batched":
        monkeypatch.setattr(emissions, "_CHUNK_ELEMS", 1 << 30)
    else:
        monkeypatch.setattr(emissions, "_CHUNK_ELEMS", 4)
    return request.param


@pytest.mark.parametrize("ctype", ["full", "diag"])
@pytest.mark.parametrize("topology", ["left-right", "ergodic"])
def test_gradcheck_obs_and_means(ctype, topology, chunking):
    m = random_model(3, 2, topology, ctype, seed=1, spread=1.0)
    g = torch.Generator().manual_seed(0)
    x = (torch.randn(3, 6, 2, generator=g, dtype=torch.float64) * 1.5).requires_grad_(True)
    L = torch.tensor([6, 4, 1])
    assert torch.autograd.gradcheck(lambda a: m.log_prob(a, L), (x,))
    mu = m.means.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda p: functional_call(m, {"means": p}, (x.detach(), L)), (mu,))


def test_gradcheck_covariances_and_transitions():
    m = random_model(3, 2, "left-right-skip", "full", seed=2, spread=1.0)
    x = torch.randn(2, 5, 2, dtype=torch.float64)
    L = torch.tensor([5, 3])
    cv = m.covars.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda c: functional_call(m, {"covars": 0.5 * (c + c.transpose(-1, -2))}, (x, L)), (cv,))
    md = random_model(3, 2, "ergodic", "diag", seed=2, spread=1.0)
    cd = md.covars.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda c: functional_call(md, {"covars": c}, (x, L)), (cd,))
    # transitions/start: the masked entries are -inf; perturb only the free ones
    lt = m.log_transmat.detach().clone()
    free = m.transmat_mask
    v = lt[free].clone().requires_grad_(True)

    def f(vals):
        full = torch.full_like(lt, float("-inf")).masked_scatter(free, vals)
        return functional_call(m, {"log_transmat": full}, (x, L))
    assert torch.autograd.gradcheck(f, (v,))
    me = random_model(3, 2, "ergodic", "full", seed=3)
    ls = me.log_startprob.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda s: functional_call(me, {"log_startprob": s}, (x, L)),
                                    (ls,))


def test_pure_forward_gradients_are_posteriors():
    m = random_model(4, 2, "left-right", "full", seed=4)
    x, _ = m.sample(3, 12, generator=torch.Generator().manual_seed(1))
    L = torch.tensor([12, 7, 2])
    lB = m.emission_log_likelihood(inference.transpose_to_internal(x)).detach()
    lB = inference.transpose_from_internal(lB).requires_grad_(True)  # (N, T, K)
    lp, lA = (t.detach().requires_grad_(True) for t in m.log_params())
    z = inference.forward(lp, lA, lB, L)
    z.sum().backward()
    post = inference.posteriors(lp, lA, lB, L)
    torch.testing.assert_close(lB.grad, post.gamma, atol=1e-12, rtol=0)
    torch.testing.assert_close(lA.grad, post.xi_sum.sum(0), atol=1e-12, rtol=0)
    torch.testing.assert_close(lp.grad, post.gamma[:, 0].sum(0), atol=1e-12, rtol=0)
    assert torch.isfinite(lA.grad).all() and torch.isfinite(lp.grad).all()


def test_weighted_upstream_gradients_are_weighted_posteriors():
    """d sum_n w_n log P_n / d logB = w_n gamma_n (and the xi / start counts weighted the same way),
    also for a sequence far from every state, which the backward redoes exactly in log space."""
    m = random_model(4, 2, "left-right", "full", seed=4)
    x, _ = m.sample(4, 12, generator=torch.Generator().manual_seed(1))
    x = x.clone()
    x[3] = x[3] + 1e3                                   # far from every state: the exact redo
    L = torch.tensor([12, 7, 2, 12])
    w = torch.tensor([0.5, -2.0, 3.0, 1.5], dtype=torch.float64)
    lB = m.emission_log_likelihood(inference.transpose_to_internal(x)).detach()
    lB = inference.transpose_from_internal(lB).requires_grad_(True)  # (N, T, K)
    lp, lA = (t.detach().requires_grad_(True) for t in m.log_params())
    z = inference.forward(lp, lA, lB, L)
    (z * w).sum().backward()
    post = inference.posteriors(lp, lA, lB, L)
    assert bool((post.gamma[3].sum(-1) - 1).abs().max() < 1e-9)      # the redo gave posteriors
    torch.testing.assert_close(lB.grad, post.gamma * w[:, None, None], atol=1e-12, rtol=0)
    torch.testing.assert_close(lA.grad, (post.xi_sum * w[:, None, None]).sum(0), atol=1e-12, rtol=0)
    torch.testing.assert_close(lp.grad, (post.gamma[:, 0] * w[:, None]).sum(0), atol=1e-12, rtol=0)


def _all_grads_finite(m, x):
    x = x.clone().requires_grad_(True)
    m.zero_grad()
    lp = m.log_prob(x)
    lp.sum().backward()
    assert torch.isfinite(lp).all()
    assert torch.isfinite(x.grad).all()
    for name, p in m.named_parameters():
        assert p.grad is None or torch.isfinite(p.grad).all(), name
    return x.grad


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_left_right_gradients_finite_long_and_far(dtype):
    m = random_model(7, 6, "left-right", "full", seed=5, dtype=dtype)
    g = torch.Generator().manual_seed(2)
    x, _ = m.sample(2, 10_000, generator=g)
    _all_grads_finite(m, x)
    far = torch.randn(2, 60, 6, generator=g, dtype=dtype) + 1e3 * 3
    gx = _all_grads_finite(m, far)
    assert (gx.abs().sum() > 0)


def test_obs_gradient_closed_form():
    """d log p / d x_t = -sum_j gamma_tj Sigma_j^-1 (x_t - mu_j)."""
    m = random_model(4, 3, "ergodic", "full", seed=6)
    x, _ = m.sample(2, 15, generator=torch.Generator().manual_seed(3))
    x.requires_grad_(True)
    m.log_prob(x).sum().backward()
    gamma = m.posteriors(x.detach())
    P = torch.linalg.inv(m.covars_)
    diff = x.detach()[:, :, None, :] - m.means_  # (N, T, K, D)
    ref = -(gamma[..., None] * torch.einsum("kde,ntke->ntkd", P, diff)).sum(2)
    torch.testing.assert_close(x.grad, ref, atol=1e-10, rtol=1e-10)
