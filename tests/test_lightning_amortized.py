"""The amortized generator: constraints exact by construction, its fast projection, robot conditioning."""
import pytest
import torch
from hypothesis import given, settings, strategies as st

import torchmove as tm

L = pytest.importorskip("lightning")
from torchmove.lightning import AmortizedData, AmortizedGenerator, robot_features, sample_requests  # noqa: E402
from torchmove.lightning.amortized import _project  # noqa: E402
from torchmove.generation.projection import project_box_hyperplane_slab  # noqa: E402


@pytest.fixture(scope="module")
def prim():
    demos = tm.data.synthetic("hand_raise", n=30, seed=1)
    return tm.MovementPrimitive.learn(demos, tm.robots.load("human_arm"), n_states=5, n_components=4)


def _randomise(model, scale, seed):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for prm in model.net.parameters():
            prm.copy_(scale * torch.randn(prm.shape, generator=g, dtype=prm.dtype))


@pytest.mark.parametrize("conditioned,output,idt", [(False, "tangent", "float32"), (True, "tangent", "float64"),
                                                    (False, "full", "float64"), (True, "full", "float32")])
def test_boundary_values_and_weight_box_exact_for_any_network(prim, conditioned, output, idt):
    model = AmortizedGenerator(prim, "humanoid2", hidden=16, condition_on_robot=conditioned,
                               robots=["humanoid2", "kibo"], output=output, inference_dtype=idt)
    _randomise(model, 1.0, seed=3)  # a wild, untrained network
    low, high = prim.basis.bounds(0.3)
    for name in ("humanoid2", "kibo"):
        robot = tm.robots.load(name)
        qs, qg = sample_requests(prim, 300, seed=5, spread=2.0, joint_limits=robot.joint_limits)
        ev = model.evaluate(qs, qg, robot)
        w = ev["weights"]
        assert ev["boundary_error"].max() < 1e-12
        assert ((w >= low - 1e-12) & (w <= high + 1e-12)).all()
        q = prim.basis.trajectory(w)
        torch.testing.assert_close(q[:, 0], qs, atol=1e-12, rtol=0)
        torch.testing.assert_close(q[:, -1], qg, atol=1e-12, rtol=0)
        assert torch.isfinite(ev["log_likelihood"]).all() and (ev["limit_violation"] >= 0).all()


def test_robot_conditioning_changes_the_output(prim):
    model = AmortizedGenerator(prim, "humanoid2", hidden=16, condition_on_robot=True)
    _randomise(model, 0.3, seed=1)
    qs, qg = sample_requests(prim, 10, seed=0)
    a = model.initial_weights(qs, qg, tm.robots.load("humanoid2"))
    b = model.initial_weights(qs, qg, tm.robots.load("kibo"))
    assert not torch.allclose(a, b)
    f = robot_features(tm.robots.load("kibo"))
    assert f.shape == (13,) and torch.isfinite(f).all()
    torch.testing.assert_close(model.initial_weights(qs, qg, f), b)  # features given directly


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), scale=st.floats(0.01, 3.0))
def test_fast_projection_is_the_exact_projection(prim, seed, scale):
    model = AmortizedGenerator(prim, "humanoid2", hidden=8)
    qs, qg = sample_requests(prim, 64, seed=seed, spread=1.5)
    stt = model._statics(qs.dtype, qs.device)
    g = torch.Generator().manual_seed(seed)
    y = scale * torch.randn(64, model.J, model.p, generator=g, dtype=qs.dtype)
    r = qg - qs - stt["dmean"]
    s_lo, s_hi = qs - stt["mean0"] - stt["o_hi"], qs - stt["mean0"] - stt["o_lo"]
    fast = _project(y, stt, r, s_lo, s_hi)
    ref = project_box_hyperplane_slab(torch.where(stt["hi_u"] > stt["lo_u"], y, torch.zeros_like(y)), stt["a_u"], r,
                                      stt["g_u"], s_lo, s_hi, stt["lo_u"], stt["hi_u"]).x
    torch.testing.assert_close(fast, ref, atol=1e-12, rtol=0)


def test_initial_weights_warm_start_generate(prim):
    robot = tm.robots.load("humanoid2")
    model = AmortizedGenerator(prim, robot, hidden=8)
    qs, qg = sample_requests(prim, 6, seed=2, joint_limits=robot.joint_limits)
    w = model.initial_weights(qs, qg)
    assert w.shape == (6, 4, prim.basis.n_components + 1)
    # an untrained network is the projected interpolation: generate from it = generate's own start
    res = tm.generate(prim, robot, qs, qg, init=w, steps=5)
    ref = tm.generate(prim, robot, qs, qg, steps=5)
    torch.testing.assert_close(res.log_likelihood, ref.log_likelihood, atol=1e-6, rtol=0)
    # the module itself as init= is the same warm start as its weights
    direct = tm.generate(prim, robot, qs, qg, init=model, steps=5)
    torch.testing.assert_close(direct.q, res.q, atol=0, rtol=0)
    with pytest.raises(tm.errors.ShapeError):
        model.initial_weights(qs[:, :3], qg[:, :3])


def test_amortized_data_targets_and_cache(prim, tmp_path):
    path = tmp_path / "p.pt"
    prim.save(path)
    dm = AmortizedData(str(path), robots=["humanoid2", "kibo"], n_train=5, n_val=3, batch_size=4,
                       cache=str(tmp_path / "c.pt"))
    dm.setup("fit")
    tr, va = dm._sets["train"], dm._sets["val"]
    assert tr["q_start"].shape == (10, 4) and va["q_start"].shape == (6, 4)
    assert set(tr["robot"].tolist()) == {0, 1}
    assert not any(torch.equal(a, b) for a in tr["q_start"] for b in va["q_start"])  # unseen validation
    batch = next(iter(dm.train_dataloader()))
    assert set(batch) >= {"q_start", "q_goal", "robot", "u", "log_likelihood"}
    dm2 = AmortizedData(str(path), robots=["humanoid2", "kibo"], n_train=5, n_val=3, cache=str(tmp_path / "c.pt"))
    dm2.setup("fit")
    assert torch.equal(dm2._sets["train"]["u"], tr["u"])
    dm3 = AmortizedData(str(path), robots=["humanoid2"], n_train=4, n_val=2, cache=str(tmp_path / "c.pt"))
    dm3.setup("fit")  # other settings: recomputed, not the stale cache
    assert dm3._sets["train"]["q_start"].shape == (4, 4)


def test_float32_network_keeps_float64_constraints_exact(prim):
    robot = tm.robots.load("humanoid2")
    m64 = AmortizedGenerator(prim, robot, hidden=16, inference_dtype="float64")
    _randomise(m64, 0.3, seed=4)
    m32 = AmortizedGenerator(prim, robot, hidden=16, inference_dtype="float32")
    m32.net.load_state_dict(m64.net.state_dict())
    qs, qg = sample_requests(prim, 200, seed=8, joint_limits=robot.joint_limits)
    w64, w32 = m64.initial_weights(qs, qg), m32.initial_weights(qs, qg)
    assert w32.dtype == torch.float64 and not torch.equal(w32, w64)   # the network really ran in float32
    torch.testing.assert_close(w32, w64, atol=1e-4, rtol=0)
    q = prim.basis.trajectory(w32)
    torch.testing.assert_close(q[:, 0], qs, atol=1e-12, rtol=0)
    torch.testing.assert_close(q[:, -1], qg, atol=1e-12, rtol=0)
    low, high = prim.basis.bounds(0.3)
    assert ((w32 >= low - 1e-12) & (w32 <= high + 1e-12)).all()
    # the float32 copy follows the trained parameters
    with torch.no_grad():
        m32.net[-1].bias.add_(0.05)
    assert not torch.allclose(m32.initial_weights(qs, qg), w32)


def test_tangent_output_moves_along_the_goal_hyperplane(prim):
    model = AmortizedGenerator(prim, "humanoid2", hidden=16, output="tangent")
    _randomise(model, 1.0, seed=6)
    qs, qg = sample_requests(prim, 50, seed=3)
    st = model._statics(qs.dtype, qs.device)
    y = model._unprojected(qs, qg)
    zero = torch.nn.Linear(model.net[0].in_features, model.J * model.p).double()
    torch.nn.init.zeros_(zero.weight), torch.nn.init.zeros_(zero.bias)
    u0 = model._unprojected(qs, qg, net=zero)
    # the step N z has no component along the hyperplane normal: a·y = a·u0
    torch.testing.assert_close((st["a_u"] * y).sum(-1), (st["a_u"] * u0).sum(-1), atol=1e-10, rtol=0)
    # u0 is eq. (4)'s interpolation in normalised weights
    w0 = prim.basis.interpolate(qs, qg)[..., : model.p]
    torch.testing.assert_close(u0, torch.where(st["hi_u"] > st["lo_u"], w0 / st["scale"], torch.zeros_like(w0)),
                               atol=1e-10, rtol=0)


def test_pretraining_epochs_use_the_distillation_loss_alone(prim):
    model = AmortizedGenerator(prim, "humanoid2", hidden=16, pretrain_epochs=1, distill_weight=1.0)
    _randomise(model, 0.3, seed=2)
    model.log = lambda *a, **k: None
    qs, qg = sample_requests(prim, 8, seed=1)
    with torch.no_grad():
        y = model._unprojected(qs, qg)
    batch = {"q_start": qs, "q_goal": qg, "u": y + 0.1}
    loss = model._loss(batch, "train")               # current_epoch 0 < pretrain_epochs
    torch.testing.assert_close(loss, torch.tensor(0.01 * model.J * model.p, dtype=loss.dtype), rtol=1e-9, atol=0)
    loss.backward()
    assert all(p.grad is not None for p in model.net.parameters())
    full = model._loss(dict(batch, u=model.normalised_weights(qs, qg).detach()), "val")   # validation: full loss
    assert torch.isfinite(full) and full.item() < 0   # the -log P / M term dominates


@pytest.mark.parametrize("kw", [{"output": "other"}, {"pretrain_epochs": -1}, {"pretrain_epochs": 1.5},
                                {"inference_dtype": "float16"}])
def test_bad_options_are_refused(prim, kw):
    with pytest.raises(tm.errors.ParameterError):
        AmortizedGenerator(prim, "humanoid2", hidden=8, **kw)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 100_000), p=st.integers(1, 6), zero=st.floats(0.0, 0.5), fixed=st.floats(0.0, 0.3))
def test_breakpoint_rows_is_the_box_hyperplane_projection(seed, p, zero, fixed):
    from torchmove.generation.projection import project_box_hyperplane
    from torchmove.lightning.amortized import _breakpoint_rows

    g = torch.Generator().manual_seed(seed)
    n, dt = 200, torch.float64
    a = torch.randn(n, p, generator=g, dtype=dt) * (torch.rand(n, p, generator=g) >= zero)    # zero normals too
    lo = -2 * torch.rand(n, p, generator=g, dtype=dt)
    hi = lo + 3 * torch.rand(n, p, generator=g, dtype=dt) * (torch.rand(n, p, generator=g) >= fixed)   # lo == hi too
    y = 3 * torch.randn(n, p, generator=g, dtype=dt)
    inside = lo + (hi - lo) * torch.rand(n, p, generator=g, dtype=dt)
    r = (a * inside).sum(-1) + 5.0 * (torch.rand(n, generator=g) < 0.1)     # some hyperplanes miss the box
    ref = project_box_hyperplane(y, a, r, lo, hi)
    inv_a = torch.where(a != 0, 1.0 / torch.where(a != 0, a, 1.0), 0.0)
    x = _breakpoint_rows(y.t().contiguous(), a.t().contiguous(), inv_a.t().contiguous(), r,
                         torch.stack([hi.t(), lo.t()]).contiguous()).t()
    assert torch.isfinite(x).all() and ((x >= lo) & (x <= hi)).all()
    ok = ~ref.empty
    torch.testing.assert_close(x[ok], ref.x[ok], atol=1e-12, rtol=0)
    assert ((a * x).sum(-1) - r)[ok].abs().max() < 1e-12


@pytest.mark.parametrize("conditioned,output", [(False, "tangent"), (True, "tangent"), (True, "full")])
def test_fused_inference_network_is_the_training_network(prim, conditioned, output):
    model = AmortizedGenerator(prim, "humanoid2", hidden=16, depth=3, condition_on_robot=conditioned, output=output,
                               inference_dtype="float64")
    _randomise(model, 0.5, seed=9)
    robot = tm.robots.load("kibo")
    qs, qg = sample_requests(prim, 40, seed=4, joint_limits=robot.joint_limits)
    with torch.no_grad():
        ref = model._unprojected(qs, qg, robot) * model._statics(qs.dtype, qs.device)["free_f"]
        torch.testing.assert_close(model._fused_unprojected(qs, qg, robot), ref, atol=1e-12, rtol=0)
        if conditioned:   # (B, F) features: the same as the robot's
            f = robot_features(robot, qs.dtype).expand(40, -1)
            torch.testing.assert_close(model._fused_unprojected(qs, qg, f), ref, atol=1e-12, rtol=0)
        w = model.initial_weights(qs, qg, robot)
        torch.testing.assert_close(w, model.weights_from_normalised(model.normalised_weights(qs, qg, robot), qs),
                                   atol=1e-12, rtol=0)
        model.net[0].bias.add_(0.1)      # the folded copy follows the parameters
    assert not torch.allclose(model.initial_weights(qs, qg, robot), w)


def test_amortized_data_cache_is_extended_not_recomputed(prim, tmp_path, monkeypatch):
    path, cache = tmp_path / "p.pt", str(tmp_path / "c.pt")
    prim.save(path)
    AmortizedData(str(path), robots=["humanoid2", "kibo"], n_train=3, n_val=2, cache=cache).setup("fit")
    solved = []
    orig = AmortizedData._solve
    monkeypatch.setattr(AmortizedData, "_solve", lambda self, seed, n, start=0: solved.append((seed, n, start))
                        or orig(self, seed, n, start))
    big = AmortizedData(str(path), robots=["humanoid2", "kibo"], n_train=5, n_val=2, cache=cache)
    big.setup("fit")
    assert solved == [(0, 5, 3)]          # only requests 3, 4 of each robot (the validation set reused)
    fresh = AmortizedData(str(path), robots=["humanoid2", "kibo"], n_train=5, n_val=2)
    fresh.setup("fit")
    for k in ("q_start", "q_goal", "robot"):
        assert torch.equal(big._sets["train"][k], fresh._sets["train"][k])
    torch.testing.assert_close(big._sets["train"]["log_likelihood"], fresh._sets["train"]["log_likelihood"],
                               atol=1e-6, rtol=0)
    solved.clear()
    small = AmortizedData(str(path), robots=["humanoid2", "kibo"], n_train=2, n_val=1, cache=cache)
    small.setup("fit")                      # a subset: nothing solved, the larger cache kept
    assert solved == [] and small._sets["train"]["q_start"].shape == (4, 4)
    assert torch.equal(small._sets["train"]["q_start"][2:], fresh._sets["train"]["q_start"][5:7])
    assert torch.load(cache, weights_only=True)["train"]["q_start"].shape == (10, 4)


def test_init_from_starts_a_fit_from_a_checkpoints_network(prim, tmp_path):
    src = AmortizedGenerator(prim, "humanoid2", hidden=8)
    _randomise(src, 0.3, seed=7)
    ck = tmp_path / "a.ckpt"
    torch.save({"state_dict": src.state_dict()}, ck)
    model = AmortizedGenerator(prim, "humanoid2", hidden=8, init_from=str(ck))
    model.setup("fit")
    for p_, q_ in zip(model.net.parameters(), src.net.parameters()):
        assert torch.equal(p_, q_)
    with pytest.raises(tm.errors.ParameterError, match="init_from"):
        AmortizedGenerator(prim, "humanoid2", hidden=16, init_from=str(ck)).setup("fit")   # another shape
    with pytest.raises(tm.errors.ParameterError, match="init_from"):
        AmortizedGenerator(prim, "humanoid2", hidden=8, init_from=str(tmp_path / "missing.ckpt")).setup("fit")
    with pytest.raises(tm.errors.ParameterError, match="init_from"):
        AmortizedGenerator(prim, "humanoid2", hidden=8, init_from=3)


def test_init_from_keeps_the_checkpoints_feature_statistics(prim, tmp_path):
    """A conditioned network fine-tuned from a checkpoint keeps the feature standardisation its first layer
    learned on (another robot set's statistics, or raw features for a checkpoint saved before them)."""
    src = AmortizedGenerator(prim, "humanoid2", hidden=8, condition_on_robot=True, robots=["humanoid2", "kibo"])
    _randomise(src, 0.3, seed=5)
    ck = tmp_path / "c.ckpt"
    torch.save({"state_dict": src.state_dict()}, ck)
    model = AmortizedGenerator(prim, "humanoid2", hidden=8, condition_on_robot=True,
                               robots=["humanoid2", "humanoid3", "kibo"], init_from=str(ck))
    assert not torch.equal(model.rf_mean, src.rf_mean)      # this robot set's own statistics differ
    model.setup("fit")
    assert torch.equal(model.rf_mean, src.rf_mean) and torch.equal(model.rf_std, src.rf_std)
    old = {k: v for k, v in src.state_dict().items() if not k.startswith("rf_")}   # before standardisation
    torch.save({"state_dict": old}, ck)
    model.setup("fit")
    assert bool((model.rf_mean == 0).all()) and bool((model.rf_std == 1).all())


FIVE = ["human_arm", "humanoid1", "humanoid2", "humanoid3", "kibo"]


@pytest.mark.parametrize("idt", ["float64", "float32"])
def test_robot_features_are_standardised_over_the_served_robots(prim, idt):
    model = AmortizedGenerator(prim, "humanoid2", hidden=16, condition_on_robot=True, robots=FIVE, inference_dtype=idt)
    f = torch.stack([robot_features(tm.robots.load(r)) for r in FIVE])
    torch.testing.assert_close(model.rf_mean, f.mean(0), atol=1e-15, rtol=0)
    spread = f.std(0, correction=0)
    varies = spread > 0.05
    assert varies.sum() >= 3   # the upper/fore-arm proportions, the reach, kibo's elbow limit
    qs, qg = sample_requests(prim, 20, seed=1)
    x = torch.stack([model._features(qs, qg, tm.robots.load(r))[0, 2 * model.J:] for r in FIVE])
    torch.testing.assert_close(x.mean(0), torch.zeros(13, dtype=x.dtype), atol=1e-12, rtol=0)
    torch.testing.assert_close(x.std(0, correction=0)[varies], torch.ones(int(varies.sum()), dtype=x.dtype),
                               atol=1e-12, rtol=0)
    assert (x.abs()[:, ~varies] <= 1.0 + 1e-12).all()   # near-constant features: the floor scale, |x| <= 1
    # the fused inference network folds the standardisation in: the same output for robots and features
    _randomise(model, 0.3, seed=2)
    tol = 1e-12 if idt == "float64" else 2e-5
    for r in ("humanoid3", "kibo"):
        robot = tm.robots.load(r)
        with torch.no_grad():
            ref = model._unprojected(qs, qg, robot) * model._statics(qs.dtype, qs.device)["free_f"]
        torch.testing.assert_close(model._fused_unprojected(qs, qg, robot), ref, atol=tol, rtol=tol)
        torch.testing.assert_close(model._fused_unprojected(qs, qg, robot_features(robot).expand(20, -1)), ref,
                                   atol=tol, rtol=tol)
    # one robot: nothing to standardise over, its features are centred on it and unscaled
    one = AmortizedGenerator(prim, "humanoid2", hidden=8, condition_on_robot=True)
    torch.testing.assert_close(one.rf_std, torch.ones(13, dtype=one.rf_std.dtype))
    # unconditioned networks carry no feature statistics (their checkpoints are unchanged)
    assert "rf_mean" not in AmortizedGenerator(prim, "humanoid2", hidden=8).state_dict()


def test_checkpoint_without_feature_statistics_loads_as_raw_features(prim, tmp_path):
    model = AmortizedGenerator(prim, "humanoid2", hidden=8, condition_on_robot=True, robots=FIVE)
    _randomise(model, 0.3, seed=4)
    sd = {k: v for k, v in model.state_dict().items() if not k.startswith("rf_")}
    ck = {"state_dict": sd}
    model.on_load_checkpoint(ck)
    torch.testing.assert_close(ck["state_dict"]["rf_mean"], torch.zeros(13, dtype=torch.float64))
    torch.testing.assert_close(ck["state_dict"]["rf_std"], torch.ones(13, dtype=torch.float64))
    model.load_state_dict(ck["state_dict"])
    qs, qg = sample_requests(prim, 5, seed=3)
    raw = torch.cat([(torch.cat([qs, qg], -1) - model.in_mean) / model.in_std,
                     robot_features(tm.robots.load("kibo")).expand(5, -1)], -1)
    torch.testing.assert_close(model._features(qs, qg, tm.robots.load("kibo")), raw, atol=1e-15, rtol=0)


@pytest.mark.parametrize("bad", [-0.01, float("nan"), float("inf"), True, "0.1"])
def test_bad_limit_margin_is_refused(prim, bad):
    with pytest.raises(tm.errors.ParameterError, match=r"limit_margin is .*expected a finite number >= 0"):
        AmortizedGenerator(prim, "humanoid2", hidden=8, limit_margin=bad)


def test_limit_margin_penalises_movements_near_the_limits(prim):
    robot = tm.robots.load("humanoid2")
    qs, qg = sample_requests(prim, 64, seed=6, spread=2.0, joint_limits=robot.joint_limits)
    batch = {"q_start": qs, "q_goal": qg}
    losses = {}
    for m in (0.0, 0.05):
        model = AmortizedGenerator(prim, robot, hidden=8, likelihood_weight=0.0, limit_weight=1.0, limit_margin=m)
        _randomise(model, 0.0, seed=0)   # both: the projected interpolation
        losses[m] = float(model._loss(batch, "train").detach())
        # by hand: the squared excess over the limits shrunk by m, summed over joints, mean over instants
        q = model.primitive.basis.trajectory(model.initial_weights(qs, qg, robot))
        lim = robot.joint_limits.to(q)
        g = torch.stack([q - (lim[:, 1] - m), (lim[:, 0] + m) - q], -1).clamp(min=0)
        torch.testing.assert_close(torch.tensor(losses[m], dtype=q.dtype), (g ** 2).sum((-1, -2)).mean(-1).mean(),
                                   atol=1e-9, rtol=1e-6)
    assert losses[0.05] > losses[0.0] >= 0.0


def test_multi_robot_limits_stage_config(prim, tmp_path):
    """Stage 3 (amortized_multi_robot_limits.yaml): from a previous stage's network, limits shrunk by 0.02 rad."""
    import runpy
    from pathlib import Path

    pytest.importorskip("jsonargparse")
    root = Path(__file__).resolve().parents[1]
    main = runpy.run_path(str(root / "train" / "train_amortized.py"), run_name="torchmove_test")["main"]
    path = tmp_path / "p.pt"
    prim.save(path)
    common = [f"--data.primitive={path}", "--data.n_train=6", "--data.n_val=4", "--data.batch_size=6",
              f"--data.cache={tmp_path / 'c.pt'}", "--trainer.max_epochs=1"]
    s1, s3 = tmp_path / "s1", tmp_path / "s3"
    cfg = root / "train" / "configs"
    main(["fit", "--config", str(cfg / "amortized_multi_robot.yaml"), *common, f"--trainer.default_root_dir={s1}",
          f"--trainer.logger.init_args.save_dir={s1}"])
    ck1 = next(s1.rglob("*.ckpt"))
    cli = main(["fit", "--config", str(cfg / "amortized_multi_robot_limits.yaml"), *common, f"--model.init_from={ck1}",
                f"--trainer.default_root_dir={s3}", f"--trainer.logger.init_args.save_dir={s3}"])
    assert cli.model.limit_margin == 0.02 and cli.model.condition_on_robot and len(cli.model.robots) == 5
    model = AmortizedGenerator.load_from_checkpoint(str(next(s3.rglob("*.ckpt"))), map_location="cpu")
    assert model.limit_margin == 0.02
    stage1 = AmortizedGenerator.load_from_checkpoint(str(ck1), map_location="cpu")
    assert not torch.equal(model.net[0].weight, stage1.net[0].weight)
    torch.testing.assert_close(model.rf_std, stage1.rf_std)   # the same five arms, the same feature scales
