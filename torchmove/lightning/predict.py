"""Distributed generation: ``Trainer.predict`` runs :func:`torchmove.generate` over shards of requests.

* :class:`GenerationModule` — a LightningModule whose ``predict_step`` solves one shard of requests.
* :class:`ShardWriter` — a ``BasePredictionWriter`` that writes each shard to ``shard-KKKKKK.npz``
  (atomically: a finished file is complete) and, at the end, ``index.json``. On a restart it tells the
  DataModule which shards exist, so they are skipped; a folder written by a different job (other
  requests or generation settings) is refused.
* :func:`generate_many` — the LightningCLI entry point (``train/generate.py``, ``torchmove generate-many``).

With ``strategy="ddp"`` (or "ddp_spawn"; gloo on CPU, nccl on GPUs, any number of nodes) every process
takes every world_size-th shard (:class:`~torchmove.lightning.data.RequestShards`): no request is padded,
duplicated or missing, and each shard is solved as the same batch whatever the process count, so the
results do not depend on it.
"""
from __future__ import annotations

import glob
import json
import os
import re
import tempfile
import time
from typing import Optional

import numpy as np
import torch

from ..errors import DataFormatError, IncompatibleError, ParameterError
from ._lightning import BasePredictionWriter, LightningModule, require_lightning
from ._specs import load_primitive, load_robot

__all__ = ["GenerationModule", "ShardWriter", "generate_many", "read_results", "RESULT_FIELDS"]

RESULT_FIELDS = ("q", "weights", "log_likelihood", "feasible", "boundary_error", "limit_violation",
                 "converged", "request_steps")
_SHARD = re.compile(r"shard-(\d+)\.npz$")


class GenerationModule(LightningModule):
    """``predict_step``: :func:`torchmove.generate` on one shard of requests.

    Args:
        primitive: saved primitive (.pt) or ``"synthetic:KIND"``.
        robot: bundled robot name.
        delta, method, steps: passed to :func:`torchmove.generate` (None = its defaults).
        dtype: "float64" or "float32". threads: ``torch.set_num_threads`` per process (None: leave).
    """

    def __init__(self, primitive: str = "synthetic:hand_raise", robot: str = "humanoid2", delta: float = 0.3,
                 method: Optional[str] = None, steps: Optional[int] = None, dtype: str = "float64",
                 threads: Optional[int] = None):
        require_lightning()
        super().__init__()
        self.primitive_spec, self.robot_spec = primitive, robot
        self.delta, self.method, self.steps, self.dtype_name = float(delta), method, steps, dtype
        self.threads = threads
        self._prim = None
        self._robot = None

    def describe(self) -> dict:
        return {"primitive": str(self.primitive_spec), "robot": str(self.robot_spec), "delta": self.delta,
                "method": self.method, "steps": self.steps, "dtype": self.dtype_name}

    def setup(self, stage: str) -> None:
        if self.threads is not None:
            torch.set_num_threads(int(self.threads))
        self._prim = load_primitive(self.primitive_spec, self.dtype_name).to(self.device)
        self._robot = load_robot(self.robot_spec, self.dtype_name).to(device=self.device)

    def predict_step(self, batch, batch_idx: int = 0, dataloader_idx: int = 0):
        import torchmove as tm

        if self._prim is None:
            self.setup("predict")
        # (Trainer.predict may run under inference mode: generate re-enters autograd and copies the batch)
        res = tm.generate(self._prim, self._robot, batch["q_start"], batch["q_goal"],
                          joint_limits=batch.get("joint_limits"), delta=self.delta, steps=self.steps,
                          method=self.method)
        out = {"shard": int(batch["shard"]), "index": batch["index"].cpu().numpy()}
        for k in RESULT_FIELDS:
            out[k] = getattr(res, k).detach().cpu().numpy()
        return out


def _atomic_savez(path: str, arrays: dict) -> None:
    d = os.path.dirname(path)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".npz", dir=d)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _atomic_json(path: str, obj) -> None:
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".json", dir=os.path.dirname(path))
    with os.fdopen(fd, "w") as fh:
        json.dump(obj, fh, indent=1, sort_keys=True)
    os.replace(tmp, path)


def finished_shards(output_dir: str) -> list:
    """Shard numbers whose result file exists (files are written atomically, so each is complete)."""
    out = []
    for f in glob.glob(os.path.join(output_dir, "shard-*.npz")):
        m = _SHARD.search(f)
        if m:
            out.append(int(m.group(1)))
    return sorted(out)


class ShardWriter(BasePredictionWriter):
    """Writes each solved shard to ``output_dir/shard-KKKKKK.npz`` and ``output_dir/index.json`` at the end.

    A shard file holds ``index`` (b,) (global request indices) and the :data:`RESULT_FIELDS` arrays
    (``q`` (b, M, J), ``weights`` (b, J, p+1), ``log_likelihood``, ``feasible``, ``boundary_error``,
    ``limit_violation``, ``converged``, ``request_steps`` (b,)). ``job.json`` describes the job; a restart
    with the same description skips the shards already written.
    """

    def __init__(self, output_dir: str = "generated", overwrite: bool = False):
        require_lightning()
        super().__init__(write_interval="batch")
        if not isinstance(output_dir, (str, os.PathLike)) or os.fspath(output_dir) == "":
            raise ParameterError(f"output_dir is {output_dir!r}; expected a folder name (str or path)")
        self.output_dir = os.fspath(output_dir)
        self.overwrite = bool(overwrite)

    def _job(self, trainer, pl_module) -> dict:
        dm = trainer.datamodule
        job = {"format": "torchmove.generate-many", "version": 1}
        if dm is not None and hasattr(dm, "describe"):
            job["requests"] = dm.describe()
        if hasattr(pl_module, "describe"):
            job["generation"] = pl_module.describe()
        return job

    def setup(self, trainer, pl_module, stage: str) -> None:
        if stage != "predict":
            return
        os.makedirs(self.output_dir, exist_ok=True)
        job = self._job(trainer, pl_module)
        path = os.path.join(self.output_dir, "job.json")
        if os.path.exists(path):
            with open(path) as fh:
                old = json.load(fh)
            if old != json.loads(json.dumps(job)) and not self.overwrite:
                raise IncompatibleError(f"{self.output_dir} holds results of another job ({path} differs from "
                                        f"this job's requests / settings); use another output_dir or "
                                        f"overwrite=True")
        if self.overwrite and trainer.is_global_zero:
            for k in finished_shards(self.output_dir):
                os.remove(os.path.join(self.output_dir, f"shard-{k:06d}.npz"))
        trainer.strategy.barrier("torchmove-shardwriter-setup")
        if trainer.is_global_zero:
            _atomic_json(path, job)
        done = finished_shards(self.output_dir)
        dm = trainer.datamodule
        if dm is not None and hasattr(dm, "skip"):
            dm.skip = set(done)
        self._skipped = len(done)

    def on_predict_start(self, trainer, pl_module) -> None:
        self._t0 = time.perf_counter()

    def write_on_batch_end(self, trainer, pl_module, prediction, batch_indices, batch, batch_idx,
                           dataloader_idx=0) -> None:
        k = int(prediction.pop("shard"))
        _atomic_savez(os.path.join(self.output_dir, f"shard-{k:06d}.npz"), prediction)

    def on_predict_end(self, trainer, pl_module) -> None:
        trainer.strategy.barrier("torchmove-shardwriter-end")
        if trainer.is_global_zero:
            elapsed = time.perf_counter() - getattr(self, "_t0", time.perf_counter())
            write_index(self.output_dir, run={"predict_seconds": elapsed, "world_size": trainer.world_size,
                                              "shards_skipped": getattr(self, "_skipped", 0)})
        trainer.strategy.barrier("torchmove-shardwriter-index")


def write_index(output_dir: str, run: Optional[dict] = None) -> dict:
    """Scan the shard files of ``output_dir`` and write ``index.json``: per shard its file, first/last
    request index, count and number feasible; totals; ``complete`` when every request has a result;
    ``run``: facts about the last run (its predict wall time in s, world size, shards skipped)."""
    with open(os.path.join(output_dir, "job.json")) as fh:
        job = json.load(fh)
    shards = []
    for k in finished_shards(output_dir):
        name = f"shard-{k:06d}.npz"
        with np.load(os.path.join(output_dir, name)) as z:
            idx, feas = z["index"], z["feasible"]
        shards.append({"shard": k, "file": name, "first": int(idx[0]) if idx.size else None,
                       "last": int(idx[-1]) if idx.size else None, "n": int(idx.size),
                       "n_feasible": int(feas.sum())})
    req = job.get("requests", {})
    n_total = req.get("n_requests")
    n_done = sum(s["n"] for s in shards)
    index = {"job": job, "shards": shards, "n_done": n_done, "n_requests": n_total,
             "n_feasible": sum(s["n_feasible"] for s in shards),
             "complete": n_total is not None and n_done == n_total, "last_run": run or {}}
    _atomic_json(os.path.join(output_dir, "index.json"), index)
    return index


def read_results(output_dir: str) -> dict:
    """All shards of a finished (or partial) job, concatenated in request order: a dict of arrays,
    ``index`` (N,) and the :data:`RESULT_FIELDS`. Raises if a request index appears twice."""
    files = [os.path.join(output_dir, f"shard-{k:06d}.npz") for k in finished_shards(output_dir)]
    if not files:
        raise DataFormatError(f"{output_dir} holds no shard-*.npz result files")
    parts = {}
    for f in files:
        with np.load(f) as z:
            for key in z.files:
                parts.setdefault(key, []).append(z[key])
    out = {k: np.concatenate(v) for k, v in parts.items()}
    order = np.argsort(out["index"], kind="stable")
    out = {k: v[order] for k, v in out.items()}
    if np.unique(out["index"]).size != out["index"].size:
        raise DataFormatError(f"{output_dir}: some request indices appear in more than one shard")
    return out


def generate_many(config=None, args: Optional[list] = None, run: bool = True):
    """Run a generation job from a LightningCLI YAML config (``train/configs/generate_*.yaml``).

    Args:
        config: path of the YAML config (or None: everything from ``args``).
        args: further LightningCLI arguments, e.g. ``["--trainer.devices=2", "--data.n=1000"]``
            (config and args both None: the command line, ``sys.argv[1:]``).
        run: False = build the CLI objects only (returns the LightningCLI without predicting).

    Returns:
        the ``index.json`` content (a dict) of the output folder, on every process (or the LightningCLI
        when run=False).
    """
    require_lightning()
    from lightning.pytorch.cli import LightningCLI

    from .data import GenerationRequests

    argv = None if config is None and args is None else \
        (["--config", os.fspath(config)] if config is not None else []) + list(args or [])
    cli = LightningCLI(GenerationModule, GenerationRequests, args=argv, run=False, save_config_callback=None,
                       trainer_defaults={"logger": False, "enable_checkpointing": False,
                                         "use_distributed_sampler": False, "inference_mode": False},
                       parser_kwargs={"description": "torchmove generate-many: distributed generation"})
    if not run:
        return cli
    writers = [c for c in cli.trainer.callbacks if isinstance(c, ShardWriter)]
    if not writers:
        raise ParameterError("the config has no ShardWriter in trainer.callbacks; add "
                             "{class_path: torchmove.lightning.ShardWriter, init_args: {output_dir: ...}}")
    cli.trainer.predict(cli.model, datamodule=cli.datamodule, return_predictions=False)
    with open(os.path.join(writers[0].output_dir, "index.json")) as fh:
        return json.load(fh)
