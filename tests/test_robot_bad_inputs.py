"""Bad or extreme inputs to Robot / the URDF reader / torchmove.robots (issue 12): each ends in a torchmove
error of the expected class whose message names the offending argument or URDF field, or in a correct
result (the last tests). Single-threaded (OMP_NUM_THREADS=1)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import torchmove as tm
from torchmove.errors import (DataFormatError, IncompatibleError, ModelFormatError, NonFiniteError,
                              ParameterError, ShapeError, TorchmoveError)
from torchmove.kinematics import Robot

torch.set_num_threads(1)


def urdf(joints_xml, links=None, name="t"):
    import re
    links = links if links is not None else sorted(set(re.findall(r'link="([^"]+)"', joints_xml)))
    return f'<robot name="{name}">' + "".join(f'<link name="{l}"/>' for l in links) + joints_xml + "</robot>"


def joint(name="j", type_="revolute", parent="b", child="h", xyz="0 0 -0.3", rpy="0 0 0", axis="0 1 0",
          limit=("-1", "1"), extra=""):
    ax = f'<axis xyz="{axis}"/>' if axis is not None else ""
    lim = (f'<limit lower="{limit[0]}" upper="{limit[1]}" effort="1" velocity="1"/>' if limit is not None else "")
    return (f'<joint name="{name}" type="{type_}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{xyz}" rpy="{rpy}"/>{ax}{lim}{extra}</joint>')


ARM = tm.robots.path("human_arm").read_text()
TWO = urdf(joint("a", parent="b", child="l", xyz="0 0 0") + joint("e", parent="l", child="h"))


def from_urdf(src, end="h", **kw):
    return lambda: Robot.from_urdf(src, end, **kw)


def arm(**kw):
    end = kw.pop("end", "hand")
    return lambda: Robot.from_urdf(ARM, end, **kw)


def on_arm(f):
    return lambda: f(tm.robots.load("human_arm"))


Q = torch.zeros(5, 4, dtype=torch.float64)
QN = Q.clone()
QN[3, 2] = float("nan")
QI = Q.clone()
QI[0, 0] = -float("inf")
_BODY = '<link name="b"/><link name="h"/>' + joint() + "</robot>"
BILLION_LAUGHS = ('<?xml version="1.0"?><!DOCTYPE robot [<!ENTITY a0 "aaaaaaaaaa">'
                  + "".join(f'<!ENTITY a{i + 1} "' + f"&a{i};" * 10 + '">' for i in range(9))
                  + ']><robot name="&a9;">' + _BODY)
EXTERNAL_ENTITY = ('<?xml version="1.0"?><!DOCTYPE robot [<!ENTITY x SYSTEM "file:///etc/passwd">]>'
                   '<robot name="&x;">' + _BODY)
EARLY_MIMIC = urdf(joint("m", parent="b", child="l1", xyz="0 0 0", extra='<mimic joint="a"/>')
                   + joint("a", parent="l1", child="h"))

# (id, callable, error class, regex the message must match: it names the argument or the URDF field)
CASES = [
    # ------------------------------------------------------------------ the source
    ("empty str", from_urdf(""), ModelFormatError, "URDF text is empty"),
    ("blank str", from_urdf("  \n\t "), ModelFormatError, "URDF text is empty"),
    ("empty bytes", from_urdf(b""), ModelFormatError, "URDF text is empty"),
    ("int source", from_urdf(12345), ModelFormatError, "URDF source of type int"),
    ("None source", from_urdf(None), ModelFormatError, "URDF source of type NoneType"),
    ("missing file", from_urdf("no/such/file.urdf"), DataFormatError, "URDF file 'no/such/file.urdf' does not exist"),
    ("directory", from_urdf("."), DataFormatError, "URDF file '.' does not exist \\(or is not a file\\)"),
    ("bytes not utf-8", from_urdf(b"\xff\xfe<robot name='x'/>"), ModelFormatError, "URDF bytes are not UTF-8"),
    ("text that is no XML", from_urdf("robot\nname"), ModelFormatError, "neither XML text"),
    # ------------------------------------------------------------------ the XML / URDF content
    ("malformed XML", from_urdf("<robot name='x'><link name='a'></robot>", "a"), ModelFormatError, "malformed URDF XML"),
    ("entity expansion bomb", from_urdf(BILLION_LAUGHS), ModelFormatError, "malformed URDF XML.*amplification"),
    ("external entity", from_urdf(EXTERNAL_ENTITY), ModelFormatError, "malformed URDF XML.*external entity"),
    ("root not robot", from_urdf("<sdf><link name='a'/></sdf>", "a"), ModelFormatError, "root element is <sdf>"),
    ("xyz not a number", from_urdf(urdf(joint(xyz="0 zero 1"))), ModelFormatError, "joint 'j', origin xyz"),
    ("xyz two numbers", from_urdf(urdf(joint(xyz="0 1"))), ModelFormatError, "joint 'j', origin xyz"),
    ("xyz 1e200", from_urdf(urdf(joint(xyz="0 0 1e200"))), ModelFormatError, "joint 'j' has origin xyz"),
    ("xyz nan", from_urdf(urdf(joint(xyz="0 nan 0"))), ModelFormatError, "joint 'j' has origin xyz"),
    ("xyz inf", from_urdf(urdf(joint(xyz="inf 0 0"))), ModelFormatError, "joint 'j' has origin xyz"),
    ("rpy 1e300", from_urdf(urdf(joint(rpy="1e300 0 0"))), ModelFormatError, "joint 'j' has origin rpy"),
    ("axis zero", from_urdf(urdf(joint(axis="0 0 0"))), ModelFormatError, "joint 'j' has axis xyz"),
    ("axis nan", from_urdf(urdf(joint(axis="nan 0 1"))), ModelFormatError, "joint 'j' has axis xyz"),
    ("limit not a number", from_urdf(urdf(joint(limit=("abc", "1")))), ModelFormatError, "joint 'j', limit lower"),
    ("limit nan", from_urdf(urdf(joint(limit=("nan", "1")))), ModelFormatError, "joint 'j' has limit lower"),
    ("limit lower > upper", from_urdf(urdf(joint(limit=("2", "1")))), ModelFormatError, "joint 'j' has limit lower=2.0 > upper=1.0"),
    ("unknown joint type", from_urdf(urdf(joint(type_="hinge"))), ModelFormatError, "joint 'j' has type 'hinge'"),
    ("undefined child link", from_urdf(urdf(joint(), links=["b"])), ModelFormatError, "joint 'j' has child link 'h', which is not defined"),
    ("duplicate link", from_urdf(urdf(joint(), links=["b", "h", "b"])), ModelFormatError, "links \\['b'\\] are defined more than once"),
    ("duplicate joint", from_urdf(urdf(joint(child="l") + joint(parent="l"))), ModelFormatError, "joint 'j' is defined more than once"),
    ("link child twice", from_urdf(urdf(joint("a") + joint("c"))), ModelFormatError, "link 'h' is the child of two joints"),
    ("mimic undefined", from_urdf(urdf(joint(extra='<mimic joint="zz"/>'))), ModelFormatError, "joint 'j' mimics joint 'zz'"),
    ("mimic multiplier text", from_urdf(urdf(joint(extra='<mimic joint="j" multiplier="x"/>'))), ModelFormatError, "joint 'j', mimic multiplier"),
    ("mimic multiplier inf", from_urdf(urdf(joint("a", child="l") + joint(parent="l", extra='<mimic joint="a" multiplier="inf"/>'))),
     ModelFormatError, "joint 'j' has mimic multiplier"),
    ("joint without name", from_urdf(urdf(joint().replace(' name="j"', ""))), ModelFormatError, "joint.*name"),
    ("joint without parent", from_urdf(urdf(joint().replace('<parent link="b"/>', ""), links=["b", "h"])), ModelFormatError, "joint 'j'.*parent"),
    ("mimic loop", from_urdf(urdf(joint("a", child="l", extra='<mimic joint="c"/>') + joint("c", parent="l", child="m", extra='<mimic joint="a"/>') + joint("d", parent="m"))),
     ModelFormatError, "mimic joints .* form a loop"),
    # ------------------------------------------------------------------ the chain arguments
    ("end_link missing", arm(end="hnd"), ModelFormatError, "end_link 'hnd' is not a link.*'hand'"),
    ("base_link missing", arm(base_link="trso"), ModelFormatError, "base_link 'trso' is not a link.*'torso'"),
    ("end not below base", arm(end="upper_arm", base_link="forearm"), ModelFormatError, "end_link 'upper_arm' is not below base_link 'forearm'"),
    ("end_link not str", arm(end=3), ParameterError, "end_link must be a link name"),
    ("base_link not str", arm(base_link=["torso"]), ParameterError, "base_link must be a link name"),
    ("no movable joint", arm(end="shoulder_base"), ModelFormatError, "no movable joint"),
    ("zero-DOF below base", arm(base_link="forearm"), ModelFormatError, "no movable joint"),
    ("joints unknown", arm(joints=["shoulder_abduction", "wrist"]), IncompatibleError, "joints names 'wrist', which is not a joint"),
    ("joints fixed", arm(joints=["forearm_to_hand"]), IncompatibleError, "joints names 'forearm_to_hand', which is a fixed joint"),
    ("joints off chain", arm(end="upper_arm", joints=["elbow_flexion"]), IncompatibleError, "joints names 'elbow_flexion', which is not on the chain"),
    ("joints duplicated", arm(joints=["elbow_flexion", "elbow_flexion"]), ParameterError, "joints names \\['elbow_flexion'\\] more than once"),
    ("joints empty", arm(joints=[]), ParameterError, "joints is empty"),
    ("joints an int", arm(joints=5), ParameterError, "joints = 5"),
    ("joints not str", arm(joints=[1]), ParameterError, "joints must be joint names"),
    ("fixed_values unknown", arm(joints=["elbow_flexion"], fixed_values={"wrist": 1.0}), IncompatibleError, "fixed_values names 'wrist'"),
    ("fixed_values nan", arm(joints=["elbow_flexion"], fixed_values={"shoulder_flexion": float("nan")}), ParameterError, "fixed_values\\['shoulder_flexion'\\]"),
    ("fixed_values text", arm(joints=["elbow_flexion"], fixed_values={"shoulder_flexion": "up"}), ParameterError, "fixed_values\\['shoulder_flexion'\\]"),
    ("fixed_values not a dict", arm(joints=["elbow_flexion"], fixed_values=[("shoulder_flexion", 1.0)]), ParameterError, "fixed_values = "),
    ("fixed_values active", arm(joints=["elbow_flexion"], fixed_values={"elbow_flexion": 1.0}), ParameterError, "fixed_values names the active joint"),
    ("dtype int", arm(dtype=torch.int64), ParameterError, "dtype torch.int64"),
    ("dtype str", arm(dtype="float64"), ParameterError, "dtype 'float64'"),
    ("dtype complex", arm(dtype=torch.complex128), ParameterError, "dtype torch.complex128"),
    ("device typo", arm(device="cude"), ParameterError, "device 'cude'"),
    ("device absent", arm(device="cuda:7"), ParameterError, "device 'cuda:7'"),
    ("name not str", arm(name=5), ParameterError, "name must be a str"),
    ("kernel unknown", arm(kernel="fastest"), ParameterError, "kernel = 'fastest'"),
    ("kernel fast refused", from_urdf(EARLY_MIMIC, kernel="fast"), ModelFormatError, "kernel='auto' or 'pk'"),
    # ------------------------------------------------------------------ q, duration
    ("q last dim", on_arm(lambda r: r.fk(torch.zeros(5, 3, dtype=torch.float64))), ShapeError, "q"),
    ("q 0-dim", on_arm(lambda r: r.fk(torch.tensor(0.0, dtype=torch.float64))), ShapeError, "q"),
    ("q nan", on_arm(lambda r: r.fk(QN)), NonFiniteError, "q.*\\(3, 2\\)"),
    ("q -inf", on_arm(lambda r: r.fk(QI)), NonFiniteError, "q"),
    ("q bool", on_arm(lambda r: r.fk(torch.zeros(2, 4, dtype=torch.bool))), ParameterError, "q has dtype torch.bool"),
    ("q complex", on_arm(lambda r: r.fk(torch.zeros(2, 4, dtype=torch.complex128))), ParameterError, "q has dtype torch.complex128"),
    ("q strings", on_arm(lambda r: r.fk([["a", "b", "c", "d"]])), ParameterError, "q = .* cannot be read as numbers"),
    ("q ragged", on_arm(lambda r: r.fk([[0.0, 1.0], [0.0]])), ParameterError, "q = .* cannot be read as numbers"),
    ("q None", on_arm(lambda r: r.fk(None)), TorchmoveError, "q"),
    ("features T=1", on_arm(lambda r: r.task_features(torch.zeros(3, 1, 4, dtype=torch.float64))), ShapeError, "q has shape \\(3, 1, 4\\)"),
    ("features nan", on_arm(lambda r: r.task_features(QN[None])), NonFiniteError, "q"),
    ("duration 0", on_arm(lambda r: r.task_features(Q, duration=0.0)), ParameterError, "duration = 0.0"),
    ("duration nan", on_arm(lambda r: r.task_features(Q, duration=float("nan"))), ParameterError, "duration = nan"),
    ("duration text", on_arm(lambda r: r.task_features(Q, duration="1s")), ParameterError, "duration = '1s'"),
    ("duration bool", on_arm(lambda r: r.task_features(Q, duration=True)), ParameterError, "duration = True"),
    ("duration tensor", on_arm(lambda r: r.task_features(Q, duration=torch.ones(2))), ParameterError, "duration must be one number"),
    ("features of zero reach", lambda: Robot.from_urdf(urdf(joint(xyz="0 0 0")), "h").task_features(Q[:, :1]), ModelFormatError, "reach 0.0"),
    # ------------------------------------------------------------------ with_limits / to / from_dict / robots
    ("limits unknown joint", on_arm(lambda r: r.with_limits(wrist=(0, 1))), IncompatibleError, "with_limits names 'wrist'"),
    ("limits low > high", on_arm(lambda r: r.with_limits(elbow_flexion=(1.0, 0.0))), ParameterError, "limits for 'elbow_flexion'.*low <= high"),
    ("limits nan", on_arm(lambda r: r.with_limits(elbow_flexion=(float("nan"), 1.0))), ParameterError, "limits for 'elbow_flexion'"),
    ("limits in degrees", on_arm(lambda r: r.with_limits(elbow_flexion=(0.0, 150.0))), ParameterError, "limits for 'elbow_flexion'.*looks like degrees; limits are in radians"),
    ("limits degrees array", on_arm(lambda r: r.with_limits(np.rad2deg(r.joint_limits.numpy()))), ParameterError, "looks like degrees"),
    ("limits shape", on_arm(lambda r: r.with_limits(torch.zeros(3, 2))), ShapeError, "limits has shape \\(3, 2\\)"),
    ("limits text", on_arm(lambda r: r.with_limits("wide")), ParameterError, "limits = 'wide'"),
    ("limits scalar", on_arm(lambda r: r.with_limits(elbow_flexion=1.0)), ParameterError, "limits for 'elbow_flexion' = 1.0"),
    ("limits str pair", on_arm(lambda r: r.with_limits(elbow_flexion="01")), ParameterError, "limits for 'elbow_flexion'"),
    ("to device typo", on_arm(lambda r: r.to("cude")), ParameterError, "device 'cude'"),
    ("to int dtype", on_arm(lambda r: r.to(torch.int32)), ParameterError, "dtype torch.int32"),
    ("from_dict not a dict", lambda: Robot.from_dict([1, 2]), DataFormatError, "format 'list'"),
    ("from_dict version", on_arm(lambda r: Robot.from_dict(dict(r.to_dict(), version=99))), DataFormatError, "version 99"),
    ("from_dict no urdf", on_arm(lambda r: Robot.from_dict({k: v for k, v in r.to_dict().items() if k != "urdf"})), DataFormatError, "lacks the field 'urdf'"),
    ("from_dict dtype", on_arm(lambda r: Robot.from_dict(dict(r.to_dict(), dtype="float9"))), DataFormatError, "dtype 'float9'"),
    ("from_dict limits length", on_arm(lambda r: Robot.from_dict(dict(r.to_dict(), joint_limits=[[0, 1]]))), DataFormatError, "1 joint_limits for 4 joints"),
    ("robots unknown", lambda: tm.robots.load("r2d2"), ParameterError, "unknown bundled robot 'r2d2'"),
    ("robots not a name", lambda: tm.robots.path(3), ParameterError, "unknown bundled robot 3"),
]


@pytest.mark.parametrize("call, cls, pattern", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input(call, cls, pattern):
    with pytest.raises(cls, match=pattern) as info:
        call()
    assert isinstance(info.value, TorchmoveError) and isinstance(info.value, ValueError)
    assert "expected" in str(info.value) or "looks like degrees" in str(info.value) or "use kernel" in str(info.value)


def test_cases_are_distinct_and_many():
    assert len(CASES) >= 30 and len({c[0] for c in CASES}) == len(CASES)


# ------------------------------------------------------------------------------ extreme inputs, correct results
def test_q_dtypes_layouts_compute_correctly():
    r = tm.robots.load("human_arm")
    g = torch.Generator().manual_seed(0)
    q = torch.rand(40, 4, generator=g, dtype=torch.float64) * 2 - 1
    ref = r.fk(q)
    torch.testing.assert_close(r.fk(torch.zeros(3, 4, dtype=torch.int64)), r.fk(torch.zeros(3, 4, dtype=torch.float64)))
    for dt, tol in ((torch.float32, 1e-6), (torch.float16, 2e-3), (torch.bfloat16, 2e-2)):
        p = r.fk(q.to(dt))
        assert p.dtype == dt and (p.double() - ref).abs().max() <= tol
        f = r.task_features(q.reshape(4, 10, 4).to(dt), 1.0)
        assert f.dtype == dt and f.isfinite().all()
        qg = q.to(dt).requires_grad_(True)
        r.fk(qg).sum().backward()
        assert qg.grad.dtype == dt and qg.grad.isfinite().all()
    qn = q.t().contiguous().t()  # non-contiguous
    assert not qn.is_contiguous()
    torch.testing.assert_close(r.fk(qn), ref, atol=0, rtol=0)
    torch.testing.assert_close(r.fk(q[::2]), ref[::2], atol=0, rtol=0)  # strided
    torch.testing.assert_close(r.fk(q[:1].expand(5, 4)), ref[:1].expand(5, 3), atol=0, rtol=0)  # stride 0
    assert r.fk(torch.zeros(0, 4, dtype=torch.float64)).shape == (0, 3)
    assert r.fk(np.zeros((2, 4))).dtype == torch.float64
    assert r.fk(torch.full((2, 4), 1e6, dtype=torch.float64)).isfinite().all()  # huge angles: finite


def test_zero_length_arm_and_extreme_but_valid_urdfs():
    r = Robot.from_urdf(urdf(joint(xyz="0 0 0")), "h")  # every joint at one point: reach 0
    assert r.reach == 0.0 and r.fk(torch.ones(2, 1, dtype=torch.float64)).abs().max() == 0
    big = Robot.from_urdf(urdf(joint("a", child="l", xyz="0 0 0") + joint(parent="l", xyz="0 0 -9000")), "h")
    assert big.reach == pytest.approx(9000.0)
    unbounded = Robot.from_urdf(urdf(joint(limit=("-inf", "inf"))), "h")
    assert unbounded.joint_limits[0].tolist() == [-math.inf, math.inf]
    no_effort = urdf(joint()).replace(' effort="1" velocity="1"', "")  # kinematics needs neither
    assert Robot.from_urdf(no_effort, "h").joint_limits[0].tolist() == [-1.0, 1.0]
    assert Robot.from_urdf(b"\xef\xbb\xbf" + TWO.encode(), "h").dof == 2  # BOM in bytes
    assert Robot.from_urdf('<?xml version="1.0" encoding="utf-8"?>\n' + TWO, "h").dof == 2


def test_with_limits_radians_and_restores():
    r = tm.robots.load("human_arm")
    ok = r.with_limits(shoulder_rotation=(-2 * math.pi, 2 * math.pi), elbow_flexion=(0.0, math.inf))
    assert ok.joint_limits[2].tolist() == [-2 * math.pi, 2 * math.pi]
    # a URDF's own limit beyond 2 pi is kept (and survives to_dict / from_dict)
    wide = Robot.from_urdf(urdf(joint(limit=("-12", "12"))), "h")
    again = Robot.from_dict(wide.with_limits(j=(-12.0, 1.0)).to_dict())
    assert again.joint_limits[0].tolist() == [-12.0, 1.0]
    with pytest.raises(ParameterError, match="looks like degrees"):
        wide.with_limits(j=(-90.0, 90.0))
    slide = Robot.from_urdf(urdf(joint(type_="prismatic", limit=("-1", "1"))), "h")
    assert slide.with_limits(j=(-20.0, 20.0)).joint_limits[0].tolist() == [-20.0, 20.0]  # metres: no check
