"""Bad or extreme inputs to the Python API outside the robot / data / HMM / primitive-file suites (issue 12):
generate and its options, the primitive's methods, the basis, the prior, the baselines, retargeting and the
Lightning pieces. Each case must end in the torchmove error class given, with a message that names the
offending argument (the regular expression). The last tests pin the extreme inputs that have a correct result.
Single-threaded (OMP_NUM_THREADS=1)."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

import torchmove as tm
from torchmove.errors import (DataFormatError, IncompatibleError, NonFiniteError, ParameterError, ShapeError,
                              TorchmoveError)

torch.set_num_threads(1)
NAN, INF = math.nan, math.inf


@pytest.fixture(scope="module")
def setup():
    demos = tm.data.synthetic("hand_raise", n=10, seed=0)
    human = tm.robots.load("human_arm")
    prim = tm.MovementPrimitive.learn(demos, human)
    q = demos.to_tensor()
    return dict(prim=prim, human=human, robot=tm.robots.load("humanoid2"), q=q, qs=q[:3, 0].clone(),
                qg=q[:3, -1].clone(), P=prim.basis.n_components + 1, demos=demos)


def _gen(**kw):
    def call(s):
        qs = kw.pop("qs", s["qs"]) if "qs" in kw else s["qs"]
        qg = kw.pop("qg", s["qg"]) if "qg" in kw else s["qg"]
        args = {k: (v(s) if callable(v) and not isinstance(v, type) and k not in ("init",) else v) for k, v in kw.items()}
        if callable(kw.get("init")) and not hasattr(kw["init"], "initial_weights"):
            args["init"] = kw["init"](s)
        return tm.generate(s["prim"], s["robot"], qs(s) if callable(qs) else qs, qg(s) if callable(qg) else qg, **args)
    return call


def _w(value, s, shape="P"):
    return torch.full((3, 4, s["P"]), value, dtype=torch.float64)


CASES = [
    # q_start / q_goal
    ("q_start NaN", _gen(qs=lambda s: torch.full_like(s["qs"], NAN)), NonFiniteError, "q_start"),
    ("q_start inf", _gen(qs=lambda s: torch.full_like(s["qs"], INF)), NonFiniteError, "q_start"),
    ("q_goal NaN", _gen(qg=lambda s: torch.full_like(s["qg"], NAN)), NonFiniteError, "q_goal"),
    ("q_start 3-D", _gen(qs=lambda s: s["qs"][None]), ShapeError, "q_start"),
    ("q_start 5 joints", _gen(qs=torch.zeros(3, 5, dtype=torch.float64)), ShapeError, "q_start"),
    ("q_start scalar", _gen(qs=torch.tensor(0.1, dtype=torch.float64)), ShapeError, "q_start"),
    ("q_start empty vs 3", _gen(qs=lambda s: s["qs"][:0]), ShapeError, "q_start"),
    ("q_goal empty vs 3", _gen(qg=lambda s: s["qg"][:0]), ShapeError, "q_goal"),
    ("q_start string", _gen(qs="a"), ShapeError, "q_start"),
    ("q_start None", _gen(qs=lambda s: None), ShapeError, "q_start"),
    ("q_start bool", _gen(qs=lambda s: s["qs"] > 0), ParameterError, "q_start"),
    ("q_start complex", _gen(qs=lambda s: s["qs"].to(torch.complex128)), ParameterError, "q_start"),
    ("q_goal bool numpy", _gen(qg=lambda s: s["qg"].numpy() > 0), ParameterError, "q_goal"),
    ("q_start B mismatch", _gen(qs=lambda s: s["q"][:2, 0]), ShapeError, "q_start"),
    ("q_start meta device", _gen(qs=lambda s: s["qs"].to("meta")), IncompatibleError, "q_start"),
    # delta / steps / lr / tol / method / init / generator
    ("delta -1", _gen(delta=-1.0), ParameterError, "delta"),
    ("delta NaN", _gen(delta=NAN), ParameterError, "delta"),
    ("delta string", _gen(delta="a"), ParameterError, "delta"),
    ("delta None", _gen(delta=None), ParameterError, "delta"),
    ("delta bool", _gen(delta=True), ParameterError, "delta"),
    ("delta 1e12", _gen(delta=1e12), ParameterError, "delta"),
    ("delta tensor", _gen(delta=torch.tensor(0.3)), ParameterError, "delta"),
    ("steps 0", _gen(steps=0), ParameterError, "steps"),
    ("steps -1", _gen(steps=-1), ParameterError, "steps"),
    ("steps 1.5", _gen(steps=1.5), ParameterError, "steps"),
    ("steps string", _gen(steps="a"), ParameterError, "steps"),
    ("steps bool", _gen(steps=True), ParameterError, "steps"),
    ("lr 0", _gen(lr=0.0), ParameterError, "lr"),
    ("lr NaN", _gen(lr=NAN), ParameterError, "lr"),
    ("lr -1", _gen(lr=-1.0), ParameterError, "lr"),
    ("lr inf", _gen(lr=INF), ParameterError, "lr"),
    ("lr string", _gen(lr="x"), ParameterError, "lr"),
    ("tol -1", _gen(tol=-1.0), ParameterError, "tol"),
    ("tol NaN", _gen(tol=NAN), ParameterError, "tol"),
    ("tol inf", _gen(tol=INF), ParameterError, "tol"),
    ("tol string", _gen(tol="x"), ParameterError, "tol"),
    ("method unknown", _gen(method="foo"), ParameterError, "method"),
    ("method upper case", _gen(method="ADAM"), ParameterError, "method"),
    ("method int", _gen(method=3), ParameterError, "method"),
    ("init unknown", _gen(init="foo"), ParameterError, "init"),
    ("init None", _gen(init=None), ParameterError, "init"),
    ("init int", _gen(init=3), ParameterError, "init"),
    ("init shape", _gen(init=lambda s: torch.zeros(3, 4, 2, dtype=torch.float64)), ShapeError, "init"),
    ("init NaN", _gen(init=lambda s: _w(NAN, s)), NonFiniteError, "init"),
    ("init inf", _gen(init=lambda s: _w(INF, s)), NonFiniteError, "init"),
    ("generator int", _gen(init="random", generator=3), ParameterError, "generator"),
    ("strict_box string", _gen(strict_box="yes"), ParameterError, "strict_box"),
    ("fused string", _gen(fused="yes"), ParameterError, "fused"),
    # joint limits
    ("limits NaN", _gen(joint_limits=torch.full((4, 2), NAN, dtype=torch.float64)), NonFiniteError, "joint_limits"),
    ("limits inverted", _gen(joint_limits=torch.tensor([[1.0, 0.0]] * 4, dtype=torch.float64)), ParameterError,
     "joint_limits"),
    ("limits (4, 3)", _gen(joint_limits=torch.zeros(4, 3, dtype=torch.float64)), ShapeError, "joint_limits"),
    ("limits wrong B", _gen(joint_limits=torch.zeros(5, 4, 2, dtype=torch.float64)), ShapeError, "joint_limits"),
    ("limits string", _gen(joint_limits="x"), ShapeError, "joint_limits"),
    ("limits complex", _gen(joint_limits=torch.zeros(4, 2, dtype=torch.complex128)), ParameterError, "joint_limits"),
    # joint-space via-points
    ("via t=0", _gen(via=lambda s: [(0.0, s["qs"])]), ParameterError, r"via\[0\]"),
    ("via t=1", _gen(via=lambda s: [(1.0, s["qs"])]), ParameterError, r"via\[0\]"),
    ("via t NaN", _gen(via=lambda s: [(NAN, s["qs"])]), ParameterError, r"via\[0\]"),
    ("via t string", _gen(via=lambda s: [("a", s["qs"])]), ParameterError, r"via\[0\]"),
    ("via t list", _gen(via=lambda s: [([0.5], s["qs"])]), ParameterError, r"via\[0\]"),
    ("via values inf", _gen(via=lambda s: [(0.5, torch.full_like(s["qs"], INF))]), NonFiniteError, r"via\[0\]"),
    ("via values shape", _gen(via=lambda s: [(0.5, torch.zeros(2, 4, dtype=torch.float64))]), ShapeError, r"via\[0\]"),
    ("via not a list", _gen(via=0.5), ParameterError, "via"),
    ("via dict", _gen(via=lambda s: {0.5: s["qs"]}), ParameterError, "via"),
    ("via single item", _gen(via=lambda s: [0.5]), ParameterError, r"via\[0\]"),
    # task-space via-points
    ("via_hand tol 0", _gen(via_hand=[(0.5, torch.zeros(3), 0.0)]), ParameterError, r"via_hand\[0\]"),
    ("via_hand tol NaN", _gen(via_hand=[(0.5, torch.zeros(3), NAN)]), ParameterError, r"via_hand\[0\]"),
    ("via_hand tol -1", _gen(via_hand=[(0.5, torch.zeros(3), -1.0)]), ParameterError, r"via_hand\[0\]"),
    ("via_hand position NaN", _gen(via_hand=[(0.5, torch.full((3,), NAN), 0.01)]), NonFiniteError, r"via_hand\[0\]"),
    ("via_hand position 1e300", _gen(via_hand=[(0.5, torch.full((3,), 1e300, dtype=torch.float64), 0.01)]),
     ParameterError, r"via_hand\[0\]"),
    ("via_hand position mm", _gen(via_hand=[(0.5, torch.tensor([300.0, 0.0, -5000.0]), 0.01)]), ParameterError,
     r"via_hand\[0\].*metres"),
    ("via_hand position in millimetres", _gen(via_hand=[(0.5, torch.tensor([100.0, -250.0, 300.0]), 0.01)]),
     ParameterError, "via_hand.*millimetres"),
    ("via_hand position (4,)", _gen(via_hand=[(0.5, torch.zeros(4), 0.01)]), ShapeError, r"via_hand\[0\]"),
    ("via_hand pair", _gen(via_hand=[(0.5, torch.zeros(3))]), ParameterError, r"via_hand\[0\]"),
    ("via_hand t 2", _gen(via_hand=[(2.0, torch.zeros(3), 0.01)]), ParameterError, r"via_hand\[0\]"),
    ("via_hand not a list", _gen(via_hand=3), ParameterError, "via_hand"),
]

OBJECTS = [
    # primitive / robot arguments of generate
    ("generate primitive None", lambda s: tm.generate(None, s["robot"], s["qs"], s["qg"]), ParameterError, "primitive"),
    ("generate primitive path", lambda s: tm.generate("prim.pt", s["robot"], s["qs"], s["qg"]), ParameterError,
     "primitive.*MovementPrimitive.load"),
    ("generate robot None", lambda s: tm.generate(s["prim"], None, s["qs"], s["qg"]), ParameterError, "robot"),
    ("generate robot int", lambda s: tm.generate(s["prim"], 3, s["qs"], s["qg"]), ParameterError, "robot"),
    ("generate robot unknown name", lambda s: tm.generate(s["prim"], "foo", s["qs"], s["qg"]), ParameterError, "foo"),
    ("generate robot list with None", lambda s: tm.generate(s["prim"], [s["robot"], None, s["robot"]], s["qs"], s["qg"]),
     ParameterError, r"robot\[1\]"),
    ("generate robot list length", lambda s: tm.generate(s["prim"], [s["robot"]] * 2, s["qs"], s["qg"]), ShapeError,
     "robot"),
    ("generate robot empty list", lambda s: tm.generate(s["prim"], [], s["qs"], s["qg"]), ShapeError, "robot"),
    ("generate robot other joints", lambda s: tm.generate(s["prim"], "g1_right_arm", s["qs"], s["qg"]),
     IncompatibleError, "retarget|joints"),
    # joint values sized for that arm (what a user who forgot to retarget passes): the missing retarget is named
    ("generate robot other joints, its own joint count",
     lambda s: tm.generate(s["prim"], "g1_right_arm", torch.zeros(3, 6, dtype=torch.float64),
                           torch.zeros(3, 6, dtype=torch.float64)), IncompatibleError, r"retarget\(robot\)"),
    ("generate robot float32", lambda s: tm.generate(s["prim"], tm.robots.load("humanoid2").to(dtype=torch.float32),
                                                     s["qs"], s["qg"]), IncompatibleError, "robot"),
    # MovementPrimitive methods
    ("log_likelihood string", lambda s: s["prim"].log_likelihood("x"), ShapeError, "q"),
    ("log_likelihood NaN", lambda s: s["prim"].log_likelihood(torch.full((2, 100, 4), NAN, dtype=torch.float64)),
     NonFiniteError, "q"),
    ("log_likelihood wrong M", lambda s: s["prim"].log_likelihood(torch.zeros(2, 50, 4, dtype=torch.float64)),
     ShapeError, "q"),
    ("log_likelihood wrong J", lambda s: s["prim"].log_likelihood(torch.zeros(2, 100, 5, dtype=torch.float64)),
     ShapeError, "q"),
    ("log_likelihood robot None type", lambda s: s["prim"].log_likelihood(s["q"][:2], 3), IncompatibleError, "robot"),
    ("log_likelihood robot other joints", lambda s: s["prim"].log_likelihood(s["q"][:2], "g1_right_arm"),
     IncompatibleError, "joints"),
    ("save None", lambda s: s["prim"].save(None), ParameterError, "path"),
    ("save empty path", lambda s: s["prim"].save(""), ParameterError, "path"),
    ("save missing folder", lambda s: s["prim"].save("/nonexistent/dir/p.pt"), ParameterError, "path"),
    ("load None", lambda s: tm.MovementPrimitive.load(None), ParameterError, "path"),
    ("load folder", lambda s: tm.MovementPrimitive.load("/"), DataFormatError, "folder"),
    ("load missing", lambda s: tm.MovementPrimitive.load("/nonexistent.pt"), DataFormatError, "does not exist"),
    ("to cuda without CUDA", lambda s: (pytest.skip("CUDA present") if torch.cuda.is_available() else
                                        tm.MovementPrimitive.load(s["prim"].save(s["tmp"] / "p.pt")).to("cuda")),
     IncompatibleError, "cuda"),
    ("to float16", lambda s: tm.MovementPrimitive.load(s["prim"].save(s["tmp"] / "p.pt")).to(torch.float16),
     ParameterError, "float16"),
    ("to int64", lambda s: tm.MovementPrimitive.load(s["prim"].save(s["tmp"] / "p.pt")).to(torch.int64),
     ParameterError, "int64"),
    ("to junk", lambda s: tm.MovementPrimitive.load(s["prim"].save(s["tmp"] / "p.pt")).to("foo"), ParameterError,
     "to"),
    # learn
    ("learn M 1e7", lambda s: tm.MovementPrimitive.learn(s["demos"], s["human"], M=10 ** 7), ParameterError, "M"),
    ("learn M 2", lambda s: tm.MovementPrimitive.learn(s["demos"], s["human"], M=2), ParameterError, "M"),
    ("learn M float", lambda s: tm.MovementPrimitive.learn(s["demos"], s["human"], M=100.0), ParameterError, "M"),
    ("learn n_states 0", lambda s: tm.MovementPrimitive.learn(s["demos"], s["human"], n_states=0), ParameterError,
     "n_states"),
    ("learn n_states > M", lambda s: tm.MovementPrimitive.learn(s["demos"], s["human"], n_states=1000),
     ParameterError, "n_states"),
    ("learn variance 2", lambda s: tm.MovementPrimitive.learn(s["demos"], s["human"], variance=2.0), ParameterError,
     "variance"),
    ("learn variance NaN", lambda s: tm.MovementPrimitive.learn(s["demos"], s["human"], variance=NAN),
     ParameterError, "variance"),
    ("learn topology", lambda s: tm.MovementPrimitive.learn(s["demos"], s["human"], topology="foo"), TorchmoveError,
     "topology"),
    ("learn one demonstration", lambda s: tm.MovementPrimitive.learn(s["q"][:1], s["human"]), ShapeError, "q"),
    ("learn identical demonstrations", lambda s: tm.MovementPrimitive.learn(s["q"][:1].expand(5, -1, -1).clone(),
                                                                            s["human"]), DataFormatError, "variance"),
    ("learn demonstrator None", lambda s: tm.MovementPrimitive.learn(s["demos"], None), IncompatibleError,
     "demonstrator"),
    ("learn demonstrator other joints", lambda s: tm.MovementPrimitive.learn(s["demos"], "g1_right_arm"),
     IncompatibleError, "demonstrator"),
    # basis
    ("basis trajectory shape", lambda s: s["prim"].basis.trajectory(torch.zeros(2, 4, 2, dtype=torch.float64)),
     ShapeError, "weights"),
    ("basis trajectory t NaN", lambda s: s["prim"].basis.trajectory(torch.zeros(2, 4, s["P"], dtype=torch.float64),
                                                                    t=torch.tensor([NAN])), NonFiniteError, "t"),
    ("basis trajectory t 2", lambda s: s["prim"].basis.trajectory(torch.zeros(2, 4, s["P"], dtype=torch.float64),
                                                                  t=torch.tensor([2.0])), ParameterError, "t"),
    ("basis project NaN", lambda s: s["prim"].basis.project(torch.full((2, 100, 4), NAN, dtype=torch.float64)),
     NonFiniteError, "q"),
    ("basis bounds -1", lambda s: s["prim"].basis.bounds(-1.0), ParameterError, "delta"),
    ("basis interpolate NaN", lambda s: s["prim"].basis.interpolate(torch.full_like(s["qs"], NAN), s["qg"]),
     NonFiniteError, "q_start"),
    # prior
    ("weight_prior one demonstration", lambda s: tm.prior.weight_prior(s["prim"].basis, s["q"][:1]), ShapeError, "q"),
    ("weight_prior shrinkage 2", lambda s: tm.prior.weight_prior(s["prim"].basis, s["q"], shrinkage=2.0),
     ParameterError, "shrinkage"),
    ("weight_prior eps 0", lambda s: tm.prior.weight_prior(s["prim"].basis, s["q"], eps=0.0), ParameterError, "eps"),
    ("conditioned_weights q_start shape", lambda s: tm.prior.conditioned_weights(
        s["prim"].basis, tm.prior.weight_prior(s["prim"].basis, s["q"]), torch.zeros(2, 5), s["qg"]),
     ShapeError, "q_start"),
    ("conditioned_weights q_goal NaN", lambda s: tm.prior.conditioned_weights(
        s["prim"].basis, tm.prior.weight_prior(s["prim"].basis, s["q"]), s["qs"], torch.full_like(s["qg"], NAN)),
     NonFiniteError, "q_goal"),
    ("conditioned_weights string", lambda s: tm.prior.conditioned_weights(
        s["prim"].basis, tm.prior.weight_prior(s["prim"].basis, s["q"]), "x", s["qg"]), ShapeError, "q_start"),
    ("map_objective weight -1", lambda s: tm.prior.map_objective(tm.prior.weight_prior(s["prim"].basis, s["q"]),
                                                                 weight=-1.0), ParameterError, "weight"),
    # baselines
    ("slsqp q_start NaN", lambda s: tm.baselines.slsqp(s["prim"], s["robot"], torch.full_like(s["qs"], NAN), s["qg"]),
     NonFiniteError, "q_start"),
    ("replay NaN", lambda s: tm.baselines.replay(s["prim"], s["robot"], torch.full((2, 100, 4), NAN,
                                                                                     dtype=torch.float64)),
     NonFiniteError, "q"),
    ("criterion unknown", lambda s: tm.baselines.criterion_objective("foo"), ParameterError, "criterion"),
    # retargeting
    ("match_boundary NaN", lambda s: tm.match_boundary(torch.full((2, 4), NAN, dtype=torch.float64), s["human"],
                                                       s["robot"]), NonFiniteError, "q"),
    ("match_boundary shape", lambda s: tm.match_boundary(torch.zeros(2, 5, dtype=torch.float64), s["human"],
                                                         s["robot"]), ShapeError, "q"),
    ("match_boundary mode", lambda s: tm.match_boundary(s["qs"], s["human"], s["robot"], match="foo"),
     ParameterError, "match"),
    ("retarget robot None", lambda s: s["prim"].retarget(None), IncompatibleError, "robot"),
    ("retarget correspondence int", lambda s: s["prim"].retarget("g1_right_arm", correspondence=3), ParameterError,
     "correspondence"),
    ("retarget correspondence unknown joint", lambda s: s["prim"].retarget("g1_right_arm",
                                                                           correspondence={"foo": "bar"}),
     IncompatibleError, "correspondence"),
    ("retarget wrist_posture NaN", lambda s: s["prim"].retarget("g1_right_arm",
                                                                wrist_posture={"right_wrist_roll_joint": NAN}),
     ParameterError, "wrist_posture"),
    ("retarget base_rotation (2, 2)", lambda s: s["prim"].retarget("g1_right_arm", base_rotation=torch.eye(2)),
     ShapeError, "base_rotation"),
    ("retarget base_rotation scaled", lambda s: s["prim"].retarget("g1_right_arm", base_rotation=2 * torch.eye(3)),
     ParameterError, "base_rotation"),
    ("base_rotation left-handed", lambda s: tm.retarget.base_rotation("x", "x", "z"), ParameterError, "forward"),
    # Lightning pieces
    ("NaturalnessLoss primitive None", lambda s: tm.lightning.NaturalnessLoss(None), ParameterError, "primitive"),
    ("NaturalnessLoss robot int", lambda s: tm.lightning.NaturalnessLoss(s["prim"], 3), ParameterError, "robot"),
    ("NaturalnessLoss reduction", lambda s: tm.lightning.NaturalnessLoss(s["prim"], reduction="max"), ParameterError,
     "reduction"),
    ("NaturalnessLoss q string", lambda s: tm.lightning.NaturalnessLoss(s["prim"])("x"), ShapeError, "q"),
    ("NaturalnessLoss empty batch", lambda s: tm.lightning.NaturalnessLoss(s["prim"])(torch.zeros(0, 100, 4,
                                                                                               dtype=torch.float64)),
     ShapeError, "empty"),
    ("NaturalnessLoss NaN", lambda s: tm.lightning.NaturalnessLoss(s["prim"])(torch.full((2, 100, 4), NAN,
                                                                                       dtype=torch.float64)),
     NonFiniteError, "q"),
    ("AmortizedGenerator primitive None", lambda s: tm.lightning.AmortizedGenerator(None), ParameterError, "primitive"),
    ("AmortizedGenerator hidden 0", lambda s: tm.lightning.AmortizedGenerator(s["prim"], hidden=0), ParameterError,
     "hidden"),
    ("AmortizedGenerator depth -1", lambda s: tm.lightning.AmortizedGenerator(s["prim"], depth=-1), ParameterError,
     "depth"),
    ("AmortizedGenerator lr 0", lambda s: tm.lightning.AmortizedGenerator(s["prim"], lr=0.0), ParameterError, "lr"),
    ("AmortizedGenerator delta NaN", lambda s: tm.lightning.AmortizedGenerator(s["prim"], delta=NAN), ParameterError,
     "delta"),
    ("ShardWriter None", lambda s: tm.lightning.ShardWriter(None), ParameterError, "output_dir"),
    ("ShardWriter empty", lambda s: tm.lightning.ShardWriter(""), ParameterError, "output_dir"),
    ("PrimitiveLearner demonstrator None", lambda s: tm.lightning.PrimitiveLearner(None), ParameterError,
     "demonstrator"),
]


@pytest.fixture(scope="module")
def ctx(setup, tmp_path_factory):
    return dict(setup, tmp=tmp_path_factory.mktemp("bad"))


@pytest.mark.parametrize("name, call, error, pattern", CASES + OBJECTS, ids=[c[0] for c in CASES + OBJECTS])
def test_bad_input_is_refused(ctx, name, call, error, pattern):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(error, match=pattern):
            call(ctx)


def test_suite_is_large_and_distinct():
    names = [c[0] for c in CASES + OBJECTS]
    assert len(names) == len(set(names)) and len(names) >= 100


# ------------------------------------------------------------------ extreme inputs with a correct result
def test_extreme_inputs_with_a_result(ctx):
    s = ctx
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = tm.generate(s["prim"], s["robot"], s["qs"], s["qg"])
        # a bundled robot's name is loaded; integer and numpy inputs are converted
        by_name = tm.generate(s["prim"], "humanoid2", s["qs"], s["qg"])
        assert torch.equal(by_name.q, ref.q)
        as_numpy = tm.generate(s["prim"], s["robot"], s["qs"].numpy(), s["qg"].numpy())
        assert torch.equal(as_numpy.q, ref.q)
        # a start far outside the weight box is clamped before the projection: the result is the usual one
        far = tm.generate(s["prim"], s["robot"], s["qs"], s["qg"], init=_w(1e300, s))
        assert all(st in ("ok", "box_widened") for st in far.status)
        assert float(far.boundary_error.max()) <= 1e-9
        # a start value far outside the limits is reported, not optimised into NaN
        huge = s["qs"].clone()
        huge[0, 0] = 1e300
        out = tm.generate(s["prim"], s["robot"], huge, s["qg"])
        assert out.status[0] == "start_outside_limits" and torch.isfinite(out.q[1:]).all()
        # an empty batch gives empty results
        empty = tm.generate(s["prim"], s["robot"], s["qs"][:0], s["qg"][:0])
        assert empty.q.shape == (0, s["prim"].M, 4) and empty.status == []
