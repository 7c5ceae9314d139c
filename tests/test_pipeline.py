"""End-to-end: the whole pipeline on synthetic data (the demo), on real DHP19 recordings, and the CLI."""
from __future__ import annotations

import os
import pathlib

import numpy as np
import pytest
import torch

import torchmove as tm
from torchmove.cli import main as cli_main

REPO = pathlib.Path(__file__).resolve().parents[1]
DATA = pathlib.Path(os.environ.get("TORCHMOVE_DATA", REPO.parent / "shared" / "data"))
DHP = DATA / "dhp19_vicon"


@pytest.mark.slow
def test_demo_pipeline_reproduces_the_papers_orderings(tmp_path):
    from torchmove.demo import run_demo

    report = run_demo(out_dir=tmp_path, n_demos=30, n_requests=10, progress=False, plot=True)
    text = report.render()
    assert "humanoid2" in text and "batched" in text
    rows = {r["robot"]: r for r in report.robots}
    for name, r in rows.items():
        assert r["boundary_error"] <= 1e-9, name
        assert r["limit_violation"] <= 1e-4, name
        # optimised movements are more likely than the demonstrations replayed on the robot (paper IV-B)
        assert r["optimised"] > r["replay"], name
    # a binding joint limit costs likelihood (paper: -56.3 -> -95.9)
    tight = [n for n in rows if n.startswith("humanoid1 elbow<=0.")][0]
    assert rows[tight]["optimised"] < rows["humanoid1"]["optimised"]
    # ours beats the minimum velocity / acceleration criteria under the HMM (paper IV-D)
    crit = report.criteria
    assert all(crit["ours"] > crit[k] for k in ("MV", "MA", "MAV", "MAA"))
    assert report.batch["feasible"] == report.batch["requests"]
    # predicting new people: every method scored; the duration-aware objective beats eq. 4 interpolation
    err = report.prediction["errors"]
    assert set(err) == {"ours", "ours + prior", "paced", "eq4", "MV", "MA", "ProMP"}
    assert all(0 < v < 1 for v in err.values())
    assert err["paced"] < err["eq4"] and "predicting 10 new people" in text
    assert pathlib.Path(report.figure).stat().st_size > 10_000
    loaded = tm.MovementPrimitive.load(report.primitive_path)
    assert loaded.hmm.n_states == 5


@pytest.mark.skipif(not (DHP / "S1_1_2.mat").is_file(), reason=f"DHP19 recordings not found at {DHP}")
def test_real_dhp19_raises_to_generated_movements_for_other_robots():
    from scipy.io import loadmat

    s = loadmat(DHP / "S1_1_2.mat")["XYZPOS"][0, 0]
    m = {k: np.asarray(s[k], dtype=np.float64) for k in s.dtype.names}
    pelvis = 0.5 * (m["hipL"] + m["hipR"])
    ik = tm.data.from_markers(m["shoulderR"], m["elbowR"], m["handR"], torso=(m["shoulderL"], m["shoulderR"], pelvis),
                              scale=1e-3)
    segs = tm.data.segment(m["handR"][:, 2], "up", expected=10)
    demos = tm.data.Demonstrations.from_segments(ik.q, segs, ik.joint_names, M=100, rate=100.0)
    assert len(demos) == 10
    human = tm.robots.load("human_arm")
    prim = tm.MovementPrimitive.learn(demos, human, n_states=5, n_components=4, hmm_kwargs={"min_covar": 0.05})
    q = demos.to_tensor()
    for name in ("humanoid2", "kibo"):
        robot = tm.robots.load(name)
        res = tm.generate(prim, robot, q[:, 0], q[:, -1], generator=torch.Generator().manual_seed(0))
        replay = tm.baselines.replay(prim, robot, q)
        assert torch.isfinite(res.log_likelihood).all()
        assert (res.boundary_error[res.feasible] <= 1e-9).all()
        assert (res.limit_violation[res.feasible] <= 1e-4).all()
        assert int(res.feasible.sum()) >= 8, name
        # the optimised movements are at least as natural as the human joint data replayed on the robot
        ok = res.feasible & replay.feasible
        assert (res.log_likelihood[ok] >= replay.log_likelihood[ok] - 1.0).float().mean() >= 0.8, name


def test_cli_learn_info_generate_roundtrip(tmp_path, capsys):
    prim_path = tmp_path / "raise.pt"
    assert cli_main(["learn", "--synthetic", "hand_raise", "--demos", "20", "--components", "4",
                     "--out", str(prim_path), "--no-progress"]) == 0
    assert cli_main(["info", str(prim_path)]) == 0
    out = capsys.readouterr().out
    assert "5-state HMM" in out and "shoulder_abduction" in out
    demos = tm.data.synthetic("hand_raise", n=3, seed=5).to_tensor()
    np.savez(tmp_path / "req.npz", q_start=demos[:, 0].numpy(), q_goal=demos[:, -1].numpy())
    assert cli_main(["generate", str(prim_path), "--robot", "humanoid3", "--requests", str(tmp_path / "req.npz"),
                     "--out", str(tmp_path / "mov.npz"), "--plot", str(tmp_path / "mov.png"), "--no-progress"]) == 0
    res = np.load(tmp_path / "mov.npz")
    assert res["q"].shape == (3, 100, 4) and np.isfinite(res["log_likelihood"]).all()
    assert (tmp_path / "mov.png").is_file()
    assert cli_main(["robots"]) == 0
    assert "kibo" in capsys.readouterr().out


def test_cli_bad_input_is_a_clear_error_not_a_traceback(tmp_path, capsys):
    assert cli_main(["info", str(tmp_path / "missing.pt")]) == 2
    assert "error" in capsys.readouterr().err
    prim_path = tmp_path / "raise.pt"
    cli_main(["learn", "--synthetic", "hand_raise", "--demos", "12", "--components", "4", "--out", str(prim_path),
              "--no-progress"])
    capsys.readouterr()
    # three joint values for a four-joint primitive
    assert cli_main(["generate", str(prim_path), "--start", "0,0,0", "--goal", "3,0,0,0", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "--start" in err and "4 joint values" in err
    assert cli_main(["generate", str(prim_path), "--no-progress"]) == 2
    assert "--start" in capsys.readouterr().err


def test_cli_learn_defaults_meet_new_boundary_values_and_report_infeasible(tmp_path, capsys):
    prim_path = tmp_path / "raise.pt"
    assert cli_main(["learn", "--synthetic", "hand_raise", "--demos", "20", "--out", str(prim_path),
                     "--no-progress"]) == 0
    assert "4 components explain" in capsys.readouterr().out
    # the README's example request
    assert cli_main(["generate", str(prim_path), "--robot", "humanoid2", "--start", "0.1,0,0,0",
                     "--goal", "3.0,0,0,0", "--elbow-limit", "2.0944", "--out", str(tmp_path / "m.npz"),
                     "--no-progress"]) == 0
    # a goal outside the joint limits: reported, best effort saved, exit code 3
    assert cli_main(["generate", str(prim_path), "--start", "0.1,0,0,0", "--goal", "3.5,0,0,0",
                     "--out", str(tmp_path / "m2.npz"), "--no-progress"]) == 3
    err = capsys.readouterr().err
    # the reason names the joint, its value and the limit; no advice about components
    assert "could not be met" in err and "shoulder_abduction" in err and "3.5" in err and "limit" in err
    assert "--components" not in err
    assert (tmp_path / "m2.npz").is_file()


def test_cli_reports_missing_npz_keys_unknown_robots_and_bad_output_folders(tmp_path, capsys):
    prim_path = tmp_path / "raise.pt"
    cli_main(["learn", "--synthetic", "hand_raise", "--demos", "12", "--out", str(prim_path), "--no-progress"])
    capsys.readouterr()
    np.savez(tmp_path / "bad.npz", start=np.zeros((2, 4)))
    assert cli_main(["generate", str(prim_path), "--requests", str(tmp_path / "bad.npz"), "--no-progress"]) == 2
    assert "q_start" in capsys.readouterr().err
    assert cli_main(["generate", str(prim_path), "--robot", "nosuch", "--start", "0,0,0,0", "--goal", "1,0,0,0",
                     "--no-progress"]) == 2
    assert "bundled robot" in capsys.readouterr().err
    assert cli_main(["learn", "--synthetic", "hand_raise", "--out", str(tmp_path / "no" / "dir" / "p.pt"),
                     "--no-progress"]) == 2
    assert "does not exist" in capsys.readouterr().err


@pytest.mark.slow
def test_demo_uses_boundary_matching_and_shows_a_via_point_when_the_build_has_them(tmp_path, monkeypatch):
    """The demo's wiring to torchmove.match_boundary and generate(via=), with stand-ins (see test_cli.py)."""
    from torchmove import demo
    from torchmove.generation import generate as real

    matched, vias = [], []

    def match_boundary(q, from_robot, to_robot):
        matched.append(to_robot.name)
        return q

    def generate(primitive, robot, q_start, q_goal, *args, via=None, **kw):
        vias.append(via)
        return real(primitive, robot, q_start, q_goal, *args, **kw)

    monkeypatch.setattr(tm, "match_boundary", match_boundary, raising=False)
    monkeypatch.setattr("torchmove.generation.generate", generate)
    report = demo.run_demo(out_dir=tmp_path, n_demos=12, n_requests=0, progress=False, plot=True)
    rows = {r["robot"]: r for r in report.robots}
    assert {rows[n]["request"] for n in ("humanoid1", "humanoid2", "humanoid3", "kibo")} == {"hand-matched"}
    via_rows = [r for r in report.robots if r["request"] == "via"]
    assert len(via_rows) == 1 and via_rows[0]["robot"].startswith("humanoid1 via")
    (t, v), = [v for v in vias if v][0]
    assert t == demo.VIA_TIME and int((~torch.isnan(v)).sum()) == 1
    assert set(matched) >= {"humanoid1", "humanoid2", "humanoid3", "kibo"}
    assert report.notes == [] and "via" in report.render() and pathlib.Path(report.figure).is_file()
