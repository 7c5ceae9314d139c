"""Measures for predicting what people do: the normalised hand-path error of a movement against a person's,
and joint limits widened to hold the recorded takes (real takes touch or cross a model's nominal limits)."""
from __future__ import annotations

import torch


def hand_path_error(robot, q: torch.Tensor, q_person: torch.Tensor) -> torch.Tensor:
    """Mean over the M instants of |hand(q_t) - hand(q_person_t)| / reach: (...,) for joint trajectories
    q and q_person (..., M, J) on ``robot`` (broadcast against each other; no gradient)."""
    with torch.no_grad():
        return ((robot.fk(q) - robot.fk(q_person)).norm(dim=-1) / robot.reach).mean(-1)


def limits_holding(limits: torch.Tensor, q: torch.Tensor, margin: float = 1e-3) -> torch.Tensor:
    """``limits`` (J, 2) (rad) widened where needed to hold every joint value of q (..., J), with ``margin``."""
    flat = q.reshape(-1, q.shape[-1]).to(limits.dtype)
    return torch.stack([torch.minimum(limits[:, 0], flat.amin(0) - margin),
                        torch.maximum(limits[:, 1], flat.amax(0) + margin)], -1)
