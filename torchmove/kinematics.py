"""Robot arms from URDF: a fast batched position-only forward kinematics and the task-space features.

:class:`Robot` reads a URDF (through pytorch-kinematics for validation and chain extraction, and through
:mod:`xml.etree` for the numbers, in float64; see :mod:`torchmove._urdf`), keeps the serial chain from a base
link to an end link, and evaluates the end link's position for any batch of joint configurations.

FK kernel (product of exponentials, position only)
--------------------------------------------------
At construction, every joint that moves with ``q`` (the active joints, and mimic joints that follow an active
master) becomes a *stage* ``k`` with, in the base frame at the zero configuration, its origin ``o_k``, its unit
axis ``w_k`` and the constant vector ``c_k = o_{k+1} - o_k`` to the next stage (the last one to the end link).
Fixed joints and held (non-active) movable joints are folded into those constants in float64. Then ::

    fk(q) = R_1 (c_1 + R_2 (c_2 + ... + R_K c_K))          R_k = exp(phi_k [w_k]x),  phi_k = m_k q_src(k) + b_k

evaluated from the end link inwards on the position vector only (no 4x4 matrices), with one tensor per
coordinate and the Python-float constants pruned where they are zero (axis-aligned joints cost a plane
rotation). The backward pass is analytic (:class:`_FKFunction`): with ``v_k`` the inward vector after stage
``k`` and ``g_k = (R_1 ... R_{k-1})^T g``, ``dL/dphi_k = g_k . (w_k x v_k)`` (revolute) or ``g_k . w_k``
(prismatic). Second derivatives (``create_graph=True``) fall back to plain autograd through the same kernel.
All batch dimensions are flattened; there is no Python loop over the batch.
"""
from __future__ import annotations

import copy
import math
import os
import warnings
from dataclasses import dataclass
from typing import Any, Mapping, Optional, Sequence, Union

import numpy as np
import torch

from . import _urdf
from .errors import (DataFormatError, IncompatibleError, ModelFormatError, ParameterError, ShapeError,
                     require_finite, require_last_dim)

__all__ = ["Robot"]

_FORMAT = "torchmove.Robot"
_VERSION = 1


# ------------------------------------------------------------------------------------------- kernel helpers
def _mac(acc, x, y, coeff=1.0):
    """``acc + coeff * x * y`` for a tensor ``x`` and a tensor-or-float ``y``; ``acc`` may be None (= 0)."""
    if not isinstance(y, torch.Tensor):
        k = coeff * y
        if k == 0.0:
            return acc
        if acc is None:
            return x * k
        return torch.add(acc, x, alpha=k)
    if acc is None:
        return x * y if coeff == 1.0 else torch.mul(x, y).mul_(coeff)
    return torch.addcmul(acc, x, y, value=coeff)


def _fin(acc):
    return 0.0 if acc is None else acc


def _lin(terms, const=0.0):
    """``const + sum(coef * t)`` over (coef, tensor-or-float) pairs, skipping zero coefficients."""
    acc = None
    for coef, t in terms:
        if coef == 0.0:
            continue
        if not isinstance(t, torch.Tensor):
            const += coef * t
        elif acc is None:
            acc = t if coef == 1.0 else t * coef
        else:
            acc = torch.add(acc, t, alpha=coef)
    if acc is None:
        return const
    if const != 0.0:
        acc = acc + const
    return acc


@dataclass(frozen=True)
class _Stage:
    """One joint that moves with q: constants in the base frame at the zero configuration (float64)."""

    joint: str
    revolute: bool
    w: tuple  # unit axis
    origin: tuple  # o_k, base frame, relative to the first moving joint (the shoulder)
    c: tuple  # o_{k+1} - o_k (last stage: end link - o_K)
    src: int  # index of the active joint (column of q) driving it
    m: float = 1.0  # phi = m * q[src] + b
    b: float = 0.0
    aligned: Optional[tuple] = None  # (k, sign, i, j) when w = sign * e_k

    @property
    def direct(self) -> bool:
        return self.m == 1.0 and self.b == 0.0


def _rotate(v, st: _Stage, c, s, sgn=1.0):
    """Rotate the 3-vector ``v`` (tensors or floats) by the angle with cosine ``c`` and sine ``sgn * s``."""
    if st.aligned is not None:
        _, sig, i, j = st.aligned
        sig = sig * sgn
        vi, vj = v[i], v[j]
        out = list(v)
        out[i] = _fin(_mac(_mac(None, c, vi), s, vj, -sig))
        out[j] = _fin(_mac(_mac(None, s, vi, sig), c, vj))
        return out
    w = st.w
    d = _lin([(w[a], v[a]) for a in range(3)])
    cr = [_lin([(w[1], v[2]), (-w[2], v[1])]),
          _lin([(w[2], v[0]), (-w[0], v[2])]),
          _lin([(w[0], v[1]), (-w[1], v[0])])]
    out = []
    for a in range(3):
        u = _lin([(1.0, v[a]), (-w[a], d)])
        r = _fin(_mac(_mac(None, c, u), s, cr[a], sgn))
        out.append(_lin([(1.0, r), (w[a], d)]))
    return out


class _Kernel:
    """Position-only FK over stages; works on transposed joint values ``qT`` of shape (dof, N)."""

    def __init__(self, stages: Sequence[_Stage], dof: int):
        self.stages = tuple(stages)
        self.dof = dof

    def angles(self, qT, C, S, st: _Stage):
        if st.direct:
            return qT[st.src], C[st.src], S[st.src]
        ph = qT[st.src] * st.m
        if st.b != 0.0:
            ph = ph + st.b
        return ph, torch.cos(ph), torch.sin(ph)

    def forward(self, qT: torch.Tensor, save: bool = False):
        """Returns the 3 coordinates (each (N,) tensor or float) and, if ``save``, what backward needs."""
        C = torch.cos(qT)
        S = torch.sin(qT)
        v = [0.0, 0.0, 0.0]
        saved = []
        for st in reversed(self.stages):
            v = [_lin([(1.0, v[a])], st.c[a]) for a in range(3)]
            ph, c, s = self.angles(qT, C, S, st)
            if st.revolute:
                v = _rotate(v, st, c, s)
            else:
                v = [_lin([(1.0, v[a]), (st.w[a], ph)]) for a in range(3)]
            if save:
                saved.append((c, s, v))
        saved.reverse()
        return v, saved

    def backward(self, saved, g):
        """``g``: list of 3 (N,) tensors (dL/dp). Returns dL/dq as a (dof, N) tensor."""
        N = g[0].shape[0]
        contrib: list = [None] * self.dof
        K = len(self.stages)
        for k, st in enumerate(self.stages):
            c, s, v = saved[k]
            if st.revolute:
                if st.aligned is not None:
                    _, sig, i, j = st.aligned
                    t = _mac(_mac(None, g[j], v[i], sig), g[i], v[j], -sig)
                else:
                    w = st.w
                    cr = [_lin([(w[1], v[2]), (-w[2], v[1])]),
                          _lin([(w[2], v[0]), (-w[0], v[2])]),
                          _lin([(w[0], v[1]), (-w[1], v[0])])]
                    t = None
                    for a in range(3):
                        t = _mac(t, g[a], cr[a])
            else:
                t = _lin([(st.w[a], g[a]) for a in range(3)])
                t = None if not isinstance(t, torch.Tensor) else t
            if t is not None:
                if st.m != 1.0:
                    t = t * st.m
                contrib[st.src] = t if contrib[st.src] is None else contrib[st.src] + t
            if st.revolute and k < K - 1:
                g = _rotate(g, st, c, s, sgn=-1.0)
                g = [x if isinstance(x, torch.Tensor) else torch.full((N,), x, dtype=g[0].dtype,
                                                                       device=g[0].device) for x in g]
        ref = g[0]
        rows = [r if r is not None else torch.zeros_like(ref) for r in contrib]
        return torch.stack(rows, 0)


def _stack3(v, like: torch.Tensor) -> torch.Tensor:
    N = like.shape[-1]
    cols = [x if isinstance(x, torch.Tensor) else torch.full((N,), float(x), dtype=like.dtype, device=like.device)
            for x in v]
    return torch.stack(cols, dim=-1)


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


class _FKFunction(torch.autograd.Function):
    """FK with the analytic backward (geometric Jacobian applied to the incoming gradient)."""

    @staticmethod
    def forward(ctx, q2: torch.Tensor, kernel: _Kernel):  # q2 (N, dof)
        qT = q2.t().contiguous()
        v, saved = kernel.forward(qT, save=True)
        ctx.kernel = kernel
        ctx.fk_saved = saved
        ctx.save_for_backward(q2)
        return _stack3(v, qT)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        kernel = ctx.kernel
        (q2,) = ctx.saved_tensors
        if torch.is_grad_enabled():  # create_graph=True: differentiate the plain kernel instead
            with torch.enable_grad():
                v, _ = kernel.forward(q2.t())
                p = _stack3(v, q2.t())
                (gq,) = torch.autograd.grad(p, q2, grad_out, create_graph=True)
            return gq, None
        gT = grad_out.t().contiguous()
        dq = kernel.backward(ctx.fk_saved, [gT[0], gT[1], gT[2]])
        return dq.t(), None


def _snap_axis(w: np.ndarray) -> tuple:
    w = np.where(np.abs(w) < 1e-13, 0.0, w)
    w = w / np.linalg.norm(w)
    return tuple(float(x) for x in w)


def _aligned(w: tuple) -> Optional[tuple]:
    nz = [a for a in range(3) if w[a] != 0.0]
    if len(nz) == 1 and abs(abs(w[nz[0]]) - 1.0) < 1e-15:
        k = nz[0]
        return (k, 1.0 if w[k] > 0 else -1.0, (k + 1) % 3, (k + 2) % 3)
    return None


def _snap_vec(c: np.ndarray) -> tuple:
    return tuple(0.0 if abs(float(x)) < 1e-15 else float(x) for x in c)


def _functorch_active() -> bool:
    """True inside torch.func transforms (vmap, grad, jacrev...): there fk uses plain autograd and skips the
    data-dependent finiteness check."""
    f = getattr(torch._C, "_are_functorch_transforms_active", None)
    return bool(f()) if f is not None else False


def _check_dtype(dtype) -> torch.dtype:
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point or dtype.is_complex:
        raise ParameterError(f"dtype {dtype!r} is not a real floating-point torch dtype; expected e.g. "
                             f"torch.float64 or torch.float32")
    return dtype


def _enc(x: float):
    return x if math.isfinite(x) else ("inf" if x > 0 else "-inf")


def _dec(x) -> float:
    return float(x)  # float("inf") / float("-inf") accept the encoded strings


# ------------------------------------------------------------------------------------------------ the robot
class Robot:
    """A serial arm from a URDF: joint names and limits, link lengths, batched FK and task-space features.

    Build with :meth:`from_urdf` (or :func:`torchmove.robots.load`). Instances are immutable: :meth:`to` and
    :meth:`with_limits` return copies. The kinematic constants are Python floats computed in float64, so
    :meth:`fk` runs in the dtype and on the device of its input; ``dtype``/``device`` of the robot only set
    those of :attr:`joint_limits`, :attr:`link_lengths` and of inputs given as lists/arrays.
    """

    def __init__(self, *args, **kwargs):
        raise TypeError("build a Robot with Robot.from_urdf(source, end_link, ...), Robot.from_dict(d) or "
                        "torchmove.robots.load(name)")

    # ------------------------------------------------------------------------------------ construction
    @classmethod
    def from_urdf(cls, source: Union[str, bytes, os.PathLike], end_link: str, base_link: Optional[str] = None,
                  joints: Optional[Sequence[str]] = None, dtype: torch.dtype = torch.float64, device=None, *,
                  fixed_values: Optional[Mapping[str, float]] = None, name: Optional[str] = None) -> "Robot":
        """Read the serial chain ``base_link -> end_link`` of a URDF.

        Args:
            source: path to a .urdf file, or the URDF text (str or bytes; an XML declaration is fine).
            end_link: the link whose origin :meth:`fk` returns (the hand reference point).
            base_link: the link whose frame :meth:`fk` is expressed in; default the root above ``end_link``.
            joints: the active joints, in the order of the columns of ``q``; default every movable, non-mimic
                joint on the chain in chain order. Other movable joints on the chain are held at
                ``fixed_values`` (default 0); mimic joints follow their master (``m * q_master + offset``)
                when the master is active and are held otherwise.
            dtype, device: of :attr:`joint_limits`, :attr:`link_lengths` and list/array inputs.
            fixed_values: ``{joint name: value (rad or m)}`` for held joints on the chain.
            name: the robot's name (default the URDF ``<robot name>``).

        Raises:
            DataFormatError: missing or unreadable file.
            ModelFormatError: malformed XML or URDF; unknown end/base link; end link not below the base; no
                movable joint on the chain; a floating or planar joint on the chain.
            IncompatibleError: ``joints`` or ``fixed_values`` naming a joint that is not a movable joint of the
                chain. ParameterError: duplicate joint names, non-finite held values, a bad dtype.
        """
        dtype = _check_dtype(dtype)
        text = _urdf.read_source(source)
        root, model = _urdf.parse_xml(text)
        if base_link is not None and not isinstance(base_link, str):
            raise ParameterError(f"base_link must be a link name (str) or None; got {base_link!r}")
        if not isinstance(end_link, str):
            raise ParameterError(f"end_link must be a link name (str); got {end_link!r}")
        base, path = model.path(end_link, base_link)
        chain_desc = f"{base!r} -> {end_link!r}"
        for j in path:
            if j.type in ("floating", "planar"):
                raise ModelFormatError(
                    f"joint {j.name!r} on the chain {chain_desc} is {j.type}; expected revolute, continuous, "
                    f"prismatic or fixed joints only (choose a base_link below it)")
        movable = [j for j in path if j.movable]
        if not movable:
            raise ModelFormatError(f"the chain {chain_desc} of URDF robot {model.name!r} has no movable joint "
                                   f"(joints on it: {[j.name for j in path]}); expected at least one revolute, "
                                   f"continuous or prismatic joint")
        movable_names = [j.name for j in movable]
        by_name = {j.name: j for j in movable}

        # pytorch-kinematics: validation and chain extraction; it must agree with the float64 reading
        pk_stripped = None
        try:
            chain, pk_stripped = _urdf.pk_serial_chain(text, root, end_link, base)
        except ModelFormatError as e:  # pk refuses a file that the XML reading accepts: go on without pk
            warnings.warn(f"{e}; using torchmove's own URDF reading only", RuntimeWarning, stacklevel=2)
        else:
            pk_joints = [f.joint.name for f in chain._serial_frames if f.joint.joint_type != "fixed"]
            if pk_joints != movable_names:
                raise ModelFormatError(f"pytorch-kinematics extracts the movable joints {pk_joints} for the chain "
                                       f"{chain_desc}, the URDF XML has {movable_names}; expected them to agree")

        # active joints
        if joints is None:
            active = [j.name for j in movable if j.mimic is None]
            if not active:
                raise ModelFormatError(f"every movable joint on the chain {chain_desc} is a mimic joint; "
                                       f"expected an independent joint (pass joints=[...])")
        else:
            if isinstance(joints, str):
                joints = [joints]
            active = list(joints)
            if not active:
                raise ParameterError("joints is empty; expected at least one joint name (or None for all)")
            for n in active:
                if not isinstance(n, str):
                    raise ParameterError(f"joints must be joint names (str); got {n!r}")
            dup = sorted({n for n in active if active.count(n) > 1})
            if dup:
                raise ParameterError(f"joints names {dup} more than once; expected each joint once")
            for n in active:
                if n not in model.joints:
                    raise IncompatibleError(f"joint {n!r} is not a joint of URDF robot {model.name!r}; expected one "
                                            f"of the movable joints on the chain {chain_desc}: {movable_names}")
                if n not in by_name:
                    jt = model.joints[n]
                    why = (f"a {jt.type} joint" if any(j.name == n for j in path) else "not on the chain")
                    raise IncompatibleError(f"joint {n!r} is {why} {chain_desc}; expected one of the movable "
                                            f"joints on the chain: {movable_names}")
                if by_name[n].mimic is not None:
                    raise ParameterError(f"joint {n!r} mimics joint {by_name[n].mimic[0]!r}; expected an "
                                         f"independent joint (name {by_name[n].mimic[0]!r} instead)")
        def resolve(n: str, seen: tuple = ()) -> tuple:
            """(independent joint, multiplier, offset) that joint ``n`` follows through its mimic chain."""
            j = model.joints[n]
            if j.mimic is None or n in active:
                return n, 1.0, 0.0
            if n in seen:
                raise ModelFormatError(f"mimic joints {list(seen)} form a loop; expected each chain of <mimic> "
                                       f"to end at an independent joint")
            r, m, b = resolve(j.mimic[0], seen + (n,))
            return r, j.mimic[1] * m, j.mimic[1] * b + j.mimic[2]

        fixed_values = dict(fixed_values or {})
        for n, val in fixed_values.items():
            if n not in by_name:
                raise IncompatibleError(f"fixed_values names {n!r}, which is not a movable joint on the chain "
                                        f"{chain_desc}; expected one of {movable_names}")
            if n in active:
                raise ParameterError(f"fixed_values names the active joint {n!r}; expected only held joints")
            if resolve(n)[0] in active:
                raise ParameterError(f"fixed_values names {n!r}, which mimics the active joint "
                                     f"{resolve(n)[0]!r}; expected only held joints")
            try:
                val = float(val)
            except (TypeError, ValueError):
                raise ParameterError(f"fixed_values[{n!r}] = {val!r} is not a number; expected a float")
            if not math.isfinite(val):
                raise ParameterError(f"fixed_values[{n!r}] = {val}; expected a finite value")
            fixed_values[n] = val

        def held_value(n: str) -> float:
            if n in fixed_values:
                return fixed_values[n]
            r, m, b = resolve(n)
            return m * fixed_values.get(r, 0.0) + b

        # stages in float64
        T = np.eye(4)
        raw = []  # (joint, revolute, w, origin relative to the shoulder, src, m, b)
        held = {}
        shoulder = None
        for j in path:
            T = T @ _urdf.origin_matrix(j)
            if not j.movable:
                continue
            root_j, m_j, b_j = resolve(j.name)
            if shoulder is None and root_j in active:
                # positions from here on are accumulated relative to the first moving joint (exact offsets)
                shoulder = T[:3, 3].copy()
                T[:3, 3] = 0.0
            w = T[:3, :3] @ np.asarray(j.axis, dtype=np.float64)
            rev = j.type != "prismatic"
            if j.name in active:
                raw.append((j.name, rev, w, T[:3, 3].copy(), active.index(j.name), 1.0, 0.0))
            elif root_j in active:  # a mimic joint following an active joint (possibly through other mimics)
                raw.append((j.name, rev, w, T[:3, 3].copy(), active.index(root_j), m_j, b_j))
            else:
                held[j.name] = held_value(j.name)
                T = T @ _urdf.motion_matrix(j, held[j.name])
        o_end = T[:3, 3].copy()
        if raw[0][0] not in active:
            raise ModelFormatError(f"mimic joint {raw[0][0]!r} moves with q before the first active joint on the "
                                   f"chain {chain_desc}; expected the first moving joint to be active")
        stages = []
        for k, (jn, rev, w, o, src, m, b) in enumerate(raw):
            nxt = raw[k + 1][3] if k + 1 < len(raw) else o_end
            wt = _snap_axis(w)
            stages.append(_Stage(jn, rev, wt, tuple(float(x) for x in o), _snap_vec(nxt - o), src, float(m),
                                 float(b), _aligned(wt) if rev else None))
        chain_active = [st for st in stages if st.joint in active]
        pts = [np.asarray(st.origin) for st in chain_active] + [o_end]
        link_lengths = [float(np.linalg.norm(pts[i + 1] - pts[i])) for i in range(len(chain_active))]

        limits = np.empty((len(active), 2), dtype=np.float64)
        for i, n in enumerate(active):
            j = by_name[n]
            limits[i] = (-math.inf, math.inf) if j.type == "continuous" else (j.lower, j.upper)

        self = cls.__new__(cls)
        self._name = name if name is not None else model.name
        self._urdf_text = text
        self._end_link = end_link
        self._base_link = base
        self._base_link_arg = base_link
        self._joint_names = active
        self._fixed_values_arg = fixed_values
        self._held = held
        self._urdf_limits = limits.copy()
        self._limits = limits
        self._stages = tuple(stages)
        self._kernel = _Kernel(self._stages, len(active))
        self._shoulder = shoulder
        self._end_zero = o_end
        self._link_lengths = np.asarray(link_lengths)
        self._chain_joint_order = [st.joint for st in chain_active]
        self._chain_joints = [j.name for j in path]
        self._pk_stripped = pk_stripped
        self._dtype = dtype
        self._device = torch.device(device) if device is not None else torch.device("cpu")
        return self

    # ------------------------------------------------------------------------------------- attributes
    @property
    def kernel(self):
        """The position-only FK kernel on transposed joint values: ``kernel.forward(qT (dof, N), save)``
        -> (3 coordinates, saved) and ``kernel.backward(saved, grad_coords)`` -> (dof, N); no input checks
        (callers validate once). Positions are in the base frame, metres, relative to the shoulder origin
        as :meth:`fk` returns them."""
        return self._kernel

    @property
    def name(self) -> str:
        return self._name

    @property
    def joint_names(self) -> list:
        """Names of the active joints, in the order of the last dimension of ``q``."""
        return list(self._joint_names)

    @property
    def dof(self) -> int:
        return len(self._joint_names)

    @property
    def joint_limits(self) -> torch.Tensor:
        """(dof, 2) [low, high] per active joint (rad or m); continuous joints are (-inf, inf)."""
        return torch.tensor(self._limits, dtype=self._dtype, device=self._device)

    @property
    def urdf_joint_limits(self) -> torch.Tensor:
        """(dof, 2) limits as read from the URDF (before :meth:`with_limits`)."""
        return torch.tensor(self._urdf_limits, dtype=self._dtype, device=self._device)

    @property
    def link_lengths(self) -> torch.Tensor:
        """(dof,) metres: distance from each active joint's origin to the next one along the chain (chain
        order), the last to the end link, at the zero configuration."""
        return torch.tensor(self._link_lengths, dtype=self._dtype, device=self._device)

    @property
    def reach(self) -> float:
        """Sum of :attr:`link_lengths` (m): the normaliser of the task-space features."""
        return float(self._link_lengths.sum())

    @property
    def dtype(self) -> torch.dtype:
        return self._dtype

    @property
    def device(self) -> torch.device:
        return self._device

    @property
    def base_link(self) -> str:
        return self._base_link

    @property
    def end_link(self) -> str:
        return self._end_link

    @property
    def urdf(self) -> str:
        """The URDF text the robot was read from."""
        return self._urdf_text

    @property
    def held_joints(self) -> dict:
        """``{name: value}`` of the movable joints on the chain held fixed (not active, not following one)."""
        return dict(self._held)

    @property
    def shoulder_position(self) -> torch.Tensor:
        """(3,) m: origin of the first active joint in the base frame (fk(q) is relative to it)."""
        return torch.tensor(self._shoulder, dtype=self._dtype, device=self._device)

    @property
    def pk_chain(self):
        """A fresh pytorch-kinematics SerialChain of the same chain (pk's own float32-parsed constants), in
        this robot's dtype/device. For comparisons and benchmarks; not used by :meth:`fk`."""
        root, _ = _urdf.parse_xml(self._urdf_text)
        chain, _ = _urdf.pk_serial_chain(self._urdf_text, root, self._end_link, self._base_link)
        return chain.to(dtype=self._dtype, device=self._device)

    def __repr__(self) -> str:
        return (f"Robot(name={self._name!r}, dof={self.dof}, joints={self._joint_names}, "
                f"base_link={self._base_link!r}, end_link={self._end_link!r}, reach={self.reach:.4g}, "
                f"dtype={self._dtype}, device={self._device})")

    # --------------------------------------------------------------------------------------- copies
    def _copy(self) -> "Robot":
        new = copy.copy(self)
        new._limits = self._limits.copy()
        return new

    def to(self, *args, dtype: Optional[torch.dtype] = None, device=None) -> "Robot":
        """A copy with another default dtype and/or device: ``robot.to(torch.float32)``, ``.to("cuda")``,
        ``.to(device=..., dtype=...)``. (Like ``Tensor.to``, it returns a new object.)"""
        for a in args:
            if isinstance(a, torch.dtype):
                dtype = a
            elif isinstance(a, torch.Tensor):
                dtype, device = a.dtype, a.device
            else:
                device = a
        new = self._copy()
        if dtype is not None:
            new._dtype = _check_dtype(dtype)
        if device is not None:
            new._device = torch.device(device)
        return new

    def with_limits(self, limits=None, **per_joint) -> "Robot":
        """A copy with some joint limits replaced.

        Args:
            limits: a (dof, 2) tensor/array of [low, high], or a dict ``{joint name: (low, high)}``.
            **per_joint: ``joint_name=(low, high)``, applied after ``limits``
                (e.g. ``robot.with_limits(elbow_flexion=(0.0, 2 * math.pi / 3))``).
        """
        new = self._copy()
        updates = {}
        if limits is not None:
            if isinstance(limits, Mapping):
                updates.update(limits)
            else:
                arr = torch.as_tensor(limits, dtype=torch.float64).detach().cpu().numpy()
                if arr.shape != (self.dof, 2):
                    raise ShapeError(f"limits has shape {tuple(arr.shape)}; expected ({self.dof}, 2) "
                                     f"([low, high] for each of {self._joint_names})")
                updates.update({n: tuple(arr[i]) for i, n in enumerate(self._joint_names)})
        updates.update(per_joint)
        for n, lh in updates.items():
            if n not in self._joint_names:
                raise IncompatibleError(f"with_limits names {n!r}, which is not an active joint; expected one of "
                                        f"{self._joint_names}")
            try:
                lo, hi = (float(x) for x in lh)
            except (TypeError, ValueError):
                raise ParameterError(f"limits for {n!r} = {lh!r}; expected a pair (low, high) of numbers")
            if math.isnan(lo) or math.isnan(hi) or lo > hi:
                raise ParameterError(f"limits for {n!r} = ({lo}, {hi}); expected low <= high, no NaN")
            new._limits[self._joint_names.index(n)] = (lo, hi)
        return new

    # ------------------------------------------------------------------------------------ save / load
    def to_dict(self) -> dict:
        """A JSON-able description (URDF text + arguments + current limits) that :meth:`from_dict` rebuilds."""
        return {
            "format": _FORMAT,
            "version": _VERSION,
            "name": self._name,
            "urdf": self._urdf_text,
            "end_link": self._end_link,
            "base_link": self._base_link_arg,
            "joints": list(self._joint_names),
            "fixed_values": dict(self._fixed_values_arg),
            "joint_limits": [[_enc(float(lo)), _enc(float(hi))] for lo, hi in self._limits],
            "dtype": str(self._dtype).replace("torch.", ""),
            "device": str(self._device),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], dtype: Optional[torch.dtype] = None, device=None) -> "Robot":
        """Rebuild a robot saved with :meth:`to_dict` (optionally on another dtype/device)."""
        if not isinstance(d, Mapping) or d.get("format") != _FORMAT:
            raise DataFormatError(f"not a saved torchmove Robot (format {d.get('format') if isinstance(d, Mapping) else type(d).__name__!r}); "
                                  f"expected a dict from Robot.to_dict() with format {_FORMAT!r}")
        if d.get("version") != _VERSION:
            raise DataFormatError(f"saved Robot has version {d.get('version')!r}; expected {_VERSION}")
        try:
            if dtype is None:
                dtype = getattr(torch, d.get("dtype", "float64"))
            robot = cls.from_urdf(d["urdf"], d["end_link"], d.get("base_link"), d.get("joints"), dtype=dtype,
                                  device=device if device is not None else d.get("device", "cpu"),
                                  fixed_values=d.get("fixed_values") or None, name=d.get("name"))
        except KeyError as e:
            raise DataFormatError(f"saved Robot lacks the field {e}; expected the fields of Robot.to_dict()")
        lim = d.get("joint_limits")
        if lim is not None:
            robot = robot.with_limits(dict(zip(robot.joint_names, [(_dec(a), _dec(b)) for a, b in lim])))
        return robot

    # -------------------------------------------------------------------------------------- kinematics
    def _as_q(self, q, name: str = "q") -> torch.Tensor:
        if not isinstance(q, torch.Tensor):
            q = torch.as_tensor(np.asarray(q, dtype=np.float64), dtype=self._dtype, device=self._device)
        elif not q.is_floating_point():
            q = q.to(self._dtype)
        require_last_dim(q, self.dof, name, what=f"joint values, one per joint {self._joint_names}")
        # one cheap reduction: a NaN/inf anywhere makes the sum non-finite (the full check then finds it;
        # a finite sum that overflowed passes it)
        if q.numel() and not _functorch_active() and not math.isfinite(float(q.detach().sum())):
            require_finite(q, name)
        return q

    def fk(self, q, *, analytic_grad: bool = True) -> torch.Tensor:
        """Hand (end link origin) position relative to the shoulder (first active joint origin), base frame.

        Args:
            q: (..., dof) joint values (rad; m for prismatic joints), any number of leading dims.
            analytic_grad: use the analytic backward (default); False differentiates the kernel with plain
                autograd (slower; same values).

        Returns:
            (..., 3) metres, dtype and device of ``q``. Differentiable (also twice, and under torch.func
            transforms, where the non-finite check is skipped).
        """
        return self._fk_checked(self._as_q(q), analytic_grad)

    def _fk_checked(self, q: torch.Tensor, analytic_grad: bool = True) -> torch.Tensor:
        """:meth:`fk` of a ``q`` that :meth:`_as_q` has already validated (no second host sync)."""
        batch = q.shape[:-1]
        q2 = q.reshape(-1, self.dof)
        if analytic_grad and q2.requires_grad and torch.is_grad_enabled() and not _functorch_active():
            p = _FKFunction.apply(q2, self._kernel)
        else:
            qT = q2.t().contiguous()
            v, _ = self._kernel.forward(qT)
            p = _stack3(v, qT)
        return p.reshape(*batch, 3)

    def joint_positions(self, q) -> torch.Tensor:
        """(..., dof + 1, 3) m: origins of the active joints (chain order) and the end link, relative to the
        shoulder, base frame. Plain autograd (for plotting and checks, not a hot path)."""
        q = self._as_q(q)
        dt, dev = q.dtype, q.device
        P = torch.eye(3, dtype=dt, device=dev).expand(*q.shape[:-1], 3, 3)
        pos = torch.zeros(*q.shape[:-1], 3, dtype=dt, device=dev)
        out = []
        for st in self._stages:
            ph = q[..., st.src] * st.m + st.b
            w = torch.tensor(st.w, dtype=dt, device=dev)
            c = torch.tensor(st.c, dtype=dt, device=dev)
            if st.joint in self._joint_names:
                out.append(pos)
            if st.revolute:
                K = torch.zeros(3, 3, dtype=dt, device=dev)
                K[0, 1], K[0, 2], K[1, 2] = -w[2], w[1], -w[0]
                K = K - K.T
                s, co = torch.sin(ph)[..., None, None], torch.cos(ph)[..., None, None]
                R = torch.eye(3, dtype=dt, device=dev) + s * K + (1 - co) * (K @ K)
                P = P @ R
                pos = pos + (P @ c)
            else:
                pos = pos + (P @ (w * ph[..., None] + c)[..., None])[..., 0]
        out.append(pos)
        return torch.stack(out, dim=-2)

    def clamp(self, q) -> torch.Tensor:
        """``q`` (..., dof) clipped to :attr:`joint_limits`."""
        q = self._as_q(q)
        lim = torch.as_tensor(self._limits, dtype=q.dtype, device=q.device)
        return torch.maximum(torch.minimum(q, lim[:, 1]), lim[:, 0])

    def task_features(self, q, duration: float = 1.0) -> torch.Tensor:
        """Task-space features of joint trajectories: normalised hand position and velocity.

        Args:
            q: (..., T, dof) trajectories sampled at T instants uniform on [0, duration] (dt = duration/(T-1)).
            duration: seconds (positive).

        Returns:
            (..., T, 6): ``fk(q) / reach`` (dimensionless) and its time derivative (1/s), the velocity by
            second-order finite differences: central ``(p[t+1] - p[t-1]) / (2 dt)`` inside, one-sided
            ``(-3 p0 + 4 p1 - p2) / (2 dt)`` and ``(3 p[-1] - 4 p[-2] + p[-3]) / (2 dt)`` at the ends (as
            ``torch.gradient(..., edge_order=2)``). T >= 3; T == 2 uses the first-order difference.
            Differentiable.
        """
        q = self._as_q(q)
        if q.dim() < 2 or q.shape[-2] < 2:
            raise ShapeError(f"q has shape {tuple(q.shape)}; expected (..., T, {self.dof}) with T >= 2 time samples")
        if isinstance(duration, torch.Tensor):
            if duration.numel() != 1:
                raise ParameterError(f"duration must be one number (seconds); got a tensor of shape "
                                     f"{tuple(duration.shape)}")
            duration = float(duration)
        try:
            duration = float(duration)
        except (TypeError, ValueError):
            raise ParameterError(f"duration = {duration!r}; expected a positive number of seconds")
        if not (math.isfinite(duration) and duration > 0):
            raise ParameterError(f"duration = {duration}; expected a positive finite number of seconds")
        reach = self.reach
        if not reach > 0:
            raise ModelFormatError(f"robot {self._name!r} has reach {reach}; task features need a positive reach")
        T = q.shape[-2]
        p = self._fk_checked(q) / reach
        dt = duration / (T - 1)
        if T == 2:
            d = (p[..., 1:, :] - p[..., :1, :]) / dt
            v = torch.cat([d, d], dim=-2)
        else:
            return _PositionVelocity.apply(p, 0.5 / dt)
        return torch.cat([p, v], dim=-1)
