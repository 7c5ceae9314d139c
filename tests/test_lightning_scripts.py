"""Every train/ script runs with each of its configs (tiny sizes, CSV logs, checkpoints where they apply)."""
import runpy
from pathlib import Path

import pytest
import torch

import torchmove as tm

L = pytest.importorskip("lightning")
pytest.importorskip("jsonargparse")

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "train" / "configs"
KINDS = ["hand_raise", "figure3"]
AMORTIZED = ["hand_raise", "figure3", "multi_robot"]


def _script(name):
    return runpy.run_path(str(ROOT / "train" / name), run_name="torchmove_test")


@pytest.fixture(scope="module")
def primitive_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("prims")
    out = {}
    for kind, states in (("hand_raise", 5), ("figure3", 7)):
        demos = tm.data.synthetic(kind, n=20, seed=2)
        prim = tm.MovementPrimitive.learn(demos, tm.robots.load("human_arm"), n_states=states, n_components=4)
        out[kind] = str(prim.save(d / f"{kind}.pt"))
    return out


@pytest.mark.parametrize("kind", KINDS)
def test_learn_primitive_script(kind, tmp_path):
    main = _script("learn_primitive.py")["main"]
    out = tmp_path / "p.pt"
    cli = main(["fit", "--config", str(CONFIGS / f"learn_{kind}.yaml"), "--data.n=15", "--model.n_iter=5",
                f"--model.output={out}", f"--trainer.default_root_dir={tmp_path}",
                f"--trainer.logger.init_args.save_dir={tmp_path}"])
    prim = tm.MovementPrimitive.load(out)
    assert prim.joint_names == tm.data.synthetic(kind, n=1).joint_names
    metrics = (Path(cli.trainer.logger.log_dir) / "metrics.csv").read_text()
    assert "val/log_likelihood" in metrics and "train/log_likelihood" in metrics


@pytest.mark.parametrize("kind", AMORTIZED)
def test_train_amortized_script(kind, tmp_path, primitive_files):
    main = _script("train_amortized.py")["main"]
    cli = main(["fit", "--config", str(CONFIGS / f"amortized_{kind}.yaml"), f"--data.primitive={primitive_files[kind if kind in KINDS else 'hand_raise']}",
                "--data.n_train=12", "--data.n_val=6", "--data.batch_size=6", f"--data.cache={tmp_path / 'c.pt'}",
                "--trainer.max_epochs=2", f"--trainer.default_root_dir={tmp_path}",
                f"--trainer.logger.init_args.save_dir={tmp_path}"])
    assert (tmp_path / "c.pt").exists()
    ckpts = list(tmp_path.rglob("*.ckpt"))
    assert ckpts, "no checkpoint written"
    model = tm.lightning.AmortizedGenerator.load_from_checkpoint(str(ckpts[0]), map_location="cpu")
    qs, qg = tm.lightning.sample_requests(model.primitive, 5, seed=123)
    w = model.initial_weights(qs, qg)
    assert w.shape == (5, 4, model.p + 1) and torch.isfinite(w).all()
    metrics = (Path(cli.trainer.logger.log_dir) / "metrics.csv").read_text()
    assert "val/loss" in metrics and "val/gap_median" in metrics


@pytest.mark.parametrize("kind", ["hand_raise", "multi_robot"])
def test_train_amortized_finetune_stage(kind, tmp_path, primitive_files):
    """Stage 2 (amortized_KIND_finetune.yaml) starts from stage 1's network on the same (extended) cache."""
    main = _script("train_amortized.py")["main"]
    common = [f"--data.primitive={primitive_files['hand_raise']}", "--data.n_val=4", "--data.batch_size=6",
              f"--data.cache={tmp_path / 'c.pt'}", "--trainer.max_epochs=1"]
    s1, s2 = tmp_path / "s1", tmp_path / "s2"
    main(["fit", "--config", str(CONFIGS / f"amortized_{kind}.yaml"), "--data.n_train=6", *common,
          f"--trainer.default_root_dir={s1}", f"--trainer.logger.init_args.save_dir={s1}"])
    ck1 = next(s1.rglob("*.ckpt"))
    cli = main(["fit", "--config", str(CONFIGS / f"amortized_{kind}_finetune.yaml"), "--data.n_train=8", *common,
                f"--model.init_from={ck1}", f"--trainer.default_root_dir={s2}",
                f"--trainer.logger.init_args.save_dir={s2}"])
    assert cli.model.init_from == str(ck1) and cli.model.likelihood_weight == {"hand_raise": 2.0, "multi_robot": 3.0}[kind]
    model = tm.lightning.AmortizedGenerator.load_from_checkpoint(str(next(s2.rglob("*.ckpt"))), map_location="cpu")
    stage1 = tm.lightning.AmortizedGenerator.load_from_checkpoint(str(ck1), map_location="cpu")
    assert not torch.equal(model.net[0].weight, stage1.net[0].weight)   # trained on from stage 1
    n_robots = len(model.robots)
    assert torch.load(tmp_path / "c.pt", weights_only=True)["train"]["q_start"].shape[0] == 8 * n_robots


@pytest.mark.parametrize("kind", KINDS)
def test_generate_script_config(kind, tmp_path, primitive_files):
    index = tm.lightning.generate_many(CONFIGS / f"generate_{kind}.yaml",
                                       [f"--model.primitive={primitive_files[kind]}",
                                        f"--data.primitive={primitive_files[kind]}", "--data.n=7",
                                        "--data.shard_size=4", "--model.steps=3",
                                        f"--trainer.callbacks.output_dir={tmp_path / 'out'}"])
    assert index["complete"] and index["n_done"] == 7 and len(index["shards"]) == 2
    assert "generate_many" in (ROOT / "train" / "generate.py").read_text()
