"""Baselines of the paper (Kwon & Park 2008, Sec. IV): replay, linear interpolation, and the alternative
optimality criteria on the same basis and constraints.

* :func:`replay` — the demonstrator's joint trajectories played directly on the target robot.
* :func:`interpolate` — paper eq. (4): the weights that meet q and dq/dt at both ends (no optimisation).
* :func:`slsqp` — the paper's solver (Matlab fmincon) stand-in: scipy SLSQP, one request at a time, on
  the same objective, equalities, joint limits (every instant) and bounds, with exact torch gradients.
* :func:`minimum_hand_velocity` (MV), :func:`minimum_hand_acceleration` (MA),
  :func:`minimum_joint_velocity` (MAV), :func:`minimum_joint_acceleration` (MAA) — the same constrained
  problem as :func:`torchmove.generate` (boundary equalities, joint limits at every instant, weight box,
  offset bound; optionally ``via``, ``via_hand``, ``dq_start`` / ``dq_goal``), solved by generate's
  optimisers through :func:`torchmove.generation.solve` (quasi-Newton by default, its BFGS model started
  from a multiple of the identity), with the HMM log-likelihood replaced by the mean squared hand / joint
  velocity or acceleration over the M instants.

Every function returns a :class:`torchmove.generation.GenerationResult`; its ``log_likelihood`` is always
the primitive's HMM log-likelihood of the resulting hand path on the robot (what the paper compares),
``objective`` the criterion's value. Velocities are with respect to physical time (the primitive's
duration); hand quantities are normalised by the robot's reach like the HMM features.
"""
from __future__ import annotations

from typing import Any, Callable, Dict

import torch

from .errors import ParameterError, ShapeError, require_finite
from .generation import GenerationResult, solve
from .generation.objective import log_likelihood as _ll_of
from .generation.problem import boundary_tol as _boundary_tol, feasibility_tol as _feasibility_tol
from .generation.requests import prepare as _prepare
from .generation.grad_mode import with_autograd

__all__ = ["replay", "interpolate", "minimum_hand_velocity", "minimum_hand_acceleration",
           "minimum_joint_velocity", "minimum_joint_acceleration", "CRITERIA", "criterion_objective",
           "compare", "slsqp"]


def _dt(primitive, M: int) -> float:
    return float(getattr(primitive, "duration", 1.0)) / (M - 1)


def _hand_velocity(primitive, robot, q):
    """Normalised hand velocity (A, M, 3) (reach / s)."""
    return robot.task_features(q, float(getattr(primitive, "duration", 1.0)))[..., 3:6]


def _diff(x, dt):
    """Time derivative along dim -2 (second-order finite differences, as torch.gradient edge_order=2)."""
    return torch.gradient(x, spacing=dt, dim=-2, edge_order=2)[0]


def criterion_objective(name: str) -> Callable:
    """``factory(primitive, robot) -> objective(q (A, M, J), idx) -> (A,)`` for a criterion name.

    Names: "MV" (hand velocity), "MA" (hand acceleration), "MAV" (joint velocity), "MAA" (joint
    acceleration); each is the mean over the M instants of the squared Euclidean norm.
    """
    key = name.upper()
    if key not in ("MV", "MA", "MAV", "MAA"):
        raise ParameterError(f"unknown criterion {name!r}; expected one of 'MV', 'MA', 'MAV', 'MAA'")

    def factory(primitive, robot):
        M = int(primitive.M)
        dt = _dt(primitive, M)

        def objective(q, idx):
            if key == "MV":
                x = _hand_velocity(primitive, robot, q)
            elif key == "MA":
                x = _diff(_hand_velocity(primitive, robot, q), dt)
            elif key == "MAV":
                x = _diff(q, dt)
            else:
                x = _diff(_diff(q, dt), dt)
            return (x * x).sum(-1).mean(-1)

        return objective

    return factory


def _criterion(name):
    def run(primitive, robot, q_start, q_goal, joint_limits=None, delta=0.3, steps=None, lr=None,
            init="interpolate", tol=1e-6, generator=None, progress=False, via=None, via_hand=None,
            dq_start=None, dq_goal=None, strict_box=False) -> GenerationResult:
        return solve(primitive, robot, q_start, q_goal, joint_limits=joint_limits, delta=delta, steps=steps,
                     lr=lr, init=init, tol=tol, generator=generator, progress=progress,
                     objective_factory=criterion_objective(name), history="objective", via=via,
                     via_hand=via_hand, dq_start=dq_start, dq_goal=dq_goal, strict_box=strict_box)

    return run


minimum_hand_velocity = _criterion("MV")
minimum_hand_velocity.__name__ = "minimum_hand_velocity"
minimum_hand_velocity.__doc__ = ("MV: minimise the mean squared normalised hand velocity under the generation "
                                 "constraints (arguments as :func:`torchmove.generate`).")
minimum_hand_acceleration = _criterion("MA")
minimum_hand_acceleration.__name__ = "minimum_hand_acceleration"
minimum_hand_acceleration.__doc__ = "MA: minimise the mean squared normalised hand acceleration (as generate)."
minimum_joint_velocity = _criterion("MAV")
minimum_joint_velocity.__name__ = "minimum_joint_velocity"
minimum_joint_velocity.__doc__ = "MAV: minimise the mean squared joint velocity (rad/s) (as generate)."
minimum_joint_acceleration = _criterion("MAA")
minimum_joint_acceleration.__name__ = "minimum_joint_acceleration"
minimum_joint_acceleration.__doc__ = "MAA: minimise the mean squared joint acceleration (rad/s^2) (as generate)."

CRITERIA: Dict[str, Callable[..., GenerationResult]] = {
    "MV": minimum_hand_velocity, "MA": minimum_hand_acceleration,
    "MAV": minimum_joint_velocity, "MAA": minimum_joint_acceleration,
}


def _evaluate(primitive, robot, q, weights, q_start, q_goal, lim, objective=None) -> GenerationResult:
    with torch.no_grad():
        ll = _ll_of(primitive.hmm, robot, q, float(getattr(primitive, "duration", 1.0)))
        berr = torch.maximum((q[:, 0] - q_start).abs().amax(-1), (q[:, -1] - q_goal).abs().amax(-1))
        low, high = lim[..., 0], lim[..., 1]
        viol = torch.maximum((q - high[:, None]).clamp(min=0), (low[:, None] - q).clamp(min=0)).amax((-2, -1))
        dtype = q.dtype
        feas = (berr <= _boundary_tol(dtype)) & (viol <= _feasibility_tol(dtype)) & torch.isfinite(ll)
    B = q.shape[0]
    return GenerationResult(q=q, weights=weights, log_likelihood=ll, boundary_error=berr, limit_violation=viol,
                            feasible=feas, converged=torch.ones(B, dtype=torch.bool, device=q.device), steps=0,
                            history=[], request_steps=torch.zeros(B, dtype=torch.long, device=q.device),
                            objective=-ll / q.shape[-2])


def replay(primitive, robot, q, joint_limits=None) -> GenerationResult:
    """The demonstrated joint trajectories replayed directly on ``robot`` (paper Sec. IV-B).

    Args:
        q: (N, M, J) joint trajectories (tensor/array) or :class:`torchmove.data.Demonstrations`
            (resampled to the primitive's M instants when needed), in the primitive's joint order.
        joint_limits: None (the robot's), (J, 2) or (N, J, 2).
    Returns:
        GenerationResult with ``q`` the trajectories, ``weights`` their least-squares basis weights,
        ``log_likelihood`` on the robot, boundary_error 0 (their own end values), the limit violation.
    """
    M = int(primitive.M)
    if hasattr(q, "to_tensor"):
        demos = q
        if getattr(demos, "is_ragged", False) or demos.to_tensor().shape[1] != M:
            demos = demos.resample(M)
        x = demos.to_tensor(dtype=primitive.dtype).to(primitive.device)
    else:
        x = torch.as_tensor(q, dtype=primitive.dtype, device=primitive.device)
    J = len(primitive.joint_names)
    if x.dim() == 2:
        x = x[None]
    if x.dim() != 3 or tuple(x.shape[1:]) != (M, J):
        raise ShapeError(f"q has shape {tuple(x.shape)}; expected (N, {M}, {J}) trajectories at the primitive's "
                         f"M = {M} instants (resample first)")
    require_finite(x, "q")
    qs, qg, lim, _ = _prepare(primitive, robot, x[:, 0], x[:, -1], joint_limits, 0.3)
    weights = primitive.basis.project(x).to(x.dtype)
    return _evaluate(primitive, robot, x, weights, qs, qg, lim)


def interpolate(primitive, robot, q_start, q_goal, joint_limits=None, dq_start=0.0, dq_goal=0.0) -> GenerationResult:
    """Paper eq. (4): the basis weights that meet q and dq/dt at both ends, no optimisation.

    ``dq_start``, ``dq_goal``: velocities with respect to normalised time (rad), as PCABasis.interpolate.
    The weights are not clipped to the weight box; ``feasible`` reports boundary and limit satisfaction.
    """
    qs, qg, lim, _ = _prepare(primitive, robot, q_start, q_goal, joint_limits, 0.3)
    weights = primitive.basis.interpolate(qs, qg, dq_start, dq_goal).to(qs.dtype)
    q = primitive.basis.trajectory(weights).to(qs.dtype)
    return _evaluate(primitive, robot, q, weights, qs, qg, lim)


def compare(primitive, robot, q_start, q_goal, joint_limits=None, **kwargs: Any) -> Dict[str, GenerationResult]:
    """Ours (:func:`torchmove.generate`), interpolation and MV / MA / MAV / MAA on the same requests.

    Returns a dict name -> GenerationResult with keys "ours", "interpolate", "MV", "MA", "MAV", "MAA";
    compare their ``log_likelihood`` (paper Sec. IV-D). ``kwargs`` go to the optimisers.
    """
    from .generation import generate

    out = {"ours": generate(primitive, robot, q_start, q_goal, joint_limits=joint_limits, **kwargs),
           "interpolate": interpolate(primitive, robot, q_start, q_goal, joint_limits=joint_limits)}
    for name, fn in CRITERIA.items():
        out[name] = fn(primitive, robot, q_start, q_goal, joint_limits=joint_limits, **kwargs)
    return out


@with_autograd
def slsqp(primitive, robot, q_start, q_goal, joint_limits=None, delta=0.3, init="interpolate", maxiter=500,
          ftol=1e-10, objective_factory=None, via=None, via_hand=None, dq_start=None,
          dq_goal=None) -> GenerationResult:
    """Reference solver: scipy SLSQP per request (the stand-in for the paper's fmincon).

    Variables: the full weights (J, p + 1) of each request; objective −log P / M (or
    ``objective_factory``) with its exact gradient from torch; equalities q(0) = q_start, q(1) = q_goal;
    inequalities low <= q(t_k) <= high at every instant (linear, exact Jacobians); bounds
    ``basis.bounds(delta)``; joint-space via-points ``via`` and end velocities ``dq_start`` / ``dq_goal``
    (as :func:`torchmove.generate`) as more linear equalities; task-space via-points ``via_hand`` (as
    :func:`torchmove.generate`) as the smooth inequalities ``tol'² − ‖fk(q(t)) − xyz‖² >= 0`` with
    ``tol' = (1 − 1e-7) tol`` (so that SLSQP's constraint tolerance still leaves the distance <= tol), their
    exact gradients from torch; ``via_hand_error`` is the largest distance (m). Start: the paper eq. (4) weights (``init="interpolate"``),
    clipped to the bounds, or zeros (``"mean"``). Slow (a Python loop over requests): for tests and
    benchmarks. ``request_steps`` holds SLSQP's iteration counts, ``converged`` its success flags.
    """
    import numpy as np
    from scipy.optimize import minimize

    from .generation import log_likelihood_objective
    from .generation.requests import parse_end_velocity, parse_via, parse_via_hand

    qs, qg, lim, groups = _prepare(primitive, robot, q_start, q_goal, joint_limits, delta)
    basis = primitive.basis
    dtype, device = qs.dtype, qs.device
    mean_t, comp_t = (x.to(torch.float64).cpu() for x in basis.evaluate(None))
    M, J, p = comp_t.shape
    lo_w, hi_w = (x.to(torch.float64).cpu() for x in basis.bounds(delta))
    A = np.zeros((M, J, J, p + 1))
    for j in range(J):
        A[:, j, j, :p] = comp_t[:, j, :].numpy()
        A[:, j, j, p] = 1.0
    A = A.reshape(M * J, J * (p + 1))
    mean = mean_t.numpy().reshape(-1)
    A_eq = np.vstack([A[:J], A[-J:]])
    via_t, via_q = parse_via(via, qs.shape[0], J, qs.dtype, qs.device)
    A_via = np.zeros((0, J * (p + 1)))
    if via_t is not None:
        mean_v, comp_v = (x.to(torch.float64).cpu().numpy() for x in basis.evaluate(via_t))
        V = len(via_t)
        A_via = np.zeros((V, J, J, p + 1))
        for j in range(J):
            A_via[:, j, j, :p] = comp_v[:, j, :]
            A_via[:, j, j, p] = 1.0
        A_via = A_via.reshape(V * J, J * (p + 1))
        via_np = via_q.double().cpu().numpy().reshape(qs.shape[0], V * J)
        mean_vf = mean_v.reshape(-1)
    B = qs.shape[0]
    vel = [(0, v) for v in [parse_end_velocity(dq_start, "dq_start", B, J, qs.dtype, qs.device)]
           if v is not None]
    vel += [(1, v) for v in [parse_end_velocity(dq_goal, "dq_goal", B, J, qs.dtype, qs.device)] if v is not None]
    A_vel = np.zeros((0, J * (p + 1)))
    if vel:   # rows of dq/dt at t = 0 / 1 (the offset contributes 0)
        t_v = torch.tensor([float(t) for t, _ in vel], dtype=torch.float64)
        mean_d1, comp_d1 = (x.to(torch.float64).cpu().numpy() for x in basis.evaluate(t_v, derivative=1))
        A_vel = np.zeros((len(vel), J, J, p + 1))
        for j in range(J):
            A_vel[:, j, j, :p] = comp_d1[:, j, :]
        A_vel = A_vel.reshape(len(vel) * J, J * (p + 1))
        mean_d1f = mean_d1.reshape(-1)
        vel_np = torch.stack([v for _, v in vel], 1).double().cpu().numpy().reshape(B, -1)
    hand_t, hand_x, hand_tol = parse_via_hand(via_hand, B, qs.dtype, qs.device)
    if hand_t is not None:
        mean_h, comp_h = (x.to(dtype=dtype, device=device) for x in basis.evaluate(hand_t))
        radius2 = ((1 - 1e-7) * hand_tol) ** 2
    bnds = list(zip(lo_w.numpy().reshape(-1), hi_w.numpy().reshape(-1)))
    if init == "interpolate":
        W0 = basis.interpolate(qs, qg).to(torch.float64).cpu()
    else:
        W0 = torch.zeros(qs.shape[0], J, p + 1, dtype=torch.float64)
    W0 = torch.minimum(torch.maximum(W0, lo_w), hi_w)
    weights = torch.zeros(B, J, p + 1, dtype=torch.float64)
    nit = torch.zeros(B, dtype=torch.long)
    success = torch.zeros(B, dtype=torch.bool)
    factory = objective_factory or log_likelihood_objective
    # copies: a basis made under torch.inference_mode() holds inference tensors, which autograd cannot save
    comp_d, mean_d = (x.to(dtype=dtype, device=device).clone() for x in (comp_t, mean_t))
    for rb, gi in groups:
        objective = factory(primitive, rb)
        for b in gi.tolist():
            s_b, g_b = qs[b].double().cpu().numpy(), qg[b].double().cpu().numpy()
            lo_b = np.tile(lim[b, :, 0].double().cpu().numpy(), M)
            hi_b = np.tile(lim[b, :, 1].double().cpu().numpy(), M)
            idx = torch.tensor([b], device=device)

            def f(x):
                W = torch.tensor(x, dtype=dtype, device=device).reshape(J, p + 1).requires_grad_(True)
                q = (torch.einsum("tjp,jp->tj", comp_d, W[:, :p]) + mean_d + W[None, :, p])[None]
                val = objective(q, idx)[0]
                (g,) = torch.autograd.grad(val, W)
                return float(val.detach()), g.detach().double().cpu().reshape(-1).numpy()

            Ae, be = A_eq, np.concatenate([mean[:J] - s_b, mean[-J:] - g_b])
            if via_t is not None:
                on = np.isfinite(via_np[b])
                Ae = np.vstack([A_eq, A_via[on]])
                be = np.concatenate([be, mean_vf[on] - via_np[b][on]])
            if vel:
                on = np.isfinite(vel_np[b])
                Ae = np.vstack([Ae, A_vel[on]])
                be = np.concatenate([be, mean_d1f[on] - vel_np[b][on]])
            cons = [dict(type="eq", fun=lambda x, Ae=Ae, be=be: Ae @ x + be, jac=lambda x, Ae=Ae: Ae),
                    dict(type="ineq", fun=lambda x: np.concatenate([hi_b - (A @ x + mean), (A @ x + mean) - lo_b]),
                         jac=lambda x: np.vstack([-A, A]))]
            if hand_t is not None:
                def hand_gap(x, rb=rb, b=b):
                    """(value (V,), Jacobian (V, n)) of tol'² − ‖fk(q(t_v)) − xyz_v‖²."""
                    W = torch.tensor(x, dtype=dtype, device=device).reshape(J, p + 1)
                    qv = (torch.einsum("vjp,jp->vj", comp_h, W[:, :p]) + mean_h + W[None, :, p]).detach()
                    qv.requires_grad_(True)
                    with torch.enable_grad():
                        gap = radius2 - ((rb.fk(qv) - hand_x[b]) ** 2).sum(-1)          # (V,)
                        (jq,) = torch.autograd.grad(gap.sum(), qv)                         # (V, J)
                    jw = torch.cat([jq[:, :, None] * comp_h, jq[:, :, None]], -1)       # (V, J, p + 1)
                    return (gap.detach().double().cpu().numpy(),
                            jw.reshape(gap.shape[0], -1).detach().double().cpu().numpy())

                cons.append(dict(type="ineq", fun=lambda x, h=hand_gap: h(x)[0], jac=lambda x, h=hand_gap: h(x)[1]))
            res = minimize(f, W0[b].reshape(-1).numpy(), jac=True, method="SLSQP", bounds=bnds, constraints=cons,
                           options=dict(maxiter=maxiter, ftol=ftol))
            weights[b] = torch.from_numpy(np.clip(res.x, lo_w.numpy().reshape(-1), hi_w.numpy().reshape(-1))
                                          ).reshape(J, p + 1)
            nit[b] = int(res.nit)
            success[b] = bool(res.success)
    weights = weights.to(dtype=dtype, device=device)
    out = []
    for rb, gi in groups:
        q = basis.trajectory(weights[gi]).to(dtype)
        out.append((gi, _evaluate(primitive, rb, q, weights[gi], qs[gi], qg[gi], lim[gi])))
    if len(out) == 1:
        res = out[0][1]
    else:
        res = _evaluate(primitive, groups[0][0], basis.trajectory(weights).to(dtype), weights, qs, qg, lim)
        for gi, r in out:
            for k in ("log_likelihood", "boundary_error", "limit_violation", "feasible", "objective"):
                getattr(res, k)[gi] = getattr(r, k)
    if via_t is not None:
        q_v = basis.trajectory(weights, t=via_t).to(dtype)
        res.via_error = torch.nan_to_num((q_v - via_q).abs(), nan=0.0).flatten(1).amax(-1)
        res.feasible = res.feasible & (res.via_error <= _boundary_tol(dtype))
    if vel:
        v_err = torch.zeros(B, dtype=dtype, device=device)
        for t, v in vel:
            got = basis.trajectory(weights, t=torch.tensor([float(t)], dtype=dtype), derivative=1)[:, 0].to(dtype)
            v_err = torch.maximum(v_err, torch.nan_to_num((got - v).abs(), nan=0.0).amax(-1))
        res.velocity_error = v_err
        res.feasible = res.feasible & (v_err <= _boundary_tol(dtype))
    if hand_t is not None:
        q_h = basis.trajectory(weights, t=hand_t).to(dtype)
        dist = torch.zeros(B, hand_t.shape[0], dtype=dtype, device=device)
        for rb, gi in groups:
            dist[gi] = (rb.fk(q_h[gi]) - hand_x[gi]).norm(dim=-1)
        res.via_hand_error = dist.amax(-1)
        res.feasible = res.feasible & (dist <= hand_tol).all(-1)
    res.converged = success.to(device)
    res.request_steps = nit.to(device)
    res.steps = int(nit.max()) if B else 0
    return res
