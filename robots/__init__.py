"""The bundled robot arms: URDF files in the repository's top-level robots/ folder, installed as the package data of
torchmove.robots (see pyproject.toml and setup.py).

All five share one joint convention (see ``README.md`` in this folder): right arm, ROS base frame (x forward,
y left, z up), zero pose arm hanging down with the elbow straight, active joints ``shoulder_abduction``,
``shoulder_flexion``, ``shoulder_rotation``, ``elbow_flexion`` and the end link ``hand``. A primitive learned
on ``human_arm`` therefore applies to every one of them directly.

>>> import torchmove as tm
>>> tm.robots.names()
['human_arm', 'humanoid1', 'humanoid2', 'humanoid3', 'kibo']
>>> tm.robots.load("kibo").link_lengths
tensor([0.0000, 0.0000, 0.1200, 0.1200], dtype=torch.float64)
"""
from __future__ import annotations

import pathlib
from importlib import resources

from ..errors import ParameterError

__all__ = ["names", "path", "load", "END_LINK", "JOINT_NAMES"]

_NAMES = ("human_arm", "humanoid1", "humanoid2", "humanoid3", "kibo")
END_LINK = "hand"
JOINT_NAMES = ("shoulder_abduction", "shoulder_flexion", "shoulder_rotation", "elbow_flexion")


def names() -> list:
    """Names of the bundled robots."""
    return list(_NAMES)


def _resource(name: str):
    if not isinstance(name, str) or name not in _NAMES:
        raise ParameterError(f"unknown bundled robot {name!r}; expected one of {list(_NAMES)}")
    return resources.files(__name__).joinpath(f"{name}.urdf")


def path(name: str) -> pathlib.Path:
    """Path of the bundled URDF file ``<name>.urdf`` (inside the installed package)."""
    return pathlib.Path(str(_resource(name)))


def load(name: str, **kw):
    """The bundled robot ``name`` as a :class:`torchmove.kinematics.Robot` with end link ``hand``.

    Keyword arguments go to :meth:`Robot.from_urdf` (``dtype``, ``device``, ``joints``, ``fixed_values``...).
    """
    from ..kinematics import Robot

    text = _resource(name).read_text(encoding="utf-8")
    kw.setdefault("name", name)
    return Robot.from_urdf(text, kw.pop("end_link", END_LINK), **kw)
