"""The :class:`Demonstrations` container: N executions of one movement class as joint trajectories.

Each execution is a joint trajectory sampled at uniform instants of its own (normalised) time
``t in [0, 1]``; after :meth:`Demonstrations.resample` all executions have the same number of samples M
and form one ``(N, M, J)`` tensor, which is what :class:`torchmove.PCABasis` and
:class:`torchmove.MovementPrimitive` consume.

Angles are in radians, in the order of ``joint_names`` (for the bundled arms: ``shoulder_abduction``,
``shoulder_flexion``, ``shoulder_rotation``, ``elbow_flexion``). ``duration`` is the length in seconds that
every execution is given after time normalisation (the task-space velocities are computed with
``dt = duration / (M - 1)``).
"""
from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch

from torchmove.data import io as _io
from torchmove.errors import (
    DataFormatError,
    IncompatibleError,
    NonFiniteDataError,
    NonFiniteError,
    ParameterError,
    ShapeError,
)

__all__ = ["Demonstrations", "resample_trajectory", "load", "save"]


def _as_float_tensor(x: Any, name: str) -> torch.Tensor:
    """``x`` as a floating tensor (integer input becomes float64; float dtypes/devices are kept)."""
    if isinstance(x, torch.Tensor):
        t = x.detach()
    else:
        try:
            t = torch.as_tensor(np.asarray(x))
        except (TypeError, ValueError) as exc:
            raise ShapeError(
                f"{name} could not be converted to a tensor ({exc}); expected an array of joint angles"
            ) from None
    if t.is_complex():
        raise ParameterError(f"{name} is complex; expected real joint angles in radians")
    if not t.is_floating_point():
        t = t.to(torch.float64)
    return t


def resample_trajectory(q: torch.Tensor, M: int) -> torch.Tensor:
    """Resample one trajectory to ``M`` instants uniform in normalised time.

    Args:
        q: (M_i, J) samples at ``t_k = k / (M_i - 1)``, ``M_i >= 2``.
        M: number of output samples (>= 2), at ``t = linspace(0, 1, M)``.

    Returns:
        (M, J) tensor, same dtype/device as ``q``.

    The interpolant is scipy's C2 cubic spline with not-a-knot end conditions (exact for cubic
    polynomials; a straight line for M_i == 2, a parabola for M_i == 3). The end samples are kept
    exactly. Computed in float64 on the CPU.
    """
    from scipy.interpolate import CubicSpline

    if M < 2:
        raise ParameterError(f"M = {M}; expected at least 2 samples per execution")
    Mi = q.shape[0]
    qd = q.detach().to("cpu", torch.float64).numpy()
    if Mi == M:
        return q.clone()
    t_in = np.linspace(0.0, 1.0, Mi)
    t_out = np.linspace(0.0, 1.0, M)
    out = CubicSpline(t_in, qd, axis=0, bc_type="not-a-knot")(t_out)
    out[0] = qd[0]
    out[-1] = qd[-1]
    return torch.as_tensor(out, dtype=q.dtype, device=q.device)


class Demonstrations:
    """N executions of one movement, as joint trajectories.

    Args:
        q: an (N, M, J) tensor/array (all executions sampled at the same M instants), or a list of
            (M_i, J) tensors/arrays (ragged: executions of different lengths). Radians. Each execution
            is taken to be sampled uniformly in its own time, start to end.
        joint_names: the J joint names, in the order of the last dimension of ``q``.
        duration: seconds of each execution after time normalisation (> 0, default 1.0).
        robot: optional :class:`torchmove.Robot` (or a bundled robot's name, e.g. ``"human_arm"``) that
            performed the executions; its ``joint_names`` must equal ``joint_names``.
        metadata: optional dict of free-form information (source file, frame rate, segment ranges, ...).

    Attributes:
        joint_names (list[str]), duration (float), robot (Robot or None), lengths ((N,) long tensor of
        M_i), is_ragged (bool), n_joints (J), dtype, device, metadata (dict).

    Indexing: ``demos[i]`` (an int) is the i-th execution, a (M_i, J) tensor (a view: do not modify it);
    ``demos[a:b]``, ``demos[[i, j]]``, a bool mask or an index tensor give a new :class:`Demonstrations`
    (per-execution metadata such as ``"segments"`` follows the selection).

    Raises:
        ShapeError: q not (N, M, J) / a list of (M_i, J); no executions; an execution with fewer than
            2 samples (zero-length executions included); executions with different J.
        NonFiniteError: NaN or inf in q.
        IncompatibleError: J differs from ``len(joint_names)`` or from the robot's joints.
        ParameterError: duration not a positive finite number; duplicate joint names.
    """

    #: metadata keys holding one entry per execution (subset by indexing / split)
    _PER_EXECUTION = ("segments", "segment_durations", "ik_quality")

    def __init__(
        self,
        q: Any,
        joint_names: Sequence[str],
        duration: float = 1.0,
        robot: Any = None,
        *,
        metadata: dict | None = None,
    ) -> None:
        # --- joint names
        if isinstance(joint_names, str) or not isinstance(joint_names, Sequence):
            try:
                joint_names = list(joint_names)  # type: ignore[arg-type]
            except TypeError:
                raise ParameterError(
                    f"joint_names is {type(joint_names).__name__}; expected a list of joint name strings"
                ) from None
            if isinstance(joint_names, str):
                joint_names = [joint_names]
        names = [str(n) for n in joint_names]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ParameterError(f"joint_names has duplicates {dup}; expected distinct names")
        # --- duration
        try:
            duration = float(duration)
        except (TypeError, ValueError):
            raise ParameterError(f"duration = {duration!r}; expected a positive number of seconds") from None
        if not math.isfinite(duration) or duration <= 0:
            raise ParameterError(f"duration = {duration}; expected a positive finite number of seconds")
        # --- executions
        if isinstance(q, (list, tuple)):
            if len(q) == 0:
                raise ShapeError("q is an empty list; expected at least one execution of shape (M_i, J)")
            execs = [_as_float_tensor(x, f"q[{i}]") for i, x in enumerate(q)]
            for i, x in enumerate(execs):
                if x.dim() != 2:
                    raise ShapeError(
                        f"execution q[{i}] has shape {tuple(x.shape)}; expected (M_i, J) = (samples, joints)"
                    )
            dtype = torch.promote_types(execs[0].dtype, execs[0].dtype)
            for x in execs[1:]:
                dtype = torch.promote_types(dtype, x.dtype)
            device = execs[0].device
            execs = [x.to(device=device, dtype=dtype) for x in execs]
            J = execs[0].shape[1]
            for i, x in enumerate(execs):
                if x.shape[1] != J:
                    raise ShapeError(
                        f"execution q[{i}] has {x.shape[1]} joints but q[0] has {J}; "
                        f"expected every execution to have the same J"
                    )
            lengths = torch.tensor([x.shape[0] for x in execs], dtype=torch.long)
            Mmax = int(lengths.max())
            padded = torch.zeros((len(execs), Mmax, J), dtype=dtype, device=device)
            for i, x in enumerate(execs):
                padded[i, : x.shape[0]] = x
        else:
            padded = _as_float_tensor(q, "q")
            if padded.dim() == 2:
                raise ShapeError(
                    f"q has shape {tuple(padded.shape)}; expected (N, M, J) — for a single execution "
                    f"use q[None] or a one-element list"
                )
            if padded.dim() != 3:
                raise ShapeError(
                    f"q has shape {tuple(padded.shape)}; expected (N, M, J) = (executions, samples, joints) "
                    f"or a list of (M_i, J)"
                )
            if padded.shape[0] == 0:
                raise ShapeError(f"q has shape {tuple(padded.shape)}; expected at least one execution (N >= 1)")
            J = padded.shape[2]
            lengths = torch.full((padded.shape[0],), padded.shape[1], dtype=torch.long)
            padded = padded.clone()
        short = (lengths < 2).nonzero().flatten().tolist()
        if short:
            raise ShapeError(
                f"execution(s) {short[:10]} have {[int(lengths[i]) for i in short[:10]]} samples; expected at "
                f"least 2 samples per execution (a zero-length or single-sample execution has no trajectory)"
            )
        if J == 0:
            raise ShapeError("q has 0 joints (J = 0); expected at least one joint")
        # NaN / inf (only in the valid part of each execution)
        valid = torch.arange(padded.shape[1], device=padded.device)[None, :] < lengths.to(padded.device)[:, None]
        bad = ~torch.isfinite(padded) & valid[..., None]
        if bool(bad.any()):
            n, m, j = (int(v) for v in bad.nonzero()[0].tolist())
            raise NonFiniteError(
                f"q contains {int(bad.sum())} non-finite value(s) (NaN or inf), first in execution {n} at "
                f"sample {m}, joint {j} ({names[j] if j < len(names) else '?'}); expected finite joint angles "
                f"(fill or cut gaps before building Demonstrations)"
            )
        if J != len(names):
            raise IncompatibleError(
                f"q has J = {J} joints but joint_names has {len(names)} names {names}; expected one name per joint"
            )
        # --- robot
        if isinstance(robot, str):
            from torchmove import robots as _robots

            robot = _robots.load(robot)
        if robot is not None:
            rnames = list(getattr(robot, "joint_names", []))
            if rnames != names:
                if sorted(rnames) == sorted(names):
                    hint = "the same joints in another order; reorder the columns of q to the robot's order"
                else:
                    hint = "expected the robot's joint names"
                raise IncompatibleError(
                    f"joint_names {names} do not match robot {getattr(robot, 'name', '?')!r} joints {rnames}: {hint}"
                )
        self._q = padded
        self._lengths = lengths
        self.joint_names: list[str] = names
        self.duration: float = duration
        self.robot = robot
        self.metadata: dict = dict(metadata or {})

    # ------------------------------------------------------------------ basic properties
    @property
    def lengths(self) -> torch.Tensor:
        """(N,) long tensor: the number of samples M_i of each execution."""
        return self._lengths.clone()

    @property
    def is_ragged(self) -> bool:
        """True when the executions do not all have the same number of samples."""
        return bool((self._lengths != self._lengths[0]).any())

    @property
    def n_joints(self) -> int:
        """J, the number of joints."""
        return len(self.joint_names)

    @property
    def M(self) -> int | None:
        """The common number of samples per execution, or None when ragged."""
        return None if self.is_ragged else int(self._lengths[0])

    @property
    def dtype(self) -> torch.dtype:
        return self._q.dtype

    @property
    def device(self) -> torch.device:
        return self._q.device

    @property
    def executions(self) -> list[torch.Tensor]:
        """The executions as a list of (M_i, J) tensors (views of the internal storage; do not modify)."""
        return [self._q[i, : int(m)] for i, m in enumerate(self._lengths)]

    def __len__(self) -> int:
        return int(self._q.shape[0])

    def __iter__(self) -> Iterator[torch.Tensor]:
        return iter(self.executions)

    def __repr__(self) -> str:
        if self.is_ragged:
            shape = f"N={len(self)}, M_i in [{int(self._lengths.min())}, {int(self._lengths.max())}], J={self.n_joints}"
        else:
            shape = f"N={len(self)}, M={int(self._lengths[0])}, J={self.n_joints}"
        robot = f", robot={getattr(self.robot, 'name', '?')!r}" if self.robot is not None else ""
        return f"Demonstrations({shape}, joints={self.joint_names}, duration={self.duration}{robot})"

    def _new(self, q: Any, **kw: Any) -> Demonstrations:
        args = dict(joint_names=self.joint_names, duration=self.duration, robot=self.robot,
                    metadata=self.metadata)
        args.update(kw)
        return Demonstrations(q, **args)

    def __getitem__(self, index: Any) -> Any:
        if isinstance(index, (int, np.integer)) or (isinstance(index, torch.Tensor) and index.dim() == 0
                                                     and not index.dtype == torch.bool):
            i = int(index)
            N = len(self)
            if not -N <= i < N:
                raise IndexError(f"execution index {i} out of range for {N} executions")
            i %= N
            return self._q[i, : int(self._lengths[i])]
        idx = torch.arange(len(self))[index] if isinstance(index, slice) else None
        if idx is None:
            t = torch.as_tensor(np.asarray(index) if not isinstance(index, torch.Tensor) else index)
            if t.dtype == torch.bool:
                if t.shape != (len(self),):
                    raise ShapeError(f"bool mask has shape {tuple(t.shape)}; expected ({len(self)},)")
                idx = t.nonzero().flatten()
            else:
                idx = t.long().flatten()
                N = len(self)
                if bool(((idx < -N) | (idx >= N)).any()):
                    raise IndexError(f"execution indices {idx.tolist()} out of range for {N} executions")
                idx = idx % N
        if idx.numel() == 0:
            raise ShapeError("the selection is empty; expected at least one execution")
        sel = idx.tolist()
        # per-execution metadata lists (e.g. "segments") follow the selection
        meta = {k: ([v[i] for i in sel] if k in self._PER_EXECUTION and isinstance(v, (list, tuple))
                    and len(v) == len(self) else v) for k, v in self.metadata.items()}
        return self._new([self._q[i, : int(self._lengths[i])] for i in sel], metadata=meta)

    # ------------------------------------------------------------------ conversions
    def to_tensor(self, dtype: torch.dtype | None = torch.float64, device: Any = None) -> torch.Tensor:
        """The (N, M, J) tensor (a copy). Ragged demonstrations raise: call :meth:`resample` first."""
        if self.is_ragged:
            raise ShapeError(
                f"the executions have different lengths (M_i from {int(self._lengths.min())} to "
                f"{int(self._lengths.max())}); call .resample(M) first to get an (N, M, J) tensor"
            )
        return self._q.to(dtype=dtype or self._q.dtype, device=device or self._q.device, copy=True)

    def to(self, dtype: torch.dtype | None = None, device: Any = None) -> Demonstrations:
        """A copy with another dtype and/or device."""
        q = self._q.to(dtype=dtype or self._q.dtype, device=device or self._q.device)
        return self._new([q[i, : int(m)] for i, m in enumerate(self._lengths)])

    def numpy(self) -> list[np.ndarray]:
        """The executions as a list of (M_i, J) float numpy arrays."""
        return [x.detach().cpu().numpy().copy() for x in self.executions]

    # ------------------------------------------------------------------ transformations
    def resample(self, M: int = 100) -> Demonstrations:
        """Time-normalise every execution to ``M`` samples uniform on [0, 1] (see :func:`resample_trajectory`:
        a C2 not-a-knot cubic spline through each execution's samples; the end samples are kept exactly).

        Returns a new (N, M, J) :class:`Demonstrations` with the same names, duration, robot and metadata.
        """
        if not isinstance(M, (int, np.integer)) or isinstance(M, bool):
            raise ParameterError(f"M = {M!r}; expected an integer number of samples >= 2")
        M = int(M)
        if M < 2:
            raise ParameterError(f"M = {M}; expected at least 2 samples per execution")
        out = torch.stack([resample_trajectory(x, M) for x in self.executions])
        return self._new(out)

    def reversed(self) -> Demonstrations:
        """The same executions played backwards in time (useful as a negative class)."""
        return self._new([x.flip(0) for x in self.executions])

    def split(
        self,
        train: float | Sequence[int] | torch.Tensor = 0.8,
        *,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        shuffle: bool = True,
    ) -> tuple[Demonstrations, Demonstrations]:
        """Split into (train, test).

        Args:
            train: a fraction in (0, 1): that share of the executions (rounded, at least one in each
                part) goes to ``train``; or a sequence / tensor of the indices (or an (N,) bool mask) of
                the training executions, the rest being the test part.
            generator / seed: randomness of the shuffled fraction split (``seed`` builds a
                ``torch.Generator``; neither: seed 0, so the split is reproducible).
            shuffle: with a fraction, False takes the first executions for training.

        Returns:
            (train, test), two :class:`Demonstrations`.
        """
        N = len(self)
        if isinstance(train, (float, int, np.floating, np.integer)) and not isinstance(train, bool):
            if isinstance(train, (int, np.integer)):
                raise ParameterError(
                    f"train = {train} (an int); expected a fraction in (0, 1) or a sequence of training indices"
                )
            frac = float(train)
            if not 0.0 < frac < 1.0:
                raise ParameterError(f"train fraction = {frac}; expected a number in (0, 1)")
            if N < 2:
                raise ShapeError(f"cannot split {N} execution into two non-empty parts; expected N >= 2")
            n_train = min(max(int(round(frac * N)), 1), N - 1)
            if shuffle:
                if generator is None:
                    generator = torch.Generator().manual_seed(0 if seed is None else int(seed))
                perm = torch.randperm(N, generator=generator)
            else:
                perm = torch.arange(N)
            tr, te = perm[:n_train].sort().values, perm[n_train:].sort().values
        else:
            t = torch.as_tensor(np.asarray(train) if not isinstance(train, torch.Tensor) else train)
            mask = torch.zeros(N, dtype=torch.bool)
            if t.dtype == torch.bool:
                if t.shape != (N,):
                    raise ShapeError(f"train mask has shape {tuple(t.shape)}; expected ({N},)")
                mask = t.clone()
            else:
                idx = t.long().flatten()
                if bool(((idx < -N) | (idx >= N)).any()):
                    raise IndexError(f"training indices {idx.tolist()} out of range for {N} executions")
                mask[idx % N] = True
            tr, te = mask.nonzero().flatten(), (~mask).nonzero().flatten()
            if tr.numel() == 0 or te.numel() == 0:
                raise ShapeError(
                    f"split gives {tr.numel()} training and {te.numel()} test executions; expected both non-empty"
                )
        return self[tr], self[te]

    def leave_one_out(self) -> Iterator[tuple[int, Demonstrations, Demonstrations]]:
        """Yield ``(i, train, test)`` for each execution i: test is execution i alone, train the others."""
        N = len(self)
        if N < 2:
            raise ShapeError(f"leave-one-out needs at least 2 executions; got {N}")
        for i in range(N):
            mask = torch.ones(N, dtype=torch.bool)
            mask[i] = False
            yield i, self[mask], self[[i]]

    # ------------------------------------------------------------------ files
    def save(self, path: Any, format: str | None = None) -> Any:
        """Write to a .csv or .npz file (see :mod:`torchmove.data.io`). Returns the path."""
        return save(self, path, format=format)

    @classmethod
    def load(cls, path: Any, format: str | None = None, robot: Any = None, *,
             joint_names: Sequence[str] | None = None, duration: float | None = None) -> Demonstrations:
        """Read a .csv or .npz file (see :func:`load`)."""
        return load(path, format=format, robot=robot, joint_names=joint_names, duration=duration)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_segments(
        cls,
        q: Any,
        segments: Sequence[tuple[int, int]],
        joint_names: Sequence[str],
        M: int | None = None,
        duration: float | None = None,
        robot: Any = None,
        *,
        min_length: int = 3,
        rate: float | None = None,
        metadata: dict | None = None,
        quality: Any = None,
    ) -> Demonstrations:
        """Cut one long take into executions.

        Args:
            q: (T, J) joint angles of the whole take.
            segments: (start, stop) index ranges (Python slice semantics: ``q[start:stop]``), e.g. from
                :func:`torchmove.data.segment`.
            joint_names, robot: as for the constructor.
            M: resample each execution to M samples (None: keep the raw, possibly ragged, lengths).
            duration: seconds per execution; None: the mean segment duration when ``rate`` (Hz) is
                given, otherwise 1.0.
            min_length: segments shorter than this many samples are refused.
            rate: the take's sample rate in Hz (stored in ``metadata["rate"]``).
            metadata: extra information; ``metadata["segments"]`` receives the ranges.
            quality: optional IK quality report of the take (:class:`torchmove.data.ik.IKQuality`, e.g.
                ``from_markers(...).quality``): ``metadata["ik_quality"]`` receives one summary dict per
                segment (position residual, singular / out-of-limit frames, jumps within the segment).

        Raises:
            ShapeError: q not (T, J); no segments; a segment out of range, empty or shorter than
                ``min_length`` (the message names it).
        """
        x = _as_float_tensor(q, "q")
        if x.dim() != 2:
            raise ShapeError(f"q has shape {tuple(x.shape)}; expected (T, J) joint angles of one take")
        T = x.shape[0]
        segs = [tuple(int(v) for v in s) for s in segments]
        if not segs:
            raise ShapeError("segments is empty; expected at least one (start, stop) range")
        for k, s in enumerate(segs):
            if len(s) != 2:
                raise ShapeError(f"segment {k} = {s}; expected a (start, stop) pair")
            a, b = s
            if not 0 <= a < b <= T:
                raise ShapeError(
                    f"segment {k} = ({a}, {b}) is outside the take of {T} samples or empty; "
                    f"expected 0 <= start < stop <= {T}"
                )
            if b - a < max(int(min_length), 2):
                raise ShapeError(
                    f"segment {k} = ({a}, {b}) has {b - a} samples; expected at least "
                    f"{max(int(min_length), 2)} (min_length)"
                )
        meta = dict(metadata or {})
        meta["segments"] = segs
        if quality is not None:
            if not hasattr(quality, "subset") or getattr(quality, "n_frames", None) != T:
                raise IncompatibleError(f"quality is {type(quality).__name__} of {getattr(quality, 'n_frames', '?')} "
                                        f"frames; expected the IKQuality report of this take ({T} frames)")
            meta["ik_quality"] = [quality.subset(a, b).summary() for a, b in segs]
        if rate is not None:
            rate = float(rate)
            if not math.isfinite(rate) or rate <= 0:
                raise ParameterError(f"rate = {rate}; expected a positive sample rate in Hz")
            meta["rate"] = rate
            meta["segment_durations"] = [(b - a - 1) / rate for a, b in segs]
        if duration is None:
            duration = float(np.mean(meta["segment_durations"])) if rate is not None else 1.0
        demos = cls([x[a:b] for a, b in segs], joint_names, duration=duration, robot=robot, metadata=meta)
        return demos.resample(M) if M is not None else demos


def save(demos: Demonstrations, path: Any, format: str | None = None) -> Any:
    """Write ``demos`` to ``path`` as CSV or NPZ (by ``format`` or the suffix; see :mod:`torchmove.data.io`).
    Returns the path.

    Metadata entries that are not JSON-serialisable are dropped; the robot is not stored (its name is
    kept in the metadata as ``"robot"``). Raises DataFormatError for a missing folder / unwritable path.
    """
    if not isinstance(demos, Demonstrations):
        raise ParameterError(f"save() got {type(demos).__name__}; expected a torchmove.data.Demonstrations")
    meta = dict(demos.metadata)
    if demos.robot is not None and "robot" not in meta:
        meta["robot"] = getattr(demos.robot, "name", None)
    return _io.write_arrays(path, demos.numpy(), demos.joint_names, demos.duration, meta, format=format)


def load(path: Any, format: str | None = None, robot: Any = None, *, joint_names: Sequence[str] | None = None,
         duration: float | None = None) -> Demonstrations:
    """Read :class:`Demonstrations` from a CSV or NPZ file: torchmove's own (written by :func:`save`) or a
    plain one holding only joint trajectories (see :mod:`torchmove.data.io`).

    Args:
        path: the file.
        format: ``"csv"`` or ``"npz"`` (default: from the suffix).
        robot: optional Robot (or bundled robot name) to attach; validated against the joint names and,
            when the file names no joints and ``joint_names`` is None, the source of the names.
        joint_names: the joint names of a plain file (one per column of q); for a file that names its
            joints, they must agree.
        duration: seconds per execution when the file does not say (default 1.0); must agree if it does.

    Raises:
        DataFormatError naming the field: missing file, non-UTF-8 text, junk header / metadata, truncated
            or inconsistent rows, a string / wrongly shaped field, object arrays, not a zip, NaN or inf
            values, a newer format version. ParameterError: bad format / joint_names / duration.
        IncompatibleError: joint_names (or the robot's) differ from the file's.
        plus the validation errors of :class:`Demonstrations` (fewer than 2 samples, ...).
    """
    execs, names, file_duration, meta = _io.read_arrays(path, format)
    J = execs[0].shape[1]
    header = meta.pop("plain_csv_header", None)
    if header is not None and joint_names is None:
        raise DataFormatError(f"{path}: header {header} is not 'execution,sample,<joint names...>'; expected "
                              f"torchmove's header, or pass joint_names=[...] to read a plain CSV of joint angles")
    if joint_names is not None:
        if isinstance(joint_names, str):
            joint_names = [n.strip() for n in joint_names.split(",")]
        given = [str(n) for n in joint_names]
        if len(given) != J:
            raise IncompatibleError(f"joint_names has {len(given)} names {given}; the file {str(path)!r} holds "
                                    f"{J} joints; expected one name per joint")
        if names is not None and names != given:
            raise IncompatibleError(f"joint_names {given} differ from the file's joint names {names}; expected "
                                    f"the same names (or omit joint_names)")
        names = given
    if names is None:
        if robot is not None:
            if isinstance(robot, str):
                from torchmove import robots as _robots

                robot = _robots.load(robot)
            names = list(getattr(robot, "joint_names", []))
        else:
            raise ParameterError(f"joint_names: the file {str(path)!r} names no joints; expected "
                                 f"joint_names=[...] ({J} names) or a robot")
    if duration is not None:
        try:
            duration = float(duration)
        except (TypeError, ValueError):
            raise ParameterError(f"duration = {duration!r}; expected a positive number of seconds") from None
        if file_duration is not None and abs(file_duration - duration) > 1e-12 * max(1.0, duration):
            raise IncompatibleError(f"duration = {duration} differs from the file's duration {file_duration}; "
                                    f"expected the same (or omit duration)")
    dur = duration if duration is not None else (file_duration if file_duration is not None else 1.0)
    for i, x in enumerate(execs):
        bad = ~np.isfinite(x)
        if bad.any():
            m, j = (int(v) for v in np.argwhere(bad)[0])
            raise NonFiniteDataError(f"{path}: q holds {int(bad.sum())} NaN/inf value(s), first in execution {i} at "
                                  f"sample {m}, joint {j}; expected finite joint angles")
    qs = [torch.as_tensor(x) for x in execs]
    q: Any = torch.stack(qs) if len({x.shape[0] for x in qs}) == 1 else qs
    return Demonstrations(q, names, duration=dur, robot=robot, metadata=meta)
