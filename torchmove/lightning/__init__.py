"""Lightning integration: the naturalness score as a loss, distributed generation, an amortized generator.

* :class:`NaturalnessLoss` — ``-log P(O(q) | HMM) / M`` of joint trajectories on a robot: a plain,
  differentiable ``nn.Module`` to add to any training objective.
* Distributed generation (:mod:`.predict`, :mod:`.data`, :mod:`.requests`): :class:`GenerationRequests`
  (requests from NPZ/NPY shards or sampled around a primitive's demonstrations), :class:`GenerationModule`
  (``predict_step`` = :func:`torchmove.generate` on a shard), :class:`ShardWriter` (resumable sharded
  output with an index), :func:`generate_many` (the LightningCLI entry point); ``Trainer.predict`` with
  DDP spreads a job over processes, GPUs and nodes.
* :class:`AmortizedGenerator` — a LightningModule: a small MLP maps a request (and optionally the robot)
  to basis weights in one forward pass, exact on the boundary values and the weight box.
* :class:`RequestDataModule` — a train / validation split of given (q_start, q_goal) pairs.
"""
from __future__ import annotations

from .amortized import AmortizedData, AmortizedGenerator, robot_features
from .data import GenerationRequests, RequestDataModule, RequestShards
from .learn import DemonstrationData, PrimitiveLearner
from .loss import NaturalnessLoss
from .predict import GenerationModule, ShardWriter, generate_many, read_results, write_index
from .requests import read_request_files, sample_requests

__all__ = ["NaturalnessLoss", "RequestDataModule", "AmortizedGenerator", "AmortizedData", "robot_features", "GenerationRequests", "RequestShards",
           "GenerationModule", "ShardWriter", "generate_many", "read_results", "write_index",
           "sample_requests", "read_request_files", "PrimitiveLearner", "DemonstrationData"]
