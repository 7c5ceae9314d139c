"""Lightning base classes (Lightning is a dependency; this keeps the loss importable without it)."""
from __future__ import annotations

from torch import nn

try:
    import lightning as L
    from lightning.pytorch.callbacks import BasePredictionWriter

    LightningModule = L.LightningModule
    LightningDataModule = L.LightningDataModule
except ImportError:  # pragma: no cover - only without Lightning installed
    L = None
    LightningModule = nn.Module
    LightningDataModule = object
    BasePredictionWriter = object


def require_lightning() -> None:
    if L is None:
        raise ImportError("this part of torchmove.lightning needs Lightning: pip install 'lightning>=2.0'")
