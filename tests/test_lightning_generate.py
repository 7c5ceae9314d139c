"""Distributed generation on Lightning: request sampling and shards, the shard writer, resume, DDP on CPU."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

import torchmove as tm

L = pytest.importorskip("lightning")
pytest.importorskip("jsonargparse")
from torchmove.lightning import (GenerationModule, GenerationRequests, RequestShards, ShardWriter,  # noqa: E402
                                 generate_many, read_request_files, read_results, sample_requests)

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "train" / "configs" / "generate_hand_raise.yaml"


@pytest.fixture(scope="module")
def primitive_file(tmp_path_factory):
    demos = tm.data.synthetic("hand_raise", n=30, seed=1)
    prim = tm.MovementPrimitive.learn(demos, tm.robots.load("human_arm"), n_states=5, n_components=4)
    path = tmp_path_factory.mktemp("prim") / "hand_raise.pt"
    prim.save(path)
    return str(path), prim


def test_sampled_request_depends_only_on_seed_and_index(primitive_file):
    _, prim = primitive_file
    qs, qg = sample_requests(prim, 50, seed=7)
    qs2, qg2 = sample_requests(prim, [49, 3, 10], seed=7)
    assert torch.equal(qs[[49, 3, 10]], qs2) and torch.equal(qg[[49, 3, 10]], qg2)
    qs3, _ = sample_requests(prim, 50, seed=8)
    assert not torch.equal(qs, qs3)
    # around the demonstrations: the sampled boundary values have the demonstrations' spread
    demos = tm.data.synthetic("hand_raise", n=30, seed=1).to_tensor()
    qs, qg = sample_requests(prim, 4000, seed=0)
    for got, ref in ((qs, demos[:, 0]), (qg, demos[:, -1])):
        assert ((got.mean(0) - ref.mean(0)).abs() < 0.05).all()
        ratio = got.std(0) / ref.std(0)
        assert ((ratio > 0.6) & (ratio < 1.6)).all(), ratio
    lim = tm.robots.load("kibo").joint_limits
    qs, qg = sample_requests(prim, 500, seed=0, spread=3.0, joint_limits=lim)
    assert ((qs >= lim[:, 0]) & (qs <= lim[:, 1]) & (qg >= lim[:, 0]) & (qg <= lim[:, 1])).all()
    with pytest.raises(tm.errors.ParameterError):
        sample_requests(prim, 3, seed=-1)


@settings(max_examples=60, deadline=None)
@given(n=st.integers(0, 300), shard=st.integers(1, 40), world=st.integers(1, 5), data=st.data())
def test_shards_partition_requests_without_padding(n, shard, world, data):
    n_shards = -(-n // shard)
    skip = data.draw(st.sets(st.integers(0, max(n_shards - 1, 0)))) if n_shards else set()
    src = lambda idx: {"q_start": torch.as_tensor(idx, dtype=torch.float64)[:, None]}  # noqa: E731
    seen = []
    for rank in range(world):
        for item in RequestShards(src, n, shard, rank, world, skip=skip):
            assert item["shard"] not in skip
            assert torch.equal(item["q_start"][:, 0].long(), item["index"])
            seen.extend(item["index"].tolist())
    expected = [i for i in range(n) if i // shard not in skip]
    assert sorted(seen) == expected  # every request once, none padded or duplicated


def test_read_request_files(tmp_path):
    a = np.random.default_rng(0).normal(size=(5, 2, 4))
    np.save(tmp_path / "a.npy", a)
    np.savez(tmp_path / "b.npz", q_start=a[:3, 0], q_goal=a[:3, 1])
    qs, qg, lim, files = read_request_files(tmp_path)
    assert qs.shape == (8, 4) and lim is None and [b for _, b in files] == [5, 3]
    np.testing.assert_array_equal(qs[:5], a[:, 0])
    np.testing.assert_array_equal(qg[5:], a[:3, 1])
    np.savez(tmp_path / "bad.npz", q_start=a[:3, 0])
    with pytest.raises(tm.errors.DataFormatError):
        read_request_files(tmp_path / "bad.npz")
    with pytest.raises(tm.errors.DataFormatError):
        read_request_files(tmp_path / "nothing*.npz")
    np.save(tmp_path / "c.npy", a[:, 0])
    with pytest.raises(tm.errors.ShapeError):
        read_request_files(tmp_path / "c.npy")


def _trainer(out, **kw):
    return L.Trainer(accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                     enable_progress_bar=False, enable_model_summary=False, inference_mode=False,
                     use_distributed_sampler=False, callbacks=[ShardWriter(str(out), **kw)])


def test_predict_writes_shards_and_resumes(primitive_file, tmp_path):
    path, prim = primitive_file
    out = tmp_path / "out"
    model = GenerationModule(primitive=path, robot="humanoid2", steps=8)
    dm = GenerationRequests(primitive=path, n=45, shard_size=10, seed=3, clamp_robot="humanoid2")
    _trainer(out).predict(model, datamodule=dm, return_predictions=False)
    index = json.loads((out / "index.json").read_text())
    assert index["complete"] and index["n_done"] == 45 and len(index["shards"]) == 5
    res = read_results(str(out))
    np.testing.assert_array_equal(res["index"], np.arange(45))
    # the same requests solved directly
    qs, qg = sample_requests(prim, 45, seed=3, joint_limits=tm.robots.load("humanoid2").joint_limits)
    direct = tm.generate(prim, tm.robots.load("humanoid2"), qs[10:20], qg[10:20], steps=8)
    np.testing.assert_array_equal(res["weights"][10:20], direct.weights.numpy())
    np.testing.assert_array_equal(res["log_likelihood"][10:20], direct.log_likelihood.numpy())
    # resume: a lost shard is recomputed, the others are left alone
    os.remove(out / "shard-000002.npz")
    stamps = {f: os.stat(out / f).st_mtime_ns for f in ("shard-000000.npz", "shard-000004.npz")}
    calls = []
    model2 = GenerationModule(primitive=path, robot="humanoid2", steps=8)
    orig = model2.predict_step
    model2.predict_step = lambda batch, *a: (calls.append(int(batch["shard"])), orig(batch, *a))[1]
    dm2 = GenerationRequests(primitive=path, n=45, shard_size=10, seed=3, clamp_robot="humanoid2")
    _trainer(out).predict(model2, datamodule=dm2, return_predictions=False)
    assert calls == [2]
    assert {f: os.stat(out / f).st_mtime_ns for f in stamps} == stamps
    res2 = read_results(str(out))
    for k in res:
        np.testing.assert_array_equal(res[k], res2[k])
    # another job in the same folder is refused
    dm3 = GenerationRequests(primitive=path, n=45, shard_size=10, seed=4, clamp_robot="humanoid2")
    with pytest.raises(tm.errors.IncompatibleError):
        _trainer(out).predict(GenerationModule(primitive=path, steps=8), datamodule=dm3, return_predictions=False)


def test_predict_from_request_files_with_limits(primitive_file, tmp_path):
    path, prim = primitive_file
    qs, qg = sample_requests(prim, 12, seed=0)
    lim = np.broadcast_to(tm.robots.load("kibo").joint_limits.numpy(), (12, 4, 2))
    np.savez(tmp_path / "req.npz", q_start=qs.numpy(), q_goal=qg.numpy(), joint_limits=lim)
    index = generate_many(CONFIG, [f"--model.primitive={path}", "--data.primitive=null", "--data.n=null",
                                   f"--data.requests={tmp_path / 'req.npz'}", "--data.shard_size=5",
                                   "--model.steps=5", f"--trainer.callbacks.output_dir={tmp_path / 'o'}"])
    assert index["complete"] and index["n_done"] == 12
    res = read_results(str(tmp_path / "o"))
    direct = tm.generate(prim, tm.robots.load("humanoid2"), qs[:5], qg[:5], joint_limits=torch.as_tensor(lim[:5]),
                         steps=5)
    np.testing.assert_array_equal(res["q"][:5], direct.q.numpy())


def _run_job(out, devices, n, primitive, timeout):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    env.pop("MASTER_PORT", None)  # Lightning picks a free port
    cmd = [sys.executable, str(ROOT / "train" / "generate.py"), "--config", str(CONFIG),
           f"--model.primitive={primitive}", f"--data.primitive={primitive}", f"--data.n={n}",
           f"--trainer.devices={devices}", f"--trainer.callbacks.output_dir={out}", "--model.steps=10"]
    if devices > 1:
        cmd.append("--trainer.strategy=ddp")
    proc = subprocess.run(cmd, env=env, cwd=str(ROOT), capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return read_results(str(out))


@pytest.mark.slow
def test_two_processes_match_one_process_request_for_request(primitive_file, tmp_path):
    path, _ = primitive_file
    one = _run_job(tmp_path / "one", 1, 2000, path, timeout=900)
    two = _run_job(tmp_path / "two", 2, 2000, path, timeout=900)
    np.testing.assert_array_equal(one["index"], np.arange(2000))
    assert set(one) == set(two)
    for k in one:
        np.testing.assert_array_equal(one[k], two[k], err_msg=k)
    index = json.loads((tmp_path / "two" / "index.json").read_text())
    assert index["complete"] and index["n_done"] == 2000
