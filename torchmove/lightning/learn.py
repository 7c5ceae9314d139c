"""Learning a primitive under Lightning: ``Trainer.fit`` runs PCA + EM once, validates on held-out demonstrations.

EM is not gradient descent, so the LightningModule uses manual optimisation: the single training step
receives all training demonstrations as one batch and calls :meth:`torchmove.MovementPrimitive.learn`
(the paper's PCA basis and Baum-Welch EM). What Lightning adds is the rest of a training pipeline: a
YAML config (LightningCLI), loggers (``train/log_likelihood``, ``val/log_likelihood`` of demonstrations
the primitive was not learned from), checkpoints, and the saved primitive file (``output``).
"""
from __future__ import annotations

import os
from typing import Optional

import torch

from ..errors import ParameterError
from ._lightning import LightningDataModule, LightningModule, require_lightning

__all__ = ["PrimitiveLearner", "DemonstrationData"]


class DemonstrationData(LightningDataModule):
    """Demonstrations from a file (:func:`torchmove.data.load`, CSV/NPZ) or ``"synthetic:KIND"`` (n, seed),
    split into training and validation executions (``val_fraction``, reproducible ``split_seed``).
    Each loader yields one batch: the (N, M, J) trajectory tensor of its part."""

    def __init__(self, source: str = "synthetic:hand_raise", n: int = 200, seed: int = 0,
                 val_fraction: float = 0.2, split_seed: int = 0):
        require_lightning()
        super().__init__()
        if not 0.0 <= val_fraction < 1.0:
            raise ParameterError(f"val_fraction is {val_fraction}; expected a number in [0, 1)")
        self.source, self.n, self.seed = source, int(n), int(seed)
        self.val_fraction, self.split_seed = float(val_fraction), int(split_seed)
        self.train_demos = self.val_demos = None

    def setup(self, stage: Optional[str] = None) -> None:
        import torchmove as tm

        if self.train_demos is not None:
            return
        if self.source.startswith("synthetic:"):
            demos = tm.data.synthetic(self.source.split(":", 1)[1], n=self.n, seed=self.seed)
        elif os.path.isfile(self.source):
            demos = tm.data.load(self.source)
        else:
            raise ParameterError(f"source is {self.source!r}; expected a demonstrations file (CSV/NPZ) or "
                                 f"'synthetic:hand_raise' / 'synthetic:figure3'")
        if self.val_fraction > 0:
            self.train_demos, self.val_demos = demos.split(1.0 - self.val_fraction, seed=self.split_seed)
        else:
            self.train_demos, self.val_demos = demos, None

    @staticmethod
    def _one_batch(demos):
        return torch.utils.data.DataLoader([demos.to_tensor()], batch_size=None)

    def train_dataloader(self):
        return self._one_batch(self.train_demos)

    def val_dataloader(self):
        return [] if self.val_demos is None else self._one_batch(self.val_demos)


class PrimitiveLearner(LightningModule):
    """``fit`` = :meth:`MovementPrimitive.learn` on the training demonstrations (one step, manual
    optimisation); validation = log-likelihood of the held-out demonstrations on the demonstrator.

    Args:
        demonstrator: bundled robot name of the demonstrations' arm. n_states, n_components, variance:
        as in ``learn`` (n_states None = the movement's default). output: where the primitive is saved.
    """

    def __init__(self, demonstrator: str = "human_arm", n_states: Optional[int] = None,
                 n_components: Optional[int] = 4, variance: float = 0.8, n_iter: Optional[int] = None,
                 output: str = "primitive.pt"):
        require_lightning()
        super().__init__()
        if not isinstance(demonstrator, str):
            raise ParameterError(f"demonstrator is {type(demonstrator).__name__}; expected a bundled robot's name "
                                 f"or a URDF path (str)")
        self.save_hyperparameters()
        self.automatic_optimization = False
        self.__dict__["primitive"] = None   # not a registered submodule: the checkpoint holds its payload

    def configure_optimizers(self):
        return None

    def training_step(self, batch, batch_idx):
        import torchmove as tm
        from torchmove import defaults

        if self.primitive is not None:  # a second epoch has nothing to add (EM has converged)
            return None
        hp = self.hparams
        kind = None
        dm = self.trainer.datamodule if self.trainer is not None else None
        if dm is not None and str(getattr(dm, "source", "")).startswith("synthetic:"):
            kind = dm.source.split(":", 1)[1]
        n_states = hp.n_states or defaults.N_STATES_BY_MOVEMENT.get(kind, defaults.N_STATES)
        with torch.inference_mode(False), torch.enable_grad():
            self.__dict__["primitive"] = tm.MovementPrimitive.learn(
                batch.clone(), tm.robots.load(hp.demonstrator), n_states=n_states, n_components=hp.n_components,
                variance=hp.variance, hmm_kwargs=None if hp.n_iter is None else {"n_iter": hp.n_iter})
        ll = self.primitive.training_log_likelihood
        self.log("train/log_likelihood", ll.mean(), batch_size=batch.shape[0])
        return None

    def validation_step(self, batch, batch_idx):
        if self.primitive is None:
            return None
        ll = self.primitive.log_likelihood(batch.to(self.primitive.dtype), self.primitive.demonstrator)
        self.log("val/log_likelihood", ll.mean(), batch_size=batch.shape[0], prog_bar=True)
        self.log("val/log_likelihood_median", ll.median(), batch_size=batch.shape[0])
        return None

    def on_train_end(self) -> None:
        if self.primitive is not None and self.trainer.is_global_zero:
            out = self.hparams.output
            os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
            self.primitive.save(out)

    def on_save_checkpoint(self, checkpoint) -> None:
        # the primitive's own file format (no pickled code); the state dict holds no parameters
        if self.primitive is not None:
            checkpoint["torchmove_primitive"] = self.primitive._payload()
