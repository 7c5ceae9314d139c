"""Bad data inputs (issue 12): every malformed file or degenerate data set ends in a TorchmoveError
subclass whose message names the offending argument or field."""
from __future__ import annotations

import zipfile

import numpy as np
import pytest
import torch

from torchmove.basis import PCABasis
from torchmove.data import Demonstrations, load, read_amc, read_bvh, save, synthetic
from torchmove.errors import (DataFormatError, IncompatibleError, NonFiniteError, ParameterError, ShapeError,
                              TorchmoveError)

NAMES = ["a", "b"]
GOOD_CSV = "# torchmove-demonstrations 1\n# duration: 1.0\nexecution,sample,a,b\n0,0,0.1,0.2\n0,1,0.3,0.4\n"


def npz(path, **arrays):
    np.savez(path, **arrays)
    return path


def text(path, s, encoding="utf-8"):
    path.write_bytes(s.encode(encoding) if isinstance(s, str) else s)
    return path


# (id, writer(tmp_path) -> path, load kwargs, error class, regex the message must contain)
FILE_CASES = [
    ("csv-non-utf8", lambda d: text(d / "x.csv", b"execution,sample,a\n0,0,\xff\xfe\n"), {}, DataFormatError, "UTF-8"),
    ("csv-nul-bytes", lambda d: text(d / "x.csv", "execution,sample,a\n0,0,1\x00\n"), {}, DataFormatError, "NUL"),
    ("csv-junk-metadata", lambda d: text(d / "x.csv", "# metadata: {not json\n" + GOOD_CSV.split("\n", 2)[2]), {},
     DataFormatError, "metadata"),
    ("csv-metadata-not-object", lambda d: text(d / "x.csv", "# metadata: [1, 2]\nexecution,sample,a\n0,0,1\n0,1,2\n"),
     {}, DataFormatError, "metadata"),
    ("csv-junk-duration", lambda d: text(d / "x.csv", "# duration: soon\nexecution,sample,a\n0,0,1\n0,1,2\n"), {},
     DataFormatError, "duration"),
    ("csv-negative-duration", lambda d: text(d / "x.csv", "# duration: -2\nexecution,sample,a\n0,0,1\n0,1,2\n"), {},
     DataFormatError, "duration"),
    ("csv-bad-version", lambda d: text(d / "x.csv", "# torchmove-demonstrations v1\nexecution,sample,a\n0,0,1\n"), {},
     DataFormatError, "format_version"),
    ("csv-newer-version", lambda d: text(d / "x.csv", "# torchmove-demonstrations 9\nexecution,sample,a\n0,0,1\n"), {},
     DataFormatError, "format_version"),
    ("csv-truncated-row", lambda d: text(d / "x.csv", GOOD_CSV + "0,2,0.5\n"), {}, DataFormatError, "truncated"),
    ("csv-non-numeric", lambda d: text(d / "x.csv", GOOD_CSV + "0,2,abc,0.5\n"), {}, DataFormatError, "non-numeric"),
    ("csv-nan", lambda d: text(d / "x.csv", GOOD_CSV + "0,2,nan,0.5\n"), {}, DataFormatError, "NaN"),
    ("csv-inf", lambda d: text(d / "x.csv", GOOD_CSV + "0,2,inf,0.5\n"), {}, NonFiniteError, "q"),
    ("csv-empty", lambda d: text(d / "x.csv", ""), {}, DataFormatError, "no data"),
    ("csv-comments-only", lambda d: text(d / "x.csv", "# duration: 1\n# hello\n"), {}, DataFormatError, "no data"),
    ("csv-header-no-joints", lambda d: text(d / "x.csv", "execution,sample\n0,0\n"), {}, DataFormatError, "joint"),
    ("csv-plain-header-without-names", lambda d: text(d / "x.csv", "x,y\n1,2\n3,4\n"), {}, DataFormatError,
     "joint_names"),
    ("csv-plain-no-names", lambda d: text(d / "x.csv", "1,2\n3,4\n"), {}, ParameterError, "joint_names"),
    ("csv-plain-wrong-name-count", lambda d: text(d / "x.csv", "1,2\n3,4\n"), {"joint_names": ["a"]},
     IncompatibleError, "joint_names"),
    ("csv-plain-ragged", lambda d: text(d / "x.csv", "1,2\n3\n"), {"joint_names": NAMES}, DataFormatError, "line 2"),
    ("csv-plain-text-value", lambda d: text(d / "x.csv", "1,2\n3,x\n"), {"joint_names": NAMES}, DataFormatError,
     "column 2"),
    ("csv-names-disagree", lambda d: text(d / "x.csv", GOOD_CSV), {"joint_names": ["b", "a"]}, IncompatibleError,
     "joint_names"),
    ("csv-duration-disagrees", lambda d: text(d / "x.csv", GOOD_CSV), {"duration": 2.0}, IncompatibleError,
     "duration"),
    ("npz-not-a-zip", lambda d: text(d / "x.npz", b"this is not a zip file at all"), {}, DataFormatError, "NPZ"),
    ("npz-fake-zip-magic", lambda d: text(d / "x.npz", b"PK\x03\x04 truncated"), {}, DataFormatError, "NPZ"),
    ("npz-a-npy-file", lambda d: _npy_as_npz(d), {}, DataFormatError, "npy"),
    ("npz-no-q", lambda d: npz(d / "x.npz", a=np.zeros(3)), {}, DataFormatError, "'q'"),
    ("npz-string-q", lambda d: npz(d / "x.npz", q=np.array([["a", "b"], ["c", "d"]])), {"joint_names": NAMES},
     DataFormatError, "q has dtype"),
    ("npz-object-q", lambda d: npz(d / "x.npz", q=np.array([np.zeros(2), np.zeros(3)], dtype=object)),
     {"joint_names": NAMES}, DataFormatError, "pickled"),
    ("npz-1d-q", lambda d: npz(d / "x.npz", q=np.zeros(5)), {"joint_names": NAMES}, DataFormatError, "q has shape"),
    ("npz-4d-q", lambda d: npz(d / "x.npz", q=np.zeros((1, 2, 3, 2))), {"joint_names": NAMES}, DataFormatError,
     "q has shape"),
    ("npz-vector-duration", lambda d: npz(d / "x.npz", q=np.zeros((2, 5, 2)), duration=np.array([1.0, 2.0])),
     {"joint_names": NAMES}, DataFormatError, "duration"),
    ("npz-string-duration", lambda d: npz(d / "x.npz", q=np.zeros((2, 5, 2)), duration=np.array("1 s")),
     {"joint_names": NAMES}, DataFormatError, "duration"),
    ("npz-zero-duration", lambda d: npz(d / "x.npz", q=np.zeros((2, 5, 2)), duration=np.array(0.0)),
     {"joint_names": NAMES}, DataFormatError, "duration"),
    ("npz-vector-format-version", lambda d: npz(d / "x.npz", format_version=np.array([1, 1]), q=np.zeros((1, 2, 2)),
                                                lengths=np.array([2]), joint_names=np.array(NAMES),
                                                duration=np.array(1.0)), {}, DataFormatError, "format_version"),
    ("npz-float-format-version", lambda d: npz(d / "x.npz", format_version=np.array(1.5), q=np.zeros((1, 2, 2)),
                                               lengths=np.array([2]), joint_names=np.array(NAMES),
                                               duration=np.array(1.0)), {}, DataFormatError, "format_version"),
    ("npz-newer-version", lambda d: npz(d / "x.npz", format_version=np.array(7), q=np.zeros((1, 2, 2)),
                                        lengths=np.array([2]), joint_names=np.array(NAMES), duration=np.array(1.0)),
     {}, DataFormatError, "format_version"),
    ("npz-torchmove-missing-lengths", lambda d: npz(d / "x.npz", format_version=np.array(1), q=np.zeros((1, 2, 2)),
                                                    joint_names=np.array(NAMES), duration=np.array(1.0)), {},
     DataFormatError, "lengths"),
    ("npz-lengths-too-long", lambda d: npz(d / "x.npz", q=np.zeros((1, 2, 2)), lengths=np.array([5])),
     {"joint_names": NAMES}, DataFormatError, "lengths"),
    ("npz-lengths-float", lambda d: npz(d / "x.npz", q=np.zeros((1, 2, 2)), lengths=np.array([2.0])),
     {"joint_names": NAMES}, DataFormatError, "lengths"),
    ("npz-joint-names-count", lambda d: npz(d / "x.npz", q=np.zeros((1, 4, 2)), joint_names=np.array(["a"])), {},
     DataFormatError, "joint_names"),
    ("npz-joint-names-numbers", lambda d: npz(d / "x.npz", q=np.zeros((1, 4, 2)), joint_names=np.array([1, 2])), {},
     DataFormatError, "joint_names"),
    ("npz-metadata-not-json", lambda d: npz(d / "x.npz", q=np.zeros((1, 4, 2)), metadata_json=np.array("{x")),
     {"joint_names": NAMES}, DataFormatError, "metadata_json"),
    ("npz-nan", lambda d: npz(d / "x.npz", q=np.array([[[0.0, np.nan], [1.0, 1.0]]])), {"joint_names": NAMES},
     DataFormatError, "NaN"),
    ("npz-inf", lambda d: npz(d / "x.npz", q=np.array([[[0.0, np.inf], [1.0, 1.0]]])), {"joint_names": NAMES},
     NonFiniteError, "q"),
    ("npz-single-sample", lambda d: npz(d / "x.npz", q=np.zeros((1, 1, 2))), {"joint_names": NAMES}, ShapeError,
     "samples"),
    ("npz-robot-mismatch", lambda d: npz(d / "x.npz", q=np.zeros((1, 4, 2))), {"robot": "human_arm"},
     IncompatibleError, "joint"),
    ("missing-file", lambda d: d / "nope.npz", {}, DataFormatError, "does not exist"),
    ("a-directory", lambda d: d, {"format": "csv"}, DataFormatError, "does not exist"),
    ("unknown-format", lambda d: text(d / "x.txt", "1,2\n"), {}, ParameterError, "format"),
    ("format-not-a-string", lambda d: text(d / "x.csv", GOOD_CSV), {"format": 3}, ParameterError, "format"),
    ("duration-not-a-number", lambda d: text(d / "x.csv", GOOD_CSV.replace("# duration: 1.0\n", "")),
     {"duration": "long"}, ParameterError, "duration"),
]


def _npy_as_npz(d):
    p = d / "x.npz"
    with open(p, "wb") as fh:
        np.save(fh, np.zeros((2, 3, 2)))
    return p


@pytest.mark.parametrize("case", FILE_CASES, ids=[c[0] for c in FILE_CASES])
def test_bad_file(tmp_path, case):
    _, make, kw, cls, pattern = case
    path = make(tmp_path)
    with pytest.raises(cls, match=pattern) as info:
        load(path, **kw)
    assert isinstance(info.value, TorchmoveError)


def test_plain_files_load(tmp_path):
    q = np.random.default_rng(0).normal(size=(3, 20, 2))
    d = load(npz(tmp_path / "p.npz", q=q), joint_names=NAMES)
    assert len(d) == 3 and d.joint_names == NAMES and d.duration == 1.0
    np.testing.assert_array_equal(d.to_tensor().numpy(), q)
    d1 = load(npz(tmp_path / "one.npz", q=q[0]), joint_names="a,b", duration=2.0)
    assert len(d1) == 1 and d1.duration == 2.0
    p = tmp_path / "p.csv"
    p.write_text("a,b\n" + "\n".join(f"{float(x)!r},{float(y)!r}" for x, y in q[0]) + "\n")
    d2 = load(p, joint_names=NAMES)
    np.testing.assert_array_equal(d2.to_tensor().numpy()[0], q[0])
    p.write_text("\n".join(f"{float(x)!r},{float(y)!r}" for x, y in q[0]) + "\n")
    np.testing.assert_array_equal(load(p, joint_names=NAMES).to_tensor().numpy()[0], q[0])
    qa = np.zeros((2, 10, 4))
    qa[:, :, 0] = np.linspace(0, 1, 10)
    assert load(npz(tmp_path / "arm.npz", q=qa), robot="human_arm").joint_names[0] == "shoulder_abduction"


def test_save_to_missing_folder_or_unwritable(tmp_path):
    demos = synthetic("hand_raise", n=3, M=20)
    with pytest.raises(DataFormatError, match="folder"):
        save(demos, tmp_path / "missing" / "x.npz")
    with pytest.raises(DataFormatError, match="path"):
        save(demos, tmp_path, format="csv")        # a directory is not a writable file


# ---- degenerate data sets
DEGENERATE = [
    ("all-zero", lambda: torch.zeros(5, 20, 4, dtype=torch.float64), {}, DataFormatError, "no variance"),
    ("identical", lambda: torch.linspace(0, 1, 20, dtype=torch.float64)[None, :, None].repeat(6, 1, 3), {},
     DataFormatError, "no variance"),
    ("identical-fixed-components", lambda: torch.ones(5, 20, 2, dtype=torch.float64), {"n_components": 2},
     DataFormatError, "no variance"),
    ("one-demonstration", lambda: torch.randn(1, 20, 2, dtype=torch.float64), {}, ShapeError, "demonstration"),
    ("too-few-for-components", lambda: torch.randn(3, 20, 2, dtype=torch.float64), {"n_components": 4}, ShapeError,
     "n_components"),
    ("nan", lambda: torch.full((3, 20, 2), float("nan"), dtype=torch.float64), {}, NonFiniteError, "q"),
    ("string-array", lambda: np.array([["a"]]), {}, ShapeError, "q"),
]


@pytest.mark.parametrize("case", DEGENERATE, ids=[c[0] for c in DEGENERATE])
def test_degenerate_demonstrations_refused(case):
    _, make, kw, cls, pattern = case
    with pytest.raises(cls, match=pattern):
        PCABasis.fit(make(), **kw)


# ---- truncated / malformed motion-capture files
ASF_HEAD = """:version 1.10
:name x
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
"""


def _bvh(d, body):
    p = d / "x.bvh"
    p.write_text(body)
    return p


BVH_OK = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT RightArm
  {
    OFFSET -10 0 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT RightForeArm
    {
      OFFSET -28 0 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      JOINT RightHand
      {
        OFFSET -29 0 0
        CHANNELS 3 Zrotation Xrotation Yrotation
        End Site
        {
          OFFSET -5 0 0
        }
      }
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.01
""" + "0 0 0 0 0 0 0 0 0 10 0 0 0 0 0\n" * 2

BVH_CASES = [
    ("bvh-truncated-motion", BVH_OK.rsplit("\n", 2)[0] + "\n"),
    ("bvh-truncated-hierarchy", BVH_OK[:200]),
    ("bvh-empty", ""),
    ("bvh-frames-not-number", BVH_OK.replace("Frames: 2", "Frames: two")),
    ("bvh-nan-value", BVH_OK.replace("0 0 0 0 0 0 0 0 0 10", "0 0 0 0 0 0 0 0 0 nan", 1)),
]


@pytest.mark.parametrize("case", BVH_CASES, ids=[c[0] for c in BVH_CASES])
def test_bad_bvh(tmp_path, case):
    with pytest.raises(TorchmoveError) as info:
        read_bvh(_bvh(tmp_path, case[1]), scale=0.01)
    assert isinstance(info.value, (DataFormatError, NonFiniteError)), info.value
    assert "bvh" in str(info.value).lower() or "line" in str(info.value).lower() or "frame" in str(info.value).lower()


def test_bad_asf_amc(tmp_path):
    asf = tmp_path / "x.asf"
    asf.write_text(ASF_HEAD + "begin\n  id 1\n  name rhumerus\n  direction 1 0")   # truncated mid-bone
    amc = tmp_path / "x.amc"
    amc.write_text(":FULLY-SPECIFIED\n:DEGREES\n1\nroot 0 0\n")
    with pytest.raises(DataFormatError, match=r"x\.asf"):
        read_amc(asf, amc)
    asf.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(DataFormatError):
        read_amc(asf, amc)
    with pytest.raises(DataFormatError, match="nope"):
        read_amc(tmp_path / "nope.asf", amc)
