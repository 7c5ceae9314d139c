"""Tests of the BVH reader torchmove.data.read_bvh (hand-written BVH files)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from torchmove.data import read_bvh
from torchmove.data.bvh import bvh_fk, parse_bvh
from torchmove.errors import DataFormatError

# y up, z forward, x the character's left; centimetres
TINY = """HIERARCHY
ROOT Hips
{
  OFFSET 0 90 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Spine
  {
    OFFSET 0 40 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT LeftArm
    {
      OFFSET 15 0 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      End Site
      {
        OFFSET 0 -28 0
      }
    }
    JOINT RightArm
    {
      OFFSET -15 0 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      JOINT RightForeArm
      {
        OFFSET 0 -28 0
        CHANNELS 3 Zrotation Xrotation Yrotation
        JOINT RightHand
        {
          OFFSET 0 -29 0
          CHANNELS 3 Zrotation Xrotation Yrotation
          End Site
          {
            OFFSET 0 -8 0
          }
        }
      }
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.01
0 90 0 0 0 0  0 0 0  0 0 0  0 0 0  0 -60 0  0 0 0
10 90 5 0 0 0  0 0 0  0 0 0  -90 0 0  0 -60 0  0 0 0
-20 91 3 0 0 90  0 0 0  0 0 0  0 -45 0  0 -60 0  0 0 0
"""


@pytest.fixture
def tiny(tmp_path):
    p = tmp_path / "tiny.bvh"
    p.write_text(TINY)
    return p


def test_tiny_bvh_angles_by_reasoning(tiny):
    r = read_bvh(tiny, scale=0.01)
    q = r.q.numpy()
    # frame 1: arm down, forearm bent forward 60 deg; frame 2: abduction pi/2; frame 3: body turned 90 deg
    # about the vertical (the torso frame removes it), upper arm flexed forward 45 deg
    np.testing.assert_allclose(q[0], [0, 0, 0, np.pi / 3], atol=1e-12)
    np.testing.assert_allclose(q[1], [np.pi / 2, 0, 0, np.pi / 3], atol=1e-12)
    np.testing.assert_allclose(q[2], [0, np.pi / 4, 0, np.pi / 3], atol=1e-12)
    assert r.rate == pytest.approx(100.0) and r.upper_arm == pytest.approx(0.28) and r.forearm == pytest.approx(0.29)
    # without the torso joints the fixed y-up frame is used: frames 1-2 agree, frame 3 sees the turn
    r2 = read_bvh(tiny, scale=0.01, torso=None)
    np.testing.assert_allclose(r2.q.numpy()[:2], q[:2], atol=1e-12)


TINY_LEFT = """HIERARCHY
ROOT Hips
{
  OFFSET 0 90 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Spine
  {
    OFFSET 0 40 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT LeftArm
    {
      OFFSET 15 0 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      JOINT LeftForeArm
      {
        OFFSET 0 -28 0
        CHANNELS 3 Zrotation Xrotation Yrotation
        JOINT LeftHand
        {
          OFFSET 0 -29 0
          CHANNELS 3 Zrotation Xrotation Yrotation
          End Site
          {
            OFFSET 0 -8 0
          }
        }
      }
    }
    JOINT RightArm
    {
      OFFSET -15 0 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      End Site
      {
        OFFSET 0 -28 0
      }
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.01
0 90 0 0 0 0  0 0 0  0 0 0  0 -60 0  0 0 0  0 0 0
10 90 5 0 0 0  0 0 0  90 0 0  0 -60 0  0 0 0  0 0 0
-20 91 3 0 0 90  0 0 0  0 -45 0  0 -60 0  0 0 0  0 0 0
"""


def test_left_arm_mirrored(tmp_path):
    p = tmp_path / "left.bvh"
    p.write_text(TINY_LEFT)
    assert list(parse_bvh(p).joints) == ["Hips", "Spine", "LeftArm", "LeftForeArm", "LeftHand", "RightArm"]
    r = read_bvh(p, joints=("LeftArm", "LeftForeArm", "LeftHand"), scale=0.01, mirror=True)
    q = r.q.numpy()
    np.testing.assert_allclose(q[0], [0, 0, 0, np.pi / 3], atol=1e-12)
    np.testing.assert_allclose(q[1], [np.pi / 2, 0, 0, np.pi / 3], atol=1e-12)  # left arm raised sideways
    np.testing.assert_allclose(q[2], [0, np.pi / 4, 0, np.pi / 3], atol=1e-12)


ORDERS = ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"]


@pytest.mark.parametrize("seed", range(4))
def test_fk_any_channel_order_matches_scipy(tmp_path, seed):
    rng = np.random.default_rng(seed)
    orders = [ORDERS[i] for i in rng.integers(0, 6, 4)]
    offs = rng.normal(0, 10, (4, 3))
    T = 5
    ang = rng.uniform(-180, 180, (T, 4, 3))
    root_pos = rng.normal(0, 50, (T, 3))
    names = ["A", "B", "C", "D"]
    lines = ["HIERARCHY"]
    ind = ""
    for k, (n, o, off) in enumerate(zip(names, orders, offs)):
        lines.append(f"{ind}{'ROOT' if k == 0 else 'JOINT'} {n}")
        lines.append(f"{ind}{{")
        lines.append(f"{ind}  OFFSET {off[0]} {off[1]} {off[2]}")
        ch = " ".join(f"{c}rotation" for c in o)
        lines.append(f"{ind}  CHANNELS {6 if k == 0 else 3} " + ("Xposition Yposition Zposition " if k == 0 else "") + ch)
        ind += "  "
    lines.append(f"{ind}End Site\n{ind}{{\n{ind}  OFFSET 0 1 0\n{ind}}}")
    for k in range(4):
        ind = ind[:-2]
        lines.append(f"{ind}}}")
    lines += ["MOTION", f"Frames: {T}", "Frame Time: 0.008333"]
    for t in range(T):
        lines.append(" ".join(str(v) for v in [*root_pos[t], *ang[t].ravel()]))
    p = tmp_path / "rand.bvh"
    p.write_text("\n".join(lines) + "\n")
    P = bvh_fk(parse_bvh(p))
    for t in range(T):
        G = np.eye(3)
        pos = root_pos[t]
        ref = {}
        for k, n in enumerate(names):
            if k > 0:
                pos = pos + G @ offs[k]
            R = Rotation.from_euler(orders[k], ang[t, k], degrees=True).as_matrix()  # intrinsic = product in order
            G = G @ R
            ref[n] = pos
        for n in names:
            np.testing.assert_allclose(P[n][t], ref[n], atol=1e-9)


# ------------------------------------------------------------------ bad input
def test_missing_file(tmp_path):
    with pytest.raises(DataFormatError, match="does not exist"):
        read_bvh(tmp_path / "none.bvh")


def test_truncated_motion(tiny):
    tiny.write_text(TINY.rsplit("\n", 2)[0] + "\n")  # last frame missing
    with pytest.raises(DataFormatError, match="truncated"):
        read_bvh(tiny, scale=0.01)
    tiny.write_text(TINY[:-20])  # last row cut in the middle
    with pytest.raises(DataFormatError, match="values; expected 21"):
        read_bvh(tiny, scale=0.01)
    tiny.write_text(TINY.split("MOTION")[0])
    with pytest.raises(DataFormatError, match="MOTION"):
        read_bvh(tiny, scale=0.01)


def test_truncated_hierarchy(tiny):
    tiny.write_text(TINY.split("MOTION")[0].rsplit("}", 3)[0] + "\nMOTION\nFrames: 0\nFrame Time: 0.01\n")
    with pytest.raises(DataFormatError, match="unbalanced"):
        read_bvh(tiny, scale=0.01)


def test_malformed(tiny):
    tiny.write_text(TINY.replace("CHANNELS 3 Zrotation Xrotation Yrotation\n    JOINT LeftArm",
                                 "CHANNELS 3 Zrotation Xrotation Wrotation\n    JOINT LeftArm"))
    with pytest.raises(DataFormatError, match="CHANNELS"):
        read_bvh(tiny, scale=0.01)
    tiny.write_text(TINY.replace("OFFSET 0 40 0", "OFFSET 0 forty 0"))
    with pytest.raises(DataFormatError, match="non-numeric"):
        read_bvh(tiny, scale=0.01)
    tiny.write_text(TINY.replace("Frame Time: 0.01", "Frame Time: -1"))
    with pytest.raises(DataFormatError, match="Frame Time"):
        read_bvh(tiny, scale=0.01)
    tiny.write_text(TINY.replace("-20 91 3", "-20 nan 3"))
    with pytest.raises(DataFormatError):
        read_bvh(tiny, scale=0.01)
    tiny.write_text("just text\n")
    with pytest.raises(DataFormatError, match="HIERARCHY"):
        read_bvh(tiny)


def test_missing_joints(tiny):
    with pytest.raises(DataFormatError, match="RightShoulder.*it has"):
        read_bvh(tiny, joints=("RightShoulder", "RightForeArm", "RightHand"))
    with pytest.raises(DataFormatError, match="chain"):
        read_bvh(tiny, joints=("Spine", "RightForeArm", "RightHand"), scale=0.01)


def test_units_hint(tiny):
    with pytest.raises(DataFormatError, match="centimetres"):
        read_bvh(tiny)  # forgot scale=0.01: a 57 m arm
