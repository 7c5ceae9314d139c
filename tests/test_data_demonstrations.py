"""Tests of torchmove.data.Demonstrations (issue 4 container)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchmove.data import Demonstrations
from torchmove.errors import IncompatibleError, NonFiniteError, ParameterError, ShapeError, TorchmoveError

NAMES = ["shoulder_abduction", "shoulder_flexion", "shoulder_rotation", "elbow_flexion"]


def _q(N=5, M=20, J=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(N, M, J, generator=g, dtype=torch.float64)


class FakeRobot:
    name = "fake"
    joint_names = list(NAMES)
    dof = 4


def test_basic_tensor():
    q = _q()
    d = Demonstrations(q, NAMES)
    assert len(d) == 5 and not d.is_ragged and d.M == 20 and d.n_joints == 4
    assert d.duration == 1.0 and d.robot is None
    assert d.lengths.dtype == torch.long and d.lengths.tolist() == [20] * 5
    t = d.to_tensor()
    assert t.dtype == torch.float64 and torch.equal(t, q)
    t[0, 0, 0] = 99.0  # to_tensor is a copy
    assert d[0][0, 0] == q[0, 0, 0]
    assert d.to_tensor(torch.float32).dtype == torch.float32
    assert torch.equal(d[1], q[1])
    assert torch.equal(d[-1], q[-1])
    sub = d[1:3]
    assert isinstance(sub, Demonstrations) and len(sub) == 2 and torch.equal(sub.to_tensor(), q[1:3])
    assert torch.equal(d[[0, 4]].to_tensor(), q[[0, 4]])
    mask = torch.tensor([True, False, True, False, False])
    assert torch.equal(d[mask].to_tensor(), q[mask])
    assert "N=5" in repr(d)
    assert [x.shape for x in d] == [(20, 4)] * 5


def test_numpy_and_int_input():
    d = Demonstrations(np.zeros((2, 3, 4), dtype=np.int64), NAMES)
    assert d.dtype == torch.float64
    d32 = Demonstrations(np.zeros((2, 3, 4), dtype=np.float32), NAMES)
    assert d32.dtype == torch.float32 and d32.to_tensor(None).dtype == torch.float32


def test_ragged_and_resample():
    execs = [torch.linspace(0, 1, m, dtype=torch.float64)[:, None].repeat(1, 4) for m in (7, 11, 30)]
    d = Demonstrations(execs, NAMES, duration=2.5)
    assert d.is_ragged and d.M is None and d.lengths.tolist() == [7, 11, 30]
    with pytest.raises(ShapeError, match="resample"):
        d.to_tensor()
    r = d.resample(50)
    assert not r.is_ragged and r.duration == 2.5 and r.joint_names == NAMES
    # linear functions of normalised time are reproduced exactly by the spline
    torch.testing.assert_close(r.to_tensor(), torch.linspace(0, 1, 50, dtype=torch.float64)[None, :, None]
                               .expand(3, 50, 4), atol=1e-12, rtol=0)
    assert torch.equal(d[1], execs[1])


def test_resample_is_smooth_and_exact_for_cubics():
    t = np.linspace(0, 1, 13)
    x = 1 - 2 * t + 3 * t ** 2 - 4 * t ** 3
    d = Demonstrations(torch.tensor(x)[None, :, None], ["j"])
    r = d.resample(101).to_tensor()[0, :, 0].numpy()
    tt = np.linspace(0, 1, 101)
    np.testing.assert_allclose(r, 1 - 2 * tt + 3 * tt ** 2 - 4 * tt ** 3, atol=1e-12)
    # a smooth function is interpolated accurately
    y = np.sin(2 * np.pi * t)
    r = Demonstrations(torch.tensor(y)[None, :, None], ["j"]).resample(101).to_tensor()[0, :, 0].numpy()
    assert np.abs(r - np.sin(2 * np.pi * tt)).max() < 5e-3
    # end samples are kept exactly; M unchanged is identity
    assert r[0] == y[0] and r[-1] == y[-1]
    q = _q(M=17)
    assert torch.equal(Demonstrations(q, NAMES).resample(17).to_tensor(), q)


def test_resample_two_samples_is_linear():
    d = Demonstrations([torch.tensor([[0.0], [1.0]], dtype=torch.float64)], ["j"])
    np.testing.assert_allclose(d.resample(5).to_tensor()[0, :, 0].numpy(), [0, 0.25, 0.5, 0.75, 1.0], atol=1e-15)


@settings(max_examples=25, deadline=None)
@given(st.integers(2, 40), st.integers(2, 60))
def test_resample_property(Mi, M):
    x = torch.linspace(-1, 2, Mi, dtype=torch.float64)[:, None] * torch.tensor([[1.0, -2.0]], dtype=torch.float64)
    r = Demonstrations([x], ["a", "b"]).resample(M).to_tensor()
    assert r.shape == (1, M, 2)
    torch.testing.assert_close(r[0], torch.linspace(-1, 2, M, dtype=torch.float64)[:, None] * torch.tensor([[1.0, -2.0]],
                               dtype=torch.float64), atol=1e-12, rtol=0)


def test_split_fraction_and_indices():
    d = Demonstrations(_q(N=10), NAMES)
    tr, te = d.split(0.8, seed=3)
    assert len(tr) == 8 and len(te) == 2
    tr2, te2 = d.split(0.8, seed=3)
    assert torch.equal(tr.to_tensor(), tr2.to_tensor())  # deterministic per seed
    g = torch.Generator().manual_seed(3)
    tr3, _ = d.split(0.8, generator=g)
    assert torch.equal(tr3.to_tensor(), tr.to_tensor())
    # disjoint and complete
    all_rows = torch.cat([tr.to_tensor(), te.to_tensor()]).reshape(10, -1)
    assert torch.equal(all_rows.sort(0).values, d.to_tensor().reshape(10, -1).sort(0).values)
    tr, te = d.split([0, 2, 4])
    assert torch.equal(tr.to_tensor(), d.to_tensor()[[0, 2, 4]])
    assert torch.equal(te.to_tensor(), d.to_tensor()[[1, 3, 5, 6, 7, 8, 9]])
    tr, te = d.split(0.5, shuffle=False)
    assert torch.equal(tr.to_tensor(), d.to_tensor()[:5])
    loo = list(d.leave_one_out())
    assert len(loo) == 10 and all(len(a) == 9 and len(b) == 1 for _, a, b in loo)
    assert torch.equal(loo[3][2][0], d[3])


def test_split_bad():
    d = Demonstrations(_q(N=4), NAMES)
    with pytest.raises(ParameterError):
        d.split(1.5)
    with pytest.raises(ParameterError):
        d.split(3)
    with pytest.raises(ShapeError):
        d.split([0, 1, 2, 3])  # empty test part
    with pytest.raises(ShapeError):
        Demonstrations(_q(N=1), NAMES).split(0.5)


def test_reversed_and_to():
    q = _q()
    d = Demonstrations(q, NAMES, duration=3.0)
    assert torch.equal(d.reversed().to_tensor(), q.flip(1))
    d32 = d.to(torch.float32)
    assert d32.dtype == torch.float32 and d32.duration == 3.0


def test_robot_check():
    d = Demonstrations(_q(), NAMES, robot=FakeRobot())
    assert d.robot.name == "fake"
    with pytest.raises(IncompatibleError, match="reorder"):
        Demonstrations(_q(), NAMES[::-1], robot=FakeRobot())
    with pytest.raises(IncompatibleError):
        Demonstrations(_q(J=3), NAMES[:3], robot=FakeRobot())


def test_from_segments():
    q = torch.arange(100, dtype=torch.float64)[:, None].repeat(1, 4)
    d = Demonstrations.from_segments(q, [(0, 10), (20, 45)], NAMES)
    assert d.is_ragged and d.lengths.tolist() == [10, 25] and d.metadata["segments"] == [(0, 10), (20, 45)]
    d = Demonstrations.from_segments(q, [(0, 10), (20, 45)], NAMES, M=30, rate=100.0)
    assert not d.is_ragged and d.M == 30
    assert d.duration == pytest.approx((9 / 100 + 24 / 100) / 2)
    torch.testing.assert_close(d[1][:, 0], torch.linspace(20, 44, 30, dtype=torch.float64))
    assert d[[1]].metadata["segments"] == [(20, 45)] and d[[1]].metadata["rate"] == 100.0
    tr, te = d.split([0])
    assert tr.metadata["segments"] == [(0, 10)] and te.metadata["segments"] == [(20, 45)]


# ------------------------------------------------------------------ bad input, one test each
def test_rejects_zero_length_execution():
    with pytest.raises(ShapeError, match="at least 2 samples"):
        Demonstrations([torch.zeros(5, 4), torch.zeros(0, 4)], NAMES)


def test_rejects_single_sample():
    with pytest.raises(ShapeError, match="at least 2 samples"):
        Demonstrations(torch.zeros(3, 1, 4), NAMES)


def test_rejects_nan():
    q = _q()
    q[2, 7, 1] = float("nan")
    with pytest.raises(NonFiniteError, match="execution 2 at sample 7, joint 1"):
        Demonstrations(q, NAMES)


def test_rejects_inf_in_list():
    with pytest.raises(NonFiniteError):
        Demonstrations([torch.zeros(3, 4), torch.tensor([[0.0, 0, 0, float("inf")]] * 3)], NAMES)


def test_rejects_joint_count_mismatch():
    with pytest.raises(IncompatibleError, match="joint_names"):
        Demonstrations(_q(J=3), NAMES)


def test_rejects_mixed_joint_counts():
    with pytest.raises(ShapeError):
        Demonstrations([torch.zeros(3, 4), torch.zeros(3, 3)], NAMES)


def test_rejects_bad_shapes():
    with pytest.raises(ShapeError, match=r"q\[None\]"):
        Demonstrations(torch.zeros(10, 4), NAMES)
    with pytest.raises(ShapeError):
        Demonstrations(torch.zeros(2, 3, 4, 1), NAMES)
    with pytest.raises(ShapeError):
        Demonstrations([], NAMES)
    with pytest.raises(ShapeError):
        Demonstrations(torch.zeros(0, 3, 4), NAMES)


def test_rejects_bad_duration_and_names():
    with pytest.raises(ParameterError):
        Demonstrations(_q(), NAMES, duration=0.0)
    with pytest.raises(ParameterError):
        Demonstrations(_q(), NAMES, duration=float("nan"))
    with pytest.raises(ParameterError, match="duplicates"):
        Demonstrations(_q(), ["a", "a", "b", "c"])


def test_rejects_bad_resample_M():
    d = Demonstrations(_q(), NAMES)
    with pytest.raises(ParameterError):
        d.resample(1)
    with pytest.raises(ParameterError):
        d.resample(10.5)


def test_rejects_short_segment():
    q = torch.zeros(100, 4, dtype=torch.float64)
    with pytest.raises(ShapeError, match="segment 1"):
        Demonstrations.from_segments(q, [(0, 10), (20, 22)], NAMES, min_length=5)
    with pytest.raises(ShapeError, match="outside"):
        Demonstrations.from_segments(q, [(90, 120)], NAMES)


def test_errors_are_torchmove_errors():
    with pytest.raises(TorchmoveError):
        Demonstrations(_q(J=3), NAMES)
    with pytest.raises(ValueError):
        Demonstrations(_q(J=3), NAMES)


def test_bundled_robot_name():
    d = Demonstrations(_q(), NAMES, robot="human_arm")
    assert d.robot.joint_names == NAMES
