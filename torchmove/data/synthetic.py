"""The synthetic demonstrator: humanlike repetitions of a gesture on the ``human_arm`` (4 DOF).

``synthetic(kind, n=50, seed=0, M=100)`` returns :class:`~torchmove.data.Demonstrations` with the joints
``["shoulder_abduction", "shoulder_flexion", "shoulder_rotation", "elbow_flexion"]`` (rad; the bundled robots' arm
convention: x forward, y left, z up, right arm, zero pose hanging straight down; upper arm 0.28 m,
forearm 0.29 m). It is the embedded default of ``torchmove demo`` and of tests that need many
executions. Deterministic for a given ``seed`` (numpy ``default_rng``), and fast (a few ms).

Common ingredients, the way a person repeats a gesture:

* **Minimum-jerk timing**: the progress of each stroke is ``s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5``
  (Flash & Hogan 1985), so the hand speed is bell-shaped, zero at start and end.
* **Time warping**: ``tau = w(t)``, ``w(t) = t + beta t (1 - t)`` with ``beta ~ U(-0.35, 0.35)`` per
  execution (monotone: the speed peak comes earlier or later).
* **Per-execution path and posture variability**: start/end postures, the path's shape and the use of
  the elbow are drawn per execution (Gaussian, clipped to the joint limits), plus a small smooth
  perturbation ``sum_k c_k sin(k pi s)`` (k = 2, 3; zero at both ends).

``"hand_raise"`` (the paper's first case study, and the abduction raise of the DHP19 recordings): the
hand goes from low at the side of the hip to overhead, raised sideways. Joint space model with
progress ``s``:

* abduction ``a = a0 + (a1 - a0) s``, ``a0 ~ N(0.10, 0.05)``, ``a1 ~ N(2.90, 0.08)`` (overhead is pi);
* flexion ``f = f0 + (f1 - f0) s + h_f sin(pi s)``: the arm travels a little in front of the frontal
  plane (``h_f ~ N(0.30, 0.10)``);
* rotation ``r = r0 + (r1 - r0) s`` (external rotation on the way up, ``r1 ~ N(-0.5, 0.15)``);
* elbow ``e = e0 + (e1 - e0) s + e_peak sin(pi s^g)``, ``e0, e1 ~ |N(0.05, 0.03)|`` drawn
  independently (a person does not return to the very same elbow angle), ``e_peak ~ N(0.7, 0.2)``
  clipped to [0.2, 1.6], ``g ~ N(1, 0.12)`` clipped to [0.7, 1.4]: straight at the start and the end, bent mid-movement — the
  paper's states 1 (hand low, elbow straight), 3 (hand mid, elbow bent) and 5 (hand up, elbow straight).

``"figure3"`` (the paper's second case study): the hand writes a "3" in a vertical plane in front of the
body, then closed-form IK turns the hand path into joint angles. Task space model (shoulder frame, m):

* the plane: ``x = depth ~ N(0.36, 0.02)``, the glyph's arc centres at ``y ~ N(-0.05, 0.02)`` (in front of the
  right shoulder, its left edge straight ahead of it), ``z ~ N(-0.10, 0.02)``; tilted about the vertical by
  ``N(0, 0.08)`` rad;
* the glyph: two arcs bulging to the subject's right, each of radius ``R ~ N(0.065, 0.006)`` (horizontal
  scale ``~ N(1, 0.08)``): the upper arc from top-left over the top and right side to the middle cusp, the
  lower arc from the cusp over the right side and the bottom to bottom-left; start/end angles vary
  by ``N(0, 0.12)`` rad;
* timing: two strokes (upper arc, lower arc), each with minimum-jerk timing along its arc length (so
  the hand stops at the cusp, as in handwriting); the first stroke takes a share ``~ N(0.5, 0.04)`` of
  the time; the whole is time-warped as above;
* the elbow: the swivel angle about the shoulder-hand axis puts the elbow down and out by
  ``phi ~ N(0.45, 0.12)`` rad, varying smoothly during the execution (amplitude 0.08 rad).

With ``duration = 1`` s the hand travels ~1.2 m along the raise (peak speed ~3 m/s) and ~0.55 m along
the "3" (two speed peaks of ~1.4 m/s, a stop at the cusp).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from torchmove.data.demonstrations import Demonstrations
from torchmove.errors import ParameterError

__all__ = ["synthetic", "minimum_jerk", "KINDS", "JOINTS", "UPPER_ARM", "FOREARM"]

JOINTS = ["shoulder_abduction", "shoulder_flexion", "shoulder_rotation", "elbow_flexion"]
UPPER_ARM = 0.28
FOREARM = 0.29
KINDS = ("hand_raise", "figure3")
_LIMITS = np.array([[-0.5, 3.1], [-0.9, 3.1], [-1.5, 1.5], [-0.05, 2.6]])


def minimum_jerk(tau: np.ndarray) -> np.ndarray:
    """Minimum-jerk progress ``10 tau^3 - 15 tau^4 + 6 tau^5`` for ``tau`` in [0, 1] (numpy or torch)."""
    return tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)


def _warp(rng: np.random.Generator, n: int, t: np.ndarray, scale: float) -> np.ndarray:
    beta = rng.uniform(-0.35, 0.35, size=(n, 1)) * scale
    return t[None] + beta * t[None] * (1.0 - t[None])


def _smooth(rng: np.random.Generator, n: int, s: np.ndarray, amp: float, J: int) -> np.ndarray:
    c = rng.normal(0.0, amp, size=(n, 1, J, 2))
    return (c[..., 0] * np.sin(2 * np.pi * s[..., None]) + c[..., 1] * np.sin(3 * np.pi * s[..., None]))


def _hand_raise(rng: np.random.Generator, n: int, M: int, v: float) -> np.ndarray:
    t = np.linspace(0.0, 1.0, M)
    s = minimum_jerk(_warp(rng, n, t, v))  # (n, M)

    def g(mean, std, size=(n, 1)):
        return mean + std * v * rng.standard_normal(size)

    a0, a1 = g(0.10, 0.05), g(2.90, 0.08)
    f0, f1, hf = g(0.05, 0.05), g(0.15, 0.08), g(0.30, 0.10)
    r0, r1 = g(0.0, 0.10), g(-0.5, 0.15)
    e0, e1 = np.abs(g(0.05, 0.03)), np.abs(g(0.05, 0.03))
    e_peak = np.clip(g(0.7, 0.20), 0.2, 1.6)
    gam = np.clip(g(1.0, 0.12), 0.7, 1.4)
    a = a0 + (a1 - a0) * s
    f = f0 + (f1 - f0) * s + hf * np.sin(np.pi * s)
    r = r0 + (r1 - r0) * s
    e = e0 + (e1 - e0) * s + e_peak * np.sin(np.pi * np.clip(s, 0, 1) ** gam)
    q = np.stack([a, f, r, e], -1) + _smooth(rng, n, s, 0.03 * v, 4)
    return q


def _figure3(rng: np.random.Generator, n: int, M: int, v: float) -> np.ndarray:
    from torchmove.data.ik import directions_to_angles, elbow_from_swivel

    def g(mean, std, size=(n, 1)):
        return mean + std * v * rng.standard_normal(size)

    t = np.linspace(0.0, 1.0, M)
    tau = np.clip(_warp(rng, n, t, v), 0.0, 1.0)  # (n, M)
    share = np.clip(g(0.5, 0.04), 0.35, 0.65)
    # per-stroke minimum-jerk progress: stroke 1 on [0, share], stroke 2 on [share, 1]
    in1 = tau < share
    p1 = minimum_jerk(np.clip(tau / share, 0, 1))
    p2 = minimum_jerk(np.clip((tau - share) / (1 - share), 0, 1))
    R = g(0.065, 0.006)
    wscale = g(1.0, 0.08)
    th1s, th1e = g(5 * np.pi / 6, 0.12), g(-np.pi / 2 - 0.25, 0.12)  # upper arc: top-left -> cusp
    th2s, th2e = g(np.pi / 2 + 0.25, 0.12), g(-5 * np.pi / 6, 0.12)  # lower arc: cusp -> bottom-left
    th = np.where(in1, th1s + (th1e - th1s) * p1, th2s + (th2e - th2s) * p2)
    cz = np.where(in1, R, -R)
    # glyph coordinates: hh to the subject's right, vv up (arcs of radius R, centres (0, +-R))
    hh = wscale * R * np.cos(th)
    vv = cz + R * np.sin(th)
    # smooth small path perturbation, zero at both ends
    pert = _smooth(rng, n, minimum_jerk(tau), 0.004 * v, 2)
    hh = hh + pert[..., 0]
    vv = vv + pert[..., 1]
    depth, cy, cz0 = g(0.36, 0.02), g(-0.05, 0.02), g(-0.10, 0.02)
    tilt = g(0.0, 0.08)
    # plane: horizontal axis = -y (subject's right) rotated about z by tilt; vertical = z
    hx, hy = np.sin(tilt), -np.cos(tilt)
    hand = np.stack([depth + hx * hh, cy + hy * hh, cz0 + vv], -1)  # (n, M, 3), shoulder at origin
    phi = g(0.45, 0.12) + 0.08 * v * rng.standard_normal((n, 1)) * np.sin(np.pi * t[None] + rng.uniform(0, np.pi, (n, 1)))
    elbow, hand = elbow_from_swivel(hand, UPPER_ARM, FOREARM, phi, clip=True)
    d = elbow / UPPER_ARM
    u = (hand - elbow) / np.linalg.norm(hand - elbow, axis=-1, keepdims=True)
    return directions_to_angles(d, u)


def synthetic(kind: str, n: int = 50, seed: int = 0, M: int = 100, *, duration: float = 1.0,
              variability: float = 1.0, robot=None, dtype: torch.dtype = torch.float64) -> Demonstrations:
    """Synthetic humanlike demonstrations on the ``human_arm`` (see the module docstring for the model).

    Args:
        kind: ``"hand_raise"`` or ``"figure3"``.
        n: number of executions (>= 1).
        seed: random seed (the result is a deterministic function of all arguments).
        M: samples per execution (>= 2), uniform on [0, duration].
        duration: seconds per execution.
        variability: scales every between-execution standard deviation (0 gives n identical executions).
        robot: optional Robot (or name) attached to the Demonstrations (must have the 4 arm joints).
        dtype: floating dtype of the result.

    Returns:
        :class:`Demonstrations` (n, M, 4), ``metadata = {"kind", "seed", "upper_arm", "forearm"}``.
    """
    if kind not in KINDS:
        raise ParameterError(f"kind = {kind!r}; expected one of {list(KINDS)}")
    if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
        raise ParameterError(f"n = {n!r}; expected a positive integer number of executions")
    if not isinstance(M, (int, np.integer)) or isinstance(M, bool) or M < 2:
        raise ParameterError(f"M = {M!r}; expected an integer number of samples >= 2")
    variability = float(variability)
    if not math.isfinite(variability) or variability < 0:
        raise ParameterError(f"variability = {variability}; expected a non-negative number")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ParameterError(f"seed = {seed!r}; expected a non-negative integer")
    rng = np.random.default_rng(int(seed))
    q = _hand_raise(rng, int(n), int(M), variability) if kind == "hand_raise" else _figure3(rng, int(n), int(M), variability)
    q = np.clip(q, _LIMITS[:, 0], _LIMITS[:, 1])
    meta = {"kind": kind, "seed": int(seed), "upper_arm": UPPER_ARM, "forearm": FOREARM, "source": "synthetic"}
    return Demonstrations(torch.as_tensor(q, dtype=dtype), JOINTS, duration=duration, robot=robot, metadata=meta)
