"""Transition topologies: boolean masks of allowed transitions and allowed initial states."""
from __future__ import annotations

import numpy as np
import torch

from ..errors import ModelFormatError

__all__ = ["topology_masks", "is_left_to_right", "reachable", "count_free"]

NAMES = ("left-right", "left-right-skip", "ergodic")


def topology_masks(topology, n_states: int, device=None):
    """(transmat_mask (K, K) bool, startprob_mask (K,) bool) for a topology name or a bool mask.

    "left-right": self and next state; "left-right-skip": self, next and next-but-one; "ergodic": all.
    A user mask (K, K) of bools (or 0/1) is validated: no empty row, every state reachable from the
    allowed initial states, which are the states without incoming transitions from other states
    (all states if there are none).
    """
    K = n_states
    if isinstance(topology, str):
        if topology not in NAMES:
            raise ModelFormatError(f"unknown topology {topology!r}; expected one of {NAMES} or a "
                                   f"boolean ({K}, {K}) mask")
        idx = torch.arange(K, device=device)
        diff = idx[None, :] - idx[:, None]
        if topology == "ergodic":
            mask = torch.ones(K, K, dtype=torch.bool, device=device)
            start = torch.ones(K, dtype=torch.bool, device=device)
        else:
            width = 1 if topology == "left-right" else 2
            mask = (diff >= 0) & (diff <= width)
            start = idx == 0
        return mask, start
    mask = torch.as_tensor(np.asarray(topology) if not torch.is_tensor(topology) else topology,
                           device=device)
    if tuple(mask.shape) != (K, K):
        raise ModelFormatError(f"topology mask has shape {tuple(mask.shape)}; expected ({K}, {K})")
    if mask.dtype != torch.bool:
        if mask.is_floating_point() and not bool(torch.isfinite(mask).all()):
            raise ModelFormatError("topology mask contains NaN/inf; expected booleans")
        if not bool(((mask == 0) | (mask == 1)).all()):
            raise ModelFormatError("topology mask must be boolean (or 0/1)")
        mask = mask != 0
    empty = (~mask.any(1)).nonzero().flatten()
    if empty.numel():
        raise ModelFormatError(f"topology mask row(s) {empty.tolist()} allow no transition; every "
                               f"state needs at least one allowed successor (e.g. itself)")
    offdiag = mask & ~torch.eye(K, dtype=torch.bool, device=mask.device)
    start = ~offdiag.any(0)
    if not bool(start.any()):
        start = torch.ones(K, dtype=torch.bool, device=mask.device)
    check_reachable(mask, start)
    return mask, start


def reachable(mask: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
    """(K,) bool: states reachable from the allowed initial states."""
    r = start.clone()
    for _ in range(mask.shape[0]):
        new = r | (r[:, None] & mask).any(0)
        if bool((new == r).all()):
            break
        r = new
    return r


def check_reachable(mask, start):
    r = reachable(mask, start)
    if not bool(r.all()):
        bad = (~r).nonzero().flatten().tolist()
        raise ModelFormatError(f"state(s) {bad} cannot be reached from the initial state(s) "
                               f"{start.nonzero().flatten().tolist()} under this topology mask; "
                               f"expected every state to be reachable")


def is_left_to_right(mask: torch.Tensor) -> bool:
    """True if no transition goes to a lower state index (upper-triangular mask)."""
    return not bool(torch.tril(mask, -1).any())


def count_free(mask: torch.Tensor) -> int:
    """Free parameters of a stochastic vector/matrix with this support (each row: allowed - 1)."""
    m = mask.reshape(-1, mask.shape[-1])
    return int((m.sum(-1) - 1).clamp_min(0).sum())
