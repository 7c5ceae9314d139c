"""The bundled robot arms: URDF files in the repository's top-level robots/ folder, installed as the package
data of torchmove.robots (see pyproject.toml and setup.py).

Five arms share the demonstrator's joint convention (see ``README.md`` in this folder): right arm, ROS base
frame (x forward, y left, z up), zero pose arm hanging down with the elbow straight, active joints
``shoulder_abduction``, ``shoulder_flexion``, ``shoulder_rotation``, ``elbow_flexion`` and the end link
``hand``. A primitive learned on ``human_arm`` applies to every one of them directly.

``g1_right_arm`` is a real robot's arm (Unitree G1, kinematics only, BSD-3-Clause) with its own joint names,
axes and zero pose (``right_shoulder_pitch_joint`` ... ``right_wrist_pitch_joint``, end link
``right_wrist_pitch_link``): a human-trained primitive needs retargeting to it.

>>> import torchmove as tm
>>> tm.robots.names()
['human_arm', 'humanoid1', 'humanoid2', 'humanoid3', 'kibo', 'g1_right_arm']
>>> tm.robots.names(convention="demonstrator")
['human_arm', 'humanoid1', 'humanoid2', 'humanoid3', 'kibo']
>>> tm.robots.load("kibo").link_lengths
tensor([0.0000, 0.0000, 0.1200, 0.1200], dtype=torch.float64)
"""
from __future__ import annotations

import pathlib
from importlib import resources
from typing import Optional

from ..errors import ParameterError

__all__ = ["names", "path", "load", "end_link", "END_LINK", "JOINT_NAMES", "CONVENTIONS"]

END_LINK = "hand"
JOINT_NAMES = ("shoulder_abduction", "shoulder_flexion", "shoulder_rotation", "elbow_flexion")
# name -> (end link, joint convention)
_ROBOTS = {
    "human_arm": (END_LINK, "demonstrator"),
    "humanoid1": (END_LINK, "demonstrator"),
    "humanoid2": (END_LINK, "demonstrator"),
    "humanoid3": (END_LINK, "demonstrator"),
    "kibo": (END_LINK, "demonstrator"),
    "g1_right_arm": ("right_wrist_pitch_link", "unitree_g1"),
}
CONVENTIONS = ("demonstrator", "unitree_g1")


def names(convention: Optional[str] = None) -> list:
    """Names of the bundled robots; ``convention="demonstrator"``: only those with the demonstrator's joint
    names and conventions (a primitive learned on ``human_arm`` applies to them without retargeting)."""
    if convention is not None and convention not in CONVENTIONS:
        raise ParameterError(f"convention = {convention!r}; expected None or one of {list(CONVENTIONS)}")
    return [n for n, (_, c) in _ROBOTS.items() if convention is None or c == convention]


def end_link(name: str) -> str:
    """The end link (hand reference point) that :func:`load` uses for the bundled robot ``name``."""
    _resource(name)
    return _ROBOTS[name][0]


def path(name: str) -> pathlib.Path:
    """Path of the bundled URDF file ``<name>.urdf`` (inside the installed package)."""
    return pathlib.Path(str(_resource(name)))


def load(name: str, **kw):
    """The bundled robot ``name`` as a :class:`torchmove.kinematics.Robot` (end link :func:`end_link`).

    Keyword arguments go to :meth:`Robot.from_urdf` (``dtype``, ``device``, ``joints``, ``fixed_values``...).
    """
    from ..kinematics import Robot

    text = _resource(name).read_text(encoding="utf-8")
    kw.setdefault("name", name)
    return Robot.from_urdf(text, kw.pop("end_link", _ROBOTS[name][0]), **kw)


def _resource(name: str):
    if not isinstance(name, str) or name not in _ROBOTS:
        raise ParameterError(f"unknown bundled robot {name!r}; expected one of {list(_ROBOTS)}")
    return resources.files(__name__).joinpath(f"{name}.urdf")
