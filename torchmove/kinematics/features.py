"""Task-space features: normalised hand positions and their finite-difference velocities.

One stencil (:func:`fd_velocity_into`, transposed by :func:`fd_velocity_grad_add`) serves
:meth:`Robot.task_features`, the fused generation objective and the Gauss-Newton model.
"""
from __future__ import annotations

import math

import torch

from ..errors import ParameterError

__all__ = ["fd_velocity_into", "fd_velocity_grad_add", "features_from_positions", "check_duration"]


def features_from_positions(p: torch.Tensor, duration: float) -> torch.Tensor:
    """(..., T, 3) normalised positions sampled uniformly on [0, duration] -> (..., T, 6) positions and
    velocities (1/s) by :func:`fd_velocity_into`; T >= 2. Differentiable (the backward of T >= 3 is the
    transposed stencil, no autograd graph of slices)."""
    T = p.shape[-2]
    dt = duration / (T - 1)
    if T == 2:
        d = (p[..., 1:, :] - p[..., :1, :]) / dt
        return torch.cat([p, torch.cat([d, d], dim=-2)], dim=-1)
    return _PositionVelocity.apply(p, 0.5 / dt)


def check_duration(duration) -> float:
    """``duration`` as a positive finite float (seconds), or ParameterError."""
    if isinstance(duration, torch.Tensor):
        if duration.numel() != 1:
            raise ParameterError(f"duration must be one number (seconds); got a tensor of shape "
                                 f"{tuple(duration.shape)}; expected a positive number of seconds")
        duration = float(duration)
    if isinstance(duration, bool):
        raise ParameterError(f"duration = {duration!r}; expected a positive number of seconds")
    try:
        duration = float(duration)
    except (TypeError, ValueError):
        raise ParameterError(f"duration = {duration!r}; expected a positive number of seconds")
    if not (math.isfinite(duration) and duration > 0):
        raise ParameterError(f"duration = {duration}; expected a positive finite number of seconds")
    return duration


def fd_velocity_into(p: torch.Tensor, h: float, out: torch.Tensor) -> torch.Tensor:
    """Finite-difference velocities of ``p`` along dim 0 written into ``out`` (same shape; views allowed),
    ``h = 1 / (2 dt)``: central ``(p[t+1] - p[t-1]) h`` inside, second-order one-sided
    ``(-3 p0 + 4 p1 - p2) h`` and ``(3 p[-1] - 4 p[-2] + p[-3]) h`` at the ends (as
    ``torch.gradient(..., edge_order=2)``); T = 2: the first-order difference at both instants.
    The one stencil of :meth:`Robot.task_features`, the fused generation objective and the Gauss-Newton
    model."""
    if p.shape[0] == 2:
        d = (p[1] - p[0]) * (2.0 * h)
        out[0] = d
        out[1] = d
        return out
    torch.sub(p[2:], p[:-2], out=out[1:-1])
    out[1:-1].mul_(h)
    out[0] = (-3.0 * p[0] + 4.0 * p[1] - p[2]) * h
    out[-1] = (3.0 * p[-1] - 4.0 * p[-2] + p[-3]) * h
    return out


def fd_velocity_grad_add(g: torch.Tensor, h: float, gp: torch.Tensor) -> torch.Tensor:
    """``gp += (d velocity / d p)^T g`` along dim 0: the transposed stencil of :func:`fd_velocity_into`
    (g: gradient w.r.t. the velocities, gp: accumulated gradient w.r.t. the positions, same shape)."""
    gv = g * h
    if g.shape[0] == 2:
        s = (gv[0] + gv[1]) * 2.0
        gp[1] += s
        gp[0] -= s
        return gp
    gp[2:] += gv[1:-1]
    gp[:-2] -= gv[1:-1]
    gp[0] -= 3.0 * gv[0]
    gp[1] += 4.0 * gv[0]
    gp[2] -= gv[0]
    gp[-1] += 3.0 * gv[-1]
    gp[-2] -= 4.0 * gv[-1]
    gp[-3] += gv[-1]
    return gp


class _PositionVelocity(torch.autograd.Function):
    """(..., T, 3) positions -> (..., T, 6) positions and :func:`fd_velocity_into` velocities, T >= 3, with
    the transposed stencil as its backward (no autograd graph of slices and concatenations)."""

    @staticmethod
    def forward(ctx, p: torch.Tensor, h: float):
        out = p.new_empty(p.shape[:-1] + (6,))
        out[..., :3] = p
        fd_velocity_into(p.movedim(-2, 0), h, out[..., 3:].movedim(-2, 0))
        ctx.h = h
        return out

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        gp = g[..., :3].clone()
        fd_velocity_grad_add(g[..., 3:].movedim(-2, 0), ctx.h, gp.movedim(-2, 0))
        return gp, None
