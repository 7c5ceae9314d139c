"""GaussianHMM covariance floors that follow each feature's scale (issue 13 item 4): per-feature floors
``min_covar=(f_1..f_D)`` (an eigenvalue floor in the space whitened by diag(f)) and the relative floor
``min_covar_scale=c`` (f_d = max(c var_d, min_covar)), in the M-step and the initialisation, "full" and "diag"."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

import torchmove as tm
from torchmove.errors import ParameterError
from torchmove.hmm import GaussianHMM
from torchmove.hmm.emissions import floor_covariance
from torchmove.hmm.init import global_covariance

F64 = torch.float64


def _spd(rng, C, D, spread):
    A = rng.standard_normal((C, D, D)) * np.asarray(spread)[None, :, None]
    return A @ A.transpose(0, 2, 1) / D + 1e-9 * np.eye(D)


def _reference_floor(S, f):
    """Independent numpy version: whiten by diag(f)^-1/2, raise eigenvalues to 1, map back."""
    out = S.copy()
    r = np.sqrt(f)
    for c in range(S.shape[0]):
        W = S[c] / np.outer(r, r)
        W = 0.5 * (W + W.T)
        lam, V = np.linalg.eigh(W)
        if lam.min() < 1.0:
            out[c] = (V * np.maximum(lam, 1.0)) @ V.T * np.outer(r, r)
    return out


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), C=st.integers(1, 4), D=st.integers(1, 5),
       logf=st.lists(st.floats(-6, 1), min_size=5, max_size=5), logs=st.lists(st.floats(-3, 3), min_size=5, max_size=5))
def test_whitened_floor_property(seed, C, D, logf, logs):
    rng = np.random.default_rng(seed)
    spread = 10.0 ** np.asarray(logs[:D])
    S = _spd(rng, C, D, spread)
    f = 10.0 ** np.asarray(logf[:D])
    out = floor_covariance(torch.tensor(S), torch.tensor(f), "full").numpy()
    # symmetric, every whitened eigenvalue >= 1, only raised (out - S is positive semi-definite); the
    # tolerances follow the whitened matrix's largest eigenvalue (eigh is accurate relative to it)
    assert np.allclose(out, out.transpose(0, 2, 1), rtol=0, atol=1e-12 * np.abs(out).max())
    r = np.sqrt(f)
    big = 1.0
    for c in range(C):
        lam = np.linalg.eigvalsh(out[c] / np.outer(r, r))
        big = max(big, float(np.abs(lam).max()))
        tol = 1e-12 * max(1.0, np.abs(lam).max())
        assert lam.min() >= 1.0 - tol
        d = np.linalg.eigvalsh((out[c] - S[c]) / np.outer(r, r))
        assert d.min() >= -tol
    # the same as an independent numpy implementation
    ref = _reference_floor(S, f)
    scale = np.sqrt(np.einsum("cii,cjj->cij", np.abs(ref), np.abs(ref))) + 1e-300
    assert np.abs((out - ref) / scale).max() < 1e-12 * big
    # scale equivariance: features scaled by s, floors by s^2 -> the floored covariance scaled the same way
    s = 10.0 ** rng.uniform(-2, 2, D)
    out_s = floor_covariance(torch.tensor(S * np.outer(s, s)), torch.tensor(f * s * s), "full").numpy()
    assert np.abs((out_s / np.outer(s, s) - out) / scale).max() < 1e-12 * big
    # diag: the per-feature maximum
    v = np.abs(rng.standard_normal((C, D))) * spread ** 2
    assert torch.equal(floor_covariance(torch.tensor(v), torch.tensor(f), "diag"), torch.tensor(np.maximum(v, f)))


def test_components_above_the_floor_are_unchanged_bitwise():
    rng = np.random.default_rng(0)
    S = torch.tensor(_spd(rng, 3, 4, [1, 1, 1, 1])) + 2.0 * torch.eye(4, dtype=F64)
    S = 0.5 * (S + S.transpose(-1, -2))
    f = torch.tensor([0.1, 0.2, 0.05, 0.3], dtype=F64)
    assert torch.equal(floor_covariance(S, f, "full"), S)


@pytest.mark.parametrize("ctype", ["full", "diag"])
def test_equal_per_feature_floors_are_the_scalar_floor(ctype):
    rng = np.random.default_rng(1)
    S = torch.tensor(_spd(rng, 4, 3, [1.0, 0.1, 0.01]))
    if ctype == "diag":
        S = torch.diagonal(S, dim1=-2, dim2=-1).clone()
    for c in (1e-4, 0.05, 1.0):
        a = floor_covariance(S, c, ctype)
        b = floor_covariance(S, torch.full((3,), c, dtype=F64), ctype)
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-15)
    x = torch.tensor(rng.standard_normal((200, 3)))
    for c in (1e-6, 0.5):
        a = global_covariance(x, ctype, c)
        b = global_covariance(x, ctype, torch.full((3,), c, dtype=F64))
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-15)


def _data(seed=0, D=3):
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, 40, dtype=F64)
    base = torch.stack([torch.sin(3 * t), t ** 2, torch.cos(2 * t)], -1)[:, :D]
    x = base[None] + 0.05 * torch.randn(6, 40, D, generator=g, dtype=F64)
    return x * torch.tensor([1.0, 0.01, 30.0][:D], dtype=F64)     # very different feature scales


@pytest.mark.parametrize("ctype", ["full", "diag"])
def test_fit_with_equal_per_feature_floors_matches_the_scalar_fit(ctype):
    x = _data()
    a = GaussianHMM(3, 3, covariance_type=ctype, min_covar=0.02).fit(x)
    b = GaussianHMM(3, 3, covariance_type=ctype, min_covar=[0.02, 0.02, 0.02]).fit(x)
    assert torch.allclose(a.covars, b.covars, rtol=1e-9, atol=1e-12)
    assert torch.allclose(a.means, b.means, rtol=1e-9, atol=1e-12)
    assert a.covar_floor_ is None and torch.equal(b.covar_floor_, torch.full((3,), 0.02, dtype=F64))


@pytest.mark.parametrize("ctype", ["full", "diag"])
@pytest.mark.parametrize("n_mix", [1, 2])
def test_relative_floor_follows_the_features_variance(ctype, n_mix):
    x = _data()
    c, lo = 0.1, 1e-7
    m = GaussianHMM(3, 3, covariance_type=ctype, n_mix=n_mix, min_covar=lo, min_covar_scale=c).fit(x)
    want = torch.maximum(c * x.reshape(-1, 3).var(0), torch.full((3,), lo, dtype=F64))
    assert torch.allclose(m.covar_floor_, want, rtol=1e-12)
    cov = m.covars.reshape(-1, 3, 3) if ctype == "full" else m.covars.reshape(-1, 3)
    if ctype == "full":
        r = want.sqrt()
        lam = torch.linalg.eigvalsh(cov / (r[:, None] * r[None, :]))
        assert float(lam.min()) >= 1 - 1e-9
    else:
        assert bool((cov >= want * (1 - 1e-12)).all())
    # an absolute floor cannot do this: 0.1 x the small feature's variance is far below the large one's
    assert float(want.max() / want.min()) > 1e5
    assert torch.isfinite(m.log_prob(x)).all()


def test_relative_floor_uses_the_absolute_floor_for_constant_features():
    x = _data()
    x[..., 1] = 0.25                                             # a constant feature
    m = GaussianHMM(3, 3, min_covar=1e-3, min_covar_scale=0.05).fit(x)
    assert float(m.covar_floor_[1]) == 1e-3
    assert torch.isfinite(m.log_prob(x)).all()


def test_float32_and_the_scalar_default_unchanged():
    x = _data()
    m32 = GaussianHMM(3, 3, min_covar=1e-4, min_covar_scale=0.05, dtype=torch.float32).fit(x.float())
    m64 = GaussianHMM(3, 3, min_covar=1e-4, min_covar_scale=0.05).fit(x)
    assert m32.covars.dtype == torch.float32 and m32.covar_floor_.dtype == torch.float32
    assert torch.allclose(m32.covars.double(), m64.covars, rtol=1e-4, atol=1e-6)
    d = GaussianHMM(3, 3)
    assert d.min_covar == 1e-6 and d.min_covar_scale is None and "min_covar_scale" not in d.config()


@pytest.mark.parametrize("bad", [[0.1, 0.2], [0.1, 0.2, 0.3, 0.4], [0.1, -1.0, 0.1], [0.1, float("nan"), 0.1],
                                 [0.1, float("inf"), 0.1], [[0.1, 0.1, 0.1]], "abc", True, 0.0, -1.0, None,
                                 np.zeros((3, 1)) + 0.1, torch.tensor([0.1, 0.0, 0.1])])
def test_bad_min_covar_is_refused(bad):
    with pytest.raises(ParameterError, match="min_covar"):
        GaussianHMM(2, 3, min_covar=bad)


@pytest.mark.parametrize("bad", [0.0, -0.1, float("nan"), float("inf"), "0.1", True, [0.1]])
def test_bad_min_covar_scale_is_refused(bad):
    with pytest.raises(ParameterError, match="min_covar_scale"):
        GaussianHMM(2, 3, min_covar_scale=bad)


def test_per_feature_floor_accepts_arrays_and_tensors():
    for v in (np.array([0.1, 0.2, 0.3]), torch.tensor([0.1, 0.2, 0.3]), (0.1, 0.2, 0.3)):
        m = GaussianHMM(2, 3, min_covar=v)
        assert m.min_covar == (0.1, 0.2, 0.3) or np.allclose(m.min_covar, (0.1, 0.2, 0.3))
        assert isinstance(m.config()["min_covar"], list)


@pytest.mark.parametrize("kw", [{"min_covar": [1e-3, 2e-3, 5e-2]}, {"min_covar": 1e-4, "min_covar_scale": 0.05}])
def test_config_json_and_state_dict_round_trip(kw):
    x = _data()
    m = GaussianHMM(3, 3, **kw).fit(x)
    cfg = json.loads(json.dumps(m.config()))
    m2 = GaussianHMM(**cfg)
    m2.load_state_dict(m.state_dict())
    assert m2.min_covar == m.min_covar and m2.min_covar_scale == m.min_covar_scale
    assert torch.equal(m2.log_prob(x), m.log_prob(x))
    # refitting the rebuilt model gives the same model (the relative floor is recomputed from the data)
    m3 = GaussianHMM(**cfg).fit(x)
    assert torch.equal(m3.covars, m.covars) and torch.equal(m3.covar_floor_, m.covar_floor_)


def test_hmmlearn_export_gets_the_smallest_floor():
    pytest.importorskip("hmmlearn")
    x = _data()
    m = GaussianHMM(3, 3, min_covar=1e-6, min_covar_scale=0.05).fit(x)
    h = m.to_hmmlearn()
    assert h.min_covar == pytest.approx(float(m.covar_floor_.min()))
    assert np.allclose(h.covars_, m.covars.detach().numpy())
    assert GaussianHMM(2, 3, min_covar=[0.3, 0.1, 0.2]).to_hmmlearn().min_covar == pytest.approx(0.1)
    assert GaussianHMM(2, 3, min_covar=0.05).to_hmmlearn().min_covar == 0.05


def test_primitive_learn_save_load_with_the_relative_floor(tmp_path):
    demos = tm.data.synthetic("hand_raise", n=5, seed=3, M=40)
    robot = tm.robots.load("human_arm")
    prim = tm.MovementPrimitive.learn(demos, robot, n_states=3, n_components=3, M=40,
                                      hmm_kwargs={"min_covar": 1e-4, "min_covar_scale": 0.05})
    assert prim.hmm.min_covar_scale == 0.05 and prim.hmm.covar_floor_ is not None
    assert prim.info["hmm_kwargs"] == {"min_covar": 1e-4, "min_covar_scale": 0.05}
    path = prim.save(tmp_path / "p")
    back = tm.MovementPrimitive.load(path)
    assert back.hmm.min_covar_scale == 0.05 and back.hmm.min_covar == 1e-4
    q = demos.to_tensor()
    assert torch.equal(back.log_likelihood(q, robot), prim.log_likelihood(q, robot))
