"""NaturalnessLoss and the amortized generator trained with a real Lightning Trainer."""
import math

import pytest
import torch

import torchmove as tm

L = pytest.importorskip("lightning")
from torchmove.lightning import AmortizedGenerator, NaturalnessLoss, RequestDataModule  # noqa: E402


@pytest.fixture(scope="module")
def primitive():
    demos = tm.data.synthetic("hand_raise", n=30, seed=1)
    return tm.MovementPrimitive.learn(demos, tm.robots.load("human_arm"), n_states=5, n_components=4), demos


def test_naturalness_loss_matches_log_likelihood_and_has_gradients(primitive):
    prim, demos = primitive
    robot = tm.robots.load("humanoid2")
    q = demos.to_tensor()[:5].clone().requires_grad_(True)
    loss = NaturalnessLoss(prim, robot, reduction="none")(q)
    expected = -prim.log_likelihood(q, robot) / q.shape[1]
    torch.testing.assert_close(loss, expected)
    NaturalnessLoss(prim, robot)(q).backward()
    assert q.grad is not None and torch.isfinite(q.grad).all() and q.grad.abs().sum() > 0
    with pytest.raises(tm.errors.ParameterError):
        NaturalnessLoss(prim, robot, reduction="max")


def test_amortized_generator_trains_and_meets_boundaries_exactly(primitive):
    prim, demos = primitive
    robot = tm.robots.load("humanoid1")
    q = demos.to_tensor()
    model = AmortizedGenerator(prim, robot, hidden=32, lr=3e-3)
    dm = RequestDataModule(q[:, 0], q[:, -1], batch_size=10, val_fraction=0.2)
    with torch.no_grad():
        _, _, _ = model(q[:2, 0], q[:2, -1])
        before = prim.log_likelihood(model(q[:, 0], q[:, -1])[0], robot).mean()
    trainer = L.Trainer(max_epochs=8, accelerator="cpu", logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False)
    trainer.fit(model, dm)
    with torch.no_grad():
        traj, weights, _ = model(q[:, 0], q[:, -1])
        after = prim.log_likelihood(traj, robot).mean()
    assert torch.isfinite(after)
    assert after > before
    assert (traj[:, 0] - q[:, 0]).abs().max() < 1e-9
    assert (traj[:, -1] - q[:, -1]).abs().max() < 1e-9
    low, high = prim.basis.bounds(0.3)
    assert ((weights >= low - 1e-9) & (weights <= high + 1e-9)).all()


def test_request_datamodule_rejects_bad_shapes():
    with pytest.raises(tm.errors.ShapeError):
        RequestDataModule(torch.zeros(3, 4), torch.zeros(3, 5))
    with pytest.raises(tm.errors.ParameterError):
        RequestDataModule(torch.zeros(3, 4), torch.zeros(3, 4), val_fraction=1.5)
