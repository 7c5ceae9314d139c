"""The amortized generator: a network from requests to basis weights (see the class docstring)."""
from __future__ import annotations

import torch
from torch import nn

from ..errors import ParameterError, ShapeError
from ._lightning import LightningModule as _LightningModule, require_lightning as _require_lightning
from .loss import NaturalnessLoss

__all__ = ["AmortizedGenerator"]


class AmortizedGenerator(_LightningModule):
    """MLP (q_start, q_goal) -> basis weights; boundary values and weight box exact, limits penalized.

    Args:
        primitive: the movement primitive (its basis, HMM and M).
        robot: the target robot (its joint limits are the penalized inequalities).
        hidden: hidden layer width. delta: weight-box margin as in :func:`torchmove.generate`.
        limit_weight: weight of the squared joint-limit violation (rad^2, mean over instants).
        lr: Adam learning rate.
    """

    def __init__(self, primitive, robot, hidden: int = 128, delta: float = 0.3, limit_weight: float = 100.0,
                 lr: float = 1e-3):
        _require_lightning()
        super().__init__()
        self.primitive = primitive
        self.robot = robot
        self.delta = float(delta)
        self.limit_weight = float(limit_weight)
        self.lr = float(lr)
        J = len(primitive.joint_names)
        p = int(primitive.basis.n_components)
        self.J, self.p = J, p
        dtype = primitive.dtype
        self.net = nn.Sequential(nn.Linear(2 * J, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                                 nn.Linear(hidden, J * p)).to(dtype)
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)
        self.loss_fn = NaturalnessLoss(primitive, robot, reduction="none")

    def _problem(self, q_start, q_goal):
        from ..generation import build_problem

        lim = self.robot.joint_limits.to(q_start)
        B = q_start.shape[0]
        return build_problem(self.primitive.basis, q_start, q_goal, lim[:, 0].expand(B, -1),
                             lim[:, 1].expand(B, -1), self.delta)

    def forward(self, q_start: torch.Tensor, q_goal: torch.Tensor):
        """Trajectories (B, M, J) and full weights (B, J, p+1) for requests (B, J); boundaries exact."""
        problem = self._problem(q_start, q_goal)
        u_raw = torch.tanh(self.net(torch.cat([q_start, q_goal], -1))).view(-1, self.J, self.p)
        u = problem.lo_u + (problem.hi_u - problem.lo_u) * (u_raw + 1) / 2   # inside the box
        u = problem.project(u).x                                              # exact goal hyperplane + slab
        return problem.q(u), problem.weights(u), problem

    def _loss(self, batch, stage: str):
        q_start, q_goal = batch
        q, _, problem = self(q_start, q_goal)
        nll = self.loss_fn(q)
        viol = problem.constraint(q).clamp(min=0)
        limit = (viol ** 2).sum((-1, -2)).mean(-1)
        loss = (nll + self.limit_weight * limit).mean()
        self.log(f"{stage}/loss", loss, prog_bar=True, batch_size=q.shape[0])
        self.log(f"{stage}/log_likelihood", -nll.mean() * q.shape[-2], batch_size=q.shape[0])
        return loss

    def training_step(self, batch, batch_idx):
        return self._loss(batch, "train")

    def validation_step(self, batch, batch_idx):
        return self._loss(batch, "val")

    def configure_optimizers(self):
        return torch.optim.Adam(self.net.parameters(), lr=self.lr)
