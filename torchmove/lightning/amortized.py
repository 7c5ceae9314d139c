"""The amortized generator: one forward pass from a request (and optionally the robot) to basis weights.

A small MLP predicts a step from the paper's interpolation weights (eq. 4) in box-normalised weights
u (J, p) — by default in coordinates of the goal hyperplane's directions — and the result is projected
exactly onto box ∩ goal hyperplane ∩ offset slab (closed form where the slab does not bind; the
iterative projection :func:`torchmove.generate` uses where it does), so the boundary values q(0) = q_start,
q(1) = q_goal and the weight box hold by construction (to rounding); joint limits are penalised in
training and reported (:meth:`AmortizedGenerator.evaluate`). Training (:class:`AmortizedData`):
requests sampled over the region the primitive serves (:func:`~torchmove.lightning.sample_requests`,
per robot, clamped to its limits), regressed onto :func:`torchmove.generate`'s optimal weights (a fast,
well-conditioned target) and/or trained directly on the naturalness loss; validation on requests of
another seed (unseen). With ``condition_on_robot`` the robot's proportions, reach and joint limits are
inputs, so one network serves several arms.

Uses: a movement per request in one batched pass, and a warm start, ``tm.generate(..., init=amortized)``
(a few steps from it close most of the gap to generate's optimum).
"""
from __future__ import annotations

import math
import os
from typing import Optional, Sequence

import numpy as np
import torch
from torch import nn

from ..errors import ParameterError, ShapeError
from ._lightning import LightningDataModule, LightningModule, require_lightning
from ._specs import as_dtype, load_primitive, load_robot
from .loss import NaturalnessLoss
from .requests import sample_requests

from ..generation.problem import build_problem
from ..generation.projection import project_box_hyperplane_slab

__all__ = ["AmortizedGenerator", "AmortizedData", "robot_features"]

_NORM_SEED = 2_147_483_647   # requests that set the input standardisation (never a training seed)
_FEATURE_SCALE_FLOOR = 0.05   # robot features that (nearly) agree over the served robots: 0.05 -> one unit


def robot_features(robot, dtype=None) -> torch.Tensor:
    """(3 J + 1,) description of an arm: link proportions (link_lengths / reach), reach (m), and the joint
    limits clipped to [-pi, pi] (rad)."""
    ll = robot.link_lengths
    reach = ll.sum()
    lim = robot.joint_limits.clamp(-math.pi, math.pi)
    f = torch.cat([ll / reach, reach[None], lim.flatten()])
    return f if dtype is None else f.to(dtype)


def _project(u, st, r, s_lo, s_hi, masked: bool = False):
    """Exact projection of u (B, J, p) onto box ∩ hyperplane ∩ slab, per (request, joint).

    A convex set's nearest point is also the nearest point of any convex superset containing it, so: the
    closed-form projection onto the hyperplane (masked components held at 0) where it lies in the box;
    the breakpoint projection onto box ∩ hyperplane (:func:`_breakpoint_rows`) for the (request, joint)
    pairs where it does not; and where that point leaves the offset slab (rare: the slab is wide) the
    iterative :func:`torchmove.generation.projection.project_box_hyperplane_slab`. ``masked``: u is already 0
    in the masked components (the fused inference network's output)."""
    a, lo, hi, af = st["a_u"], st["lo_u"], st["hi_u"], st["af_u"]
    B, J, p = u.shape
    y = u if masked else u * st["free_f"]
    coef = ((y.reshape(B, J * p) @ st["af_bd"]) - r) * st["inv_aa"]                 # (B, J): (af·y − r) / |af|²
    x = torch.addcmul(y, coef[..., None], af, value=-1.0)
    inbox = ((x >= lo) & (x <= hi)).all(-1) & st["has_a"]
    if not bool(inbox.all()):
        k = (~inbox).view(-1).nonzero()[:, 0]                                        # flat (request, joint)
        c = st["bp_t"].index_select(1, k.remainder(J)).view(4, p, -1)               # a, 1/a, hi, lo
        xb = _breakpoint_rows(y.reshape(B * J, p).index_select(0, k).t().contiguous(), c[0], c[1],
                              r.reshape(-1).index_select(0, k), c[2:4])
        x = x.reshape(B * J, p).index_copy(0, k, xb.t()).view(B, J, p)
    gx = x.reshape(B, J * p) @ st["g_bd"]
    tol = _slab_tol(u.dtype) * (1.0 + s_lo.abs().clamp(max=1e300) + s_hi.abs().clamp(max=1e300))
    ok = (gx >= s_lo - tol) & (gx <= s_hi + tol)
    if bool(ok.all()):
        return x
    bi, ji = (~ok).nonzero(as_tuple=True)
    g = st["g_u"]
    sub = project_box_hyperplane_slab(y[bi, ji], a[ji], r[bi, ji], g[ji], s_lo[bi, ji], s_hi[bi, ji], lo[ji],
                                      hi[ji]).x
    return x.index_put((bi, ji), sub)


def _breakpoint_rows(y, a, inv_a, r, hl):
    """Projection of n points onto {x : a·x = r, lo <= x <= hi}, in columns (the n axis innermost, so every
    op runs over it): y, a, inv_a = 1 / a (0 where a = 0) (p, n); r (n,); hl (2, p, n) = (hi, lo).

    x(λ) = clip(y − λ a, lo, hi), and a·x(λ) is non-increasing in λ and linear between the breakpoints
    (where a coordinate reaches a bound), so λ* interpolates between the largest breakpoint with a·x >= r
    and the smallest with a·x < r (no sort); where r is outside a·x's range, the nearer end (best effort).
    Two polish steps spread the rounding residual over the free coordinates. Returns x (p, n)."""
    p, n = y.shape
    hi, lo = hl[0], hl[1]
    b = ((y - hl) * inv_a).reshape(2 * p, n)                                        # breakpoints
    xs = torch.clamp(y - b[:, None, :] * a, lo, hi)                                 # (2p, p, n): x(b)
    S = (xs * a).sum(1)                                                             # (2p, n): a·x(b)
    above = S >= r
    lam_lo, i_lo = torch.where(above, b, -math.inf).max(0)
    lam_hi, i_hi = torch.where(above, math.inf, b).min(0)
    cnt = above.sum(0)
    has_lo, has_hi = cnt > 0, cnt < 2 * p
    both = has_lo & has_hi
    l0 = torch.where(has_lo, lam_lo, lam_hi)
    l1 = torch.where(has_hi, lam_hi, lam_lo)
    S_lo, S_hi = S.gather(0, i_lo[None])[0], S.gather(0, i_hi[None])[0]
    den = torch.where(both, S_lo - S_hi, 1.0)                                       # > 0 where both
    t = torch.where(both, (S_lo - r) / den, 0.0).clamp(0.0, 1.0)
    x = torch.clamp(y - torch.lerp(l0, l1, t) * a, lo, hi)
    tiny = torch.finfo(y.dtype).tiny
    for _ in range(2):
        af = a * ((x > lo) & (x < hi))
        n2 = (af * af).sum(0)
        ok = n2 > tiny
        step = torch.where(ok, (r - (a * x).sum(0)) / torch.where(ok, n2, 1.0), 0.0)
        x = torch.clamp(x + step * af, lo, hi)
    return x


def _slab_tol(dtype) -> float:
    return 64.0 * torch.finfo(dtype).eps


class AmortizedGenerator(LightningModule):
    """MLP (q_start, q_goal[, robot]) -> basis weights; boundary values and weight box exact.

    Args:
        primitive: the movement primitive (its basis, HMM and M), or a spec string (see ``load_primitive``).
        robot: the default target robot (a Robot or bundled name).
        hidden, depth: hidden layer width and number of hidden layers.
        delta: weight-box margin as in :func:`torchmove.generate`.
        limit_weight: weight of the squared joint-limit violation (rad², summed over joints, mean over instants).
        limit_margin: the training penalty's limits are the robot's shrunk by this margin (rad), so held-out
            requests less often end past the real ones (0: the robot's limits).
        lr: Adam learning rate. condition_on_robot: the robot's :func:`robot_features` are inputs.
        distill_weight: weight of the squared error to the target normalised weights (batches with "u").
        likelihood_weight: weight of ``-log P / M`` (the naturalness loss).
        robots: the robots a batch's ``robot`` index refers to (names or Robots; default [robot]).
        output: "tangent" (the network's J p outputs are coordinates in an orthonormal basis of the goal
            hyperplane's directions, so the prediction moves along the hyperplane and the projection only
            clips it into the box) or "full" (a correction in u, projected across the hyperplane too).
        pretrain_epochs: the first epochs train on the distillation loss alone (squared error of the
            unprojected prediction to the target u: no projection, no likelihood; cheap).
        inference_dtype: the network's dtype in :meth:`initial_weights` / :meth:`evaluate` ("float32": a
            float32 copy of the trained network with its affine neighbours folded in, :meth:`_fused_net`;
            the interpolation, projection and offsets stay in the request's dtype, so the boundary values
            and the box stay exact).
        init_from: a checkpoint of a network of the same shape whose weights start this fit (fine-tuning with
            a new schedule or loss; read in :meth:`setup` of a fit, so a loaded checkpoint never needs it).
    """

    def __init__(self, primitive, robot="humanoid2", hidden: int = 128, delta: float = 0.3,
                 limit_weight: float = 100.0, lr: float = 1e-3, depth: int = 2, condition_on_robot: bool = False,
                 distill_weight: float = 0.0, likelihood_weight: float = 1.0, robots: Optional[Sequence] = None,
                 dtype: str = "float64", output: str = "tangent", pretrain_epochs: int = 0,
                 inference_dtype: str = "float32", init_from: Optional[str] = None, limit_margin: float = 0.0):
        require_lightning()
        super().__init__()
        if not (isinstance(primitive, str) or hasattr(primitive, "basis")):
            raise ParameterError(f"primitive is {type(primitive).__name__}; expected a torchmove.MovementPrimitive or "
                                 f"a primitive file / 'synthetic:<movement>' spec")
        for name, v in (("hidden", hidden), ("depth", depth)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ParameterError(f"{name} is {v!r}; expected an integer >= 1")
        for name, v, lo in (("delta", delta, 0.0), ("lr", lr, None), ("limit_weight", limit_weight, 0.0),
                            ("limit_margin", limit_margin, 0.0)):
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and \
                (v > 0 if lo is None else v >= lo)
            if not ok:
                raise ParameterError(f"{name} is {v!r}; expected a finite number {'> 0' if lo is None else '>= 0'}")
        ignore = [k for k, v in (("primitive", primitive), ("robot", robot)) if not isinstance(v, (str, type(None)))]
        if robots is not None and not all(isinstance(r, str) for r in robots):
            ignore.append("robots")
        self.save_hyperparameters(ignore=ignore)
        if isinstance(primitive, str):
            primitive = load_primitive(primitive, dtype)
        self.primitive = primitive
        rdt = "float64" if primitive.dtype == torch.float64 else "float32"
        self.robots = [load_robot(r, rdt) for r in (list(robots) if robots else [robot])]
        self.robot = load_robot(robot, rdt) if robot is not None else self.robots[0]
        self.delta, self.limit_weight, self.lr = float(delta), float(limit_weight), float(lr)
        self.limit_margin = float(limit_margin)
        self.distill_weight, self.likelihood_weight = float(distill_weight), float(likelihood_weight)
        self.condition_on_robot = bool(condition_on_robot)
        if output not in ("tangent", "full"):
            raise ParameterError(f"output is {output!r}; expected 'tangent' or 'full'")
        if isinstance(pretrain_epochs, bool) or not isinstance(pretrain_epochs, int) or pretrain_epochs < 0:
            raise ParameterError(f"pretrain_epochs is {pretrain_epochs!r}; expected an integer >= 0")
        self.output, self.pretrain_epochs = output, int(pretrain_epochs)
        self.inference_dtype = as_dtype(inference_dtype)
        if init_from is not None and not isinstance(init_from, (str, os.PathLike)):
            raise ParameterError(f"init_from is {type(init_from).__name__}; expected a checkpoint path or None")
        self.init_from = None if init_from is None else str(init_from)
        self._fused = None
        J, p = len(primitive.joint_names), int(primitive.basis.n_components)
        self.J, self.p = J, p
        dt = primitive.dtype
        # input standardisation from requests over the primitive's region (seed reserved for this)
        qs, qg = sample_requests(primitive, 4096, seed=_NORM_SEED)
        x = torch.cat([qs, qg], -1)
        self.register_buffer("in_mean", x.mean(0))
        self.register_buffer("in_std", x.std(0).clamp(min=1e-3))
        n_in = 2 * J + (3 * J + 1 if self.condition_on_robot else 0)
        if self.condition_on_robot:
            # the robot features standardised over the robots it serves: the arms differ by ~0.1 in a few
            # features (proportions, reach, a limit), which raw would barely move the first layer; features
            # that (nearly) agree over them get the floor scale; one robot: centred on it, unscaled
            f = torch.stack([robot_features(rb, dt) for rb in self.robots])
            std = f.std(0, correction=0).clamp(min=_FEATURE_SCALE_FLOOR) if f.shape[0] > 1 else torch.ones_like(f[0])
            self.register_buffer("rf_mean", f.mean(0))
            self.register_buffer("rf_std", std)
        layers, width = [], n_in
        for _ in range(int(depth)):
            layers += [nn.Linear(width, hidden), nn.SiLU()]
            width = hidden
        self.net = nn.Sequential(*layers, nn.Linear(width, J * p)).to(dt)
        nn.init.zeros_(self.net[-1].weight)   # starts as the projected interpolation (generate's start)
        nn.init.zeros_(self.net[-1].bias)
        self._static = None

    # ---------------------------------------------------------------- the constraint data (request-independent)
    def _statics(self, dtype, device):
        key = (dtype, device)
        if self._static is None or self._static[0] != key:
            basis = self.primitive.basis
            z = torch.zeros(1, self.J, dtype=dtype, device=device)
            inf = torch.full_like(z, math.inf)
            P = build_problem(basis, z, z, -inf, inf, self.delta)
            mean_t, _ = basis.evaluate(None)
            lo_w, hi_w = basis.bounds(self.delta)
            st = dict(a_u=P.a_u, g_u=P.g_u, lo_u=P.lo_u, hi_u=P.hi_u, scale=P.scale, mean0=P.mean0, comp0=P.comp0,
                      dmean=(mean_t[-1] - mean_t[0]).to(dtype), o_lo=lo_w[:, self.p].to(dtype),
                      o_hi=hi_w[:, self.p].to(dtype), N=P.N)
            # eq. (4) is linear in (q_start, q_goal) and separate per joint: u0 = c + q_start k_s + q_goal k_g
            free = P.hi_u > P.lo_u
            one = torch.ones_like(z)
            w = basis.interpolate(torch.cat([z, one, z]), torch.cat([z, z, one])).to(dtype)[..., : self.p]
            u = torch.where(free, w / P.scale, torch.zeros_like(w))
            st.update(u_c=u[0], u_ks=u[1] - u[0], u_kg=u[2] - u[0])
            # the projection's per-joint factors
            a = P.a_u
            af = torch.where(free, a, torch.zeros_like(a))
            aa = (af * af).sum(-1)
            st.update(s_hi_c=st["mean0"] + st["o_hi"], s_lo_c=st["mean0"] + st["o_lo"])
            bd = lambda v: torch.block_diag(*v[:, :, None])   # noqa: E731  (J, p) -> (J p, J): per-joint dots
            st.update(free_f=free.to(dtype), af_bd=bd(af), g_bd=bd(P.g_u), a_t=P.a_u.t().contiguous())
            inv_a = torch.where(a != 0, 1.0 / torch.where(a != 0, a, torch.ones_like(a)), torch.zeros_like(a))
            st.update(free_u=free, af_u=af, has_a=aa > 0, inv_aa=torch.where(aa > 0, 1.0 / aa, torch.zeros_like(aa)),
                      inv_a_t=inv_a.t().contiguous())
            # per joint, in columns, what the breakpoint projection reads: a, 1 / a, hi, lo
            st["bp_t"] = torch.cat([st["a_t"], st["inv_a_t"], P.hi_u.t(), P.lo_u.t()]).contiguous()
            self._static = (key, st)
        return self._static[1]

    def _features(self, q_start, q_goal, robot=None):
        x = (torch.cat([q_start, q_goal], -1) - self.in_mean.to(q_start)) / self.in_std.to(q_start)
        if self.condition_on_robot:
            rb = robot if robot is not None else self.robot
            if torch.is_tensor(rb):
                f = rb.to(q_start)
                f = f.expand(q_start.shape[0], -1) if f.dim() == 1 else f
            else:
                f = robot_features(rb, q_start.dtype).to(q_start.device).expand(q_start.shape[0], -1)
            f = (f - self.rf_mean.to(q_start)) / self.rf_std.to(q_start)
            x = torch.cat([x, f], -1)
        return x

    def _check_requests(self, q_start, q_goal):
        if q_start.shape != q_goal.shape or q_start.dim() != 2 or q_start.shape[-1] != self.J:
            raise ShapeError(f"q_start {tuple(q_start.shape)} and q_goal {tuple(q_goal.shape)}; expected both "
                             f"(B, {self.J}) rad")

    def _unprojected(self, q_start, q_goal, robot=None, net=None):
        """The prediction before the projection, (B, J, p): interpolation + the network's step."""
        st = self._statics(q_start.dtype, q_start.device)
        u0 = st["u_c"] + q_start[..., None] * st["u_ks"] + q_goal[..., None] * st["u_kg"]
        net = self.net if net is None else net
        x = self._features(q_start, q_goal, robot)
        dt = next(net.parameters()).dtype
        z = net(x.to(dt)).to(q_start.dtype).view(-1, self.J, self.p)
        if self.output == "tangent":   # N (J, p, p) z (B, J, p): a step within the goal hyperplane
            z = (st["N"] * z[..., None, :]).sum(-1)
        return u0 + z

    def _project_requests(self, y, q_start, q_goal, masked: bool = False):
        st = self._statics(q_start.dtype, q_start.device)
        r = q_goal - q_start - st["dmean"]
        s_lo = q_start - st["s_hi_c"]
        s_hi = q_start - st["s_lo_c"]
        return _project(y, st, r, s_lo, s_hi, masked)

    def normalised_weights(self, q_start: torch.Tensor, q_goal: torch.Tensor, robot=None) -> torch.Tensor:
        """u (B, J, p): box-normalised component weights, exactly on box ∩ goal hyperplane ∩ offset slab
        (differentiable; the training network).

        ``robot``: a Robot, or (B, 3 J + 1) / (3 J + 1,) :func:`robot_features` (conditioned networks)."""
        self._check_requests(q_start, q_goal)
        return self._project_requests(self._unprojected(q_start, q_goal, robot), q_start, q_goal)

    def _param_key(self):
        return tuple((p_.data_ptr(), p_._version, p_.device) for p_ in self.net.parameters())

    @torch.no_grad()
    def _fused_net(self, dtype, device):
        """The inference network with its affine neighbours folded in, in ``inference_dtype``:
        first layer W1 ((x − mean) / std) + b1 on the raw (q_start, q_goal); last layer D (Wo h + bo) with D
        the tangent basis (block-diagonal; identity for ``output="full"``); and eq. (4)'s interpolation u0 as
        one matrix on the raw (q_start, q_goal) (in the request's dtype); the masked components' rows zero.
        Remade when the parameters change."""
        key = (self._param_key(), dtype, device)
        if self._fused is not None and self._fused[0] == key:
            return self._fused[1]
        st = self._statics(dtype, device)
        J, p, wdt = self.J, self.p, self.net[0].weight.dtype
        lin = [m for m in self.net if isinstance(m, nn.Linear)]
        W1, b1 = lin[0].weight.to(device), lin[0].bias.to(device)
        mean, std = self.in_mean.to(device, wdt), self.in_std.to(device, wdt)
        Wq = W1[:, : 2 * J] / std
        b1 = b1 - Wq @ mean
        Wf = None
        if self.condition_on_robot:   # W ((f - rf_mean) / rf_std) on the raw features
            Wf = W1[:, 2 * J:] / self.rf_std.to(device, wdt)
            b1 = b1 - Wf @ self.rf_mean.to(device, wdt)
            Wf = Wf.t()
        first = (Wq.t(), b1, Wf)
        hidden = [(m.weight.to(device).t(), m.bias.to(device)) for m in lin[1:-1]]
        Wo, bo = lin[-1].weight.to(device), lin[-1].bias.to(device)
        eye = torch.eye(p, dtype=wdt, device=device).expand(J, p, p)
        D = torch.block_diag(*(st["N"].to(wdt) if self.output == "tangent" else eye))
        keep = st["free_u"].reshape(-1).to(wdt)[:, None]                      # (J p, 1)
        Wo, bo = keep * (D @ Wo), keep[:, 0] * (D @ bo)
        S = torch.zeros(2 * J, J * p, dtype=wdt, device=device)
        for j in range(J):   # u0[j] = u_c[j] + q_start[j] u_ks[j] + q_goal[j] u_kg[j]
            S[j, j * p:(j + 1) * p] = st["u_ks"][j].to(wdt)
            S[J + j, j * p:(j + 1) * p] = st["u_kg"][j].to(wdt)
        idt = self.inference_dtype
        cast = lambda t: None if t is None else t.to(idt).contiguous()   # noqa: E731
        # u0 stays in the request's dtype: an untrained network starts exactly where generate does
        fused = {"first": tuple(cast(t) for t in first), "hidden": [(cast(W), cast(b)) for W, b in hidden],
                 "out": (cast(Wo.t()), cast(bo)), "skip": (S.to(dtype), st["u_c"].reshape(-1).to(dtype))}
        self._fused = (key, fused)
        return fused

    def _fused_unprojected(self, q_start, q_goal, robot=None):
        """The unprojected prediction (B, J, p) in the request's dtype through :meth:`_fused_net` (no_grad)."""
        f = self._fused_net(q_start.dtype, q_start.device)
        idt = self.inference_dtype
        xq = torch.cat([q_start, q_goal], -1)
        x = xq.to(idt)
        Wq, b1, Wf = f["first"]
        if Wf is not None:
            rb = robot if robot is not None else self.robot
            if torch.is_tensor(rb):
                rf = rb.to(device=x.device, dtype=idt)
            else:
                rf = robot_features(rb, idt).to(x.device)
            if rf.dim() == 1:
                h = torch.addmm(b1 + rf @ Wf, x, Wq)
            else:
                h = torch.addmm(b1, x, Wq).addmm_(rf.expand(x.shape[0], -1), Wf)
        else:
            h = torch.addmm(b1, x, Wq)
        h = nn.functional.silu(h, inplace=True)
        for W, b in f["hidden"]:
            h = nn.functional.silu(torch.addmm(b, h, W), inplace=True)
        Wo, bo = f["out"]
        S, u_c = f["skip"]
        return torch.addmm(u_c, xq, S).add_(torch.addmm(bo, h, Wo)).view(-1, self.J, self.p)

    def weights_from_normalised(self, u: torch.Tensor, q_start: torch.Tensor) -> torch.Tensor:
        """Full weights (B, J, p + 1): components u h and the offset that makes q(0) = q_start."""
        st = self._statics(u.dtype, u.device)
        c = u * st["scale"]
        off = q_start - st["mean0"] - (c * st["comp0"]).sum(-1)
        return torch.cat([c, off[..., None]], -1)

    @torch.no_grad()
    def initial_weights(self, q_start, q_goal, robot=None) -> torch.Tensor:
        """Basis weights (B, J, p + 1) for requests (B, J) rad: the amortized movement, e.g. as
        ``tm.generate(..., init=...)``. ``robot``: see :meth:`normalised_weights`."""
        dt = self.primitive.dtype
        qs = torch.as_tensor(q_start, dtype=dt, device=self.in_mean.device)
        qg = torch.as_tensor(q_goal, dtype=dt, device=self.in_mean.device)
        if qs.dim() == 1:
            qs, qg = qs[None], qg[None]
        self._check_requests(qs, qg)
        with torch.no_grad():   # not inference_mode: the cached constraint data also serve training
            y = self._fused_unprojected(qs, qg, robot)
            return self.weights_from_normalised(self._project_requests(y, qs, qg, masked=True), qs)

    def forward(self, q_start: torch.Tensor, q_goal: torch.Tensor, robot=None):
        """Trajectories (B, M, J), full weights (B, J, p+1) and the generation problem (limits of ``robot``)."""
        rb = robot if robot is not None and not torch.is_tensor(robot) else self.robot
        lim = rb.joint_limits.to(q_start)
        B = q_start.shape[0]
        problem = build_problem(self.primitive.basis, q_start, q_goal, lim[:, 0].expand(B, -1),
                                   lim[:, 1].expand(B, -1), self.delta)
        u = self.normalised_weights(q_start, q_goal, robot)
        return problem.q(u), problem.weights(u), problem

    @torch.no_grad()
    def evaluate(self, q_start, q_goal, robot=None) -> dict:
        """Per request (B,): log_likelihood, boundary_error (rad), limit_violation (rad), feasible."""
        rb = robot if robot is not None else self.robot
        w = self.initial_weights(q_start, q_goal, rb)
        q = self.primitive.basis.trajectory(w)
        lim = rb.joint_limits.to(q)
        viol = torch.maximum((q - lim[:, 1]).clamp(min=0), (lim[:, 0] - q).clamp(min=0)).amax((-2, -1))
        berr = torch.maximum((q[:, 0] - q_start).abs().amax(-1), (q[:, -1] - q_goal).abs().amax(-1))
        ll = self.primitive.log_likelihood(q, rb)
        tol = 1e-4 if q.dtype == torch.float64 else 1e-3
        return {"log_likelihood": ll, "boundary_error": berr, "limit_violation": viol,
                "feasible": (viol <= tol) & torch.isfinite(ll), "weights": w}

    # ---------------------------------------------------------------- training
    def on_load_checkpoint(self, checkpoint) -> None:
        # a conditioned network saved before the robot features were standardised saw them raw
        sd = checkpoint.get("state_dict", {})
        if self.condition_on_robot and "rf_mean" not in sd and "net.0.weight" in sd:
            sd["rf_mean"] = torch.zeros_like(self.rf_mean)
            sd["rf_std"] = torch.ones_like(self.rf_std)

    def setup(self, stage: str) -> None:
        if stage != "fit" or self.init_from is None:
            return
        if not os.path.isfile(self.init_from):
            raise ParameterError(f"init_from is {self.init_from!r}: no such checkpoint file")
        state = torch.load(self.init_from, map_location="cpu", weights_only=False)["state_dict"]
        net = {k[len("net."):]: v for k, v in state.items() if k.startswith("net.")}
        try:
            self.net.load_state_dict(net)
        except RuntimeError as e:
            raise ParameterError(f"init_from {self.init_from!r}: its network does not match this one's shape "
                                 f"(hidden, depth, condition_on_robot): {e}") from None
        if self.condition_on_robot:
            # the first layer learned on the features as *that* network standardised them (raw, in a
            # checkpoint from before the standardisation): keep its statistics, not this robot set's
            mean = state.get("rf_mean", torch.zeros_like(self.rf_mean))
            std = state.get("rf_std", torch.ones_like(self.rf_std))
            if mean.shape != self.rf_mean.shape or std.shape != self.rf_std.shape:
                raise ParameterError(f"init_from {self.init_from!r}: its robot features have shape "
                                     f"{tuple(mean.shape)}, this network's {tuple(self.rf_mean.shape)}")
            self.rf_mean.copy_(mean.to(self.rf_mean))
            self.rf_std.copy_(std.to(self.rf_std))

    def _loss(self, batch, stage: str):
        if isinstance(batch, (list, tuple)):
            batch = {"q_start": batch[0], "q_goal": batch[1]}
        qs, qg = batch["q_start"], batch["q_goal"]
        ridx = batch.get("robot")
        if stage == "train" and "u" in batch and self.current_epoch < self.pretrain_epochs:
            return self._distill_loss(batch, ridx)
        groups = [(0, torch.arange(qs.shape[0], device=qs.device))] if ridx is None else \
            [(int(k), (ridx == k).nonzero().flatten()) for k in torch.unique(ridx)]
        total, n, lls, gaps = 0.0, qs.shape[0], [], []
        for k, gi in groups:
            rb = self.robots[k]
            lim = rb.joint_limits.to(qs)
            problem = build_problem(self.primitive.basis, qs[gi], qg[gi], lim[:, 0].expand(gi.numel(), -1),
                                    lim[:, 1].expand(gi.numel(), -1), self.delta)
            u = self.normalised_weights(qs[gi], qg[gi], rb)
            q = problem.q(u)
            viol = (problem.constraint(q) + self.limit_margin).clamp(min=0)
            loss = self.limit_weight * (viol ** 2).sum((-1, -2)).mean(-1)
            need_ll = self.likelihood_weight > 0 or stage != "train"
            if need_ll:
                ll = self.primitive.log_likelihood(q, rb)
                lls.append(ll.detach())
                if "log_likelihood" in batch:
                    gaps.append((batch["log_likelihood"][gi] - ll).detach())
                if self.likelihood_weight > 0:
                    loss = loss - self.likelihood_weight * ll / q.shape[-2]
            if "u" in batch and self.distill_weight > 0:
                loss = loss + self.distill_weight * ((u - batch["u"][gi]) ** 2).sum((-1, -2))
            total = total + loss.sum()
        loss = total / n
        self.log(f"{stage}/loss", loss, prog_bar=True, batch_size=n)
        if lls:
            self.log(f"{stage}/log_likelihood", torch.cat(lls).mean(), batch_size=n)
        if gaps:
            self.log(f"{stage}/gap_median", torch.cat(gaps).median(), batch_size=n, prog_bar=True)
        return loss

    def _distill_loss(self, batch, ridx):
        """Squared error of the unprojected prediction to the target u, summed over (J, p), batch mean."""
        qs, qg, n = batch["q_start"], batch["q_goal"], batch["q_start"].shape[0]
        feats = None
        if self.condition_on_robot and ridx is not None:
            feats = torch.stack([robot_features(rb, qs.dtype).to(qs.device) for rb in self.robots])[ridx]
        y = self._unprojected(qs, qg, feats)
        loss = ((y - batch["u"]) ** 2).sum((-1, -2)).mean()
        self.log("train/loss", loss, prog_bar=True, batch_size=n)
        return loss

    def training_step(self, batch, batch_idx):
        return self._loss(batch, "train")

    def validation_step(self, batch, batch_idx):
        return self._loss(batch, "val")

    def configure_optimizers(self):
        opt = torch.optim.Adam(self.net.parameters(), lr=self.lr)
        if self.trainer is None or not self.trainer.max_epochs or self.trainer.max_epochs < 1:
            return opt
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=self.trainer.max_epochs)
        return {"optimizer": opt, "lr_scheduler": sched}


class AmortizedData(LightningDataModule):
    """Training and validation requests for :class:`AmortizedGenerator`, with generate's optimal weights.

    Per robot: ``n_train`` requests of ``seed`` and ``n_val`` requests of ``seed + 1`` (unseen), sampled by
    :func:`~torchmove.lightning.sample_requests` (``spread``) and clamped to the robot's limits, each
    solved by :func:`torchmove.generate` (targets "u", "log_likelihood"; cached in ``cache`` (.pt) when
    given). Batches are dicts with q_start, q_goal, robot (index into ``robots``), u, log_likelihood.
    """

    def __init__(self, primitive: str = "synthetic:hand_raise", robots: Sequence[str] = ("humanoid2",),
                 n_train: int = 2000, n_val: int = 500, seed: int = 0, spread: float = 1.0, batch_size: int = 256,
                 delta: float = 0.3, cache: Optional[str] = None, dtype: str = "float64"):
        require_lightning()
        super().__init__()
        self.primitive_spec, self.robots = primitive, list(robots)
        self.n_train, self.n_val, self.seed, self.spread = int(n_train), int(n_val), int(seed), float(spread)
        self.batch_size, self.delta, self.cache, self.dtype = int(batch_size), float(delta), cache, dtype
        self._sets = None

    def _solve(self, seed: int, n: int, start: int = 0) -> dict:
        """Requests start..n-1 of every robot (request i depends only on (seed, i)), solved by generate."""
        import torchmove as tm

        prim = load_primitive(self.primitive_spec, self.dtype)
        parts = []
        for k, name in enumerate(self.robots):
            rb = load_robot(name, self.dtype)
            qs, qg = sample_requests(prim, np.arange(start, n), seed=seed + 1000 * k, spread=self.spread,
                                     joint_limits=rb.joint_limits)
            m = n - start
            res = tm.generate(prim, rb, qs, qg, delta=self.delta)
            P = build_problem(prim.basis, qs, qg, rb.joint_limits[:, 0].expand(m, -1),
                              rb.joint_limits[:, 1].expand(m, -1), self.delta)
            u = res.weights[..., :-1] / P.scale
            parts.append({"q_start": qs, "q_goal": qg, "robot": torch.full((m,), k, dtype=torch.long), "u": u,
                          "log_likelihood": res.log_likelihood, "request_steps": res.request_steps})
        return {key: torch.cat([p[key] for p in parts]) for key in parts[0]}

    def _extend(self, old: dict, seed: int, n_old: int, n: int) -> dict:
        """A cached set of n_old requests per robot extended to n (the first n_old kept, the rest solved)."""
        if n <= n_old:
            keep = torch.cat([torch.arange(k * n_old, k * n_old + n) for k in range(len(self.robots))])
            return {key: v[keep] for key, v in old.items()}
        new = self._solve(seed, n, start=n_old)
        m = n - n_old
        return {key: torch.cat([torch.cat([old[key][k * n_old:(k + 1) * n_old], new[key][k * m:(k + 1) * m]])
                                for k in range(len(self.robots))]) for key in old}

    def _key(self, n_train=None, n_val=None):
        return repr((str(self.primitive_spec), self.robots, self.n_train if n_train is None else n_train,
                     self.n_val if n_val is None else n_val, self.seed, self.spread, self.delta, self.dtype))

    def setup(self, stage: Optional[str] = None) -> None:
        if self._sets is not None:
            return
        key = self._key()
        sets = None
        if self.cache and os.path.exists(self.cache):
            sets = torch.load(self.cache, weights_only=True)
            if sets.get("key") == key:
                self._sets = sets
                return
        old = _cached_counts(sets.get("key")) if isinstance(sets, dict) else None
        if old is not None and sets["key"] == self._key(*old):
            # the same requests with other counts: reuse the solved prefix, solve only the new requests
            self._sets = {"train": self._extend(sets["train"], self.seed, old[0], self.n_train),
                          "val": self._extend(sets["val"], self.seed + 1, old[1], self.n_val), "key": key}
            if self.n_train <= old[0] and self.n_val <= old[1]:
                return   # a subset: the larger cache stays as it is
        else:   # a cache of other settings is recomputed
            self._sets = {"train": self._solve(self.seed, self.n_train), "val": self._solve(self.seed + 1, self.n_val)}
        self._sets["key"] = key
        if self.cache:
            os.makedirs(os.path.dirname(os.path.abspath(self.cache)), exist_ok=True)
            torch.save(self._sets, self.cache)

    def _loader(self, name: str, shuffle: bool):
        d = self._sets[name]
        keys = list(d)
        ds = _DictDataset(d, keys)
        return torch.utils.data.DataLoader(ds, batch_size=self.batch_size, shuffle=shuffle,
                                           collate_fn=lambda rows: {k: torch.stack([r[k] for r in rows]) for k in keys})

    def train_dataloader(self):
        return self._loader("train", True)

    def val_dataloader(self):
        return self._loader("val", False)


def _cached_counts(key):
    """(n_train, n_val) of a cache key (the repr of AmortizedData's settings), or None."""
    import ast

    try:
        k = ast.literal_eval(key)
        return int(k[2]), int(k[3])
    except (ValueError, SyntaxError, TypeError, IndexError):
        return None


class _DictDataset(torch.utils.data.Dataset):
    def __init__(self, d, keys):
        self.d, self.keys, self.n = d, keys, int(d[keys[0]].shape[0])

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return {k: self.d[k][i] for k in self.keys}
