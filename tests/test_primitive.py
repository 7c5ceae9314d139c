"""Tests of torchmove.primitive.MovementPrimitive (learn / log_likelihood / save / load), float64."""
import math
import pickle

import pytest
import torch

import torchmove as tm
from torchmove.errors import (DataFormatError, IncompatibleError, NonFiniteError, ParameterError,
                              ShapeError)
from torchmove.primitive import FORMAT_VERSION, MovementPrimitive

torch.set_num_threads(1)
F64 = torch.float64
JOINTS = ["shoulder_abduction", "shoulder_flexion", "shoulder_rotation", "elbow_flexion"]


@pytest.fixture(scope="module")
def human():
    return tm.robots.load("human_arm")


@pytest.fixture(scope="module")
def demos():
    return tm.data.synthetic("hand_raise", n=50, seed=0)


@pytest.fixture(scope="module")
def prim(demos, human):
    return MovementPrimitive.learn(demos, human, n_states=5)


# ------------------------------------------------------------------ learning and the summary
def test_learn_attributes_and_summary(prim, demos, human):
    q = demos.to_tensor()
    assert prim.joint_names == JOINTS and prim.M == 100 and prim.duration == 1.0
    assert prim.basis.n_joints == 4 and prim.hmm.n_states == 5 and prim.hmm.n_features == 6
    assert prim.training_log_likelihood.shape == (50,)
    assert torch.allclose(prim.training_log_likelihood, prim.log_likelihood(q, human).detach())
    mean_ll = prim.hmm.log_prob(human.task_features(q.mean(0), 1.0))
    assert torch.allclose(prim.mean_log_likelihood, mean_ll.detach())
    s = prim.summary()
    ll = prim.training_log_likelihood
    assert s["training_max"] == float(ll.max()) and s["training_min"] == float(ll.min())
    assert s["most_likely"] == int(ll.argmax()) and s["least_likely"] == int(ll.argmin())
    # the mean demonstration is (much) more likely than the least likely training demonstration
    assert s["mean_demonstration_log_likelihood"] > s["training_min"]
    assert all(v >= 0.8 for v in s["explained_variance"])
    assert prim.demonstrator_name == "human_arm"
    assert torch.equal(prim.features(q[:2], human), human.task_features(q[:2], 1.0))


def test_held_out_scores_far_above_reversed_and_shuffled(prim, human):
    held = tm.data.synthetic("hand_raise", n=20, seed=123).to_tensor()
    ll = prim.log_likelihood(held, human).detach()
    rev = prim.log_likelihood(held.flip(-2), human).detach()
    shuf = prim.log_likelihood(held[..., [1, 0, 3, 2]], human).detach()
    assert float(ll.min()) > float(rev.max()) + 100
    assert float(ll.min()) > float(shuf.max()) + 100
    assert float(ll.mean() - rev.mean()) > 1000 and float(ll.mean() - shuf.mean()) > 1000
    # held-out executions are about as likely as the training ones
    assert abs(float(ll.mean()) - float(prim.training_log_likelihood.mean())) < 0.5 * abs(
        float(prim.training_log_likelihood.mean())) + 50
    # another robot with the same joints can be scored
    assert prim.log_likelihood(held, tm.robots.load("humanoid2")).shape == (20,)


def known_basis_demos(n=150, M=60, seed=0):
    """Demonstrations from a known joint-space model: smooth mean + 2 known components per joint."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, M, dtype=F64)
    s = 10 * t ** 3 - 15 * t ** 4 + 6 * t ** 5
    mean = torch.stack([0.1 + 2.6 * s, 0.3 * torch.sin(math.pi * s), -0.4 * s, 0.05 + 0.8 * torch.sin(math.pi * s)], -1)
    comps = torch.stack([torch.sin(math.pi * t), torch.sin(2 * math.pi * t)], -1)   # (M, 2), known subspace
    c = torch.randn(n, 4, 2, generator=g, dtype=F64) * torch.tensor([0.15, 0.05], dtype=F64)
    q = mean + torch.einsum("tk,njk->ntj", comps, c)
    return q, comps


def test_learning_recovers_known_basis(human):
    q, comps = known_basis_demos()
    p = MovementPrimitive.learn(q, human, n_states=4, M=60, n_components=2)
    qc, _ = torch.linalg.qr(comps)
    for j in range(4):
        cos = torch.linalg.svdvals(qc.T @ p.basis.eigenvectors_[j])
        assert float(cos.min()) > 0.999
    # explained variance ~ the true weight variances (0.15^2 vs 0.05^2, components of equal norm)
    evr = p.basis.explained_variance_ratio_
    assert torch.allclose(evr.sum(-1), torch.ones(4, dtype=F64), atol=1e-10)
    assert bool(((evr[:, 0] > 0.8) & (evr[:, 0] < 0.97)).all())


def plateau_demos(n=60, M=100, seed=0):
    """Joint trajectories that rest in 5 known postures with brief transitions between them."""
    g = torch.Generator().manual_seed(seed)
    postures = torch.tensor([[0.1, 0.0, 0.0, 0.05], [0.9, 0.3, -0.2, 1.0], [1.8, 0.4, -0.4, 1.4],
                             [2.4, 0.3, -0.5, 0.6], [2.9, 0.1, -0.5, 0.05]], dtype=F64)
    t = torch.linspace(0, 1, M, dtype=F64)
    centres = torch.tensor([0.2, 0.4, 0.6, 0.8], dtype=F64) + 0.02 * torch.randn(n, 4, generator=g, dtype=F64)
    steps = torch.sigmoid((t[None, :, None] - centres[:, None, :]) / 0.003)          # (n, M, 4)
    post = postures[None] + 0.02 * torch.randn(n, 5, 4, generator=g, dtype=F64)
    q = post[:, :1] + torch.einsum("nmk,nkj->nmj", steps, post[:, 1:] - post[:, :-1])
    return q, postures


def test_learning_recovers_known_hmm_structure(human):
    q, postures = plateau_demos()
    p = MovementPrimitive.learn(q, human, n_states=5, n_components=2, degree=20)
    means = p.hmm.means_
    rest = torch.cat([human.fk(postures) / human.reach, torch.zeros(5, 3, dtype=F64)], -1)
    # the first and last states are the known rest postures at zero velocity
    assert torch.allclose(means[0], rest[0], atol=0.01)
    assert torch.allclose(means[-1], rest[-1], atol=0.01)
    # left-right: upper bidiagonal transition matrix, every state visited in order by the mean path
    tm_ = p.hmm.transmat_
    assert torch.all(torch.triu(tm_, 2) == 0) and torch.all(torch.tril(tm_, -1) == 0)
    states, _ = p.hmm.viterbi(human.task_features(q[:5], 1.0))
    assert states.shape == (5, 100)
    for s in states:
        assert torch.all(s[1:] >= s[:-1]) and int(s[0]) == 0 and int(s[-1]) == 4
    # each state's mean position lies near one of the known postures' hand positions (the middle
    # states also average the brief transitions)
    d = torch.cdist(means[:, :3], rest[:, :3])
    assert torch.equal(d.argmin(1), torch.arange(5))
    assert float(d.min(1).values.max()) < 0.25   # the other postures are >= 0.5 away


def test_learn_accepts_tensor_list_and_resamples(human, demos):
    q = demos.to_tensor()[:20]
    p = MovementPrimitive.learn(q, human, n_states=3, M=50, duration=2.0)
    assert p.M == 50 and p.duration == 2.0 and p.joint_names == JOINTS
    ragged = [q[i, : 80 + i] for i in range(20)]
    p2 = MovementPrimitive.learn(ragged, "human_arm", n_states=3, M=60, hmm_kwargs={"n_iter": 20})
    assert p2.M == 60 and p2.training_log_likelihood.shape == (20,)
    with pytest.raises(ShapeError):
        p2.log_likelihood(q[:2], human)   # M = 100 != 60


def test_constant_joint_is_handled(human, demos):
    q = demos.to_tensor()[:30].clone()
    q[..., 2] = -0.3
    p = MovementPrimitive.learn(q, human, n_states=4)
    assert int(p.basis.n_components_per_joint_[2]) == 0
    assert torch.isfinite(p.training_log_likelihood).all()


def test_log_likelihood_is_differentiable(prim, demos, human):
    q = demos.to_tensor()[:2].clone().requires_grad_(True)
    ll = prim.log_likelihood(q, human)
    (g,) = torch.autograd.grad(ll.sum(), q)
    assert torch.isfinite(g).all()
    g2 = torch.Generator().manual_seed(0)
    v = torch.randn(q.shape, generator=g2, dtype=F64) * 1e-2
    h = 1e-5
    with torch.no_grad():
        fd = (prim.log_likelihood(q + h * v, human) - prim.log_likelihood(q - h * v, human)).sum() / (2 * h)
    assert math.isclose(float((g * v).sum()), float(fd), rel_tol=1e-4, abs_tol=1e-4)


def test_to_float32(prim, demos, human):
    import copy
    p32 = copy.deepcopy(prim).to(torch.float32)
    assert p32.dtype == torch.float32 and p32.basis.dtype == torch.float32
    q = demos.to_tensor()[:4]
    ll32 = p32.log_likelihood(q.float(), human.to(dtype=torch.float32))
    assert ll32.dtype == torch.float32
    assert torch.allclose(ll32.double(), prim.log_likelihood(q, human).detach(), rtol=1e-3, atol=1.0)


# ------------------------------------------------------------------ save / load
def test_save_load_bit_exact(prim, demos, human, tmp_path):
    path = prim.save(tmp_path / "hand_raise.tmp")
    p2 = MovementPrimitive.load(path)
    sd1, sd2 = prim.state_dict(), p2.state_dict()
    assert sd1.keys() == sd2.keys()
    for k in sd1:
        if isinstance(sd1[k], torch.Tensor):
            assert sd1[k].dtype == sd2[k].dtype and torch.equal(sd1[k], sd2[k]), k
        else:
            assert sd1[k] == sd2[k], k
    for k in prim.basis.to_dict()["tensors"]:
        assert torch.equal(getattr(prim.basis, k), getattr(p2.basis, k)), k
    assert p2.basis.metadata == prim.basis.metadata
    assert p2.joint_names == prim.joint_names and p2.M == prim.M and p2.duration == prim.duration
    q = demos.to_tensor()
    assert torch.equal(prim.log_likelihood(q, human), p2.log_likelihood(q, human))
    assert torch.equal(prim.basis.interpolate(q[:, 0], q[:, -1]), p2.basis.interpolate(q[:, 0], q[:, -1]))
    assert p2.demonstrator is not None and p2.demonstrator.joint_names == JOINTS
    assert torch.equal(p2.log_likelihood(q[:3]), prim.log_likelihood(q[:3]))   # default robot
    # saving again gives the same payload
    p2.save(tmp_path / "again.tmp")
    a = torch.load(tmp_path / "hand_raise.tmp", weights_only=True)
    b = torch.load(tmp_path / "again.tmp", weights_only=True)
    assert a["checksum"] == b["checksum"]


def test_load_refuses_newer_tampered_and_foreign_files(prim, tmp_path):
    path = prim.save(tmp_path / "p.tmp")
    payload = torch.load(path, weights_only=True)
    newer = dict(payload, format_version=FORMAT_VERSION + 1)
    torch.save(newer, tmp_path / "newer.tmp")
    with pytest.raises(DataFormatError, match="newer"):
        MovementPrimitive.load(tmp_path / "newer.tmp")
    tampered = dict(payload, tensors=dict(payload["tensors"]))
    tampered["tensors"]["basis.mean_"] = tampered["tensors"]["basis.mean_"].clone()
    tampered["tensors"]["basis.mean_"][3, 1] += 1e-6
    torch.save(tampered, tmp_path / "tampered.tmp")
    with pytest.raises(DataFormatError, match="checksum"):
        MovementPrimitive.load(tmp_path / "tampered.tmp")
    meta = dict(payload, metadata=payload["metadata"].replace('"M": 100', '"M": 99'))
    torch.save(meta, tmp_path / "meta.tmp")
    with pytest.raises(DataFormatError, match="checksum"):
        MovementPrimitive.load(tmp_path / "meta.tmp")
    torch.save({"state_dict": {"w": torch.zeros(3)}}, tmp_path / "foreign.pt")
    with pytest.raises(DataFormatError, match="not a torchmove primitive"):
        MovementPrimitive.load(tmp_path / "foreign.pt")
    (tmp_path / "junk.bin").write_bytes(b"\x00\x01 not a torch file" * 10)
    with pytest.raises(DataFormatError):
        MovementPrimitive.load(tmp_path / "junk.bin")
    raw = path.read_bytes()
    (tmp_path / "truncated.tmp").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DataFormatError):
        MovementPrimitive.load(tmp_path / "truncated.tmp")
    with pytest.raises(DataFormatError, match="does not exist"):
        MovementPrimitive.load(tmp_path / "missing.tmp")


class _Evil:
    def __reduce__(self):
        return (print, ("code executed",))


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_load_never_executes_code(tmp_path, capsys):
    with open(tmp_path / "evil.tmp", "wb") as f:
        pickle.dump({"format": "torchmove.MovementPrimitive", "x": _Evil()}, f)
    torch.save({"format": "torchmove.MovementPrimitive", "x": _Evil()}, tmp_path / "evil2.tmp")
    for name in ("evil.tmp", "evil2.tmp"):
        with pytest.raises(DataFormatError):
            MovementPrimitive.load(tmp_path / name)
    assert "code executed" not in capsys.readouterr().out


# ------------------------------------------------------------------ bad input
def test_robot_joint_name_mismatch(prim, demos):
    shuffled = tm.robots.load("human_arm", joints=["shoulder_flexion", "shoulder_abduction",
                                                   "shoulder_rotation", "elbow_flexion"])
    q = demos.to_tensor()[:2]
    with pytest.raises(IncompatibleError, match="shoulder_flexion', 'shoulder_abduction"):
        prim.log_likelihood(q, shuffled)
    with pytest.raises(IncompatibleError):
        prim.features(q, shuffled)
    with pytest.raises(IncompatibleError) as exc:
        MovementPrimitive.learn(demos, shuffled, n_states=3)
    assert "shoulder_abduction', 'shoulder_flexion" in str(exc.value)   # both lists are named
    assert "shoulder_flexion', 'shoulder_abduction" in str(exc.value)


def test_bad_demonstrations(human, demos):
    q = demos.to_tensor()[:10].clone()
    with pytest.raises(IncompatibleError, match="joints"):
        MovementPrimitive.learn(q[..., :3], human)
    bad = q.clone()
    bad[2, 5, 1] = float("nan")
    with pytest.raises(NonFiniteError):
        MovementPrimitive.learn(bad, human)
    bad[2, 5, 1] = float("inf")
    with pytest.raises(NonFiniteError):
        MovementPrimitive.learn(bad, human)
    ragged = [q[0], q[1, :0], q[2]]
    with pytest.raises(ShapeError, match="zero-length"):
        MovementPrimitive.learn(ragged, human)
    with pytest.raises(ShapeError, match="demonstrations"):
        MovementPrimitive.learn(q[:3], human, n_components=3)
    for v in (0.0, 1.2, -1.0, float("nan")):
        with pytest.raises(ParameterError, match="variance"):
            MovementPrimitive.learn(q, human, variance=v)
    with pytest.raises(ParameterError, match="hmm_kwargs"):
        MovementPrimitive.learn(q, human, hmm_kwargs={"bogus": 1})
    with pytest.raises(ParameterError, match="M"):
        MovementPrimitive.learn(q, human, M=2)
    with pytest.raises(ParameterError, match="n_states"):
        MovementPrimitive.learn(q, human, n_states=0)


def test_bad_scoring_input(prim, demos, human):
    q = demos.to_tensor()[:2]
    with pytest.raises(ShapeError, match="expected"):
        prim.log_likelihood(q[:, :50], human)
    with pytest.raises(ShapeError):
        prim.log_likelihood(q[..., :3], human)
    with pytest.raises(ShapeError):
        prim.log_likelihood(q[0, :, 0], human)
    bad = q.clone()
    bad[0, 3, 3] = float("nan")
    with pytest.raises(NonFiniteError):
        prim.log_likelihood(bad, human)
    with pytest.raises(ShapeError, match="weights"):
        prim.basis.trajectory(torch.zeros(2, 4, prim.basis.n_components, dtype=F64))


def test_float32_robot_does_not_lower_a_float64_primitives_precision():
    from torchmove import robots
    from torchmove.data import synthetic

    demos = synthetic("hand_raise", n=12, seed=3)
    prim = MovementPrimitive.learn(demos, robots.load("human_arm"), n_states=3)
    q = demos.to_tensor()
    ll64 = prim.log_likelihood(q, robots.load("humanoid2"))
    ll_r32 = prim.log_likelihood(q, robots.load("humanoid2", dtype=torch.float32))
    torch.testing.assert_close(ll_r32, ll64, rtol=1e-12, atol=1e-9)


def test_hmm_of_a_primitive_is_frozen_so_only_trajectories_get_gradients():
    from torchmove import robots
    from torchmove.data import synthetic

    demos = synthetic("hand_raise", n=12, seed=3)
    prim = MovementPrimitive.learn(demos, robots.load("human_arm"), n_states=3)
    q = demos.to_tensor().requires_grad_(True)
    prim.log_likelihood(q).sum().backward()
    assert q.grad is not None and torch.isfinite(q.grad).all()
    assert all(p.grad is None and not p.requires_grad for p in prim.hmm.parameters())


def test_load_refuses_a_text_file_with_a_clear_error(tmp_path):
    f = tmp_path / "passwd"
    f.write_text("root:x:0:0:root:/root:/bin/bash\n")
    with pytest.raises(DataFormatError, match="not a readable torchmove primitive"):
        MovementPrimitive.load(f)


# ------------------------------------------------------------------ one set of defaults (issue 11 item 1)
def test_learn_defaults_are_torchmove_defaults(demos, human):
    from torchmove import defaults
    from torchmove.basis import PCABasis

    prim = MovementPrimitive.learn(demos, human)
    q = demos.to_tensor()
    p_var = PCABasis.fit(q, variance=defaults.VARIANCE).n_components_per_joint_
    expect = torch.clamp(p_var, min=defaults.N_COMPONENTS)
    assert torch.equal(prim.basis.n_components_per_joint_, expect)
    assert prim.basis.n_components_per_joint_.min() >= 4       # the 80 % threshold alone keeps 1-2
    assert int(p_var.max()) < 4
    assert prim.hmm.n_states == defaults.N_STATES_BY_MOVEMENT["hand_raise"] and prim.M == defaults.M
    f3 = tm.data.synthetic("figure3", n=20, seed=1)
    assert MovementPrimitive.learn(f3, human).hmm.n_states == 7   # the paper's 7 states for the "3"
    raw = MovementPrimitive.learn(q, human)                        # a plain tensor: no movement kind
    assert raw.hmm.n_states == defaults.N_STATES


def test_learn_keeps_more_components_where_the_variance_threshold_asks(human):
    # a high threshold needs more than 4 components on some joints: each joint keeps its own need
    from torchmove.basis import PCABasis

    q = tm.data.synthetic("figure3", n=40, seed=2).to_tensor()
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        need = PCABasis.fit(q, variance=0.99).n_components_per_joint_
        prim = MovementPrimitive.learn(q, human, variance=0.99)
    assert int(need.max()) > 4 and int(need.min()) != int(need.max())
    got = prim.basis.n_components_per_joint_
    assert torch.equal(got, need.clamp_min(4))
    mask = prim.basis.component_mask
    assert torch.equal(mask.sum(-1), got)
    # masked slots are zero and bounded to [0, 0]
    lo, hi = prim.basis.bounds(0.3)
    p = prim.basis.n_components
    assert bool((hi[:, :p][~mask] == 0).all()) and bool((prim.basis.component_coef_[:, ~mask] == 0).all())
    # min_components=1: exactly what the threshold asks; n_components: a fixed count for every joint
    assert torch.equal(MovementPrimitive.learn(q[:, :, :], human, variance=0.8, min_components=1)
                       .basis.n_components_per_joint_, PCABasis.fit(q, variance=0.8).n_components_per_joint_)
    assert MovementPrimitive.learn(q, human, n_components=3).basis.n_components_per_joint_.tolist() == [3] * 4
    with pytest.raises(ParameterError, match="min_components"):
        MovementPrimitive.learn(q, human, min_components=0)


def test_learn_default_components_capped_by_few_demonstrations(human):
    q = tm.data.synthetic("hand_raise", n=3, seed=4).to_tensor()
    prim = MovementPrimitive.learn(q, human)
    assert prim.basis.n_components_per_joint_.max() <= 2    # rank of 3 centred demonstrations
