"""Tests of the synthetic demonstrator torchmove.data.synthetic."""
from __future__ import annotations


import numpy as np
import pytest
import torch

from torchmove.data import Demonstrations, synthetic
from torchmove.data.ik import arm_fk
from torchmove.errors import ParameterError

NAMES = ["shoulder_abduction", "shoulder_flexion", "shoulder_rotation", "elbow_flexion"]
LIMITS = torch.tensor([[-0.5, 3.1], [-0.9, 3.1], [-1.5, 1.5], [-0.05, 2.6]], dtype=torch.float64)


@pytest.mark.parametrize("kind", ["hand_raise", "figure3"])
def test_shape_names_determinism(kind):
    # (no wall-clock bound here: a timed test fails on a loaded machine; speed belongs in benchmarks/)
    d = synthetic(kind)
    assert isinstance(d, Demonstrations)
    assert d.joint_names == NAMES and len(d) == 50 and d.M == 100 and d.duration == 1.0
    q = d.to_tensor()
    assert torch.equal(q, synthetic(kind).to_tensor())  # deterministic per seed
    assert not torch.equal(q, synthetic(kind, seed=1).to_tensor())
    assert synthetic(kind, n=7, M=33).to_tensor().shape == (7, 33, 4)
    # within the human_arm joint limits, smooth (no wrap jumps)
    assert (q >= LIMITS[:, 0] - 1e-12).all() and (q <= LIMITS[:, 1] + 1e-12).all()
    assert q.diff(dim=1).abs().max() < 0.15
    # executions differ from each other (variability)
    assert q.std(0).mean() > 0.02
    d0 = synthetic(kind, variability=0.0, n=3).to_tensor()
    torch.testing.assert_close(d0[0], d0[2])
    assert synthetic(kind, dtype=torch.float32).dtype == torch.float32


def _hand(kind, n=50):
    q = synthetic(kind, n=n).to_tensor()
    _, hand = arm_fk(q, 0.28, 0.29)
    return q, hand


def _bell(speed):
    """speed (N, M): zero-ish at the ends, peak inside."""
    peak = speed.max(1).values
    assert (speed[:, 0] < 0.05 * peak).all() and (speed[:, -1] < 0.05 * peak).all()
    am = speed.argmax(1).float()
    assert ((am > 10) & (am < 90)).all()


def test_hand_raise_is_a_hand_raise():
    q, hand = _hand("hand_raise")
    # from low at the side to overhead
    assert (hand[:, 0, 2] < -0.5).all()
    assert (hand[:, -1, 2] > 0.45).all()
    # raised sideways: the hand goes out to the right (-y) on the way
    assert (hand[:, :, 1].min(1).values < -0.25).all()
    # elbow straight at start and end, bent mid-movement (paper's states 1, 3, 5)
    e = q[..., 3]
    assert (e[:, 0] < 0.2).all() and (e[:, -1] < 0.2).all()
    assert (e[:, 40:60].max(1).values > e[:, 0] + 0.15).all()
    # hand height increases monotonically overall and the hand speed is bell-shaped
    speed = hand.diff(dim=1).norm(dim=-1)
    _bell(speed)
    # timing variability: the speed peak is not at the same instant in every execution
    assert speed.argmax(1).float().std() > 3


def test_figure3_is_a_three_in_a_vertical_plane():
    q, hand = _hand("figure3")
    # in front of the body: depth roughly constant, 0.25-0.5 m
    x = hand[..., 0]
    assert (x > 0.25).all() and (x < 0.5).all()
    assert (x.std(1) < 0.02).all()
    # vertical extent ~0.2-0.35 m, starts at the top, ends at the bottom
    z = hand[..., 2]
    assert ((z.max(1).values - z.min(1).values) > 0.15).all()
    assert (z[:, 0] > z[:, -1] + 0.12).all()
    # a "3": two bulges to the right (-y) separated by a cusp to the left in the middle
    h = -hand[..., 1]  # to the subject's right
    for i in range(0, 50, 7):
        hi, zi = h[i].numpy(), z[i].numpy()
        zmid = 0.5 * (zi.max() + zi.min())
        upper = hi[zi > zmid + 0.04].max() - hi[np.abs(zi - zmid) < 0.02].min()
        lower = hi[zi < zmid - 0.04].max() - hi[np.abs(zi - zmid) < 0.02].min()
        assert upper > 0.03 and lower > 0.03
    # the hand stops at the cusp: speed has two peaks and a minimum in between
    speed = hand.diff(dim=1).norm(dim=-1)
    _bell(speed)
    mid = speed[:, 30:70].min(1).values
    assert (mid < 0.5 * speed.max(1).values).all()


def test_bad_arguments():
    with pytest.raises(ParameterError, match="hand_raise"):
        synthetic("wave")
    with pytest.raises(ParameterError):
        synthetic("hand_raise", n=0)
    with pytest.raises(ParameterError):
        synthetic("hand_raise", M=1)
    with pytest.raises(ParameterError):
        synthetic("hand_raise", variability=-1)


def test_negative_seed_is_a_clear_error():
    from torchmove.errors import ParameterError

    with pytest.raises(ParameterError, match="seed"):
        synthetic("hand_raise", seed=-1)
