"""Lightning DataModules of requests: a train/validation split of given pairs, and generation jobs."""
from __future__ import annotations

import math
from typing import Optional, Sequence, Union

import numpy as np
import torch

from ..errors import ParameterError, ShapeError
from ._lightning import LightningDataModule, require_lightning
from ._specs import as_dtype, load_primitive
from .requests import read_request_files, sample_requests

__all__ = ["RequestDataModule", "GenerationRequests", "RequestShards"]


class RequestDataModule(LightningDataModule):
    """Requests (q_start, q_goal), each (N, J) in rad, split into train / validation sets.

    Args:
        q_start, q_goal: (N, J) boundary values.
        batch_size: requests per step. val_fraction: share held out for validation.
    """

    def __init__(self, q_start: torch.Tensor, q_goal: torch.Tensor, batch_size: int = 64,
                 val_fraction: float = 0.2, seed: int = 0):
        require_lightning()
        super().__init__()
        if q_start.shape != q_goal.shape or q_start.dim() != 2:
            raise ShapeError(f"q_start {tuple(q_start.shape)} and q_goal {tuple(q_goal.shape)} must both be (N, J)")
        if not 0.0 <= val_fraction < 1.0:
            raise ParameterError(f"val_fraction is {val_fraction}; expected a number in [0, 1)")
        n = q_start.shape[0]
        perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
        n_val = int(round(val_fraction * n))
        self._train = torch.utils.data.TensorDataset(q_start[perm[n_val:]], q_goal[perm[n_val:]])
        self._val = torch.utils.data.TensorDataset(q_start[perm[:n_val]], q_goal[perm[:n_val]])
        self.batch_size = batch_size

    def train_dataloader(self):
        return torch.utils.data.DataLoader(self._train, batch_size=self.batch_size, shuffle=True)

    def val_dataloader(self):
        return torch.utils.data.DataLoader(self._val, batch_size=self.batch_size)


class RequestShards(torch.utils.data.IterableDataset):
    """The shards (fixed blocks of ``shard_size`` consecutive requests) that one process handles.

    Shard k holds requests ``[k s, min((k + 1) s, N))``; process ``rank`` of ``world_size`` takes the
    shards k with ``k % world_size == rank`` that are not in ``skip``. Each shard is one batch, so a
    request is computed in the same batch whatever the number of processes (no padding, no duplicates).
    Items are dicts: ``shard`` (int), ``index`` (b,) long, ``q_start``, ``q_goal`` (b, J), and
    ``joint_limits`` (b, J, 2) when the requests carry limits.
    """

    def __init__(self, source, n: int, shard_size: int, rank: int = 0, world_size: int = 1, skip=()):
        super().__init__()
        self.source, self.n, self.shard_size = source, int(n), int(shard_size)
        self.rank, self.world_size = int(rank), int(world_size)
        self.skip = frozenset(int(k) for k in skip)

    @property
    def n_shards(self) -> int:
        return math.ceil(self.n / self.shard_size)

    def shards(self) -> list:
        return [k for k in range(self.rank, self.n_shards, self.world_size) if k not in self.skip]

    def __len__(self) -> int:
        return len(self.shards())

    def __iter__(self):
        for k in self.shards():
            idx = np.arange(k * self.shard_size, min((k + 1) * self.shard_size, self.n))
            item = {"shard": k, "index": torch.as_tensor(idx)}
            item.update(self.source(idx))
            yield item


class GenerationRequests(LightningDataModule):
    """Requests of a generation job, read from NPZ/NPY shards or sampled around a primitive's
    demonstrations; served to :class:`~torchmove.lightning.GenerationModule` in fixed shards.

    Args:
        primitive: saved primitive (.pt) or ``"synthetic:KIND"`` (needed for sampling).
        requests: NPZ/NPY file(s), a folder or a glob (see :func:`read_request_files`); None = sample.
        n: number of requests to sample (when ``requests`` is None).
        seed, spread: of :func:`sample_requests` (request i depends only on (seed, i)).
        shard_size: requests per shard (= per ``predict_step`` batch and per output file).
        clamp_robot: sampled boundary values are clamped into this bundled robot's joint limits.
        dtype: "float64" or "float32".
    """

    def __init__(self, primitive: Optional[str] = None, requests: Union[str, Sequence[str], None] = None,
                 n: Optional[int] = None, seed: int = 0, spread: float = 1.0, shard_size: int = 250,
                 clamp_robot: Optional[str] = None, dtype: str = "float64"):
        require_lightning()
        super().__init__()
        if requests is None and (primitive is None or n is None):
            raise ParameterError("GenerationRequests needs requests (files) or primitive and n (to sample)")
        if isinstance(shard_size, bool) or not isinstance(shard_size, int) or shard_size < 1:
            raise ParameterError(f"shard_size is {shard_size!r}; expected a positive integer")
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 0):
            raise ParameterError(f"n is {n!r}; expected a non-negative integer")
        self.primitive_spec, self.requests, self.n_sample = primitive, requests, n
        self.seed, self.spread, self.shard_size = int(seed), float(spread), int(shard_size)
        self.clamp_robot, self.dtype = clamp_robot, as_dtype(dtype)
        self._dtype_name = dtype
        self.skip: set = set()
        self._loaded = None

    # -- the job -----------------------------------------------------------------------------------
    def _load(self):
        if self._loaded is not None:
            return self._loaded
        if self.requests is not None:
            qs, qg, lim, files = read_request_files(self.requests)
            qs, qg = torch.as_tensor(qs, dtype=self.dtype), torch.as_tensor(qg, dtype=self.dtype)
            lim = None if lim is None else torch.as_tensor(np.ascontiguousarray(lim), dtype=self.dtype)

            def source(idx, qs=qs, qg=qg, lim=lim):
                out = {"q_start": qs[idx], "q_goal": qg[idx]}
                if lim is not None:
                    out["joint_limits"] = lim[idx]
                return out

            self._loaded = (source, int(qs.shape[0]), {"files": [[f, b] for f, b in files]})
        else:
            prim = load_primitive(self.primitive_spec, self._dtype_name)
            limits = None
            if self.clamp_robot is not None:
                from ._specs import load_robot
                limits = load_robot(self.clamp_robot, self._dtype_name).joint_limits

            def source(idx):
                qs, qg = sample_requests(prim, idx, seed=self.seed, spread=self.spread, joint_limits=limits)
                return {"q_start": qs, "q_goal": qg}

            self._loaded = (source, int(self.n_sample),
                            {"sample": {"primitive": str(self.primitive_spec), "seed": self.seed,
                                        "spread": self.spread, "clamp_robot": self.clamp_robot}})
        return self._loaded

    @property
    def n_requests(self) -> int:
        return self._load()[1]

    @property
    def n_shards(self) -> int:
        return math.ceil(self.n_requests / self.shard_size)

    def describe(self) -> dict:
        """JSON-able description of the job's requests (compared on resume)."""
        _, n, desc = self._load()
        return {"n_requests": n, "shard_size": self.shard_size, "dtype": self._dtype_name, **desc}

    def predict_dataloader(self):
        source, n, _ = self._load()
        rank, world = 0, 1
        if self.trainer is not None:
            rank, world = int(self.trainer.global_rank), int(self.trainer.world_size)
        ds = RequestShards(source, n, self.shard_size, rank, world, skip=self.skip)
        return torch.utils.data.DataLoader(ds, batch_size=None)
