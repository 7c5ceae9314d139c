"""torchmove.evaluation: the prediction measures against direct computations."""
from __future__ import annotations

import numpy as np
import torch

import torchmove as tm
from torchmove.evaluation import hand_path_error, limits_holding


def test_hand_path_error_is_the_mean_normalised_hand_distance():
    robot = tm.robots.load("human_arm")
    g = torch.Generator().manual_seed(0)
    q = 0.3 * torch.randn(4, 20, 4, generator=g, dtype=torch.float64)
    ref = 0.3 * torch.randn(20, 4, generator=g, dtype=torch.float64)     # one person, broadcast over 4
    got = hand_path_error(robot, q, ref)
    hq, hr = robot.fk(q).detach().numpy(), robot.fk(ref).detach().numpy()
    want = np.linalg.norm(hq - hr, axis=-1).mean(-1) / robot.reach
    assert got.shape == (4,) and not got.requires_grad
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-12)
    assert float(hand_path_error(robot, ref, ref)) == 0.0


def test_limits_holding_widens_only_where_a_take_leaves_them():
    lim = torch.tensor([[-1.0, 1.0], [0.0, 2.0], [-0.5, 0.5]], dtype=torch.float64)
    q = torch.tensor([[[-1.2, 0.5, 0.0], [0.3, 2.5, 0.1]]], dtype=torch.float64)   # (1, 2, 3)
    got = limits_holding(lim, q, margin=0.01)
    expected = torch.tensor([[-1.21, 1.0], [0.0, 2.51], [-0.5, 0.5]], dtype=torch.float64)
    torch.testing.assert_close(got, expected)
