"""Tests of torchmove.data.segment."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchmove.data import Demonstrations, segment
from torchmove.errors import DataFormatError, ParameterError, ShapeError


def take(n_rep=6, seed=0, rest=40, up=60, top=15, down=50, noise=0.003):
    """A synthetic take: rest, min-jerk rise, pause at the top, fall, ... with known boundaries."""
    rng = np.random.default_rng(seed)
    parts, truth = [], []
    t0 = 0
    mj = lambda n: (lambda s: 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5)(np.linspace(0, 1, n))  # noqa: E731
    for k in range(n_rep):
        r = rest + int(rng.integers(-10, 10))
        u = up + int(rng.integers(-10, 10))
        d = down + int(rng.integers(-10, 10))
        amp = 1.0 + 0.1 * rng.standard_normal()
        parts += [np.zeros(r), amp * mj(u), np.full(top, amp), amp * (1 - mj(d))]
        truth.append((t0 + r, t0 + r + u, t0 + r + u + top, t0 + r + u + top + d))
        t0 += r + u + top + d
    parts.append(np.zeros(rest))
    x = np.concatenate(parts)
    return x + noise * rng.standard_normal(x.shape), truth


@pytest.mark.parametrize("mode", ["up", "down", "cycle"])
def test_finds_repetitions_and_boundaries(mode):
    x, truth = take()
    segs = segment(x, mode, expected=6)
    assert len(segs) == 6
    for (a, b), (r0, r1, f0, f1) in zip(segs, truth):
        if mode == "up":
            ref = (r0, r1)
        elif mode == "down":
            ref = (f0, f1)
        else:
            ref = (r0, f1)
        assert abs(a - ref[0]) <= 8 and abs(b - ref[1]) <= 8, (mode, (a, b), ref)
    assert all(s[1] <= t[0] for s, t in zip(segs, segs[1:]))  # ordered, non-overlapping


def test_torch_input_and_from_segments():
    x, _ = take(n_rep=4)
    segs = segment(torch.tensor(x), "up")
    q = torch.tensor(np.stack([x, 2 * x, -x, x ** 2], -1))
    d = Demonstrations.from_segments(q, segs, ["a", "b", "c", "d"], M=50, rate=100.0)
    assert len(d) == 4 and d.M == 50
    # each rise starts near 0 and ends near the top
    Q = d.to_tensor()
    assert (Q[:, 0, 0].abs() < 0.1).all() and (Q[:, -1, 0] > 0.8).all()


def test_noise_does_not_split_repetitions():
    x, _ = take(noise=0.03, seed=2)
    assert len(segment(x, "cycle", smooth=9)) == 6


def test_flat_signal_is_refused():
    with pytest.raises(DataFormatError, match="flat"):
        segment(np.ones(200))


def test_wrong_expected_count_is_refused():
    x, _ = take(n_rep=3)
    with pytest.raises(DataFormatError, match="expected 10"):
        segment(x, expected=10)


def test_short_segments_are_refused_or_dropped():
    x, _ = take(n_rep=3)
    blip = np.concatenate([np.zeros(30), [0.5, 1.0, 1.0, 0.5], np.zeros(30)])
    y = np.concatenate([x, blip])
    with pytest.raises(DataFormatError, match="shorter than min_length=10"):
        segment(y, "cycle", smooth=1, min_length=10)
    assert len(segment(y, "cycle", smooth=1, min_length=10, on_short="drop")) == 3


def test_bad_arguments():
    with pytest.raises(ShapeError):
        segment(np.zeros((10, 3)))
    with pytest.raises(ParameterError):
        segment(np.zeros(10), mode="sideways")
    with pytest.raises(ParameterError):
        segment(np.zeros(10), threshold=(0.8, 0.2))
    x = np.ones(20)
    x[3] = np.nan
    with pytest.raises(DataFormatError, match="NaN"):
        segment(x)
