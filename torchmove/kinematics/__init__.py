"""Robot arms from URDF: a fast batched position-only forward kinematics and the task-space features.

Layout (each module one job; imports go down the list only):

* :mod:`.urdf` — the URDF text from a path/str/bytes, read once by pytorch-kinematics' bundled parser into
  float64 joint data, checked (names, references, finite and bounded numbers);
* :mod:`.kernel` — the position-only FK kernel (product of exponentials) and its analytic backward;
* :mod:`.chain` — the serial chain base -> end: active, mimic and held joints folded into kernel stages;
* :mod:`.pk_kernel` — pytorch-kinematics' FK behind the kernel's contract, for chains the fast kernel does
  not cover;
* :mod:`.features` — task features and the one finite-difference stencil
  (:func:`fd_velocity_into` / :func:`fd_velocity_grad_add`);
* :mod:`.robot` — :class:`Robot`.
"""
from .features import fd_velocity_grad_add, fd_velocity_into
from .robot import Robot

__all__ = ["Robot", "fd_velocity_into", "fd_velocity_grad_add"]
