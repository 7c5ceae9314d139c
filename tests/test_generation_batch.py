"""Property test: a request's result does not depend on the other requests in its batch (issue 12), for
both optimisers, feasible or not, on the stand-in primitive (whose objective is exactly row-independent,
so any dependence would come from the optimisers themselves)."""
from __future__ import annotations

import pathlib
import sys
import warnings

import pytest
import torch
from hypothesis import HealthCheck, given, settings, strategies as st

from torchmove.generation import generate

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from test_generation import FakePrimitive, FakeRobot  # noqa: E402

F64 = torch.float64


def _batch(seed, B):
    """Random requests: most ordinary, some with a start outside the limits, a goal outside the weight box,
    or limits no movement meets."""
    g = torch.Generator().manual_seed(seed)
    qs = torch.rand(B, 3, generator=g, dtype=F64) * 0.4 - 0.2
    qg = qs + 0.3 + 0.2 * torch.randn(B, 3, generator=g, dtype=F64)
    lim = torch.tensor([[-3.0, 3.0]] * 3, dtype=F64).repeat(B, 1, 1)
    kind = torch.randint(0, 6, (B,), generator=g)
    for b in range(B):
        if kind[b] == 1:
            lim[b, 0, 0] = float(qs[b, 0]) + 0.1                      # start below the lower limit
        elif kind[b] == 2:
            qg[b, 2] = qs[b, 2] + 20.0                                # goal outside the weight box
            lim[b, 2] = torch.tensor([-100.0, 100.0])
        elif kind[b] == 3:
            lo, hi = sorted((float(qs[b, 1]), float(qg[b, 1])))
            lim[b, 1] = torch.tensor([lo - 1e-3, hi + 1e-3])          # limits no movement meets
    return qs, qg, lim


def _alone_and_in_batch(method, seed, B, pick):
    prim, robot = FakePrimitive(), FakeRobot()
    qs, qg, lim = _batch(seed, B)
    b = pick % B
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")          # the infeasible requests warn; not the subject here
        big = generate(prim, robot, qs, qg, joint_limits=lim, method=method)
        one = generate(prim, robot, qs[b:b + 1], qg[b:b + 1], joint_limits=lim[b:b + 1], method=method)
    return big, one, b


@pytest.mark.parametrize("method", ["quasi-newton", "adam"])
@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 10**6), B=st.integers(2, 12), pick=st.integers(0, 11))
def test_request_alone_equals_in_batch(method, seed, B, pick):
    big, one, b = _alone_and_in_batch(method, seed, B, pick)
    # not vacuous: the request was optimised (moved away from its start, several evaluations), and its
    # batch mates are other requests
    assert int(one.request_steps[0]) >= 5
    assert float(one.weights[0, :, :-1].abs().max()) > 1e-3
    assert big.q.shape[0] == B >= 2 and not torch.equal(big.q[(b + 1) % B], big.q[b])
    torch.testing.assert_close(one.q[0], big.q[b], atol=1e-10, rtol=0)
    assert one.status[0] == big.status[b]
    assert bool(one.feasible[0]) == bool(big.feasible[b])
    # both optimisers' contractions are row-independent (element-wise products and sums over a contiguous
    # last dimension, lower-triangular solves, per-matrix factorisations): the same iterates, bit for bit
    # (before, the quasi-Newton steps used batched products with a transposed operand and upper-triangular
    # solves, which round differently for a batch of one: seed 11352, B 12, pick 7 took 27 vs 34 steps)
    assert int(one.request_steps[0]) == int(big.request_steps[b])
    assert torch.equal(one.weights[0], big.weights[b])


def test_adam_batch_check_detects_rounding_level_dependence(monkeypatch):
    """The bitwise comparison above has teeth: one ulp of batch-size-dependent rounding in the trajectories
    (what a BLAS kernel chosen by the batch size gives) is caught."""
    from torchmove.generation.optim import adam

    exact = adam._trajectories

    def batch_dependent(problem, u, idx):
        q = exact(problem, u, idx)
        return q * (1 + 2 * torch.finfo(q.dtype).eps) if u.shape[0] > 1 else q

    monkeypatch.setattr(adam, "_trajectories", batch_dependent)
    big, one, b = _alone_and_in_batch("adam", 2786, 4, 0)
    assert not torch.equal(one.weights[0], big.weights[b])



def test_quasi_newton_linear_algebra_is_row_independent():
    """The quasi-Newton step's pieces give a row the same bits alone as in a batch (the property test above
    depends on it; a batched product or solve whose rounding depends on the batch size would fail here)."""
    from test_generation_batch import _batch as _b   # noqa: F401 (same module; keeps the import local)
    from torchmove.generation.problem import build_problem
    from torchmove.generation.optim import kkt
    from torchmove.generation.optim.quasi_newton import _bfgs_update
    prim = FakePrimitive()
    qs, qg, lim = _batch(5, 12)
    prob = build_problem(prim.basis, qs, qg, lim[..., 0], lim[..., 1], 0.3)
    A = 12
    M, J, p = prob.D.shape
    n = J * p
    gen = torch.Generator().manual_seed(1)
    u = prob.project(0.5 * torch.randn(A, J, p, generator=gen, dtype=F64)).x
    g = torch.randn(A, n, generator=gen, dtype=F64)
    X = torch.randn(A, n, n, generator=gen, dtype=F64)
    H = X @ X.transpose(1, 2) + n * torch.eye(n, dtype=F64)
    idx = torch.arange(A)
    eps = torch.full((A,), 1e-3, dtype=F64)
    act = kkt.active_set(prob, u, g.reshape(A, J, p), idx, eps)
    q = prob.q(u, idx)
    bind_slab = act.bind_s.clone()
    bind_slab[0, 0] = True
    fns = {
        "q": lambda s: prob.q(u[s], idx[s]),
        "q_T": lambda s: prob.q_T(u[s], idx[s]).permute(2, 0, 1),
        "grad_u": lambda s: prob.grad_u(q[s]),
        "grad_u_T": lambda s: prob.grad_u_T(q[s].permute(2, 1, 0).contiguous()),
        "kkt_step": lambda s: kkt.kkt_step(H[s], g[s], act.free[s], act.bind_s[s], prob.a_u, prob.g_u),
        # one request holds a slab: the others get (zero) slab columns in the batch, none alone
        "kkt_step_slab": lambda s: kkt.kkt_step(H[s], g[s], act.free[s], bind_slab[s], prob.a_u, prob.g_u),
        "newton_step": lambda s: kkt.newton_step(prob, u[s], g[s], H[s], kkt.ActiveSet(*(t[s] for t in act)), idx[s]),
        "bfgs": lambda s: _bfgs_update(H[s], u.reshape(A, n)[s], g[s], torch.ones(A, dtype=torch.bool)[s],
                                       torch.zeros(A, dtype=torch.bool)[s], torch.eye(n, dtype=F64)),
    }
    for name, f in fns.items():
        big = f(slice(None))
        for b in range(A):
            assert torch.equal(f(slice(b, b + 1))[0], big[b]), (name, b)
    # and the step is the KKT step (not vacuous: it moves, keeps the rows and the fixed weights)
    d = fns["kkt_step"](slice(None)).reshape(A, J, p)
    assert float(d.abs().max()) > 1e-6
    assert float(((prob.a_u * d).sum(-1)).abs().max()) < 1e-12
    assert bool((d[~act.free] == 0).all())
