"""The one naturalness objective of generation: −log P(O(q) | HMM) / M (Kwon & Park 2008, eq. 6).

Three forms, all reaching the HMM and the kinematics through their public entry points
(``Robot.task_features`` / ``Robot.kernel``, ``GaussianHMM.log_prob`` / ``emission_log_likelihood`` /
``log_params``, ``hmm.inference.forward_time_major``):

* :func:`log_likelihood` — the value log P (differentiable by autograd), what
  ``MovementPrimitive.log_likelihood`` and ``NaturalnessLoss`` compute; :func:`log_likelihood_objective`
  wraps it as a generation objective ``(q (A, M, J), idx) -> −log P / M``.
* :class:`FusedObjective` — value and gradient in the fused batch-last layout: joint values come in as
  qT (J, M, A), what the kinematics kernel reads, the task features are written directly in the HMM's
  internal layout (M, 6, A), and the backward goes through the same kernels by hand (finite-difference
  stencil transposed, the kernel's analytic backward): no transposes, no autograd graph outside the
  HMM's two functions, and none at all where the HMM's fused kernel serves the model
  (``GaussianHMM.value_and_grad_time_major``: value and gradient in one kernel call, the model prepared
  once per objective; ~0.35 ms less per call, which counts in the optimiser's tail of small batches). Values equal the generic path's to rounding (tests compare them). Where
  :mod:`torchmove.kinematics.traj` applies (a :class:`~torchmove.kinematics.kernel.PositionKernel`, CPU,
  float32/float64, the C++ extension built), the features and their backward are one C++ pass each
  (``torchmove/hmm/_traj.cpp``); elsewhere the same steps run as PyTorch operations.
* :func:`gauss_newton_curvature` — the Gauss-Newton / Fisher-scoring matrix of −log P / M in the
  normalised weights of a generation problem (the quasi-Newton method's initial Hessian model).
"""
from __future__ import annotations

from typing import Callable, Optional

import torch

from ..hmm import inference as _inf
from ..kinematics import fd_velocity_grad_add, fd_velocity_into
from ..kinematics import traj as _traj
from ..kinematics.kernel import PositionKernel

__all__ = ["log_likelihood", "log_likelihood_objective", "FusedObjective", "fused_objective",
           "gauss_newton_curvature"]


def log_likelihood(hmm, robot, q: torch.Tensor, duration: float) -> torch.Tensor:
    """log P (...,) of the hand path of joint trajectories q (..., M, J) on ``robot`` under ``hmm``:
    ``hmm.log_prob(robot.task_features(q, duration))`` (features cast to the HMM's dtype). Differentiable."""
    f = robot.task_features(q, float(duration))
    hdt = _hmm_dtype(hmm, f.dtype)
    return hmm.log_prob(f.to(hdt) if f.dtype != hdt else f)


def _hmm_dtype(hmm, default: torch.dtype) -> torch.dtype:
    for t in list(getattr(hmm, "parameters", lambda: [])()) + list(getattr(hmm, "buffers", lambda: [])()):
        if t.is_floating_point():
            return t.dtype
    return default


def log_likelihood_objective(primitive, robot) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """The paper's objective as a generation objective: ``(q (A, M, J), idx (A,)) -> −log P(O(q)) / M``."""
    duration = float(getattr(primitive, "duration", 1.0))
    hmm = primitive.hmm

    def objective(q, idx):
        return -hmm.log_prob(robot.task_features(q, duration)) / q.shape[-2]

    return objective


class FusedObjective:
    """``value_and_grad(qT (J, M, A)) -> (f (A,), df/dqT (J, M, A))`` for f = −log P(features(q)) / M.

    Built by :func:`fused_objective`, which returns None when the robot or HMM is not one this path
    knows (then the generic autograd objective is used).
    """

    def __init__(self, hmm, kernel, reach: float, duration: float, M: int):
        self.hmm = hmm
        self.kernel = kernel
        self.reach = float(reach)
        self.M = int(M)
        self.h = 0.5 * (M - 1) / float(duration)      # 1 / (2 dt)
        self._stages = isinstance(kernel, PositionKernel)    # the stages the C++ passes evaluate
        self._params = None   # the HMM prepared for its kernel once per objective (the model is fixed during generation)

    def value_and_grad(self, qT: torch.Tensor):
        J, M, A = qT.shape
        inv_r = 1.0 / self.reach
        h = self.h
        # the C++ passes (kinematics.traj) where they apply: features and their backward in one pass each
        fast = self._stages and J == self.kernel.dof and _traj.available(qT)
        if fast:
            xt, saved = _traj.features(self.kernel, qT, self.reach, h)
        else:
            v, saved = self.kernel.forward(qT.reshape(J, M * A), save=True)
            xt = torch.empty(M, 6, A, dtype=qT.dtype, device=qT.device)
            for c in range(3):
                if isinstance(v[c], torch.Tensor):
                    torch.mul(v[c].view(M, A), inv_r, out=xt[:, c])
                else:
                    xt[:, c].fill_(float(v[c]) * inv_r)
            fd_velocity_into(xt[:, :3], h, xt[:, 3:])
        hmm = self.hmm
        lengths = torch.full((A,), M, dtype=torch.long, device=qT.device)
        vg = None
        if hasattr(hmm, "value_and_grad_time_major") and fast:   # the kernel's value and gradient, no autograd
            if self._params is None or self._params[0].dtype != qT.dtype:
                self._params = hmm.kernel_params(qT.dtype)
            if self._params is not None:
                vg = hmm.value_and_grad_time_major(xt, lengths, self._params)
        if vg is not None:
            ll, gx = vg
            with torch.no_grad():
                return ll * (-1.0 / M), _traj.features_backward(self.kernel, gx, saved, J, h, -inv_r / M)
        with torch.enable_grad():
            x = xt.requires_grad_(True)
            if hasattr(hmm, "log_prob_time_major"):      # the fused HMM kernel where it applies
                ll = hmm.log_prob_time_major(x, lengths)
            else:
                logB = hmm.emission_log_likelihood(x)
                lp, lA = hmm.log_params()
                ll = _inf.forward_time_major(lp.detach(), lA.detach(), logB, lengths)
            (gx,) = torch.autograd.grad(ll.sum(), x)
        with torch.no_grad():
            f = ll.detach() * (-1.0 / M)
            if fast:    # non-finite entries of gx count as 0 there, as nan_to_num below
                return f, _traj.features_backward(self.kernel, gx, saved, J, h, -inv_r / M)
            if not torch.isfinite(gx.sum()):   # one reduction; the element-wise clean-up only when needed
                gx = torch.nan_to_num(gx, nan=0.0, posinf=0.0, neginf=0.0)
            # d f / d positions: the position rows plus the transposed velocity stencil, then / reach
            gp = fd_velocity_grad_add(gx[:, 3:], h, gx[:, :3].clone())
            gp.mul_(-inv_r / M)
            g = [gp[:, c].reshape(M * A) for c in range(3)]
            dq = self.kernel.backward(saved, g)
        return f, dq.view(J, M, A)


def fused_objective(primitive, robot) -> Optional[FusedObjective]:
    """A :class:`FusedObjective` for the paper's objective on ``robot``, or None where this path does
    not apply (not a torchmove Robot / GaussianHMM pair of one dtype, fewer than 3 instants, 6 features)."""
    hmm = getattr(primitive, "hmm", None)
    kernel = getattr(robot, "kernel", None)
    M = int(getattr(primitive, "M", 0))
    needed = ("emission_log_likelihood", "log_params", "dtype")
    if kernel is None or hmm is None or not all(hasattr(hmm, a) for a in needed) or M < 3:
        return None
    if getattr(hmm, "_D", None) != 6 or hmm.dtype != robot.dtype or any(p.requires_grad for p in hmm.parameters()):
        return None
    reach = float(getattr(robot, "reach", 0.0))
    if not reach > 0:
        return None
    return FusedObjective(hmm, kernel, reach, float(getattr(primitive, "duration", 1.0)), M)


def gauss_newton_curvature(primitive, robot, problem, reference: bool = True, posteriors=None, scale: float = 1.0):
    """``curvature(u (A, J, p), idx) -> (A, n, n)``: the Gauss-Newton / Fisher-scoring matrix of −log P / M.

    ``reference=True`` (what generation uses): the matrix at the primitive's mean movement
    ``q(t) = mean(t)`` on this robot, computed once and shared by every request (it depends on the
    problem's basis, box scaling and robot only, not on the requests). Measured on the hand-raising
    requests it is a better initial model than the matrix at each request's own (poor) initial point:
    28.2 instead of 29.1 evaluations per request, and it costs one trajectory instead of B.
    ``reference=False``: the matrix at each request's u.
    ``posteriors``: ``features (A, M, 6) -> (A, M, K)`` state weights γ other than the HMM's posteriors (an
    objective of the same Gaussian least-squares form, e.g. :mod:`torchmove.occupancy`'s), ``scale`` its weight.

    With the HMM posteriors γ fixed, −log P is a γ-weighted Gaussian least-squares in the features
    x_t = (fk(q_t) / reach, d/dt fk / reach); its Hessian in the features is Σ_k γ_tk Σ_k⁻¹ and
    ``H ≈ Σ_t J_tᵀ (Σ_k γ_tk Σ_k⁻¹) J_t / M`` with J_t = dx_t/du (q is linear in u: dq_t/du = D_t;
    dfk/dq by three reverse passes through the kinematics). Returns None when the primitive's HMM is not a
    single-Gaussian full/diagonal-covariance :class:`~torchmove.hmm.GaussianHMM` or the robot has no
    ``fk`` / ``reach`` (then the quasi-Newton iteration starts from a multiple of the identity).
    """
    hmm = getattr(primitive, "hmm", None)
    if not all(hasattr(hmm, a) for a in ("posteriors", "covars_", "n_mix")) or int(getattr(hmm, "n_mix", 0)) != 1:
        return None
    if not (hasattr(robot, "fk") and hasattr(robot, "reach") and hasattr(robot, "task_features")):
        return None
    duration = float(getattr(primitive, "duration", 1.0))
    M, J, p = problem.D.shape
    n = J * p
    dt = duration / (M - 1)
    reach = float(robot.reach)
    cov = hmm.covars_.detach().to(problem.D.dtype)
    if cov.dim() == 2:
        cov = torch.diag_embed(cov)
    if cov.shape[-1] != 6:
        return None
    prec = torch.linalg.inv(cov)                                     # (K, 6, 6)

    def matrix(q: torch.Tensor) -> torch.Tensor:
        """The matrix (A, n, n) at trajectories q (A, M, J)."""
        A = q.shape[0]
        with torch.enable_grad():
            qq = q.detach().requires_grad_(True)
            pos = robot.fk(qq)
            Jq = torch.stack([torch.autograd.grad(pos[..., i].sum(), qq, retain_graph=i < 2)[0] for i in range(3)],
                             -2) / reach                               # (A, M, 3, J)
        with torch.no_grad():
            feats = robot.task_features(qq.detach(), duration)
            gam = (hmm.posteriors if posteriors is None else posteriors)(feats).to(q.dtype)   # (A, M, K)
            K = gam.shape[-1]
            W = torch.mm(gam.reshape(A * M, K), prec.reshape(K, 36)).reshape(A, M, 6, 6)   # Σ_k γ_tk Σ_k⁻¹
            Jx = torch.empty(A, M, 6, J, p, dtype=q.dtype, device=q.device)   # (A, M, 6, n) d features / d u
            torch.mul(Jq[..., None], problem.D[:, None, :, :], out=Jx[:, :, :3])
            Jx = Jx.view(A, M, 6, n)
            fd_velocity_into(Jx[:, :, :3].transpose(0, 1), 0.5 / dt, Jx[:, :, 3:].transpose(0, 1))
            WJ = torch.matmul(W, Jx)                                   # (A, M, 6, n)
            H = torch.matmul(Jx.reshape(A, M * 6, n).transpose(1, 2), WJ.reshape(A, M * 6, n)) * (float(scale) / M)
            return 0.5 * (H + H.transpose(1, 2))

    if not reference:
        return lambda u, idx: matrix(problem.q(u.detach(), idx))
    cache = []

    def shared(u: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        if not cache:
            cache.append(matrix((problem.mean0 + problem.base)[None]))
        return cache[0].expand(u.shape[0], n, n).clone()

    return shared
