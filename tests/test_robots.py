"""Tests of the bundled robots (torchmove.robots): names, files, the shared joint convention, the README
table, and shipping as package data in a non-editable install (a wheel built and imported from a temporary
folder). Single-threaded (OMP_NUM_THREADS=1)."""
from __future__ import annotations

import math
import os
import pathlib
import re
import shutil
import subprocess
import sys
import zipfile
from importlib import resources

import pytest
import torch

import torchmove as tm
from torchmove.errors import ParameterError
from torchmove.kinematics import Robot

torch.set_num_threads(1)

REPO = pathlib.Path(__file__).resolve().parents[1]
NAMES = ["human_arm", "humanoid1", "humanoid2", "humanoid3", "kibo"]  # the demonstrator's convention
ALL = NAMES + ["g1_right_arm"]
SHARED_G1 = REPO.parent / "shared" / "robots" / "g1_29dof_rev_1_0.urdf"
JOINTS = ["shoulder_abduction", "shoulder_flexion", "shoulder_rotation", "elbow_flexion"]
SPEC = {  # contract: L_upper, L_fore, elbow limits
    "human_arm": (0.28, 0.29, (-0.05, 2.6)),
    "humanoid1": (0.28, 0.29, (-0.05, 2.6)),
    "humanoid2": (0.34, 0.22, (-0.05, 2.6)),
    "humanoid3": (0.22, 0.36, (-0.05, 2.6)),
    "kibo": (0.12, 0.12, (0.0, 110 / 180 * math.pi)),
}


def test_names_and_paths():
    assert tm.robots.names() == ALL
    assert tm.robots.names(convention="demonstrator") == NAMES
    assert tm.robots.names(convention="unitree_g1") == ["g1_right_arm"]
    with pytest.raises(ParameterError, match="convention = 'human'"):
        tm.robots.names(convention="human")
    for n in ALL:
        p = tm.robots.path(n)
        assert isinstance(p, pathlib.Path) and p.is_file() and p.name == f"{n}.urdf"
        assert resources.files("torchmove.robots").joinpath(f"{n}.urdf").read_text() == p.read_text()
    with pytest.raises(ParameterError, match="unknown bundled robot"):
        tm.robots.path("nao")
    with pytest.raises(ParameterError):
        tm.robots.load(3)


@pytest.mark.parametrize("name", NAMES)
def test_convention(name):
    r = tm.robots.load(name)
    Lu, Lf, elbow = SPEC[name]
    assert r.name == name and r.end_link == "hand" and r.base_link == "torso"
    assert r.joint_names == JOINTS and r.dof == 4
    torch.testing.assert_close(r.link_lengths, torch.tensor([0, 0, Lu, Lf], dtype=torch.float64), atol=1e-15, rtol=0)
    assert r.reach == pytest.approx(Lu + Lf, abs=1e-15)
    lim = [[-0.5, 3.1], [-0.9, 3.1], [-1.5, 1.5], list(elbow)]
    assert r.joint_limits.tolist() == lim
    assert r.shoulder_position.tolist() == [0.0, -0.18, 0.45]
    assert r.held_joints == {}
    pi = math.pi
    # zero pose hangs down; each joint moves the way the convention says
    z = torch.zeros(4, dtype=torch.float64)
    torch.testing.assert_close(r.fk(z), torch.tensor([0, 0, -(Lu + Lf)], dtype=torch.float64), atol=1e-15, rtol=0)
    up = r.fk(torch.tensor([0.3, 0, 0, 0], dtype=torch.float64))
    assert up[1] < 0 and up[2] > -(Lu + Lf)  # abduction: sideways to -y
    fw = r.fk(torch.tensor([0, 0.3, 0, 0], dtype=torch.float64))
    assert fw[0] > 0 and abs(fw[1]) < 1e-15  # flexion: forward
    el = r.fk(torch.tensor([0, 0, 0, pi / 2], dtype=torch.float64))
    torch.testing.assert_close(el, torch.tensor([Lf, 0, -Lu], dtype=torch.float64), atol=1e-15, rtol=0)
    rot = r.fk(torch.tensor([0, 0, 0.4, pi / 2], dtype=torch.float64))
    assert rot[1] > 0  # internal rotation of the right forearm: towards +y (across the body)
    # the elbow's own axis is the last stage: every stage is axis-aligned (the fast kernel path)
    assert all(s.aligned is not None for s in r._stages)


def test_urdf_files_are_simple():
    for n in ALL:
        text = tm.robots.path(n).read_text()
        assert text.startswith('<?xml version="1.0" encoding="utf-8"?>')
        for tag in ("<inertial", "<mesh", "<visual", "<collision"):
            assert tag not in text
        assert re.search(r'<robot name="%s">' % n, text)


def test_readme_table_matches_files():
    readme = (REPO / "robots" / "README.md").read_text()
    assert resources.files("torchmove.robots").joinpath("README.md").is_file()
    for n in NAMES:
        row = next(l for l in readme.splitlines() if l.startswith(f"| `{n}` |"))
        cells = [c.strip() for c in row.strip("|").split("|")]
        Lu, Lf, reach = float(cells[2]), float(cells[3]), float(cells[4])
        r = tm.robots.load(n)
        assert (Lu, Lf) == SPEC[n][:2]
        assert reach == pytest.approx(r.reach, abs=1e-12)
        lims = [[float(x) for x in re.findall(r"-?\d+(?:\.\d+)?", c)[-2:]] for c in cells[5:9]]
        if n == "kibo":
            lims[3] = [0.0, 110 / 180 * math.pi]
        torch.testing.assert_close(r.joint_limits, torch.tensor(lims, dtype=torch.float64), atol=1e-5, rtol=0)
    for j in JOINTS:
        assert f"`{j}`" in readme


def test_load_kwargs():
    r = tm.robots.load("human_arm", dtype=torch.float32, joints=["shoulder_flexion", "elbow_flexion"])
    assert r.dtype == torch.float32 and r.dof == 2 and r.held_joints == {"shoulder_abduction": 0.0,
                                                                          "shoulder_rotation": 0.0}
    assert isinstance(tm.Robot, type) and tm.Robot is Robot
    r = tm.robots.load("kibo", fixed_values={"shoulder_rotation": 0.2}, joints=JOINTS[:2] + JOINTS[3:])
    assert r.joint_names == ["shoulder_abduction", "shoulder_flexion", "elbow_flexion"]


def test_wheel_ships_urdfs(tmp_path):
    """A non-editable build (the wheel `pip install .` installs) contains the URDFs and the README, and the
    package imported from it finds and loads them through importlib.resources (no repository on the path)."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PIP_NO_INDEX="1")
    src = tmp_path / "src"  # build from a copy: setuptools writes build/ and *.egg-info into the source tree
    for d in ("torchmove", "robots"):
        shutil.copytree(REPO / d, src / d, ignore=shutil.ignore_patterns("__pycache__"))
    for f in ("pyproject.toml", "setup.py", "README.md"):
        if (REPO / f).is_file():
            shutil.copy(REPO / f, src / f)
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                          "-w", str(tmp_path / "dist"), str(src)], capture_output=True, text=True, env=env,
                         cwd=tmp_path, timeout=300)
    if out.returncode != 0:
        pytest.skip(f"cannot build a wheel here: {out.stderr[-500:]}")
    (whl,) = list((tmp_path / "dist").glob("torchmove-*.whl"))
    with zipfile.ZipFile(whl) as z:
        members = set(z.namelist())
        z.extractall(tmp_path / "site")
    for n in ALL:
        assert f"torchmove/robots/{n}.urdf" in members
    assert "torchmove/robots/README.md" in members and "torchmove/robots/LICENSE.g1_right_arm" in members
    code = ("import torchmove, torchmove.robots as R, pathlib, sys; "
            "site = pathlib.Path(sys.argv[1]).resolve(); "
            "assert pathlib.Path(torchmove.__file__).resolve().is_relative_to(site), torchmove.__file__; "
            "ps = [R.path(n) for n in R.names()]; "
            "assert all(p.is_file() and p.resolve().is_relative_to(site) for p in ps), ps; "
            "r = R.load('kibo'); g = R.load('g1_right_arm'); print(r.reach, r.dof, g.dof)")
    env["PYTHONPATH"] = str(tmp_path / "site")
    res = subprocess.run([sys.executable, "-c", code, str(tmp_path / "site")], capture_output=True, text=True,
                         env=env, cwd=tmp_path, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["0.24", "4", "6"]


def test_urdf_with_a_byte_order_mark_loads_as_text_file_and_dict(tmp_path):
    import torchmove as tm

    text = tm.robots.path("humanoid2").read_text()
    f = tmp_path / "bom.urdf"
    f.write_bytes(b"\xef\xbb\xbf" + text.encode())
    r = tm.Robot.from_urdf(f, "hand")
    r2 = tm.Robot.from_urdf("\ufeff" + text, "hand")
    r3 = tm.Robot.from_dict(r.to_dict())
    q = torch.zeros(4, dtype=torch.float64)
    for other in (r2, r3):
        torch.testing.assert_close(other.fk(q), r.fk(q))


def test_source_checkout_uses_the_top_level_robots_folder():
    """Run from a checkout, torchmove.robots is the top-level robots/ folder (installed, the same files are
    the package torchmove.robots; test_wheel_ships_urdfs checks that)."""
    import torchmove.robots as R

    if pathlib.Path(tm.__file__).resolve().parent != REPO / "torchmove":
        pytest.skip("torchmove is not imported from this checkout")
    assert pathlib.Path(R.__file__).resolve() == REPO / "robots" / "__init__.py"
    assert R.path("kibo").resolve() == REPO / "robots" / "kibo.urdf"
    assert not (REPO / "torchmove" / "robots").exists()


def test_g1_right_arm_is_the_chain_of_the_upstream_urdf():
    """The bundled kinematics-only extract gives the same robot as the full upstream G1 URDF's chain
    torso_link -> right_wrist_pitch_link (same joints, limits, shoulder, FK bit for bit), and carries its
    licence."""
    g = tm.robots.load("g1_right_arm")
    assert g.joint_names == ["right_shoulder_pitch_joint", "right_shoulder_roll_joint", "right_shoulder_yaw_joint",
                             "right_elbow_joint", "right_wrist_roll_joint", "right_wrist_pitch_joint"]
    assert g.base_link == "torso_link" and g.end_link == "right_wrist_pitch_link" == tm.robots.end_link("g1_right_arm")
    assert g.reach == pytest.approx(0.3644, abs=5e-5) and not g.uses_pk
    lic = resources.files("torchmove.robots").joinpath("LICENSE.g1_right_arm").read_text()
    assert "BSD 3-Clause" in lic and "Unitree Robotics" in lic
    assert "g1_right_arm" in (REPO / "robots" / "README.md").read_text()
    if not SHARED_G1.is_file():
        pytest.skip(f"{SHARED_G1} not found (needs ../shared/robots beside the repository)")
    s = Robot.from_urdf(SHARED_G1, "right_wrist_pitch_link", "torso_link")
    assert s.joint_names == g.joint_names
    assert torch.equal(s.joint_limits, g.joint_limits) and torch.equal(s.shoulder_position, g.shoulder_position)
    q = torch.rand(500, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 4 - 2
    assert torch.equal(g.fk(q), s.fk(q))
    assert torch.equal(g.link_lengths, s.link_lengths)
