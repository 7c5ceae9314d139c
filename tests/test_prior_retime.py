"""``torchmove.prior.retime_to_demonstrations``: a movement's path at the demonstrations' average pace."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import torchmove as tm
from torchmove.errors import NonFiniteError, ShapeError
from torchmove.prior import _dtw_index_map, retime_to_demonstrations

F64 = torch.float64


@pytest.fixture(scope="module")
def setup():
    demos = tm.data.synthetic("figure3", n=4, seed=2, M=60).to_tensor()
    return tm.robots.load("human_arm"), demos


def _dtw_reference(a, b):
    """Mean index of b matched to each index of a along the least-cost DTW path (plain loops)."""
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    T, U = d.shape
    c = np.full((T + 1, U + 1), np.inf)
    c[0, 0] = 0.0
    for i in range(1, T + 1):
        for j in range(1, U + 1):
            c[i, j] = d[i - 1, j - 1] + min(c[i - 1, j - 1], c[i - 1, j], c[i, j - 1])
    i, j, tot, cnt = T, U, np.zeros(T), np.zeros(T)
    while True:
        tot[i - 1] += j - 1
        cnt[i - 1] += 1
        if i == 1 and j == 1:
            break
        dg, up, lf = c[i - 1, j - 1], c[i - 1, j], c[i, j - 1]
        if dg <= up and dg <= lf:
            i, j = i - 1, j - 1
        elif up <= lf:
            i -= 1
        else:
            j -= 1
    return tot / cnt


def test_batched_alignment_matches_a_plain_dtw():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(4, 23, 3, dtype=F64, generator=g).cumsum(1)
    b = torch.randn(4, 17, 3, dtype=F64, generator=g).cumsum(1)
    s = _dtw_index_map(a, b)
    for r in range(4):
        np.testing.assert_array_equal(s[r].numpy(), _dtw_reference(a[r].numpy(), b[r].numpy()))


def test_identity_on_its_own_timing(setup):
    robot, demos = setup
    out = retime_to_demonstrations(robot, demos[:1], demos[:1])
    torch.testing.assert_close(out, demos[:1], rtol=0, atol=1e-12)


def test_recovers_a_slower_start(setup):
    robot, demos = setup
    q = demos[:1]
    M = q.shape[1]
    t = torch.linspace(0, 1, M, dtype=F64)
    warp = (t ** 1.6) * (M - 1)                      # the "people": same path, slower start
    lo = warp.floor().long().clamp(0, M - 2)
    f = (warp - lo)[None, :, None]
    people = q[:, lo] + f * (q[:, lo + 1] - q[:, lo])
    out = retime_to_demonstrations(robot, q, people.expand(3, -1, -1))
    before = (q - people).norm(dim=-1).mean()
    after = (out - people).norm(dim=-1).mean()
    assert after < 0.2 * before
    # boundary values exact, every instant between two of q's (per-joint ranges kept)
    torch.testing.assert_close(out[:, 0], q[:, 0], rtol=0, atol=0)
    torch.testing.assert_close(out[:, -1], q[:, -1], rtol=0, atol=0)
    assert bool((out >= q.min(1, keepdim=True).values - 1e-12).all() & (out <= q.max(1, keepdim=True).values + 1e-12).all())


def test_batched_over_requests_and_float32(setup):
    robot, demos = setup
    both = retime_to_demonstrations(robot, demos[:2], demos[2:])
    one = retime_to_demonstrations(robot, demos[1:2], demos[2:])
    torch.testing.assert_close(both[1:2], one, rtol=0, atol=1e-12)
    out32 = retime_to_demonstrations(robot, demos[:2].float(), demos[2:].float())
    assert out32.dtype == torch.float32 and bool(torch.isfinite(out32).all())


def test_bad_inputs(setup):
    robot, demos = setup
    with pytest.raises(ShapeError, match=r"expected a floating-point tensor \(B, M, J\)"):
        retime_to_demonstrations(robot, demos[0], demos)
    with pytest.raises(ShapeError, match="expected a floating-point tensor"):
        retime_to_demonstrations(robot, demos.long(), demos)
    with pytest.raises(ShapeError, match="demonstrations have shape"):
        retime_to_demonstrations(robot, demos, demos[:, :30])
    bad = demos[:1].clone()
    bad[0, 3, 1] = float("nan")
    with pytest.raises(NonFiniteError, match="q"):
        retime_to_demonstrations(robot, bad, demos)
