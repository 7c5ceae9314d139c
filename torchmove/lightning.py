"""Lightning integration: the naturalness score as a loss, and an amortized generator.

* :class:`NaturalnessLoss` — ``-log P(O(q) | HMM) / M`` of joint trajectories on a robot: a plain,
  differentiable ``nn.Module`` to add to any training objective (needs no Lightning).
* :class:`RequestDataModule` — a ``LightningDataModule`` of (q_start, q_goal) requests.
* :class:`AmortizedGenerator` — a ``LightningModule``: a small MLP maps a request to basis weights in
  one forward pass. The boundary equalities and the weight box hold exactly by construction (the
  same exact projection as :func:`torchmove.generate`), the joint limits by a penalty; it is trained
  to maximize the HMM log-likelihood. Use it where thousands of movements are needed per second, or
  as a warm start for :func:`torchmove.generate`.

Lightning (``pip install "torchmove[lightning]"``) is only imported by the last two.
"""
from __future__ import annotations

import torch
from torch import nn

from .errors import ParameterError, ShapeError

try:  # Lightning is an optional extra
    import lightning as L

    _LightningModule = L.LightningModule
    _LightningDataModule = L.LightningDataModule
except ImportError:  # pragma: no cover - exercised only without the extra
    L = None
    _LightningModule = nn.Module
    _LightningDataModule = object


def _require_lightning() -> None:
    if L is None:
        raise ImportError("torchmove.lightning needs Lightning: pip install 'torchmove[lightning]'")


class NaturalnessLoss(nn.Module):
    """``-log P(O(q) | HMM) / M`` for joint trajectories ``q`` (B, M, J) on ``robot``.

    Args:
        primitive: a :class:`torchmove.MovementPrimitive`.
        robot: the target :class:`torchmove.Robot` (default: the primitive's demonstrator).
        reduction: "mean" (a scalar), "sum", or "none" (per trajectory, (B,)).
    """

    def __init__(self, primitive, robot=None, reduction: str = "mean"):
        super().__init__()
        if reduction not in ("mean", "sum", "none"):
            raise ParameterError(f"reduction is {reduction!r}; expected 'mean', 'sum' or 'none'")
        self.primitive = primitive
        self.robot = robot
        self.reduction = reduction

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        nll = -self.primitive.log_likelihood(q, self.robot) / q.shape[-2]
        if self.reduction == "mean":
            return nll.mean()
        if self.reduction == "sum":
            return nll.sum()
        return nll


class RequestDataModule(_LightningDataModule):
    """Requests (q_start, q_goal), each (N, J) in rad, split into train / validation sets.

    Args:
        q_start, q_goal: (N, J) boundary values.
        batch_size: requests per step. val_fraction: share held out for validation.
    """

    def __init__(self, q_start: torch.Tensor, q_goal: torch.Tensor, batch_size: int = 64,
                 val_fraction: float = 0.2, seed: int = 0):
        _require_lightning()
        super().__init__()
        if q_start.shape != q_goal.shape or q_start.dim() != 2:
            raise ShapeError(f"q_start {tuple(q_start.shape)} and q_goal {tuple(q_goal.shape)} must both be (N, J)")
        if not 0.0 <= val_fraction < 1.0:
            raise ParameterError(f"val_fraction is {val_fraction}; expected a number in [0, 1)")
        n = q_start.shape[0]
        perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
        n_val = int(round(val_fraction * n))
        self._train = torch.utils.data.TensorDataset(q_start[perm[n_val:]], q_goal[perm[n_val:]])
        self._val = torch.utils.data.TensorDataset(q_start[perm[:n_val]], q_goal[perm[:n_val]])
        self.batch_size = batch_size

    def train_dataloader(self):
        return torch.utils.data.DataLoader(self._train, batch_size=self.batch_size, shuffle=True)

    def val_dataloader(self):
        return torch.utils.data.DataLoader(self._val, batch_size=self.batch_size)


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
        from .generation import build_problem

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
