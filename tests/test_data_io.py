"""Tests of torchmove.data.load / save (CSV, NPZ)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchmove.data import Demonstrations, load, save, synthetic
from torchmove.errors import DataFormatError, NonFiniteError, ParameterError, ShapeError


@pytest.mark.parametrize("ext", ["csv", "npz"])
def test_round_trip_exact(tmp_path, ext):
    d = synthetic("hand_raise", n=4, M=30, duration=1.7)
    p = save(d, tmp_path / f"d.{ext}")
    e = load(p)
    assert e.joint_names == d.joint_names and e.duration == 1.7 and not e.is_ragged
    assert torch.equal(e.to_tensor(), d.to_tensor())  # bit-exact
    assert e.metadata["kind"] == "hand_raise" and e.metadata["seed"] == 0
    # method forms
    d.save(tmp_path / f"m.{ext}")
    assert torch.equal(Demonstrations.load(tmp_path / f"m.{ext}").to_tensor(), d.to_tensor())


@pytest.mark.parametrize("ext", ["csv", "npz"])
def test_round_trip_ragged(tmp_path, ext):
    g = torch.Generator().manual_seed(0)
    d = Demonstrations([torch.randn(m, 2, generator=g, dtype=torch.float64) for m in (5, 9, 2)], ["x", "y"],
                       metadata={"obj": object(), "ok": [1, 2]})
    e = load(save(d, tmp_path / f"r.{ext}"))
    assert e.lengths.tolist() == [5, 9, 2] and e.metadata == {"ok": [1, 2]}
    for a, b in zip(d, e):
        assert torch.equal(a, b)


def test_csv_documented_columns_hand_written(tmp_path):
    p = tmp_path / "hand.csv"
    p.write_text("execution,sample,a,b\n0,0,0.0,1.0\n0,1,0.5,1.5\n7,0,1,2\n7,1,1,2\n7,2,1,2\n")
    d = load(p)
    assert d.duration == 1.0 and d.lengths.tolist() == [2, 3] and d.joint_names == ["a", "b"]
    torch.testing.assert_close(d[0], torch.tensor([[0.0, 1.0], [0.5, 1.5]], dtype=torch.float64))
    text = save(d, tmp_path / "out.csv").read_text().splitlines()
    assert text[0].startswith("# torchmove-demonstrations") and text[3] == "execution,sample,a,b"


def test_missing_file(tmp_path):
    with pytest.raises(DataFormatError, match="does not exist"):
        load(tmp_path / "nope.npz")


def test_unknown_suffix(tmp_path):
    with pytest.raises(ParameterError, match="csv"):
        load(tmp_path / "x.txt")


def test_truncated_csv(tmp_path):
    p = save(synthetic("figure3", n=2, M=10), tmp_path / "t.csv")
    lines = p.read_text().splitlines()
    p.write_text("\n".join(lines[:-1] + [lines[-1][: len(lines[-1]) // 3]]) + "\n")
    with pytest.raises(DataFormatError, match="truncated"):
        load(p)


def test_bad_csv_header_and_order(tmp_path):
    p = tmp_path / "h.csv"
    p.write_text("exec,smp,a\n0,0,1\n")
    with pytest.raises(DataFormatError, match="header"):
        load(p)
    p.write_text("execution,sample,a\n0,0,1\n0,2,1\n")
    with pytest.raises(DataFormatError, match="expected sample 1"):
        load(p)
    p.write_text("execution,sample,a\n0,0,1\n0,1,1\n1,0,1\n1,1,2\n0,0,1\n0,1,1\n")
    with pytest.raises(DataFormatError, match="twice"):
        load(p)
    p.write_text("execution,sample,a\n0,0,abc\n")
    with pytest.raises(DataFormatError, match="non-numeric"):
        load(p)


def test_csv_nan_and_single_sample_refused(tmp_path):
    p = tmp_path / "n.csv"
    p.write_text("execution,sample,a\n0,0,1\n0,1,nan\n")
    with pytest.raises(NonFiniteError):
        load(p)
    p.write_text("execution,sample,a\n0,0,1\n")
    with pytest.raises(ShapeError, match="at least 2"):
        load(p)


def test_newer_version_and_foreign_npz(tmp_path):
    d = synthetic("hand_raise", n=2, M=5)
    p = save(d, tmp_path / "v.npz")
    z = dict(np.load(p))
    z["format_version"] = np.int64(99)
    np.savez(tmp_path / "v99.npz", **z)
    with pytest.raises(DataFormatError, match="newer"):
        load(tmp_path / "v99.npz")
    np.savez(tmp_path / "foreign.npz", a=np.zeros(3))
    with pytest.raises(DataFormatError, match="missing arrays"):
        load(tmp_path / "foreign.npz")
    (tmp_path / "garbage.npz").write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(DataFormatError):
        load(tmp_path / "garbage.npz")
    # object arrays (pickles) are never loaded
    np.savez(tmp_path / "pickle.npz", format_version=np.int64(1), q=np.zeros((1, 2, 1)), lengths=np.array([2]),
             joint_names=np.array([object()], dtype=object), duration=np.float64(1.0))
    with pytest.raises(DataFormatError):
        load(tmp_path / "pickle.npz")
    p = tmp_path / "v.csv"
    p.write_text("# torchmove-demonstrations 5\nexecution,sample,a\n0,0,1\n0,1,1\n")
    with pytest.raises(DataFormatError, match="newer"):
        load(p)


def test_save_rejects_non_demonstrations(tmp_path):
    with pytest.raises(ParameterError):
        save(torch.zeros(2, 3, 4), tmp_path / "x.npz")
