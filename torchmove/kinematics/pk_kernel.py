"""The fallback FK kernel: pytorch-kinematics' own forward kinematics behind the fast kernel's contract.

Used for a chain that :class:`~.kernel.PositionKernel` does not cover (:func:`~.chain.resolve_chain` says
why) or when asked for (``Robot.from_urdf(..., kernel="pk")``). The pk chain is built here from the float64
joint data of the URDF reading (not from pk's float32 URDF conversion), so in float64 it agrees with the fast
kernel to rounding. Mimic and held joints enter through pk's joint vector ``th = q M + c``; floating and
planar joints (which pk cannot move either) are fixed at their zero pose. Gradients go through autograd:
slower than the fast kernel, same forward/backward contract, so the fused generation path works unchanged.
"""
from __future__ import annotations

import torch

from . import urdf as _urdf
from .chain import ChainSpec

__all__ = ["PKKernel"]


class PKKernel:
    """``forward(qT (dof, N), save)`` -> (3 coordinates, saved), ``backward(saved, grads)`` -> (dof, N), as
    :class:`~.kernel.PositionKernel`; positions relative to the chain's shoulder (base frame, metres)."""

    def __init__(self, spec: ChainSpec, end_link: str):
        self.dof = len(spec.active)
        self._chain64 = _build_pk_chain(spec, end_link)
        names = self._chain64.get_joint_parameter_names()
        M = torch.zeros(self.dof, len(names), dtype=torch.float64)
        c = torch.zeros(len(names), dtype=torch.float64)
        for k, n in enumerate(names):
            src, m, b = spec.drive[n]
            if src is not None:
                M[src, k] = m
            c[k] = b
        self._M, self._c = M, c
        self._shoulder = torch.as_tensor(spec.shoulder, dtype=torch.float64)
        self._cache: dict = {}
        self._end = self._chain64.frame_to_idx[end_link]

    def forward(self, qT: torch.Tensor, save: bool = False):
        if not save:  # plain autograd (higher derivatives, torch.func)
            p = self._positions(qT, analytical=False)
            return [p[:, 0], p[:, 1], p[:, 2]], []
        with torch.enable_grad():
            leaf = qT.detach().requires_grad_(True)
            p = self._positions(leaf, analytical=True)
        d = p.detach()
        return [d[:, 0], d[:, 1], d[:, 2]], (leaf, p)

    def backward(self, saved, g):
        leaf, p = saved
        (dq,) = torch.autograd.grad(p, leaf, torch.stack(list(g), -1), retain_graph=True)
        return dq

    def _positions(self, qT: torch.Tensor, analytical: bool) -> torch.Tensor:
        """(N, 3); ``analytical``: pk's first-order analytic backward (not twice differentiable)."""
        chain, M, c, sh = self._on(qT.dtype, qT.device)
        if qT.shape[-1] == 0:
            return qT.new_zeros(0, 3) + 0.0 * qT.sum()
        th = torch.addmm(c, qT.t(), M)
        frames = chain.forward_kinematics_tensor(th, analytical_grad=analytical)
        return frames[self._end, :, :3, 3] - sh

    def _on(self, dtype, device):
        key = (dtype, str(device))
        if key not in self._cache:
            import copy

            chain = copy.deepcopy(self._chain64).to(dtype=dtype, device=device)
            self._cache[key] = (chain, self._M.to(dtype=dtype, device=device),
                                self._c.to(dtype=dtype, device=device), self._shoulder.to(dtype=dtype, device=device))
        return self._cache[key]


def _build_pk_chain(spec: ChainSpec, end_link: str):
    """A pk SerialChain of ``spec.path`` with float64 offsets and axes."""
    import pytorch_kinematics as pk
    from pytorch_kinematics import frame as pkf, transforms as tf

    f64 = torch.float64
    root = pkf.Frame(spec.base, link=pkf.Link(spec.base), joint=pkf.Joint(dtype=f64))
    parent = root
    for j in spec.path:
        kind = {"revolute": "revolute", "continuous": "revolute", "prismatic": "prismatic"}.get(j.type, "fixed")
        offset = tf.Transform3d(matrix=torch.as_tensor(_urdf.origin_matrix(j), dtype=f64), dtype=f64)
        child = pkf.Frame(j.child, link=pkf.Link(j.child),
                          joint=pkf.Joint(j.name, offset=offset, joint_type=kind, axis=j.axis, dtype=f64))
        parent.children = [child]
        parent = child
    return pk.SerialChain(pk.Chain(root, dtype=f64), end_link, spec.base, dtype=f64)
