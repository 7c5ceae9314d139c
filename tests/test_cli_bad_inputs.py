"""Every bad CLI argument or path: exit code 2, one line on stderr (no traceback) naming the option.

Each case is (id, argv builder, the option the message must name, optional extra words). The builders get a
``Paths`` object with a learned primitive and prepared bad files, so no case needs its own learning run.
"""
from __future__ import annotations

import numpy as np
import pytest

import torchmove as tm
from torchmove.cli import main as cli_main


class Paths:
    def __init__(self, root, prim):
        self.root = root
        self.prim = str(prim)

    def __getattr__(self, name):  # p.foo_npz -> root/foo.npz
        stem, _, ext = name.rpartition("_")
        return str(self.root / f"{stem}.{ext}")


@pytest.fixture(scope="module")
def paths(tmp_path_factory):
    return make_paths(tmp_path_factory.mktemp("bad"))


def make_paths(root):
    """A learned primitive and the bad files of the cases, under ``root``."""
    prim = root / "prim.pt"
    assert cli_main(["learn", "--synthetic", "hand_raise", "--demos", "12", "--out", str(prim), "--no-progress"]) == 0
    q = tm.data.synthetic("hand_raise", n=3, seed=2).to_tensor().numpy()
    np.savez(root / "empty.npz", q_start=np.zeros((0, 4)), q_goal=np.zeros((0, 4)))
    np.savez(root / "strings.npz", q_start=np.array([["a", "b", "c", "d"]]), q_goal=np.array([["a", "b", "c", "d"]]))
    np.savez(root / "objects.npz", q_start=np.array([[0.0, None, 0.0, 0.0]], dtype=object),
             q_goal=np.zeros((1, 4)))
    np.save(root / "array.npy", np.zeros((2, 4)))
    (root / "junk.npz").write_text("this is not a zip file\n")
    np.savez(root / "threejoints.npz", q_start=np.zeros((2, 3)), q_goal=np.zeros((2, 3)))
    np.savez(root / "nan.npz", q_start=np.array([[0.0, np.nan, 0, 0]]), q_goal=np.zeros((1, 4)))
    np.savez(root / "nokeys.npz", start=np.zeros((2, 4)))
    np.savez(root / "mismatch.npz", q_start=np.zeros((2, 4)), q_goal=np.zeros((3, 4)))
    np.savez(root / "plain.npz", q=q)
    np.savez(root / "plainstr.npz", q=np.array(["x"] * 4))
    (root / "notes.txt").write_text("hello\n")
    (root / "afile").write_text("a file, not a folder\n")
    (root / "garbage.pt").write_bytes(b"\x00\x01not a torch file")
    (root / "bad.csv").write_bytes(b"\xff\xfe\x00garbage,\x80\n")
    (root / "dir").mkdir()
    bare = tm.MovementPrimitive.load(prim)   # a primitive that stores no demonstrations (as format-1 files)
    bare.demonstrations = None
    bare.save(root / "bare.pt")
    bare.demonstrations = tm.MovementPrimitive.load(prim).demonstrations[:1]   # one stored take
    bare.save(root / "one.pt")
    return Paths(root, prim)


S4, G4 = ["--start", "0.1,0,0,0"], ["--goal", "3.0,0,0,0"]


def gen(p, *extra, start=True):
    return ["generate", p.prim, *(S4 + G4 if start else []), "--out", str(p.root / "out.npz"), "--no-progress", *extra]


def learn(p, *extra, out=None):
    return ["learn", *extra, "--out", out or str(p.root / "new.pt"), "--no-progress"]


CASES = [
    # global options
    ("threads-negative", lambda p: ["--threads", "-1", "robots"], "--threads"),
    ("threads-not-int", lambda p: ["--threads", "two", "robots"], "--threads"),
    ("unknown-command", lambda p: ["frobnicate"], "frobnicate"),
    # learn: numbers
    ("learn-states-0", lambda p: learn(p, "--synthetic", "hand_raise", "--states", "0"), "--states"),
    ("learn-states-neg", lambda p: learn(p, "--synthetic", "hand_raise", "--states", "-3"), "--states"),
    ("learn-components-neg", lambda p: learn(p, "--synthetic", "hand_raise", "--components", "-1"), "--components"),
    ("learn-variance-0", lambda p: learn(p, "--synthetic", "hand_raise", "--variance", "0"), "--variance"),
    ("learn-variance-big", lambda p: learn(p, "--synthetic", "hand_raise", "--variance", "1.5"), "--variance"),
    ("learn-variance-nan", lambda p: learn(p, "--synthetic", "hand_raise", "--variance", "nan"), "--variance"),
    ("learn-M-2", lambda p: learn(p, "--synthetic", "hand_raise", "--M", "2"), "--M"),
    ("learn-demos-1", lambda p: learn(p, "--synthetic", "hand_raise", "--demos", "1"), "--demos"),
    ("learn-seed-neg", lambda p: learn(p, "--synthetic", "hand_raise", "--seed", "-4"), "--seed"),
    # learn: paths
    ("learn-out-missing-folder", lambda p: learn(p, "--synthetic", "hand_raise", out=str(p.root / "no" / "p.pt")),
     "--out", "does not exist"),
    ("learn-out-folder", lambda p: learn(p, "--synthetic", "hand_raise", out=str(p.root / "dir")), "--out", "folder"),
    ("learn-out-suffix", lambda p: learn(p, "--synthetic", "hand_raise", out=p.notes_txt), "--out", ".pt"),
    ("learn-out-under-file", lambda p: learn(p, "--synthetic", "hand_raise", out=str(p.root / "afile" / "p.pt")),
     "--out"),
    ("learn-out-empty", lambda p: learn(p, "--synthetic", "hand_raise", out=" "), "--out"),
    ("learn-no-source", lambda p: learn(p), "--synthetic"),
    ("learn-synthetic-unknown", lambda p: learn(p, "--synthetic", "wave"), "--synthetic"),
    ("learn-data-missing", lambda p: learn(p, "--data", str(p.root / "none.npz")), "--data", "does not exist"),
    ("learn-data-folder", lambda p: learn(p, "--data", str(p.root / "dir")), "--data", "folder"),
    ("learn-data-suffix", lambda p: learn(p, "--data", p.notes_txt), "--data", ".csv"),
    ("learn-data-not-zip", lambda p: learn(p, "--data", p.junk_npz), "--data"),
    ("learn-data-plain-without-names", lambda p: learn(p, "--data", p.plain_npz), "--data", "--joint-names"),
    ("learn-data-bad-csv", lambda p: learn(p, "--data", p.bad_csv), "--data"),
    ("learn-data-names-count", lambda p: learn(p, "--data", p.plain_npz, "--joint-names", "a,b"), "--data"),
    ("learn-data-string-q", lambda p: learn(p, "--data", p.plainstr_npz, "--joint-names", "a,b,c,d"), "--data"),
    ("learn-joint-names-empty", lambda p: learn(p, "--data", p.plain_npz, "--joint-names", "a,,b,c"), "--joint-names"),
    ("learn-joint-names-repeat", lambda p: learn(p, "--data", p.plain_npz, "--joint-names", "a,a,b,c"),
     "--joint-names"),
    ("learn-joint-names-synthetic", lambda p: learn(p, "--synthetic", "hand_raise", "--joint-names", "a,b,c,d"),
     "--joint-names"),
    ("learn-demonstrator-unknown", lambda p: learn(p, "--synthetic", "hand_raise", "--demonstrator", "robbie"),
     "--demonstrator"),
    # info
    ("info-missing", lambda p: ["info", str(p.root / "none.pt")], "primitive", "does not exist"),
    ("info-garbage", lambda p: ["info", str(p.root / "garbage.pt")], "primitive"),
    ("info-folder", lambda p: ["info", str(p.root / "dir")], "primitive", "folder"),
    # generate: the primitive and the robot
    ("gen-primitive-missing", lambda p: ["generate", str(p.root / "none.pt"), *S4, *G4], "primitive"),
    ("gen-primitive-garbage", lambda p: ["generate", str(p.root / "garbage.pt"), *S4, *G4], "primitive"),
    ("gen-robot-unknown", lambda p: gen(p, "--robot", "robbie"), "--robot", "bundled robot"),
    ("gen-robot-not-urdf", lambda p: gen(p, "--robot", p.notes_txt), "--robot"),
    ("gen-match-from-unknown", lambda p: gen(p, "--match-from", "robbie"), "--match-from"),
    # generate: start / goal
    ("gen-no-start-goal", lambda p: gen(p, start=False), "--start"),
    ("gen-no-goal", lambda p: gen(p, *S4, start=False), "--goal"),
    ("gen-start-count", lambda p: gen(p, "--start", "0,0,0", "--goal", "1,0,0,0", start=False), "--start", "4"),
    ("gen-goal-count", lambda p: gen(p, "--start", "0,0,0,0", "--goal", "1,0,0,0,0", start=False), "--goal", "4"),
    ("gen-start-nan", lambda p: gen(p, "--start", "nan,0,0,0", "--goal", "1,0,0,0", start=False), "--start"),
    ("gen-goal-inf", lambda p: gen(p, "--start", "0,0,0,0", "--goal", "1,-inf,0,0", start=False), "--goal"),
    ("gen-start-word", lambda p: gen(p, "--start", "0,a,0,0", "--goal", "1,0,0,0", start=False), "--start"),
    ("gen-start-empty-entry", lambda p: gen(p, "--start", "0,,0,0", "--goal", "1,0,0,0", start=False), "--start"),
    ("gen-start-missing-value", lambda p: ["generate", p.prim, "--goal", "1,0,0,0", "--start"], "--start"),
    # generate: options
    ("gen-elbow-degrees", lambda p: gen(p, "--elbow-limit", "120"), "--elbow-limit", "degrees"),
    ("gen-elbow-below-lower", lambda p: gen(p, "--elbow-limit", "-0.5"), "--elbow-limit"),
    ("gen-elbow-nan", lambda p: gen(p, "--elbow-limit", "nan"), "--elbow-limit"),
    ("gen-delta-negative", lambda p: gen(p, "--delta", "-1"), "--delta"),
    ("gen-delta-nan", lambda p: gen(p, "--delta", "nan"), "--delta"),
    ("gen-delta-huge", lambda p: gen(p, "--delta", "1e12"), "--delta"),
    ("gen-seed-negative", lambda p: gen(p, "--seed", "-1"), "--seed"),
    ("gen-unknown-option", lambda p: gen(p, "--speed", "3"), "--speed"),
    ("gen-objective-unknown", lambda p: gen(p, "--objective", "fastest"), "--objective"),
    ("gen-strength-without-paced", lambda p: gen(p, "--strength", "2"), "--strength", "paced"),
    ("gen-strength-with-occupancy", lambda p: gen(p, "--objective", "occupancy", "--strength", "2"), "--strength"),
    ("gen-strength-zero", lambda p: gen(p, "--objective", "paced", "--strength", "0"), "--strength"),
    ("gen-strength-nan", lambda p: gen(p, "--objective", "paced", "--strength", "nan"), "--strength"),
    ("gen-prior-weight-negative", lambda p: gen(p, "--prior-weight", "-1"), "--prior-weight"),
    ("gen-prior-weight-zero", lambda p: gen(p, "--prior-weight", "0"), "--prior-weight"),
    ("gen-prior-weight-no-demos", lambda p: ["generate", p.bare_pt, *S4, *G4, "--out", str(p.root / "out.npz"),
                                             "--no-progress", "--prior-weight", "1"], "--prior-weight", "demonstrations"),
    ("gen-prior-weight-one-demo", lambda p: ["generate", p.one_pt, *S4, *G4, "--out", str(p.root / "out.npz"),
                                             "--no-progress", "--prior-weight", "1"], "--prior-weight", "stores 1"),
    ("gen-prior-weight-nan", lambda p: gen(p, "--prior-weight", "nan"), "--prior-weight", "(0, 1e+06]"),
    ("gen-occupancy-no-demos", lambda p: ["generate", p.bare_pt, *S4, *G4, "--out", str(p.root / "out.npz"),
                                          "--no-progress", "--objective", "paced"], "--objective", "demonstrations"),
    # generate: output paths
    ("gen-out-folder", lambda p: ["generate", p.prim, *S4, *G4, "--out", str(p.root / "dir")], "--out", "folder"),
    ("gen-out-suffix", lambda p: ["generate", p.prim, *S4, *G4, "--out", str(p.root / "result.dat")], "--out",
     ".npz"),
    ("gen-out-missing-folder", lambda p: ["generate", p.prim, *S4, *G4, "--out", str(p.root / "no" / "m.npz")],
     "--out", "does not exist"),
    ("gen-out-under-file", lambda p: ["generate", p.prim, *S4, *G4, "--out", str(p.root / "afile" / "m.npz")],
     "--out"),
    ("gen-plot-suffix", lambda p: gen(p, "--plot", str(p.root / "fig.txt")), "--plot"),
    ("gen-plot-missing-folder", lambda p: gen(p, "--plot", str(p.root / "no" / "fig.png")), "--plot"),
    # generate: request files
    ("req-missing", lambda p: gen(p, "--requests", str(p.root / "none.npz"), start=False), "--requests"),
    ("req-empty", lambda p: gen(p, "--requests", p.empty_npz, start=False), "--requests", "(0, 4)"),
    ("req-strings", lambda p: gen(p, "--requests", p.strings_npz, start=False), "--requests"),
    ("req-objects", lambda p: gen(p, "--requests", p.objects_npz, start=False), "--requests"),
    ("req-npy", lambda p: gen(p, "--requests", p.array_npy, start=False), "--requests", ".npy"),
    ("req-not-zip", lambda p: gen(p, "--requests", p.junk_npz, start=False), "--requests", "zip"),
    ("req-wrong-J", lambda p: gen(p, "--requests", p.threejoints_npz, start=False), "--requests", "(2, 3)"),
    ("req-nan", lambda p: gen(p, "--requests", p.nan_npz, start=False), "--requests", "nan"),
    ("req-no-keys", lambda p: gen(p, "--requests", p.nokeys_npz, start=False), "--requests", "q_start"),
    ("req-shapes-differ", lambda p: gen(p, "--requests", p.mismatch_npz, start=False), "--requests"),
    ("req-and-start", lambda p: gen(p, "--requests", p.plain_npz), "--requests"),
    ("req-folder", lambda p: gen(p, "--requests", str(p.root / "dir"), start=False), "--requests", "folder"),
    # generate: via-points
    ("via-no-colon", lambda p: gen(p, "--via", "0.5"), "--via"),
    ("via-time-outside", lambda p: gen(p, "--via", "1.5:0,0,0,0"), "--via"),
    ("via-time-zero", lambda p: gen(p, "--via", "0:0,0,0,0"), "--via"),
    ("via-all-free", lambda p: gen(p, "--via", "0.5:nan,,nan,"), "--via"),
    ("via-inf", lambda p: gen(p, "--via", "0.5:inf,0,0,0"), "--via"),
    ("via-word", lambda p: gen(p, "--via", "0.5:up,0,0,0"), "--via"),
    ("via-two-colons", lambda p: gen(p, "--via", "0.5:0:0"), "--via"),
    ("via-count", lambda p: gen(p, "--via", "0.5:0.1,0.2"), "--via"),
    # demo and generate-many
    ("demo-demos-0", lambda p: ["demo", "--demos", "0"], "--demos"),
    ("demo-requests-negative", lambda p: ["demo", "--requests", "-5"], "--requests"),
    ("demo-out-file", lambda p: ["demo", "--out", str(p.root / "afile"), "--no-plot"], "--out", "file"),
    ("demo-kind-unknown", lambda p: ["demo", "--kind", "wave"], "--kind"),
    ("generate-many-missing-config", lambda p: ["generate-many", str(p.root / "none.yaml")], "CONFIG"),
    ("generate-many-binary-config", lambda p: ["generate-many", p.bad_csv], "CONFIG", "YAML"),
    ("generate-many-text-config", lambda p: ["generate-many", p.notes_txt], "CONFIG", "mapping"),
    ("generate-many-garbage-config", lambda p: ["generate-many", p.garbage_pt], "CONFIG", "YAML"),
]


def test_enough_distinct_cases():
    ids = [c[0] for c in CASES]
    assert len(set(ids)) == len(ids) >= 30


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_invocation_is_one_line_exit_2_naming_the_option(case, paths, capsys):
    _, build, option, *words = case
    argv = build(paths)
    rc = cli_main(argv)
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert rc == 2, (argv, rc, err)
    assert len(lines) == 1, err
    assert "Traceback" not in err and "error" in lines[0]
    assert option in lines[0], lines[0]
    for w in words:
        assert w in lines[0], lines[0]
    # nothing was written where a bad --out pointed
    assert not (paths.root / "new.pt").exists()
