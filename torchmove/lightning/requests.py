"""Generation requests: reproducible sampling over the region a primitive serves, and NPZ/NPY shards.

Pure functions (numpy / torch, no Lightning). A request is a pair (q_start, q_goal) of (J,) joint values
in rad, optionally with its own (J, 2) joint limits; a job is N requests with global indices 0..N-1.

Sampling (:func:`sample_requests`): request i draws basis weights around the demonstrations' distribution —
component weights ``c_ji ~ N(0, spread² λ_ji / M)`` (λ the PCA eigenvalues, so ``λ/M`` is the variance of
a demonstration's weight), clipped to the weight box ``bounds(delta)``, and an offset
``o_j ~ N(0, spread² σ_j²)`` (σ_j² the per-instant variance the kept components leave unexplained) — and
returns that movement's boundary values ``q(0)``, ``q(1)`` (clamped to ``joint_limits`` when given). The
random numbers of request i are a counter-based hash of (seed, i, k) (splitmix64), so request i is the
same whatever the batch, shard or process that draws it.
"""
from __future__ import annotations

import glob
import math
import os
from typing import Optional, Sequence, Union

import numpy as np
import torch

from ..errors import DataFormatError, ParameterError, ShapeError

__all__ = ["sample_requests", "read_request_files", "counter_uniform"]

_M64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    x = (x + np.uint64(0x9E3779B97F4A7C15)) & _M64
    x = ((x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & _M64
    x = ((x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & _M64
    return x ^ (x >> np.uint64(31))


def counter_uniform(seed: int, index: np.ndarray, n: int) -> np.ndarray:
    """Uniforms in (0, 1), shape (len(index), n): a pure function of (seed, index[b], k) for k < n."""
    idx = np.asarray(index, dtype=np.uint64)[:, None]
    k = np.arange(n, dtype=np.uint64)[None, :]
    with np.errstate(over="ignore"):
        key = _splitmix64(np.uint64(seed) * np.uint64(0xD1B54A32D192ED03) + idx) ^ (k * np.uint64(0x9E3779B97F4A7C15))
        bits = _splitmix64(_splitmix64(key))
    return ((bits >> np.uint64(11)).astype(np.float64) + 0.5) / float(1 << 53)


def _counter_normal(seed: int, index: np.ndarray, n: int) -> np.ndarray:
    u = counter_uniform(seed, index, 2 * n)
    return np.sqrt(-2.0 * np.log(u[:, :n])) * np.cos(2.0 * math.pi * u[:, n:])  # Box-Muller


def sample_requests(primitive, index: Union[int, Sequence[int], np.ndarray, torch.Tensor], seed: int = 0,
                    spread: float = 1.0, delta: float = 0.3, joint_limits: Optional[torch.Tensor] = None):
    """Requests over the region the primitive serves: (q_start, q_goal), each (B, J) rad.

    Args:
        primitive: a :class:`torchmove.MovementPrimitive` (its basis and M).
        index: B request indices (or an int n: indices 0..n-1); request i depends only on (seed, i).
        seed: non-negative integer. spread: scales the demonstrations' standard deviations (>= 0).
        delta: the component weights are clipped to the weight box of this margin.
        joint_limits: optional (J, 2) [low, high]: boundary values are clamped into them.

    Returns:
        q_start, q_goal: (B, J) in the primitive's dtype.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ParameterError(f"seed is {seed!r}; expected a non-negative integer")
    if not (isinstance(spread, (int, float)) and math.isfinite(spread) and spread >= 0):
        raise ParameterError(f"spread is {spread!r}; expected a finite number >= 0")
    if isinstance(index, (int, np.integer)) and not isinstance(index, bool):
        index = np.arange(int(index))
    index = np.asarray(index.cpu() if torch.is_tensor(index) else index, dtype=np.int64).reshape(-1)
    if index.size and index.min() < 0:
        raise ParameterError("index has negative entries; expected request indices >= 0")
    basis = primitive.basis
    J, p, M = basis.n_joints, basis.n_components, basis.M
    lam = basis.eigenvalues_[:, :p].double().cpu().numpy() if p else np.zeros((J, 0))
    mask = basis.component_mask.cpu().numpy()
    std_c = np.sqrt(np.clip(lam, 0, None) / M) * mask                                   # (J, p)
    resid = (basis.total_variance_.double().cpu().numpy() - lam.sum(-1)).clip(min=0) / M  # (J,)
    z = _counter_normal(int(seed), index, J * (p + 1)).reshape(-1, J, p + 1)
    c = spread * z[..., :p] * std_c
    low, high = (b.double().cpu().numpy() for b in basis.bounds(delta))
    c = np.clip(c, low[:, :p], high[:, :p])
    off = spread * z[..., p] * np.sqrt(resid)
    mean, comp = (x.double().cpu().numpy() for x in basis.evaluate(torch.tensor([0.0, 1.0], dtype=basis.dtype,
                                                                                   device=basis.device)))
    # elementwise products summed per row (not a matmul), so a request's rounding does not depend on B
    ends = mean + (c[:, None] * comp).sum(-1) + off[:, None]                              # (B, 2, J)
    ends = torch.as_tensor(ends, dtype=basis.dtype, device=basis.device)
    qs, qg = ends[:, 0], ends[:, 1]
    if joint_limits is not None:
        lim = torch.as_tensor(joint_limits, dtype=qs.dtype, device=qs.device)
        if tuple(lim.shape) != (J, 2):
            raise ShapeError(f"joint_limits has shape {tuple(lim.shape)}; expected ({J}, 2) [low, high] rad")
        qs = torch.clamp(qs, lim[:, 0], lim[:, 1])
        qg = torch.clamp(qg, lim[:, 0], lim[:, 1])
    return qs.contiguous(), qg.contiguous()


def _expand(paths: Union[str, os.PathLike, Sequence]) -> list:
    items = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
    out = []
    for it in items:
        s = os.fspath(it)
        if os.path.isdir(s):
            found = sorted(glob.glob(os.path.join(s, "*.npz")) + glob.glob(os.path.join(s, "*.npy")))
        elif any(ch in s for ch in "*?["):
            found = sorted(glob.glob(s))
        else:
            found = [s]
        if not found:
            raise DataFormatError(f"requests {s!r} matched no NPZ/NPY file")
        out.extend(found)
    return out


def read_request_files(paths, n_joints: Optional[int] = None):
    """Read request shards, concatenated in the given order (a folder or glob: sorted by name).

    ``.npz``: arrays ``q_start``, ``q_goal`` (B, J) and optionally ``joint_limits`` ((J, 2) or (B, J, 2)).
    ``.npy``: one (B, 2, J) array of [q_start, q_goal].

    Returns:
        (q_start (N, J), q_goal (N, J), joint_limits (N, J, 2) or None, files [(path, B)]), float64 numpy.
    """
    qs_all, qg_all, lim_all, files = [], [], [], []
    for path in _expand(paths):
        if not os.path.isfile(path):
            raise DataFormatError(f"request file {path!r} does not exist")
        try:
            data = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise DataFormatError(f"request file {path!r} is not a readable NPZ/NPY file ({exc})") from exc
        if isinstance(data, np.ndarray):
            if data.ndim != 3 or data.shape[1] != 2:
                raise ShapeError(f"{path}: array of shape {data.shape}; expected (B, 2, J) [q_start, q_goal]")
            qs, qg, lim = data[:, 0], data[:, 1], None
        else:
            missing = [k for k in ("q_start", "q_goal") if k not in data.files]
            if missing:
                raise DataFormatError(f"{path}: missing arrays {missing}; expected q_start, q_goal (B, J)")
            qs, qg = data["q_start"], data["q_goal"]
            lim = data["joint_limits"] if "joint_limits" in data.files else None
        qs, qg = np.atleast_2d(np.asarray(qs, np.float64)), np.atleast_2d(np.asarray(qg, np.float64))
        if qs.shape != qg.shape or qs.ndim != 2:
            raise ShapeError(f"{path}: q_start {qs.shape} and q_goal {qg.shape}; expected both (B, J)")
        J = qs.shape[1]
        if n_joints is not None and J != n_joints:
            raise ShapeError(f"{path}: requests have {J} joints; the primitive has {n_joints}")
        if not (np.isfinite(qs).all() and np.isfinite(qg).all()):
            raise DataFormatError(f"{path}: q_start / q_goal contain NaN or inf; expected finite rad")
        if lim is not None:
            lim = np.asarray(lim, np.float64)
            if lim.shape == (J, 2):
                lim = np.broadcast_to(lim, (qs.shape[0], J, 2))
            if lim.shape != (qs.shape[0], J, 2):
                raise ShapeError(f"{path}: joint_limits {lim.shape}; expected ({J}, 2) or ({qs.shape[0]}, {J}, 2)")
        qs_all.append(qs)
        qg_all.append(qg)
        lim_all.append(lim)
        files.append((path, int(qs.shape[0])))
    if len({q.shape[1] for q in qs_all}) > 1:
        raise ShapeError("request files have different numbers of joints")
    has_lim = [lm is not None for lm in lim_all]
    if any(has_lim) and not all(has_lim):
        raise DataFormatError("some request files have joint_limits and some do not; give them in all or none")
    lim = np.concatenate(lim_all) if all(has_lim) else None
    return np.concatenate(qs_all), np.concatenate(qg_all), lim, files
