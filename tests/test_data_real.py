"""Real-data acceptance tests of issue 6 (DHP19 Vicon raises and curls, pbdlib letters).

The recordings live outside the repository (``../shared/data`` from the repo root, or ``$TORCHMOVE_DATA``);
each test skips with a clear reason when they are absent. The CMU ASF/AMC checks are in test_data_amc.py.
"""
from __future__ import annotations

import os
import pathlib

import numpy as np
import pytest
import torch

from torchmove.data import Demonstrations, from_markers, segment
from torchmove.data.ik import arm_fk, from_hand_path
from torchmove.errors import DataFormatError

REPO = pathlib.Path(__file__).resolve().parents[1]


def data_dir() -> pathlib.Path:
    env = os.environ.get("TORCHMOVE_DATA")
    return pathlib.Path(env) if env else REPO.parent / "shared" / "data"


DHP = data_dir() / "dhp19_vicon"
LETTERS = data_dir() / "pbdlib_2Dletters"
needs_dhp = pytest.mark.skipif(not (DHP / "S1_1_2.mat").is_file(),
                               reason=f"DHP19 Vicon data not found at {DHP} (set TORCHMOVE_DATA)")
needs_letters = pytest.mark.skipif(not (LETTERS / "S.mat").is_file(),
                                   reason=f"pbdlib 2Dletters not found at {LETTERS} (set TORCHMOVE_DATA)")

RATE = 100.0  # DHP19 Vicon, Hz


def _markers(name):
    from scipy.io import loadmat

    s = loadmat(DHP / f"{name}.mat")["XYZPOS"][0, 0]
    return {k: np.asarray(s[k], dtype=np.float64) for k in s.dtype.names}


def _raises_from(name, mode="up"):
    """A DHP19 take -> IK (body frame from the torso markers, mm -> m) -> segmented Demonstrations (M = 100)."""
    s = _markers(name)
    pelvis = 0.5 * (s["hipL"] + s["hipR"])
    ik = from_markers(s["shoulderR"], s["elbowR"], s["handR"], torso=(s["shoulderL"], s["shoulderR"], pelvis),
                      scale=1e-3)
    segs = segment(s["handR"][:, 2], mode, expected=10)
    demos = Demonstrations.from_segments(ik.q, segs, ik.joint_names, M=100, rate=RATE,
                                         metadata={"source": f"DHP19 {name}"})
    return demos, ik, segs, s


@pytest.fixture(scope="module")
def dhp():
    if not (DHP / "S1_1_2.mat").is_file():
        pytest.skip(f"DHP19 Vicon data not found at {DHP}")
    return {"raises": _raises_from("S1_1_2"), "curls": _raises_from("S1_1_6")}


def _primitive_api():
    import torchmove as tm

    return tm.MovementPrimitive, tm.robots.load("human_arm")


# Regularised covariances: with 9 training raises of ~20 frames per state a full 6-D covariance is
# over-confident; min_covar = 0.05 (features are normalised by the reach, velocities ~1-3 /s) keeps it honest.
HMM_KW = {"min_covar": 0.05}


@needs_dhp
def test_dhp19_segmentation_and_ik(dhp):
    demos, ik, segs, s = dhp["raises"]
    assert len(demos) == 10 and demos.M == 100 and len(segs) == 10
    # each raise: hand from low (near the hip) to overhead, 0.6-1.2 s
    h = s["handR"][:, 2] * 1e-3
    sh = s["shoulderR"][:, 2] * 1e-3
    for a, b in segs:
        assert h[a] < sh[a] - 0.45 and h[b - 1] > sh[b - 1] + 0.25
        assert 0.6 < (b - a) / RATE < 1.2
    # measured segment lengths of the markers (m), plausible and stable
    assert 0.25 < ik.upper_arm < 0.4 and 0.25 < ik.forearm < 0.4
    assert float(ik.upper_arm_lengths.std()) < 0.03
    q = demos.to_tensor()
    # abduction rises by > 1.3 rad in every raise; continuous angles (no wrap jumps)
    assert ((q[:, -1, 0] - q[:, 0, 0]) > 1.3).all()
    assert ik.q.diff(dim=0).abs().max() < 0.2
    # the body-frame arm directions are reproduced by FK of the angles
    el, ha = arm_fk(ik.q, ik.upper_arm_lengths, ik.forearm_lengths)
    from torchmove.data.ik import body_frame

    B = body_frame(s["shoulderL"], s["shoulderR"], 0.5 * (s["hipL"] + s["hipR"]))
    e_meas = np.einsum("tij,tj->ti", B, (s["elbowR"] - s["shoulderR"]) * 1e-3)
    h_meas = np.einsum("tij,tj->ti", B, (s["handR"] - s["shoulderR"]) * 1e-3)
    # exactly up to the smoothing of the humeral rotation (Vicon markers slide: ~0.2 mm median, < 5 mm)
    np.testing.assert_allclose(el.numpy(), e_meas, atol=1e-9)
    assert np.abs(ha.numpy() - h_meas).max() < 5e-3 and np.median(np.abs(ha.numpy() - h_meas)) < 1e-3


@needs_dhp
def test_dhp19_leave_one_out_primitive(dhp):
    MP, robot = _primitive_api()
    raises = dhp["raises"][0]
    held, rev, train_min, train_max = [], [], [], []
    for i, train, test in raises.leave_one_out():
        prim = MP.learn(train, robot, n_states=5, hmm_kwargs=HMM_KW)
        with torch.no_grad():
            tl = prim.training_log_likelihood
            held.append(float(prim.log_likelihood(test.to_tensor(), robot)[0]))
            rev.append(float(prim.log_likelihood(test.reversed().to_tensor(), robot)[0]))
        train_min.append(float(tl.min()))
        train_max.append(float(tl.max()))
    held, rev, lo, hi = map(np.array, (held, rev, train_min, train_max))
    width = hi - lo
    # measured (float64, CPU): held-out 2..149, training ranges ~[35..65, 151..161], reversed <= -4575
    # every held-out raise lies within the range of its training raises, allowing a generalisation gap of
    # one range width below the training minimum (9 training raises); most lie strictly inside
    assert (held >= lo - width).all(), (held, lo, hi)
    assert (held <= hi + width).all()
    assert ((held >= lo) & (held <= hi)).sum() >= 8, (held, lo, hi)
    # far above the same raise played backwards
    assert (held - rev > 20 * width).all(), (held, rev)


@needs_dhp
def test_dhp19_bicep_curls_score_far_below_raises(dhp):
    MP, robot = _primitive_api()
    raises, curls = dhp["raises"][0], dhp["curls"][0]
    assert len(curls) == 10
    prim = MP.learn(raises, robot, n_states=5, hmm_kwargs=HMM_KW)
    with torch.no_grad():
        tl = prim.training_log_likelihood
        lc = prim.log_likelihood(curls.to_tensor(), robot)
    width = float(tl.max() - tl.min())
    # measured: raises [38.9, 155.8], curls [-1462, -892]
    assert float(lc.max()) < float(tl.min()) - 5 * width, (lc, tl)


@needs_dhp
def test_dhp19_nan_gaps(dhp):
    s = _markers("S1_1_2")
    el = s["elbowR"].copy()
    el[500:506] = np.nan  # 60 ms: filled
    res = from_markers(s["shoulderR"], el, s["handR"], scale=1e-3, max_gap=10)
    assert res.filled["elbow"].tolist() == list(range(500, 506)) and torch.isfinite(res.q).all()
    el[900:960] = np.nan  # 0.6 s: refused
    with pytest.raises(DataFormatError, match="frames 900-959"):
        from_markers(s["shoulderR"], el, s["handR"], scale=1e-3, max_gap=10)
    with pytest.raises(DataFormatError, match="millimetres"):
        from_markers(s["shoulderR"], s["elbowR"], s["handR"])  # forgot scale=1e-3


# ---------------------------------------------------------------------------------------------- letters
def _letter(L, depth=0.35, centre=(-0.05, -0.10), size=0.012):
    """pbdlib letter L (N demos, 200 samples, ~+-9 units) on the vertical plane x = depth in front of the
    shoulder (letter x -> the subject's right, -y; letter y -> up), ``size`` m per unit, then IK."""
    from scipy.io import loadmat

    d = loadmat(LETTERS / f"{L}.mat")["demos"][0]
    P = np.stack([d[k]["pos"][0, 0].T for k in range(len(d))])  # (N, 200, 2)
    hand = np.stack([np.full(P.shape[:2], depth), centre[0] - size * P[..., 0], centre[1] + size * P[..., 1]], -1)
    ik = from_hand_path(hand)
    return Demonstrations(ik.q, ik.joint_names, duration=2.0, metadata={"letter": L}).resample(100), hand


@needs_letters
def test_letters_on_a_plane_ik_round_trip():
    demos, hand = _letter("S")
    assert len(demos) >= 10 and demos.M == 100
    q200 = from_hand_path(hand).q
    _, h = arm_fk(q200, 0.28, 0.29)
    np.testing.assert_allclose(h.numpy(), hand, atol=1e-9)  # the hand is on the plane
    assert q200.diff(dim=1).abs().max() < 0.1


@needs_letters
def test_letters_hmm_separates_S_from_Z():
    import torchmove as tm

    robot = tm.robots.load("human_arm")
    HMM = tm.GaussianHMM
    S, _ = _letter("S")
    Z, _ = _letter("Z")
    for A, B in ((S, Z), (Z, S)):
        train, test = A.split(0.6, seed=0)
        feats = robot.task_features(train.to_tensor(), train.duration)
        hmm = HMM(7, 6, min_covar=1e-3).fit(feats)
        with torch.no_grad():
            own = hmm.log_prob(robot.task_features(test.to_tensor(), test.duration))
            other = hmm.log_prob(robot.task_features(B.to_tensor(), B.duration))
        # measured: S held-out [1077, 1131] vs Z [-1244, -896]; Z held-out [1072, 1153] vs S [-3690, -1983]
        assert float(own.min()) > float(other.max()), (own, other)
