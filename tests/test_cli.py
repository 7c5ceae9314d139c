"""The CLI as a user meets it: units, parsing, defaults, exact output paths, progress, reasons, plain data,
and the features wired to capabilities that other parts of torchmove provide (via-points, boundary
matching, per-request status, generate-many)."""
from __future__ import annotations

import argparse
import inspect
import re
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import torchmove as tm
from torchmove import cli, defaults
from torchmove.cli import main as cli_main

NAMES = ["shoulder_abduction", "shoulder_flexion", "shoulder_rotation", "elbow_flexion"]


@pytest.fixture(scope="module")
def prim_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "raise.pt"
    assert cli_main(["learn", "--synthetic", "hand_raise", "--demos", "12", "--out", str(path), "--no-progress"]) == 0
    return path


def _subparsers(parser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action
    raise AssertionError("no sub-commands")


def test_version(capsys):
    assert cli_main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"torchmove {tm.__version__}"


def test_every_option_and_command_has_help():
    parser = cli.build_parser()
    sub = _subparsers(parser)
    helps = {a.dest: a.help for a in sub._choices_actions}
    assert set(helps) == set(sub.choices) and all(helps.values())
    for name, p in [("torchmove", parser), *sub.choices.items()]:
        for action in p._actions:
            if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
                continue
            assert action.help and len(action.help) > 5, (name, action.dest)


def test_defaults_are_read_from_torchmove_defaults(monkeypatch):
    args = cli.build_parser().parse_args(["learn", "--synthetic", "hand_raise", "--out", "p.pt"])
    assert (args.components, args.variance, args.M) == (defaults.N_COMPONENTS, defaults.VARIANCE, defaults.M)
    assert cli.build_parser().parse_args(["generate", "p.pt"]).delta == defaults.DELTA
    monkeypatch.setattr(defaults, "N_COMPONENTS", 6)
    monkeypatch.setattr(defaults, "DELTA", 0.7)
    assert cli.build_parser().parse_args(["learn", "--synthetic", "hand_raise", "--out", "p.pt"]).components == 6
    assert cli.build_parser().parse_args(["generate", "p.pt"]).delta == 0.7


def test_negative_numbers_parse_in_every_list_option():
    argv = ["generate", "p.pt", "--start", "-0.1,0,0,0", "--goal", "-1e-2,0,-.5,0", "--via", "-0.5:1,2",
            "--via", "0.25:-0.2,,nan,-1", "--elbow-limit", "-0.01", "--delta", "-0"]
    parser = cli.build_parser()
    with pytest.raises(cli._ParseError):  # argparse alone takes "-0.1,0,0,0" for an option
        parser.parse_args(argv[:4] + argv[6:])
    with pytest.raises(cli._ParseError, match="outside"):  # -0.5 reached the via parser
        parser.parse_args(cli._join_negative_values(argv))
    del argv[6:8]
    args = parser.parse_args(cli._join_negative_values(argv))
    assert args.start == [-0.1, 0, 0, 0] and args.goal == [-0.01, 0, -0.5, 0]
    assert args.via[0][0] == 0.25 and args.via[0][1][0] == -0.2 and np.isnan(args.via[0][1][1:3]).all()
    assert args.via[0][1][3] == -1 and args.elbow_limit == -0.01 and args.delta == 0


def test_elbow_limit_is_in_radians(prim_path, tmp_path):
    assert cli.radians_limit("2.0944") == pytest.approx(2.0944)
    with pytest.raises(argparse.ArgumentTypeError, match="looks like degrees"):
        cli.radians_limit("120")
    out = tmp_path / "m.npz"
    # an elbow limit of 0.6 rad binds for these raises (their elbow peaks near 0.75 rad)
    rc = cli_main(["generate", str(prim_path), "--start", "-0.1,0,0,0.05", "--goal", "2.9,0.1,-0.5,0.05",
                   "--elbow-limit", "0.6", "--out", str(out), "--no-progress"])
    assert rc in (0, 3)
    q = np.load(out)["q"]
    assert q[..., 3].max() <= 0.6 + 1e-4


def test_out_is_written_exactly_where_given_and_loads_without_pickle(prim_path, tmp_path, capsys):
    out = tmp_path / "run.1.npz"
    assert cli_main(["generate", str(prim_path), "--start", "0.1,0,0,0", "--goal", "2.9,0.1,-0.5,0.05", "--out",
                     str(out), "--no-progress"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.1.npz"]
    with np.load(out, allow_pickle=False) as z:
        fields = {k: z[k] for k in z.files}
    assert fields["q"].shape == (1, 100, 4) and np.isfinite(fields["log_likelihood"]).all()
    assert f"saved {out}" in capsys.readouterr().out


def test_learn_checks_its_output_before_learning(tmp_path, monkeypatch, capsys):
    def no_learning(*a, **k):
        raise AssertionError("learn ran although --out cannot be written")

    monkeypatch.setattr(tm.MovementPrimitive, "learn", no_learning)
    (tmp_path / "file").write_text("x")
    for out in (tmp_path / "missing" / "p.pt", tmp_path / "file" / "p.pt", tmp_path / "p.npz"):
        assert cli_main(["learn", "--synthetic", "hand_raise", "--out", str(out), "--no-progress"]) == 2
        assert "--out" in capsys.readouterr().err


def test_progress_bar_ends_complete(prim_path, tmp_path, capsys):
    assert cli_main(["generate", str(prim_path), "--start", "0.1,0,0,0", "--goal", "2.9,0.1,-0.5,0.05", "--out",
                     str(tmp_path / "m.npz")]) == 0
    err = capsys.readouterr().err
    last = [seg for seg in err.replace("\n", "\r").split("\r") if "generate" in seg][-1]
    assert "100%" in last and "converged at" in last, last


def test_finishing_bars_turns_an_early_stop_into_a_complete_bar(capsys):
    import tqdm.auto

    original = tqdm.auto.tqdm
    with cli._finishing_bars():
        bar = tqdm.auto.tqdm(total=150, desc="generate")
        bar.update(36)
        bar.close()
        full = tqdm.auto.tqdm(total=10, desc="other")
        full.update(10)
        full.close()
    assert tqdm.auto.tqdm is original
    assert bar.total == 36 and "converged at 36" in bar.desc
    assert full.total == 10 and "converged" not in full.desc


def test_infeasible_requests_print_their_reasons_and_exit_3(prim_path, tmp_path, capsys):
    req = tmp_path / "req.npz"
    np.savez(req, q_start=np.array([[0.1, 0, 0, 0], [0.1, 0, 0, 0], [0.1, 0, 0, 0]]),
             q_goal=np.array([[2.9, 0.1, -0.5, 0.05], [2.9, 0.1, -0.5, 9.0], [2.9, 0.1, -0.5, 0.05]]))
    assert cli_main(["generate", str(prim_path), "--requests", str(req), "--out", str(tmp_path / "m.npz"),
                     "--no-progress"]) == 3
    err = capsys.readouterr().err
    lines = [l for l in err.splitlines() if l.strip().startswith("request")]
    assert len(lines) == 1 and lines[0].strip().startswith("request 1:")
    assert "elbow_flexion" in lines[0] and re.search(r"\b9(\.0+)? rad", lines[0]) and "limit" in lines[0]
    assert "--components" not in err
    assert np.load(tmp_path / "m.npz")["q"].shape[0] == 3


def test_reasons_use_the_results_status_and_reason_when_present():
    res = SimpleNamespace(feasible=torch.tensor([True, True, False, False]),
                          status=["ok", "box_widened", "limits_violated", "via_unreachable"],
                          reason=["", "", "elbow_flexion reaches 2.3 rad, above its limit 2.0944 rad", ""],
                          boundary_error=torch.zeros(4), limit_violation=torch.tensor([0, 0, 0.2, 0.0]))
    q = torch.zeros(4, 4)
    lim = torch.tensor([[-1.0, 1.0]] * 4)
    got = cli._reasons(res, q, q, lim, NAMES, 0.3)
    assert [b for b, _ in got] == [2, 3]
    assert got[0][1] == "limits_violated: elbow_flexion reaches 2.3 rad, above its limit 2.0944 rad"
    assert "weight box" in got[1][1]
    # without status: the feasible flag decides, and limits are checked here
    res2 = SimpleNamespace(feasible=torch.tensor([True, False]), boundary_error=torch.zeros(2),
                           limit_violation=torch.zeros(2))
    got2 = cli._reasons(res2, torch.zeros(2, 4), torch.tensor([[0, 0, 0, 0], [0, 0, -1.5, 0.0]]), lim, NAMES, 0.3)
    assert got2 == [(1, "goal_outside_limits: goal shoulder_rotation = -1.5000 rad is below its lower limit "
                         "-1.0000 rad")]


def test_learn_from_a_plain_npz_with_joint_names(tmp_path, capsys):
    q = tm.data.synthetic("hand_raise", n=12, seed=3).to_tensor().numpy()
    np.savez(tmp_path / "plain.npz", q=q)
    out = tmp_path / "p.pt"
    assert cli_main(["learn", "--data", str(tmp_path / "plain.npz"), "--joint-names", ",".join(NAMES),
                     "--out", str(out), "--no-progress"]) == 0
    prim = tm.MovementPrimitive.load(out)
    assert prim.joint_names == NAMES and prim.basis.n_components >= defaults.N_COMPONENTS
    # names in another order than the demonstrator's: refused, naming the file
    assert cli_main(["learn", "--data", str(tmp_path / "plain.npz"), "--joint-names", ",".join(NAMES[::-1]),
                     "--out", str(out), "--no-progress"]) == 2
    assert "--data" in capsys.readouterr().err


def test_learn_from_plain_csv_files_with_joint_names(tmp_path):
    q = tm.data.synthetic("hand_raise", n=12, seed=3).to_tensor().numpy()
    files = []
    for i, ex in enumerate(q):  # one execution per file, of different lengths
        rows = "\n".join(",".join(f"{v:.17g}" for v in row) for row in ex[: 80 + i])
        files.append(tmp_path / f"raise{i}.csv")
        files[-1].write_text(f"# raise {i}\n" + ",".join(NAMES) + "\n" + rows + "\n")
    out = tmp_path / "p.pt"
    assert cli_main(["learn", "--data", *map(str, files), "--joint-names", ",".join(NAMES), "--out", str(out),
                     "--no-progress"]) == 0
    assert tm.MovementPrimitive.load(out).info["n_demonstrations"] == 12


def test_learn_from_several_torchmove_files(tmp_path, capsys):
    a = tm.data.save(tm.data.synthetic("hand_raise", n=6, seed=4), tmp_path / "a.npz")
    b = tm.data.save(tm.data.synthetic("hand_raise", n=6, seed=5), tmp_path / "b.csv")
    out = tmp_path / "p.pt"
    assert cli_main(["learn", "--data", str(a), str(b), "--out", str(out), "--no-progress"]) == 0
    assert tm.MovementPrimitive.load(out).info["n_demonstrations"] == 12
    c = tm.data.save(tm.data.synthetic("hand_raise", n=6, seed=6, duration=2.0), tmp_path / "c.npz")
    assert cli_main(["learn", "--data", str(a), str(c), "--out", str(out), "--no-progress"]) == 2
    assert "--data" in capsys.readouterr().err


@pytest.mark.parametrize("fmt", ["npz", "csv"])
def test_learn_from_a_torchmove_demonstrations_file(tmp_path, fmt):
    path = tm.data.save(tm.data.synthetic("hand_raise", n=12, seed=4), tmp_path / f"demos.{fmt}")
    out = tmp_path / "p.pt"
    assert cli_main(["learn", "--data", str(path), "--out", str(out), "--no-progress"]) == 0
    assert tm.MovementPrimitive.load(out).joint_names == NAMES


def test_via_points_when_the_build_supports_them(prim_path, tmp_path, capsys):
    argv = ["generate", str(prim_path), "--start", "0.1,0,0,0", "--goal", "2.9,0.1,-0.5,0.05", "--via",
            "0.5:,0.45,,", "--out", str(tmp_path / "m.npz"), "--no-progress"]
    rc = cli_main(argv)
    err = capsys.readouterr().err
    if "via" not in inspect.signature(tm.generate).parameters:
        assert rc == 2 and "--via" in err and "not supported" in err
        return
    assert rc in (0, 3), err
    with np.load(tmp_path / "m.npz") as z:
        q = z["q"][0]
        if "via_error" in z.files:  # met exactly on the continuous movement
            assert float(z["via_error"][0]) <= 1e-9
    # t = 0.5 lies between two of the M samples: their linear interpolation is close, not exact
    assert abs(np.interp(0.5, np.linspace(0, 1, q.shape[0]), q[:, 1]) - 0.45) <= 2e-3


def test_match_from_when_the_build_supports_it(prim_path, tmp_path, capsys):
    argv = ["generate", str(prim_path), "--robot", "humanoid3", "--match-from", "human_arm", "--start", "0.1,0,0,0",
            "--goal", "2.9,0.1,-0.5,0.05", "--out", str(tmp_path / "m.npz"), "--no-progress"]
    rc = cli_main(argv)
    err = capsys.readouterr().err
    if cli._match_boundary() is None:
        assert rc == 2 and "--match-from" in err and "not supported" in err
        return
    assert rc in (0, 3), err
    human, robot = tm.robots.load("human_arm"), tm.robots.load("humanoid3")
    q = torch.as_tensor(np.load(tmp_path / "m.npz")["q"][0])
    want = human.fk(torch.tensor([0.1, 0, 0, 0], dtype=torch.float64)) / human.reach
    got = robot.fk(q[0]) / robot.reach
    assert torch.linalg.norm(got - want) <= 0.05


def test_generate_many_is_handed_to_the_lightning_entry_point(tmp_path, monkeypatch, capsys):
    cfg = tmp_path / "job.yaml"
    cfg.write_text("data: {}\n")
    entry = cli._generate_many_entry()
    if entry is None:
        assert cli_main(["generate-many", str(cfg)]) == 2
        assert "not supported" in capsys.readouterr().err
    seen = []
    import torchmove.lightning as tl

    monkeypatch.setattr(tl, "generate_many", lambda config=None, args=None: seen.append((config, args)) or {},
                        raising=False)
    assert cli_main(["generate-many", str(cfg), "--trainer.devices=2", "--data.n", "8"]) == 0
    assert seen == [(str(cfg), ["--trainer.devices=2", "--data.n", "8"])]
    assert "done" in capsys.readouterr().out


# ----------------------------------------------------------------------------------------------------------
# The wiring to interfaces other parts of torchmove announce (generate(via=, strict_box=) with per-request
# status / reason / box_scale; torchmove.match_boundary), exercised with stand-ins so it cannot rot before
# those land; the tests above run against the real ones once they exist.
def _fake_generate(calls):
    from torchmove.generation import generate as real

    def generate(primitive, robot, q_start, q_goal, joint_limits=None, delta=0.3, *, via=None, strict_box=False,
                 progress=False, generator=None, **kw):
        res = real(primitive, robot, q_start, q_goal, delta=delta, progress=progress)
        B = len(res)
        res.status, res.reason, res.box_scale = ["ok"] * B, [""] * B, torch.ones(B, dtype=torch.float64)
        if B > 2:
            res.status[1], res.box_scale[1] = "box_widened", 1.7
            res.status[2], res.feasible[2] = "via_unreachable", False
            res.reason[2] = "via-point 0 at t = 0.5: shoulder_flexion = 0.45 rad cannot be met"
        calls.append({"via": via, "strict_box": strict_box, "delta": delta})
        return res

    return generate


def test_cli_wiring_of_via_strict_box_and_status(prim_path, tmp_path, monkeypatch, capsys):
    calls = []
    monkeypatch.setattr("torchmove.generation.generate", _fake_generate(calls))
    req = tmp_path / "req.npz"
    np.savez(req, q_start=np.tile([0.1, 0, 0, 0], (3, 1)), q_goal=np.tile([2.9, 0.1, -0.5, 0.05], (3, 1)))
    out = tmp_path / "m.npz"
    rc = cli_main(["generate", str(prim_path), "--requests", str(req), "--via", "0.5:,0.45,,", "--via",
                   "0.25:0.3,nan,nan,nan", "--strict-box", "--delta", "0.5", "--out", str(out), "--no-progress"])
    captured = capsys.readouterr()
    assert rc == 3
    (call,) = calls
    assert call["strict_box"] is True and call["delta"] == 0.5
    (t0, v0), (t1, v1) = call["via"]
    assert (t0, t1) == (0.5, 0.25) and torch.isnan(v0[[0, 2, 3]]).all() and float(v0[1]) == 0.45
    assert float(v1[0]) == 0.3 and torch.isnan(v1[1:]).all()
    assert "1 request(s) needed a wider weight box" in captured.out and "1.70" in captured.out
    reasons = [l.strip() for l in captured.err.splitlines() if l.strip().startswith("request")]
    assert reasons == ["request 2: via_unreachable: via-point 0 at t = 0.5: shoulder_flexion = 0.45 rad cannot be met"]
    with np.load(out, allow_pickle=False) as z:
        assert list(z["status"]) == ["ok", "box_widened", "via_unreachable"]


def test_cli_wiring_of_match_from(prim_path, tmp_path, monkeypatch, capsys):
    seen = []

    def match_boundary(q, from_robot, to_robot):  # returns a (q, residual) pair, as torchmove.retarget's Match
        seen.append((tuple(q.shape), from_robot.name, to_robot.name))
        return SimpleNamespace(q=q + 0.01, residual=torch.zeros(q.shape[0]))

    monkeypatch.setattr(tm, "match_boundary", match_boundary, raising=False)
    out = tmp_path / "m.npz"
    assert cli_main(["generate", str(prim_path), "--robot", "humanoid3", "--match-from", "humanoid1", "--start",
                     "0.1,0,0,0", "--goal", "2.9,0.1,-0.5,0.05", "--out", str(out), "--no-progress"]) == 0
    assert seen == [((2, 4), "humanoid1", "humanoid3")]  # start and goal in one batched call
    q = np.load(out)["q"][0]
    assert np.abs(q[0] - np.array([0.11, 0.01, 0.01, 0.01])).max() <= 1e-9
    assert np.abs(q[-1] - np.array([2.91, 0.11, -0.49, 0.06])).max() <= 1e-9


# ------------------------------------------------------------------------------ --via-hand
def test_via_hand_parses_negative_numbers_and_the_default_tolerance():
    argv = ["generate", "p.pt", "--via-hand", "-0.5:0,0,0", "--via-hand", "0.5:-0.1,0.2,-3e-1",
            "--via-hand", "0.25:0.1,-0.2,0.3:0.02"]
    parser = cli.build_parser()
    with pytest.raises(cli._ParseError, match="outside"):  # -0.5 reached the via-hand parser
        parser.parse_args(cli._join_negative_values(argv))
    args = parser.parse_args(cli._join_negative_values(argv[:1] + argv[1:2] + argv[4:]))
    assert args.via_hand == [(0.5, [-0.1, 0.2, -0.3], cli.VIA_HAND_TOL), (0.25, [0.1, -0.2, 0.3], 0.02)]
    assert cli.VIA_HAND_TOL == 0.01


@pytest.mark.parametrize("value, match", [
    ("0.5", "T:X,Y,Z"), ("0.5:1,2", "three coordinates"), ("0.5:1,2,3,4", "three coordinates"),
    ("0.5:1,,3", "three coordinates"), ("1.0:0,0,0", "outside"), ("0:0,0,0", "outside"),
    ("nan:0,0,0", "not finite"), ("0.5:0,inf,0", "not finite"), ("0.5:0,a,0", "not a number"),
    ("0.5:0,0,0:0", "not > 0"), ("0.5:0,0,0:-0.01", "not > 0"), ("0.5:0,0,0:x", "not a number"),
    ("0.5:0,0,0:0.1:2", "T:X,Y,Z"),
])
def test_via_hand_bad_values_exit_2_with_one_line(value, match, capsys):
    rc = cli_main(["generate", "p.pt", "--start", "0,0,0,0", "--goal", "0,0,0,0", "--via-hand", value])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "--via-hand" in err and re.search(match, err), err


def test_via_hand_reaches_generate(prim_path, tmp_path, capsys):
    prim = tm.MovementPrimitive.load(prim_path)
    robot = tm.robots.load("humanoid1")
    qs, qg = [0.1, 0, 0, 0], [2.9, 0.1, -0.5, 0.05]
    free = tm.generate(prim, robot, torch.tensor(qs, dtype=prim.dtype), torch.tensor(qg, dtype=prim.dtype))
    at = robot.fk(prim.basis.trajectory(free.weights, t=torch.tensor([0.5], dtype=prim.dtype))[:, 0])[0]
    target = at + torch.tensor([0.0, 0.0, 0.03], dtype=prim.dtype)
    xyz = ",".join(f"{float(v):.6f}" for v in target)
    out = tmp_path / "h.npz"
    rc = cli_main(["generate", str(prim_path), "--start", "0.1,0,0,0", "--goal", "2.9,0.1,-0.5,0.05",
                   "--via-hand", f"0.5:{xyz}:0.01", "--out", str(out), "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    with np.load(out) as z:
        assert float(z["via_hand_error"][0]) <= 0.01
        assert np.abs(z["q"][0, 0] - qs).max() <= 1e-9


def test_method_adam_reaches_generate(prim_path, tmp_path, capsys):
    """--method adam runs the product card's optimiser: its result is the Python API's with method="adam"
    (the CLI's own default, quasi-Newton, takes far fewer steps); a misspelt method is refused (exit 2)."""
    prim = tm.MovementPrimitive.load(prim_path)
    qs, qg = [0.1, 0, 0, 0], [2.9, 0.1, -0.5, 0.05]
    out = tmp_path / "a.npz"
    rc = cli_main(["generate", str(prim_path), "--start", "0.1,0,0,0", "--goal", "2.9,0.1,-0.5,0.05",
                   "--method", "adam", "--out", str(out), "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    ref = tm.generate(prim, "humanoid1", torch.tensor([qs], dtype=prim.dtype), torch.tensor([qg], dtype=prim.dtype),
                      method="adam")
    with np.load(out) as z:
        assert np.abs(z["q"] - ref.q.numpy()).max() <= 1e-9
        assert int(z["request_steps"][0]) == int(ref.request_steps[0]) > 40
    capsys.readouterr()
    assert cli_main(["generate", str(prim_path), "--start", "0.1,0,0,0", "--goal", "2.9,0.1,-0.5,0.05",
                     "--method", "Adam", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--method" in err and "adam" in err, err


def _run(prim_path, tmp_path, name, *extra):
    out = tmp_path / f"{name}.npz"
    assert cli_main(["generate", str(prim_path), "--requests", str(tmp_path / "req.npz"), "--robot", "human_arm",
                     "--out", str(out), "--no-progress", *extra]) == 0
    with np.load(out) as z:
        return torch.from_numpy(z["q"]), torch.from_numpy(z["weights"])


def test_objective_and_prior_options_reach_the_library(prim_path, tmp_path):
    """--objective occupancy / paced (--strength) maximise torchmove.occupancy's scores, --prior-weight adds the
    demonstrations' weight distribution: each result scores better on its own objective than the default's."""
    from torchmove.occupancy import occupancy_log_likelihood, state_occupancy

    prim = tm.MovementPrimitive.load(prim_path)
    q = prim.demonstrations
    np.savez(tmp_path / "req.npz", q_start=q[:3, 0].numpy(), q_goal=q[:3, -1].numpy())
    q_hmm, w_hmm = _run(prim_path, tmp_path, "hmm")
    occ = state_occupancy(prim)
    score = lambda qq, a: occupancy_log_likelihood(prim.hmm, prim.features(qq), occ, a)  # noqa: E731
    with torch.no_grad():
        q_mix, _ = _run(prim_path, tmp_path, "mix", "--objective", "occupancy")
        assert bool((score(q_mix, None) > score(q_hmm, None) + 1e-6).all())
        q_paced1, _ = _run(prim_path, tmp_path, "paced1", "--objective", "paced")
        q_paced3, _ = _run(prim_path, tmp_path, "paced3", "--objective", "paced", "--strength", "3")
        # each strength's result is the better one on its own score: --strength reaches the library
        assert bool((score(q_paced3, 3.0) > score(q_paced1, 3.0) + 1e-6).all())
        assert bool((score(q_paced1, 1.0) > score(q_paced3, 1.0) + 1e-6).all())
        assert bool((score(q_paced1, 1.0) > score(q_hmm, 1.0) + 1e-6).all())
        _, w_map = _run(prim_path, tmp_path, "map", "--prior-weight", "10")
        _, w_map100 = _run(prim_path, tmp_path, "map100", "--prior-weight", "100")
        prior = prim.weight_prior()
        d2 = prior.mahalanobis2
        assert bool((d2(w_map) < d2(w_hmm) - 1e-6).all()) and bool((d2(w_map100) < d2(w_map) - 1e-6).all())
