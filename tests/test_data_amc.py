"""Tests of the CMU ASF/AMC reader torchmove.data.read_amc."""
from __future__ import annotations

import os
import pathlib

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from torchmove.data import read_amc
from torchmove.data.amc import asf_fk, parse_amc, read_asf
from torchmove.errors import DataFormatError, ParameterError

REPO = pathlib.Path(__file__).resolve().parents[1]


def data_dir() -> pathlib.Path:
    env = os.environ.get("TORCHMOVE_DATA")
    return pathlib.Path(env) if env else REPO.parent / "shared" / "data"


CMU = data_dir() / "cmu_amc"
needs_cmu = pytest.mark.skipif(not (CMU / "02.asf").is_file(),
                               reason=f"CMU mocap data not found at {CMU} (set TORCHMOVE_DATA)")

# ---------------------------------------------------------------------------- a tiny hand-written skeleton
MINI_ASF = """# tiny CMU-style skeleton: x left, y up, z forward
:version 1.10
:name MINI
:units
  mass 1.0
  length 0.45
  angle deg
:root
   order TX TY TZ RX RY RZ
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
  begin
     id 1
     name thorax
     direction 0 1 0
     length 10
     axis 0 0 0 XYZ
    dof rx ry rz
  end
  begin
     id 2
     name lclavicle
     direction 1 0 0
     length 3
     axis 0 0 0 XYZ
  end
  begin
     id 3
     name rclavicle
     direction -1 0 0
     length 3
     axis 0 0 0 XYZ
  end
  begin
     id 4
     name rhumerus
     direction 0 -1 0
     length 5
     axis 0 0 0 XYZ
    dof rx ry rz
  end
  begin
     id 5
     name rradius
     direction 0 -1 0
     length 4
     axis 0 0 0 XYZ
    dof rx
  end
:hierarchy
  begin
    root thorax
    thorax lclavicle rclavicle
    rclavicle rhumerus
    rhumerus rradius
  end
"""

MINI_AMC = """:FULLY-SPECIFIED
:DEGREES
1
root 1 2 3 0 0 0
thorax 0 0 0
rhumerus 0 0 0
rradius -60
2
root 1 2 3 0 0 0
thorax 0 0 0
rhumerus 0 0 -90
rradius -60
3
root -5 2 7 0 90 0
thorax 0 0 0
rhumerus -45 0 0
rradius -60
"""


@pytest.fixture
def mini(tmp_path):
    a = tmp_path / "mini.asf"
    m = tmp_path / "mini.amc"
    a.write_text(MINI_ASF)
    m.write_text(MINI_AMC)
    return a, m


def test_mini_skeleton_angles_by_reasoning(mini):
    r = read_amc(*mini)
    q = r.q.numpy()
    # frame 1: arm hanging, forearm bent forward 60 deg;  frame 2: upper arm out to the right (abduction pi/2),
    # forearm forward and out;  frame 3: subject turned 90 deg about the vertical (torso frame removes it),
    # upper arm flexed forward 45 deg
    np.testing.assert_allclose(q[0], [0, 0, 0, np.pi / 3], atol=1e-12)
    np.testing.assert_allclose(q[1], [np.pi / 2, 0, 0, np.pi / 3], atol=1e-12)
    np.testing.assert_allclose(q[2], [0, np.pi / 4, 0, np.pi / 3], atol=1e-12)
    inch = 0.0254 / 0.45
    assert r.upper_arm == pytest.approx(5 * inch) and r.forearm == pytest.approx(4 * inch)
    assert r.rate == 120.0 and r.frames.tolist() == [1, 2, 3] and r.duration == pytest.approx(2 / 120)
    np.testing.assert_allclose(r.positions["shoulder"][0], np.array([-3, 10, 0]) * inch + np.array([1, 2, 3]) * inch)
    d = r.demonstrations()
    assert len(d) == 1 and d.lengths.tolist() == [3]


def test_mini_left_arm_is_mirrored(tmp_path):
    # left arm: lhumerus/lradius under lclavicle
    asf = MINI_ASF.replace("rhumerus", "lhumerus").replace("rradius", "lradius").replace(
        "rclavicle lhumerus", "lclavicle lhumerus")
    amc = MINI_AMC.replace("rhumerus 0 0 -90", "lhumerus 0 0 90").replace("rhumerus", "lhumerus").replace(
        "rradius", "lradius")
    (tmp_path / "l.asf").write_text(asf)
    (tmp_path / "l.amc").write_text(amc)
    q = read_amc(tmp_path / "l.asf", tmp_path / "l.amc", arm="left").q.numpy()
    np.testing.assert_allclose(q[1], [np.pi / 2, 0, 0, np.pi / 3], atol=1e-12)  # abduction of the left arm
    np.testing.assert_allclose(q[2], [0, np.pi / 4, 0, np.pi / 3], atol=1e-12)


# ---------------------------------------------------------------------------- real CMU subject 02
# frame 1 of 02_05.amc and the bones of 02.asf on the path root -> rradius, copied from the files by hand
F1 = {
    "root": [9.62745, 17.7973, -1.03923, -6.37909, -22.4014, 3.49382],
    "lowerback": [5.60025, 1.12798, -0.0431347],
    "upperback": [2.77139, 1.49305, 0.791281],
    "thorax": [-0.311801, 0.736113, 0.749946],
    "lclavicle": [-5.42682e-014, 8.74653e-015],  # ry rz
    "rclavicle": [-5.42682e-014, 8.74653e-015],  # ry rz
    "rhumerus": [-26.2308, 10.8446, -85.4595],
    "rradius": [32.4455],
}
BONES = {  # direction, length, axis (XYZ, degrees)
    "lowerback": ([0.00952301, 0.997604, -0.0685217], 2.05943, [0, 0, 0]),
    "upperback": ([0.00494399, 0.999577, -0.0286701], 2.06523, [0, 0, 0]),
    "thorax": ([0.000729686, 0.999992, 0.00388603], 2.06807, [0, 0, 0]),
    "rclavicle": ([-0.973174, 0.211421, -0.0907389], 3.59444, [0, 0, 0]),
    "lclavicle": ([0.967826, 0.247107, -0.0474446], 3.6598, [0, 0, 0]),
    "rhumerus": ([-1, -4.48964e-011, 1.56311e-027], 5.02649, [180, 30, 90]),
    "rradius": ([-1, -4.48948e-011, 2.01724e-026], 3.36431, [180, 30, 90]),
}


def hand_fk_frame1():
    """Independent evaluation with scipy: C = R(axis, extrinsic xyz), M = R(dofs, extrinsic, dof order)."""
    def E(order, ang):
        return Rotation.from_euler(order, ang, degrees=True).as_matrix()

    G_root = E("xyz", F1["root"][3:])
    p_root = np.array(F1["root"][:3])
    out = {}

    def step(Gp, pp, bone, M):
        d, L, ax = BONES[bone]
        C = E("xyz", ax)
        G = Gp @ C @ M @ C.T
        return G, pp + L * G @ np.array(d)

    G1, p1 = step(G_root, p_root, "lowerback", E("xyz", F1["lowerback"]))
    G2, p2 = step(G1, p1, "upperback", E("xyz", F1["upperback"]))
    G3, p3 = step(G2, p2, "thorax", E("xyz", F1["thorax"]))
    G4, p4 = step(G3, p3, "rclavicle", E("yz", F1["rclavicle"]))
    _, pl = step(G3, p3, "lclavicle", E("yz", F1["lclavicle"]))
    G5, p5 = step(G4, p4, "rhumerus", E("xyz", F1["rhumerus"]))
    G6, p6 = step(G5, p5, "rradius", E("x", F1["rradius"]))
    return {"root": p_root, "rclavicle": p4, "lclavicle": pl, "rhumerus": p5, "rradius": p6}


@needs_cmu
def test_cmu_fk_matches_hand_computed_frame():
    sk = read_asf(CMU / "02.asf")
    assert sk.unit_m == pytest.approx(0.0254 / 0.45)
    frames, motion, deg = parse_amc(CMU / "02_05.amc", sk)
    assert deg and frames[0] == 1 and len(frames) == 1854
    P, _ = asf_fk(sk, {k: v[:1] for k, v in motion.items()}, deg)
    ref = hand_fk_frame1()
    for bone, p in ref.items():
        np.testing.assert_allclose(P[bone][0], p, atol=1e-9, err_msg=bone)
    # and through read_amc (metres)
    r = read_amc(CMU / "02.asf", CMU / "02_05.amc")
    u = 0.0254 / 0.45
    np.testing.assert_allclose(r.positions["shoulder"][0], ref["rclavicle"] * u, atol=1e-9)
    np.testing.assert_allclose(r.positions["elbow"][0], ref["rhumerus"] * u, atol=1e-9)
    np.testing.assert_allclose(r.positions["hand"][0], ref["rradius"] * u, atol=1e-9)


@needs_cmu
@pytest.mark.parametrize("take", ["02_05", "02_06", "02_10"])
def test_cmu_right_arm_angles(take):
    r = read_amc(CMU / "02.asf", CMU / f"{take}.amc")
    q = r.q.numpy()
    assert q.shape[1] == 4 and np.isfinite(q).all()
    # bone lengths of the skeleton, in metres
    assert r.upper_arm == pytest.approx(5.02649 * 0.0254 / 0.45) and r.forearm == pytest.approx(3.36431 * 0.0254 / 0.45)
    L = np.linalg.norm(r.positions["elbow"] - r.positions["shoulder"], axis=1)
    np.testing.assert_allclose(L, r.upper_arm, rtol=1e-12)
    # rhumerus and rradius share the bone axis: the elbow flexion is the rradius angle (rx, degrees)
    np.testing.assert_allclose(q[:, 3], np.deg2rad(np.abs(r.raw["rradius"][:, 0])), atol=1e-9)
    # continuous (no wrap or branch jumps) at 120 Hz
    assert np.abs(np.diff(q, axis=0)).max() < 0.35
    # FK of the angles reproduces the measured arm directions in the body frame
    from torchmove.data.ik import arm_fk, body_frame

    el, ha = arm_fk(r.q, r.upper_arm, r.forearm)
    B = body_frame(r.positions["left_shoulder"], r.positions["right_shoulder"], r.positions["pelvis"])
    e_meas = np.einsum("tij,tj->ti", B, r.positions["elbow"] - r.positions["shoulder"])
    h_meas = np.einsum("tij,tj->ti", B, r.positions["hand"] - r.positions["shoulder"])
    np.testing.assert_allclose(el.numpy(), e_meas, atol=1e-9)
    np.testing.assert_allclose(ha.numpy(), h_meas, atol=1e-6)  # straight-arm frames interpolate r
    # at rest at the start: the arm hangs down
    assert q[0, 0] < 0.4 and abs(q[0, 1]) < 0.4


# ---------------------------------------------------------------------------- bad input
def test_missing_files(mini, tmp_path):
    a, m = mini
    with pytest.raises(DataFormatError, match="ASF file"):
        read_amc(tmp_path / "none.asf", m)
    with pytest.raises(DataFormatError, match="AMC file"):
        read_amc(a, tmp_path / "none.amc")


def test_truncated_amc(mini):
    a, m = mini
    text = MINI_AMC.rsplit("\n", 3)[0] + "\n"  # the last frame lost its last bone lines
    m.write_text(text)
    with pytest.raises(DataFormatError, match="frame 3.*lacks bones.*truncated"):
        read_amc(a, m)


def test_truncated_line_in_amc(mini):
    a, m = mini
    m.write_text(MINI_AMC.replace("rhumerus 0 0 -90", "rhumerus 0 0"))
    with pytest.raises(DataFormatError, match="rhumerus has 2 values; expected 3"):
        read_amc(a, m)


def test_malformed_amc(mini):
    a, m = mini
    m.write_text(MINI_AMC.replace("rradius -60\n2", "rradius abc\n2"))
    with pytest.raises(DataFormatError, match="non-numeric"):
        read_amc(a, m)
    m.write_text(MINI_AMC.replace("thorax 0 0 0\nrhumerus 0 0 -90", "spine 0 0 0\nrhumerus 0 0 -90"))
    with pytest.raises(DataFormatError, match="'spine' is not in the skeleton"):
        read_amc(a, m)
    m.write_text("root 0 0 0 0 0 0\n")
    with pytest.raises(DataFormatError, match="before the first frame"):
        read_amc(a, m)
    m.write_text(":FULLY-SPECIFIED\n:DEGREES\n")
    with pytest.raises(DataFormatError, match="no frames"):
        read_amc(a, m)
    m.write_text(MINI_AMC.replace("\n2\n", "\n1\n"))
    with pytest.raises(DataFormatError, match="increasing"):
        read_amc(a, m)


def test_malformed_asf(mini):
    a, m = mini
    a.write_text(MINI_ASF.split(":hierarchy")[0])
    with pytest.raises(DataFormatError, match="hierarchy"):
        read_amc(a, m)
    a.write_text(MINI_ASF.replace("     length 5\n", ""))
    with pytest.raises(DataFormatError, match="no 'length'"):
        read_amc(a, m)
    a.write_text(MINI_ASF.replace("rclavicle rhumerus", "rclav rhumerus"))
    with pytest.raises(DataFormatError, match="'rclav' is not a bone"):
        read_amc(a, m)
    a.write_text(MINI_ASF.rsplit("  begin\n     id 5", 1)[0])
    with pytest.raises(DataFormatError):
        read_amc(a, m)


def test_skeleton_without_arm(mini, tmp_path):
    a, m = mini
    a.write_text(MINI_ASF.replace("rradius", "rforearm"))
    with pytest.raises(DataFormatError, match="rradius"):
        read_amc(a, m)


def test_bad_arm_argument(mini):
    with pytest.raises(ParameterError):
        read_amc(*mini, arm="middle")
    with pytest.raises(ParameterError):
        read_amc(*mini, rate=0)


@needs_cmu
def test_cmu_left_arm_mirrored():
    r = read_amc(CMU / "02.asf", CMU / "02_06.amc", arm="left")
    q = r.q.numpy()
    assert r.upper_arm == pytest.approx(4.86513 * 0.0254 / 0.45)
    np.testing.assert_allclose(q[:, 3], np.deg2rad(np.abs(r.raw["lradius"][:, 0])), atol=1e-9)
    assert np.abs(np.diff(q, axis=0)).max() < 0.35
    assert q[0, 0] < 0.4 and abs(q[0, 1]) < 0.4  # hanging at rest, as the right arm
