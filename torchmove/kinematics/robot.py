"""A robot arm from a URDF: joint names and limits, link lengths, batched FK and task-space features."""
from __future__ import annotations

import copy
import math
import os
import warnings
from typing import Any, Mapping, Optional, Sequence, Union

import numpy as np
import torch

from ..errors import (DataFormatError, IncompatibleError, ModelFormatError, ParameterError, ShapeError,
                      TorchmoveWarning, require_finite, require_last_dim)
from . import urdf as _urdf
from .chain import resolve_chain
from .features import check_duration, features_from_positions
from .kernel import FKFunction, PositionKernel, stack3
from .pk_kernel import PKKernel

__all__ = ["Robot"]

_FORMAT = "torchmove.Robot"
_VERSION = 1
_KERNELS = ("auto", "fast", "pk")
_TWO_PI = 2.0 * math.pi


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
                  fixed_values: Optional[Mapping[str, float]] = None, name: Optional[str] = None,
                  kernel: str = "auto") -> "Robot":
        """Read the serial chain ``base_link -> end_link`` of a URDF.

        Args:
            source: path to a .urdf file, or the URDF text (str or bytes; an XML declaration is fine).
            end_link: the link whose origin :meth:`fk` returns (the hand reference point).
            base_link: the link whose frame :meth:`fk` is expressed in; default the root above ``end_link``.
            joints: the active joints, in the order of the columns of ``q``; default every movable, non-mimic
                joint on the chain in chain order. Other movable joints on the chain are held at
                ``fixed_values`` (default 0); mimic joints follow their master (``m * q_master + offset``)
                when the master is active and are held otherwise. Floating and planar joints on the chain
                are held at their zero pose (with a warning).
            dtype, device: of :attr:`joint_limits`, :attr:`link_lengths` and list/array inputs.
            fixed_values: ``{joint name: value (rad or m)}`` for held joints on the chain.
            name: the robot's name (default the URDF ``<robot name>``).
            kernel: ``"auto"`` (default): the fast position-only kernel, or pytorch-kinematics' FK for a chain
                the fast kernel does not cover (a warning says why); ``"fast"``: the fast kernel or an error;
                ``"pk"``: pytorch-kinematics' FK (float64 constants; autograd backward; slower).

        Raises:
            DataFormatError: missing or unreadable file.
            ModelFormatError: empty text, malformed XML or URDF (the element and field named), numbers that
                are not finite or absurd, unknown end/base link, end link not below the base, no movable
                joint on the chain, a chain the fast kernel does not cover with ``kernel="fast"``.
            IncompatibleError: ``joints`` or ``fixed_values`` naming a joint that is not a movable joint of the
                chain. ParameterError: duplicate joint names, non-finite held values, a bad dtype, device,
                name or kernel.
        """
        dtype = _check_dtype(dtype)
        dev = _check_device(device)
        if base_link is not None and not isinstance(base_link, str):
            raise ParameterError(f"base_link must be a link name (str) or None; got {base_link!r}; expected e.g. "
                                 f"base_link='torso'")
        if not isinstance(end_link, str):
            raise ParameterError(f"end_link must be a link name (str); got {end_link!r}; expected e.g. end_link='hand'")
        if name is not None and not isinstance(name, str):
            raise ParameterError(f"name must be a str or None; got {name!r}; expected a robot name (default: the "
                                 f"URDF's <robot name>)")
        if kernel not in _KERNELS:
            raise ParameterError(f"kernel = {kernel!r}; expected one of {list(_KERNELS)}")
        text = _urdf.read_source(source)
        model = _urdf.read_urdf(text)
        spec = resolve_chain(model, end_link, base_link, joints, fixed_values)
        if kernel == "fast" and spec.stages is None:
            raise ModelFormatError(f"{spec.fast_refusal}; the fast kernel cannot evaluate this chain (use "
                                   f"kernel='auto' or 'pk' for pytorch-kinematics' FK)")
        if kernel == "pk" or spec.stages is None:
            if kernel == "auto":
                warnings.warn(f"{spec.fast_refusal}: FK is evaluated by pytorch-kinematics (slower)",
                              TorchmoveWarning, stacklevel=2)
            fk_kernel = PKKernel(spec, end_link)
        else:
            fk_kernel = PositionKernel(spec.stages, len(spec.active))
        link_lengths = np.asarray(spec.link_lengths, dtype=np.float64)
        if not math.isfinite(float(link_lengths.sum())):
            raise ModelFormatError(f"the chain {spec.base!r} -> {end_link!r} has non-finite link lengths "
                                   f"{link_lengths.tolist()}; expected finite joint origins")

        self = cls.__new__(cls)
        self._name = name if name is not None else model.name
        self._urdf_text = text
        self._end_link = end_link
        self._base_link = spec.base
        self._base_link_arg = base_link
        self._joint_names = list(spec.active)
        self._fixed_values_arg = dict(fixed_values or {})
        self._held = dict(spec.held)
        self._urdf_limits = spec.limits.copy()
        self._limits = spec.limits.copy()
        self._stages = tuple(spec.stages or ())
        self._kernel = fk_kernel
        self._kernel_arg = kernel
        self._revolute = {j.name: j.type != "prismatic" for j in spec.path if j.name in spec.active}
        self._chain_children = {j.name: (j.child, j.axis) for j in spec.path if j.name in spec.active}
        self._shoulder = spec.shoulder
        self._link_lengths = link_lengths
        self._chain_joint_order = list(spec.chain_joint_order)
        self._chain_joints = [j.name for j in spec.path]
        self._pk_stripped = model.stripped
        self._dtype = dtype
        self._device = dev
        return self

    # ------------------------------------------------------------------------------------- attributes
    @property
    def kernel(self):
        """The FK kernel on transposed joint values: ``kernel.forward(qT (dof, N), save)`` -> (3 coordinates,
        saved) and ``kernel.backward(saved, grad_coords)`` -> (dof, N); no input checks (callers validate
        once). Positions are in the base frame, metres, relative to the shoulder origin as :meth:`fk`
        returns them. The fast position-only kernel, or pytorch-kinematics behind the same contract
        (:attr:`uses_pk`)."""
        return self._kernel

    @property
    def uses_pk(self) -> bool:
        """True when FK is evaluated by pytorch-kinematics (the chain is not one the fast kernel covers, or
        ``kernel="pk"`` was asked for)."""
        return isinstance(self._kernel, PKKernel)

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
        """(3,) m: origin of the first active joint in the base frame at q = 0 (fk(q) is relative to it)."""
        return torch.tensor(self._shoulder, dtype=self._dtype, device=self._device)

    @property
    def pk_chain(self):
        """A fresh pytorch-kinematics SerialChain of the same chain as pk builds it from the URDF (its own
        float32-parsed constants), in this robot's dtype/device. For comparisons and benchmarks."""
        chain = _urdf.pk_serial_chain(self._urdf_text, self._end_link, self._base_link)
        return chain.to(dtype=self._dtype, device=self._device)

    def __repr__(self) -> str:
        return (f"Robot(name={self._name!r}, dof={self.dof}, joints={self._joint_names}, "
                f"base_link={self._base_link!r}, end_link={self._end_link!r}, reach={self.reach:.4g}, "
                f"dtype={self._dtype}, device={self._device}{', kernel=pk' if self.uses_pk else ''})")

    # --------------------------------------------------------------------------------------- copies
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
            new._device = _check_device(device)
        return new

    def with_limits(self, limits=None, **per_joint) -> "Robot":
        """A copy with some joint limits replaced.

        Args:
            limits: a (dof, 2) tensor/array of [low, high], or a dict ``{joint name: (low, high)}``.
            **per_joint: ``joint_name=(low, high)``, applied after ``limits``
                (e.g. ``robot.with_limits(elbow_flexion=(0.0, 2 * math.pi / 3))``).

        Values are radians (metres for prismatic joints); ±inf means unbounded. A finite revolute limit
        beyond ±2π (other than the URDF's own) is refused as a likely value in degrees.
        """
        new = self._copy()
        updates = {}
        if limits is not None:
            if isinstance(limits, Mapping):
                updates.update(limits)
            else:
                try:
                    arr = torch.as_tensor(limits, dtype=torch.float64).detach().cpu().numpy()
                except (TypeError, ValueError, RuntimeError):
                    raise ParameterError(f"limits = {limits!r}; expected a ({self.dof}, 2) array of [low, high] "
                                         f"or a dict {{joint name: (low, high)}}")
                if arr.shape != (self.dof, 2):
                    raise ShapeError(f"limits has shape {tuple(arr.shape)}; expected ({self.dof}, 2) "
                                     f"([low, high] for each of {self._joint_names})")
                updates.update({n: tuple(arr[i]) for i, n in enumerate(self._joint_names)})
        updates.update(per_joint)
        for n, lh in updates.items():
            if n not in self._joint_names:
                raise IncompatibleError(f"with_limits names {n!r}, which is not an active joint; expected one of "
                                        f"{self._joint_names}")
            i = self._joint_names.index(n)
            new._limits[i] = self._checked_limit(n, i, lh)
        return new

    def _checked_limit(self, n: str, i: int, lh) -> tuple:
        if isinstance(lh, (str, bytes)) or isinstance(lh, bool):
            raise ParameterError(f"limits for {n!r} = {lh!r}; expected a pair (low, high) of numbers")
        try:
            lo, hi = (float(x) for x in lh)
        except (TypeError, ValueError):
            raise ParameterError(f"limits for {n!r} = {lh!r}; expected a pair (low, high) of numbers")
        if math.isnan(lo) or math.isnan(hi) or lo > hi:
            raise ParameterError(f"limits for {n!r} = ({lo}, {hi}); expected low <= high, no NaN")
        if self._revolute[n]:
            own = self._urdf_limits[i]
            for v, w in ((lo, own[0]), (hi, own[1])):
                if math.isfinite(v) and abs(v) > _TWO_PI + 1e-6 and v != w:
                    raise ParameterError(f"limits for {n!r} = ({lo}, {hi}) reach beyond ±2π: looks like degrees; "
                                         f"limits are in radians (e.g. math.radians(...))")
        return (lo, hi)

    # ------------------------------------------------------------------------------------ save / load
    def to_dict(self) -> dict:
        """A JSON-able description (URDF text + arguments + current limits) that :meth:`from_dict` rebuilds."""
        d = {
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
        if self._kernel_arg != "auto":
            d["kernel"] = self._kernel_arg
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], dtype: Optional[torch.dtype] = None, device=None) -> "Robot":
        """Rebuild a robot saved with :meth:`to_dict` (optionally on another dtype/device)."""
        if not isinstance(d, Mapping) or d.get("format") != _FORMAT:
            got = d.get("format") if isinstance(d, Mapping) else type(d).__name__
            raise DataFormatError(f"not a saved torchmove Robot (format {got!r}); expected a dict from "
                                  f"Robot.to_dict() with format {_FORMAT!r}")
        if d.get("version") != _VERSION:
            raise DataFormatError(f"saved Robot has version {d.get('version')!r}; expected {_VERSION}")
        try:
            if dtype is None:
                dtype = getattr(torch, str(d.get("dtype", "float64")), None)
                if not isinstance(dtype, torch.dtype):
                    raise DataFormatError(f"saved Robot has dtype {d.get('dtype')!r}; expected e.g. 'float64'")
            robot = cls.from_urdf(d["urdf"], d["end_link"], d.get("base_link"), d.get("joints"), dtype=dtype,
                                  device=device if device is not None else d.get("device", "cpu"),
                                  fixed_values=d.get("fixed_values") or None, name=d.get("name"),
                                  kernel=d.get("kernel", "auto"))
        except KeyError as e:
            raise DataFormatError(f"saved Robot lacks the field {e}; expected the fields of Robot.to_dict()")
        lim = d.get("joint_limits")
        if lim is not None:
            try:
                pairs = [(_dec(a), _dec(b)) for a, b in lim]
            except (TypeError, ValueError):
                raise DataFormatError(f"saved Robot has joint_limits {lim!r}; expected [[low, high], ...]")
            if len(pairs) != robot.dof:
                raise DataFormatError(f"saved Robot has {len(pairs)} joint_limits for {robot.dof} joints; "
                                      f"expected one [low, high] per joint")
            robot = robot.with_limits(dict(zip(robot.joint_names, pairs)))
        return robot

    # -------------------------------------------------------------------------------------- kinematics
    def fk(self, q, *, analytic_grad: bool = True) -> torch.Tensor:
        """Hand (end link origin) position relative to the shoulder (first active joint origin), base frame.

        Args:
            q: (..., dof) joint values (rad; m for prismatic joints), any number of leading dims; a float
                tensor (float16/bfloat16 are evaluated in float32 and returned in their dtype), an integer
                tensor or a list/array (converted to the robot's dtype).
            analytic_grad: use the analytic backward (default); False differentiates the kernel with plain
                autograd (slower; same values).

        Returns:
            (..., 3) metres, dtype and device of ``q``. Differentiable (also twice, and under torch.func
            transforms, where the non-finite check is skipped).
        """
        return self._fk_checked(self._as_q(q), analytic_grad)

    def _fk_checked(self, q: torch.Tensor, analytic_grad: bool = True) -> torch.Tensor:
        """:meth:`fk` of a ``q`` that :meth:`_as_q` has already validated (no second host sync)."""
        if q.dtype in (torch.float16, torch.bfloat16):
            return self._fk_checked(q.float(), analytic_grad).to(q.dtype)
        batch = q.shape[:-1]
        q2 = q.reshape(-1, self.dof)
        if analytic_grad and q2.requires_grad and torch.is_grad_enabled() and not _functorch_active():
            p = FKFunction.apply(q2, self._kernel)
        else:
            qT = q2.t().contiguous()
            v, _ = self._kernel.forward(qT)
            p = stack3(v, qT)
        return p.reshape(*batch, 3)

    def joint_positions(self, q) -> torch.Tensor:
        """(..., dof + 1, 3) m: origins of the active joints (chain order) and the end link, relative to the
        shoulder, base frame. Plain autograd (for plotting and checks, not a hot path)."""
        q = self._as_q(q)
        if q.dtype in (torch.float16, torch.bfloat16):
            return self.joint_positions(q.float()).to(q.dtype)
        if not self._stages:
            return self._joint_positions_pk(q)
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

    def _joint_positions_pk(self, q: torch.Tensor) -> torch.Tensor:
        """:meth:`joint_positions` through pk's all-frame FK: a joint's origin is its child link's frame
        origin less the joint's own slide (prismatic joints)."""
        kern: PKKernel = self._kernel
        chain, M, c, sh = kern._on(q.dtype, q.device)
        th = torch.addmm(c, q.reshape(-1, self.dof), M)
        frames = chain.forward_kinematics(th, end_only=False)
        names = chain.get_joint_parameter_names()
        out = []
        for jn in self._chain_joint_order:
            child, axis = self._chain_children[jn]
            m = frames[child].get_matrix()
            pos = m[:, :3, 3]
            if not self._revolute[jn]:
                w = torch.tensor(axis, dtype=q.dtype, device=q.device)
                pos = pos - (m[:, :3, :3] @ w) * th[:, names.index(jn), None]
            out.append(pos - sh)
        out.append(frames[self._end_link].get_matrix()[:, :3, 3] - sh)
        return torch.stack(out, dim=-2).reshape(*q.shape[:-1], self.dof + 1, 3)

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
        duration = check_duration(duration)
        reach = self.reach
        if not reach > 0:
            raise ModelFormatError(f"robot {self._name!r} has reach {reach}; task features need a positive reach; "
                                   f"expected a chain whose joints and end link do not all sit at one point")
        if q.dtype in (torch.float16, torch.bfloat16):
            return self.task_features(q.float(), duration).to(q.dtype)
        return features_from_positions(self._fk_checked(q) / reach, duration)

    # ------------------------------------------------------------------------------------------ helpers
    def _copy(self) -> "Robot":
        new = copy.copy(self)
        new._limits = self._limits.copy()
        return new

    def _as_q(self, q, name: str = "q") -> torch.Tensor:
        if not isinstance(q, torch.Tensor):
            try:
                arr = np.asarray(q, dtype=np.float64)
            except (TypeError, ValueError) as e:
                raise ParameterError(f"{name} = {_short(q)} cannot be read as numbers ({e}); expected a (..., "
                                     f"{self.dof}) tensor or array of joint values")
            q = torch.as_tensor(arr, dtype=self._dtype, device=self._device)
        elif q.dtype == torch.bool or q.is_complex():
            raise ParameterError(f"{name} has dtype {q.dtype}; expected real joint values (a floating-point "
                                 f"tensor, e.g. torch.float64)")
        elif not q.is_floating_point():
            q = q.to(self._dtype)
        require_last_dim(q, self.dof, name, what=f"joint values, one per joint {self._joint_names}")
        # one cheap reduction: a NaN/inf anywhere makes the sum non-finite (the full check then finds it;
        # a finite sum that overflowed passes it)
        if q.numel() and not _functorch_active() and not math.isfinite(float(q.detach().sum())):
            require_finite(q, name)
        return q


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


def _check_device(device) -> torch.device:
    if device is None:
        return torch.device("cpu")
    try:
        dev = torch.device(device)
        torch.empty(0, device=dev)
    except (RuntimeError, TypeError, ValueError, AssertionError) as e:
        raise ParameterError(f"device {device!r} is not usable here ({str(e).splitlines()[0]}); expected e.g. "
                             f"'cpu' or an available 'cuda' device")
    return dev


def _short(x) -> str:
    r = repr(x)
    return r if len(r) <= 60 else r[:57] + "..."


def _enc(x: float):
    return x if math.isfinite(x) else ("inf" if x > 0 else "-inf")


def _dec(x) -> float:
    return float(x)  # float("inf") / float("-inf") accept the encoded strings
