"""Demonstrations and the tools that make them.

- :class:`Demonstrations`: N executions of one movement as joint trajectories ((N, M, J) or ragged).
- :func:`synthetic`: the synthetic demonstrator (hand raising, figure "3") on ``human_arm``.
- :func:`from_markers`: closed-form IK from shoulder/elbow/hand marker positions to the 4-DOF arm;
  :func:`from_hand_path` for a hand path alone (elbow placed by a swivel angle).
- :func:`segment`: split a take of repetitions into executions (index ranges).
- :func:`read_amc` (CMU ASF/AMC), :func:`read_bvh` (BVH): motion-capture readers.
- :func:`load` / :func:`save`: CSV and NPZ files of :class:`Demonstrations` (also plain files holding only
  joint trajectories: ``load(path, joint_names=[...])``).

Readers are imported lazily so that ``import torchmove.data`` stays light.
"""
from __future__ import annotations

import importlib
from typing import Any

from torchmove.data.demonstrations import Demonstrations, resample_trajectory

HUMAN_ARM_JOINTS = ["shoulder_abduction", "shoulder_flexion", "shoulder_rotation", "elbow_flexion"]

_LAZY = {
    "synthetic": ("torchmove.data.synthetic", "synthetic"),
    "minimum_jerk": ("torchmove.data.synthetic", "minimum_jerk"),
    "from_markers": ("torchmove.data.ik", "from_markers"),
    "IKResult": ("torchmove.data.ik", "IKResult"),
    "arm_fk": ("torchmove.data.ik", "arm_fk"),
    "from_hand_path": ("torchmove.data.ik", "from_hand_path"),
    "elbow_from_swivel": ("torchmove.data.ik", "elbow_from_swivel"),
    "body_frame": ("torchmove.data.ik", "body_frame"),
    "fill_gaps": ("torchmove.data.ik", "fill_gaps"),
    "FRAMES": ("torchmove.data.ik", "FRAMES"),
    "segment": ("torchmove.data.segment", "segment"),
    "read_amc": ("torchmove.data.amc", "read_amc"),
    "read_asf": ("torchmove.data.amc", "read_asf"),
    "parse_amc": ("torchmove.data.amc", "parse_amc"),
    "MocapArm": ("torchmove.data.amc", "MocapArm"),
    "read_bvh": ("torchmove.data.bvh", "read_bvh"),
    "parse_bvh": ("torchmove.data.bvh", "parse_bvh"),
    "load": ("torchmove.data.demonstrations", "load"),
    "save": ("torchmove.data.demonstrations", "save"),
}

__all__ = sorted(["Demonstrations", "resample_trajectory", "HUMAN_ARM_JOINTS", *_LAZY])


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        module, attr = _LAZY[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'torchmove.data' has no attribute {name!r}")


def __dir__() -> list[str]:
    return __all__
