"""End velocities of tm.generate (paper eq. 4: dq/dt given at t = 0 and t = 1, ``dq_start`` / ``dq_goal`` in
rad per unit normalised time) as equality rows of the Problem, on the hand-raising primitive."""
from __future__ import annotations

import math
import os
import sys
import warnings

import pytest
import torch

sys.path.insert(0, os.path.dirname(__file__))
from test_generation import hand_raise, hand_raise_requests  # noqa: E402,F401

from torchmove.errors import GenerationWarning, NonFiniteError, ParameterError, ShapeError  # noqa: E402
from torchmove.generation import generate  # noqa: E402

F64 = torch.float64
ENDS = torch.tensor([0.0, 1.0], dtype=F64)


def _quiet(*a, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GenerationWarning)
        return generate(*a, **kw)


def _velocities(prim, res):
    """(B, 2, J) dq/dt at t = 0 and t = 1 of a result's continuous movement."""
    return prim.basis.trajectory(res.weights, t=ENDS, derivative=1)


@pytest.fixture(scope="module")
def setup(hand_raise):
    prim, robot, lim, q = hand_raise
    qs, qg = hand_raise_requests(q, lim, 5, seed=11)
    free = generate(prim, robot, qs, qg, joint_limits=lim)
    assert free.feasible.all()
    v = _velocities(prim, free)
    vs, vg = v[:, 0].clone(), v[:, 1].clone()                          # the optimum's own end velocities
    vg[1, 2] = math.nan                                                 # one joint's goal velocity free
    return prim, robot, lim, qs, qg, free, vs, vg


@pytest.mark.parametrize("method", ["quasi-newton", "adam"])
def test_end_velocities_are_met_exactly(setup, method):
    prim, robot, lim, qs, qg, free, vs, vg = setup
    n = 5 if method == "quasi-newton" else 2
    res = generate(prim, robot, qs[:n], qg[:n], joint_limits=lim, dq_start=vs[:n], dq_goal=vg[:n], method=method)
    got = _velocities(prim, res)
    want = torch.stack([vs[:n], vg[:n]], 1)
    on = torch.isfinite(want)
    err = (got - want)[on].abs().max()
    assert float(err) <= 1e-9 and float(res.velocity_error.max()) <= 1e-9
    torch.testing.assert_close(res.velocity_error, torch.nan_to_num((got - want).abs(), nan=0.0).flatten(1).amax(-1),
                               atol=1e-12, rtol=0)
    assert res.feasible.all() and res.boundary_error.max() <= 1e-9 and res.limit_violation.max() <= 1e-4
    assert res.status == ["ok"] * n
    # the unconstrained optimum meets these rows: the constrained optimum is the same movement
    tol = 1e-6 if method == "quasi-newton" else 1e-3
    torch.testing.assert_close(res.log_likelihood, free.log_likelihood[:n], rtol=tol, atol=0)


def test_at_rest_meets_zero_velocities_with_box_widening(setup):
    prim, robot, lim, qs, qg, free, vs, vg = setup
    res = _quiet(prim, robot, qs, qg, joint_limits=lim, dq_start=0.0, dq_goal=torch.zeros(4, dtype=F64))
    assert float(_velocities(prim, res).abs().max()) <= 1e-9 and float(res.velocity_error.max()) <= 1e-9
    # with 4 components two more rows per joint leave little freedom: a limit may be violated (reported)
    assert set(res.status) <= {"ok", "box_widened", "limits_violated"} and int(res.feasible.sum()) >= 3
    assert res.feasible.tolist() == [st != "limits_violated" for st in res.status]
    for b, st in enumerate(res.status):
        if st == "box_widened" or st == "ok":
            assert (st == "box_widened") == bool(res.box_scale[b] > 1)
        if st == "box_widened":
            assert "end velocities" in res.reason[b]
    assert (res.log_likelihood < free.log_likelihood).all()            # an active constraint costs likelihood


def test_alone_equals_in_batch_and_unreachable_reported(setup):
    prim, robot, lim, qs, qg, free, vs, vg = setup
    vs_bad = vs.clone()
    vs_bad[3, 1] = 200.0                                                # no weights in the box reach it
    with pytest.warns(GenerationWarning, match="velocity_unreachable"):
        res = generate(prim, robot, qs, qg, joint_limits=lim, dq_start=vs_bad, dq_goal=vg, strict_box=True)
    assert res.feasible.tolist() == [True, True, True, False, True]
    assert res.status[3] == "velocity_unreachable" and "start velocity of joint" in res.reason[3]
    assert "'shoulder_flexion'" in res.reason[3]
    assert res.boundary_error[3] <= 1e-9 and float(res.velocity_error[3]) > 1.0   # the ends still hold
    for b in (0, 3):
        one = _quiet(prim, robot, qs[b:b + 1], qg[b:b + 1], joint_limits=lim, dq_start=vs_bad[b:b + 1],
                     dq_goal=vg[b:b + 1], strict_box=True)
        torch.testing.assert_close(one.q[0], res.q[b], atol=1e-10, rtol=0)
    # by default the box of that request is widened until the velocity is met
    wide = _quiet(prim, robot, qs, qg, joint_limits=lim, dq_start=vs_bad, dq_goal=vg)
    # (a velocity that large may then cross a joint limit: reported as such)
    assert wide.status[3] in ("box_widened", "limits_violated") and float(wide.box_scale[3]) > 1
    assert float(wide.velocity_error[3]) <= 1e-9


def test_without_velocities_unchanged(setup):
    prim, robot, lim, qs, qg, free, vs, vg = setup
    again = generate(prim, robot, qs, qg, joint_limits=lim, dq_start=None, dq_goal=None)
    assert torch.equal(again.q, free.q) and torch.equal(again.velocity_error, torch.zeros(5, dtype=F64))


@pytest.mark.parametrize("kw, err, match", [
    (dict(dq_start="0"), ParameterError, "dq_start"),
    (dict(dq_start=True), ParameterError, "dq_start"),
    (dict(dq_goal=torch.zeros(3, dtype=F64)), ShapeError, "dq_goal"),
    (dict(dq_goal=torch.zeros(2, 2, 4, dtype=F64)), ShapeError, "dq_goal"),
    (dict(dq_start=torch.zeros(3, 4, dtype=F64)), ShapeError, "dq_start"),
    (dict(dq_start=[0.0, math.inf, 0.0, 0.0]), NonFiniteError, "dq_start"),
    (dict(dq_goal=[[0.0, 1.0]]), ShapeError, "dq_goal"),
])
def test_bad_inputs_refused(setup, kw, err, match):
    prim, robot, lim, qs, qg, free, vs, vg = setup
    with pytest.raises(err, match=match):
        generate(prim, robot, qs[:2], qg[:2], joint_limits=lim, **kw)


@pytest.mark.slow
def test_end_velocities_vs_slsqp(setup):
    """End velocities 0.8x the unconstrained optimum's (an active constraint: it costs likelihood), the same
    rows in scipy SLSQP (the reference, its box never widened): met there too, and generate with the strict
    box at least as likely (>= SLSQP - 0.5) wherever SLSQP is feasible."""
    from torchmove.baselines import slsqp
    prim, robot, lim, qs, qg, free, vs, vg = setup
    v = 0.8 * _velocities(prim, free)
    res = _quiet(prim, robot, qs, qg, joint_limits=lim, dq_start=v[:, 0], dq_goal=v[:, 1], strict_box=True)
    sel = res.feasible.nonzero().flatten()       # SLSQP spends its whole iteration budget on the others
    assert sel.numel() >= 2
    ref = slsqp(prim, robot, qs[sel], qg[sel], joint_limits=lim, dq_start=v[sel, 0], dq_goal=v[sel, 1])
    ok = ref.feasible
    assert int(ok.sum()) >= 2
    assert float(ref.velocity_error[ok].max()) <= 1e-9
    assert float((_velocities(prim, ref) - v[sel]).abs()[ok].max()) <= 1e-9
    assert float(res.velocity_error[sel].max()) <= 1e-9
    assert (free.log_likelihood[sel] > res.log_likelihood[sel] + 1.0).all()      # the constraint is active
    d = (res.log_likelihood[sel] - ref.log_likelihood)[ok]
    assert (d >= -0.5).all(), d
