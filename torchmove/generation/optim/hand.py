"""Task-space via-points: an augmented-Lagrangian (PHR) term on the hand position at given times.

A hand via-point (t, x*, tol) asks ``‖fk(q(t)) − x*‖ <= tol`` (metres, the hand relative to the shoulder in
the robot's base frame, as :meth:`Robot.fk` returns it). q(t) is linear in the normalised weights u
(``q(t) = q_s + mean(t) − mean(0) + E_t u``, E_t the basis rows at t times the box half-widths), so the
constraint is smooth in u except at the target itself, where it is inactive. Per request and via-point
the constraint is ``g = d − r <= 0`` with d the distance and ``r = (1 − MARGIN) tol`` (aiming slightly
inside the ball, so that the optimiser's feasibility test — violation within the feasibility tolerance —
means d <= tol). The term ``(max(0, ν + w g)² − ν²) / (2w)`` is summed over the via-points, with the
per-request weight w of the joint-limit penalty (one weight, grown in the same updates) and multipliers ν
(B, V) updated where the limit multipliers are (PHR: ν <- max(0, ν + w g)). Its Hessian model is the
exact one, ``Σ_active (w ∇g ∇gᵀ + λ ∇²d)`` (λ = max(0, ν + w g); ∇²d by double backward through
``Robot.fk``), with its negative eigenvalues set to 0 so that the model stays positive definite (a
Gauss-Newton model without the FK second derivatives needed ~3x the evaluations).
Everything is per request (broadcast-and-sum contractions; FK of every row independently).
"""
from __future__ import annotations

import torch

__all__ = ["HandPenalty", "MARGIN"]

MARGIN = 0.01   # the optimiser aims at (1 − MARGIN) tol


class HandPenalty:
    """Per-request PHR state of the hand via-points of one group of requests (B requests, V via-points).

    Args:
        problem: the group's :class:`~torchmove.generation.problem.Problem`.
        basis: the primitive's basis (``evaluate(t)`` -> mean (V, J), components (V, J, p)).
        robot: the group's :class:`~torchmove.kinematics.Robot` (``fk``).
        times: (V,) normalised times; targets (B, V, 3) metres; tols (V,) metres (> 0).
        feas_tol: the optimiser's feasibility tolerance (the violation it reports is scaled so that
            ``violation <= feas_tol`` exactly when every distance is <= tol).
    """

    def __init__(self, problem, basis, robot, times, targets, tols, feas_tol: float):
        mean_v, comp_v = basis.evaluate(times)                     # (V, J), (V, J, p)
        dtype = problem.D.dtype
        self.E = ((comp_v.to(dtype) - problem.comp0) * problem.scale)   # (V, J, p)
        self.base = mean_v.to(dtype) - problem.mean0                  # (V, J)
        self.problem, self.robot = problem, robot
        self.targets, self.tols = targets, tols
        self.radius = tols * (1 - MARGIN)
        self.unit = feas_tol / (MARGIN * tols)                        # (V,) violation per metre
        B, V = targets.shape[:2]
        self.nu = torch.zeros(B, V, dtype=dtype, device=targets.device)

    def q(self, u: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """Joint values (A, V, J) at the via-point times for normalised weights u (A, J, p)."""
        return (self.problem.q_start[idx][:, None, :] + self.base
                + (u[:, None, :, :] * self.E).sum(-1))

    def _geometry(self, u, idx):
        qv = self.q(u, idx).detach().requires_grad_(True)
        with torch.enable_grad():
            x = self.robot.fk(qv)                                     # (A, V, 3)
            jac = torch.stack([torch.autograd.grad(x[..., k].sum(), qv, retain_graph=k < 2)[0]
                               for k in range(3)], -2)                # (A, V, 3, J)
        x = x.detach()
        diff = x - self.targets[idx]
        d = diff.norm(dim=-1)                                         # (A, V)
        nrm = diff / torch.where(d > 0, d, torch.ones_like(d))[..., None]
        ju = jac[..., None] * self.E[None, :, None]                   # (A, V, 3, J, p)
        A, V = d.shape
        ju = ju.reshape(A, V, 3, -1)
        gg = (nrm[..., None] * ju).sum(-2)                            # (A, V, n) ∇g in u
        return d, nrm, ju, gg

    def evaluate(self, u: torch.Tensor, idx: torch.Tensor, w: torch.Tensor, hessian: bool = False,
                 psd: bool = True):
        """Value (A,), gradient (A, n) in u, scaled violation (A,) and, with ``hessian``, the
        Hessian (A, n, n) of the term at u (A, J, p) for requests idx with weights w (A,): exact, with its
        negative eigenvalues set to 0 where ``psd``."""
        d, nrm, ju, gg = self._geometry(u, idx)
        g = d - self.radius
        nu = self.nu[idx]
        lam = (nu + w[:, None] * g).clamp(min=0)                     # (A, V)
        val = ((lam ** 2 - nu ** 2) / (2 * w[:, None])).sum(-1)
        grad = (lam[..., None] * gg).sum(-2)
        viol = ((d - self.radius).clamp(min=0) * self.unit).amax(-1)
        if not hessian:
            return val, grad, viol
        act = (lam > 0).to(u.dtype)
        outer = gg[..., :, None] * gg[..., None, :]                  # (A, V, n, n)
        Hd = self._distance_hessian(u, idx)                           # (A, V, J, J) ∇²_q d
        A, V, J, _ = Hd.shape
        p = self.E.shape[-1]
        # q -> u: d q_vj / d u_ji = E_vji, so ∇²_u = E_v ⊗ E_v ∘ ∇²_q
        EE = self.E[:, :, None, :, None] * self.E[:, None, :, None, :]   # (V, J, J, p, p)
        Hu = (Hd[..., None, None] * EE).permute(0, 1, 2, 4, 3, 5).reshape(A, V, J * p, J * p)
        # only active via-points contribute (also avoids 0 · ∞ where the hand sits on its target)
        on = act[..., None, None] > 0
        H = torch.where(on, w[:, None, None, None] * outer + lam[..., None, None] * Hu, torch.zeros_like(Hu)).sum(1)
        # the distance's curvature can be indefinite (FK second derivatives): keep the PSD part, so
        # that the model stays positive definite
        if not psd:
            return val, grad, viol, H
        ev, vec = torch.linalg.eigh(H)
        H = (vec * ev.clamp(min=0)[..., None, :]) @ vec.transpose(-1, -2)
        return val, grad, viol, H

    def _distance_hessian(self, u, idx):
        qv = self.q(u, idx).detach().requires_grad_(True)
        with torch.enable_grad():
            d = (self.robot.fk(qv) - self.targets[idx]).norm(dim=-1)
            (gq,) = torch.autograd.grad(d.sum(), qv, create_graph=True)
            J = qv.shape[-1]
            rows = [torch.autograd.grad(gq[..., j].sum(), qv, retain_graph=j < J - 1)[0] for j in range(J)]
        return torch.stack(rows, -2).detach()                         # (A, V, J, J)

    def update_multipliers(self, u: torch.Tensor, idx: torch.Tensor, w: torch.Tensor) -> None:
        """PHR update ν <- max(0, ν + w g) of the requests idx at u (A, J, p) with weights w (A,)."""
        d = self._geometry(u, idx)[0]
        self.nu[idx] = (self.nu[idx] + w[:, None] * (d - self.radius)).clamp(min=0)
