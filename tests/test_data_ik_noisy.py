"""Continuous, in-limits IK on noisy markers with straight-elbow stretches (issue 13 item 1), and the
per-take quality report on the real DHP19 and CMU takes."""
from __future__ import annotations

import os
import pathlib

import numpy as np
import pytest
import torch

from torchmove.data import Demonstrations, from_markers, segment
from torchmove.data.ik import HUMAN_ARM_LIMITS, IKQuality, arm_fk

REPO = pathlib.Path(__file__).resolve().parents[1]
DATA = pathlib.Path(os.environ["TORCHMOVE_DATA"]) if os.environ.get("TORCHMOVE_DATA") else REPO.parent / "shared" / "data"
DHP = DATA / "dhp19_vicon"
CMU = DATA / "cmu_amc"


def raise_q(seed: int, T: int = 120) -> np.ndarray:
    """A sideways raise whose elbow is bent (0.6-1.2 rad) at the start and end and straight in the middle 40 %."""
    r = np.random.default_rng(seed)
    s = np.linspace(0, 1, T)
    m = s * s * (3 - 2 * s)
    a = 0.1 + (2.5 + 0.2 * r.standard_normal()) * m
    f = 0.1 + 0.2 * r.standard_normal() * m
    rot = r.uniform(-1.2, 1.2) + r.uniform(-0.3, 0.3) * m
    e = r.uniform(0.6, 1.2) * np.clip(np.abs(s - 0.5) * 2 - 0.4, 0, None) / 0.6
    return np.stack([a, f, rot, e], -1)


def noisy_markers(q: np.ndarray, noise: float, rng: np.random.Generator):
    el, ha = (x.numpy() for x in arm_fk(torch.as_tensor(q)))
    sh = np.zeros_like(el)
    return tuple(x + noise * rng.standard_normal(x.shape) for x in (sh, el, ha))


@pytest.mark.parametrize("noise", [0.01, 0.02])
def test_noisy_straight_elbow_raises_are_continuous_and_accurate(noise):
    rng = np.random.default_rng(7)
    r_err, afe_err = [], []
    for seed in range(12):
        q = raise_q(seed)
        res = from_markers(*noisy_markers(q, noise, rng))
        out = res.q.numpy()
        # no branch flip: a flip turns some joint by ~pi between frames; noise alone moves < 1.3 rad
        assert np.abs(np.diff(out, axis=0)).max() < 1.3, seed
        # the rotation is where the elbow is bent (determined), within the noise's reach
        det = q[:, 3] > 0.5
        r_err.append(np.abs(out[det, 2] - q[det, 2]).max())
        afe_err.append(np.median(np.abs(out[:, [0, 1, 3]] - q[:, [0, 1, 3]])))
        assert isinstance(res.quality, IKQuality) and res.quality.confidence.shape == (len(q),)
        assert np.median(res.quality.confidence[q[:, 3] == 0]) < 0.5  # straight stretch: mostly undetermined
    # measured: 1 cm: r error max 0.12 rad; 2 cm: max 0.33 rad (median of the takes 0.08 / 0.17)
    assert max(r_err) < 0.25 * noise / 0.01 + 0.1
    assert np.median(afe_err) < 3 * noise / 0.29


def test_clean_markers_stay_exact_and_report_is_clean():
    q = raise_q(0)
    el, ha = (x.numpy() for x in arm_fk(torch.as_tensor(q)))
    res = from_markers(np.zeros_like(el), el, ha)
    det = q[:, 3] > 1e-3
    np.testing.assert_allclose(res.q.numpy()[det], q[det], atol=1e-9)
    rep = res.quality
    assert rep.straight_band < 0.01 and rep.jumps.size == 0
    assert rep.position_residual.max() < 1e-9
    s = rep.summary()
    assert s["n_frames"] == len(q) and s["n_jumps"] == 0 and s["n_singular"] == int((~det).sum())


def test_branch_inside_limits_is_chosen():
    # a take whose rotation -1.92 could equally read as -1.92 + 2 pi or (shoulder branch) 1.22: the
    # equivalent branch inside human_arm's limits is chosen, and a custom set of limits is honoured
    T = 80
    s = np.linspace(0, 1, T)
    q = np.stack([0.2 + 1.5 * s, 0.3 + 0 * s, -1.0 + 0.4 * s, 0.9 + 0 * s], -1)
    el, ha = (x.numpy() for x in arm_fk(torch.as_tensor(q)))
    out = from_markers(np.zeros_like(el), el, ha).q.numpy()
    np.testing.assert_allclose(out, q, atol=1e-9)
    assert ((out >= HUMAN_ARM_LIMITS[:, 0]) & (out <= HUMAN_ARM_LIMITS[:, 1])).all()
    lim = HUMAN_ARM_LIMITS.copy()
    lim[2] = [-1.0 + 2 * np.pi - 0.1, -0.6 + 2 * np.pi + 0.1]   # only the + 2 pi representative fits
    out2 = from_markers(np.zeros_like(el), el, ha, limits=lim)
    np.testing.assert_allclose(out2.q.numpy()[:, 2], q[:, 2] + 2 * np.pi, atol=1e-9)
    assert out2.quality.out_of_limit_frames.size == 0


def test_quality_subset_and_demonstrations_carry_it():
    q = np.concatenate([raise_q(1), raise_q(2)])
    rng = np.random.default_rng(0)
    res = from_markers(*noisy_markers(q, 0.01, rng))
    segs = [(0, 120), (120, 240)]
    sub = res.quality.subset(120, 240)
    assert sub.n_frames == 120 and (sub.singular_frames < 120).all()
    demos = Demonstrations.from_segments(res.q, segs, res.joint_names, M=50, quality=res.quality)
    reps = demos.metadata["ik_quality"]
    assert len(reps) == 2 and reps[1]["n_frames"] == 120
    assert demos[[1]].metadata["ik_quality"] == [reps[1]]


def test_batched_quality_is_a_list():
    rng = np.random.default_rng(3)
    qs = np.stack([raise_q(3), raise_q(4)])
    m = [np.stack(x) for x in zip(*(noisy_markers(q, 0.01, rng) for q in qs))]
    res = from_markers(*m)
    assert isinstance(res.quality, list) and len(res.quality) == 2


def _dhp(name):
    from scipy.io import loadmat

    s = loadmat(DHP / f"{name}.mat")["XYZPOS"][0, 0]
    return {k: np.asarray(s[k], dtype=np.float64) for k in s.dtype.names}


@pytest.mark.skipif(not (DHP / "S1_1_2.mat").is_file(), reason=f"DHP19 data not found at {DHP}")
@pytest.mark.parametrize("name", ["S1_1_2", "S1_1_6"])
def test_dhp19_takes_are_clean(name):
    s = _dhp(name)
    pelvis = 0.5 * (s["hipL"] + s["hipR"])
    res = from_markers(s["shoulderR"], s["elbowR"], s["handR"], torso=(s["shoulderL"], s["shoulderR"], pelvis),
                       scale=1e-3)
    rep = res.quality
    q = res.q.numpy()
    assert rep.jumps.size == 0 and np.abs(np.diff(q, axis=0)).max() < 0.2
    assert rep.position_residual.max() < 0.01          # directions reproduced (rotation smoothed: mm)
    # in human_arm's limits wherever an equivalent branch is. Measured: raises 10 frames (0.5 %) of rotation
    # 0.01 rad past -1.5; curls 200 frames of elbow flexion up to 2.74 > 2.6 (no branch has it inside)
    counts = rep.out_of_limit_joints
    assert counts["shoulder_rotation"] + counts["shoulder_abduction"] + counts["shoulder_flexion"] <= 0.01 * len(q)
    out_e = q[rep.out_of_limit_frames, 3]
    assert (out_e[(out_e < HUMAN_ARM_LIMITS[3, 0]) | (out_e > HUMAN_ARM_LIMITS[3, 1])] > HUMAN_ARM_LIMITS[3, 1]).all()
    segs = segment(s["handR"][:, 2], "up", expected=10)
    demos = Demonstrations.from_segments(res.q, segs, res.joint_names, M=100, rate=100.0, quality=rep)
    assert len(demos.metadata["ik_quality"]) == 10


@pytest.mark.skipif(not (CMU / "02.asf").is_file(), reason=f"CMU data not found at {CMU}")
@pytest.mark.parametrize("take", ["02_05", "02_06", "02_10"])
def test_cmu_takes_are_continuous(take):
    from torchmove.data import read_amc

    arm = read_amc(CMU / "02.asf", CMU / f"{take}.amc")
    q = arm.q.numpy()
    assert arm.quality is not None and arm.quality.jumps.size == 0
    assert np.abs(np.diff(q, axis=0)).max() < 0.5
    d = arm.demonstrations(M=100)
    assert "ik_quality" in d.metadata


@pytest.mark.skipif(not (DHP / "S1_1_2.mat").is_file(), reason=f"DHP19 data not found at {DHP}")
@pytest.mark.parametrize("noise_mm", [0.0, 20.0])
def test_basis_fit_on_noisy_real_raises_does_not_warn(noise_mm):
    import warnings

    from torchmove.basis import PCABasis

    s = _dhp("S1_1_2")
    rng = np.random.default_rng(0)
    n = lambda x: x + noise_mm * rng.standard_normal(x.shape)  # noqa: E731
    pelvis = 0.5 * (s["hipL"] + s["hipR"])
    res = from_markers(n(s["shoulderR"]), n(s["elbowR"]), n(s["handR"]),
                       torso=(s["shoulderL"], s["shoulderR"], pelvis), scale=1e-3)
    assert res.quality.jumps.size == 0
    demos = Demonstrations.from_segments(res.q, segment(s["handR"][:, 2], "up", expected=10), res.joint_names,
                                         M=100, rate=100.0, quality=res.quality)
    for nc in (None, 4):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            b = PCABasis.fit(demos, n_components=nc)
        assert np.isfinite(b.metadata["fit_error_max"])
        assert b.metadata["smoothing_fit"] == (noise_mm > 0)
