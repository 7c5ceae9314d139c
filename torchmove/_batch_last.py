"""The paper's generation objective −log P(O(q) | HMM) / M with its gradient, in a batch-last layout.

Generation evaluates the objective and its gradient for many trajectories at once, tens of times per
request. The generic path (``Robot.task_features`` then ``GaussianHMM.log_prob`` through autograd) works
in the user-facing layout (A, M, J) and converts to the layouts that the kinematics kernel (dof, N) and
the HMM (T, D, N) work in, forward and backward. Here the joint values come in as qT (J, M, A), which is
what the kinematics kernel reads, the task features are written directly in the HMM's internal layout
(M, 6, A), and the backward goes through the same kernels by hand (finite-difference stencil transposed,
the kernel's analytic backward): no transposes, no autograd graph outside the HMM's two functions.

Values equal the generic path's to rounding (``tests/test_generation.py`` compares them).
"""
from __future__ import annotations

from typing import Optional

import torch

from .hmm import inference as _inf
from .kinematics import fd_velocity_grad_add, fd_velocity_into


class BatchLastObjective:
    """``value_and_grad(qT (J, M, A)) -> (f (A,), df/dqT (J, M, A))`` for f = −log P(features(q)) / M.

    Built by :func:`batch_last_objective`, which returns None when the robot or HMM is not one this path
    knows (then the generic autograd objective is used).
    """

    def __init__(self, hmm, kernel, reach: float, duration: float, M: int):
        self.hmm = hmm
        self.kernel = kernel
        self.reach = float(reach)
        self.M = int(M)
        self.h = 0.5 * (M - 1) / float(duration)      # 1 / (2 dt)

    def value_and_grad(self, qT: torch.Tensor):
        J, M, A = qT.shape
        inv_r = 1.0 / self.reach
        h = self.h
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
        with torch.enable_grad():
            x = xt.requires_grad_(True)
            logB = hmm.emission_log_likelihood(x)
            lp, lA = hmm.log_params()
            ll = _inf.forward_time_major(lp.detach(), lA.detach(), logB, lengths)
            (gx,) = torch.autograd.grad(ll.sum(), x)
        with torch.no_grad():
            f = ll.detach() * (-1.0 / M)
            if not torch.isfinite(gx.sum()):   # one reduction; the element-wise clean-up only when needed
                gx = torch.nan_to_num(gx, nan=0.0, posinf=0.0, neginf=0.0)
            # d f / d positions: the position rows plus the transposed velocity stencil, then / reach
            gp = fd_velocity_grad_add(gx[:, 3:], h, gx[:, :3].clone())
            gp.mul_(-inv_r / M)
            g = [gp[:, c].reshape(M * A) for c in range(3)]
            dq = self.kernel.backward(saved, g)
        return f, dq.view(J, M, A)


def batch_last_objective(primitive, robot) -> Optional[BatchLastObjective]:
    """A :class:`BatchLastObjective` for the paper's objective on ``robot``, or None where this path does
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
    return BatchLastObjective(hmm, kernel, reach, float(getattr(primitive, "duration", 1.0)), M)
