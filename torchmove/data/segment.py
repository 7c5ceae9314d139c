"""Split one take of repeated executions into executions.

:func:`segment` works on a 1-D signal that rises and falls once per repetition (for a hand raise: the
hand's height; for reaching: the distance from the rest position; ...). Algorithm:

1. smooth the signal (centred moving average of ``smooth`` samples, edges padded with the end values);
2. normalise it by its robust range (5th to 95th percentile);
3. find the excursions by hysteresis: an excursion starts when the signal rises above
   ``threshold[1]`` of the range after having been below ``threshold[0]``, and ends when it falls below
   ``threshold[0]`` again (so noise around one level does not split or merge repetitions);
4. for each excursion, the rise begins at the last sample before the excursion where the signal's
   rising speed is below ``onset`` times the rise's peak speed (the end of the preceding rest phase) and
   ends at the first sample after the rise's speed peak where the rising speed is below that level; the
   fall likewise begins at the last sample before its speed peak where the falling speed is below
   ``onset`` of its peak, and ends at the first sample after the excursion where it is below it again
   (a pause at the top belongs to neither the rise nor the fall).

``mode`` picks what a segment is: ``"up"`` (the rise: rest -> top), ``"down"`` (top -> rest) or
``"cycle"`` (rest -> top -> rest). Segments are ``(start, stop)`` with Python slice semantics.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from torchmove.errors import DataFormatError, ParameterError, ShapeError

__all__ = ["segment", "smooth_signal"]


def smooth_signal(x: np.ndarray, width: int) -> np.ndarray:
    """Centred moving average of ``width`` samples (edge-padded); ``width <= 1`` returns a copy."""
    x = np.asarray(x, dtype=np.float64)
    if width <= 1:
        return x.copy()
    w = int(width)
    left, right = w // 2, w - 1 - w // 2
    xp = np.concatenate([np.full(left, x[0]), x, np.full(right, x[-1])])
    c = np.cumsum(np.concatenate([[0.0], xp]))
    return (c[w:] - c[:-w]) / w


def segment(
    signal: Any,
    mode: str = "cycle",
    *,
    min_length: int = 10,
    smooth: int = 5,
    threshold: tuple[float, float] = (0.3, 0.7),
    onset: float = 0.05,
    expected: int | None = None,
    on_short: str = "raise",
) -> list[tuple[int, int]]:
    """Index ranges of the repetitions in a take.

    Args:
        signal: (T,) samples of a signal that rises once per repetition (e.g. hand height), any units.
        mode: ``"cycle"`` (rest -> top -> rest), ``"up"`` (rest -> top) or ``"down"`` (top -> rest).
        min_length: shortest acceptable segment (samples).
        smooth: moving-average width (samples) applied before detection (1 = none).
        threshold: (low, high) hysteresis levels as fractions of the signal's robust range.
        onset: fraction of a stroke's peak speed that marks its beginning / end.
        expected: if given, the number of repetitions the take must contain.
        on_short: ``"raise"`` (default) refuses segments shorter than ``min_length``; ``"drop"`` skips them.

    Returns:
        list of ``(start, stop)`` (``signal[start:stop]`` is one segment), in time order.

    Raises:
        ShapeError: signal not 1-D or too short. NonFinite values raise DataFormatError (fill them first).
        DataFormatError: no repetition found (a flat signal), a segment shorter than ``min_length``, or not
            ``expected`` repetitions. ParameterError: bad options.
    """
    if isinstance(signal, torch.Tensor):
        signal = signal.detach().cpu().numpy()
    x = np.asarray(signal, dtype=np.float64)
    if x.ndim == 2 and 1 in x.shape:
        x = x.reshape(-1)
    if x.ndim != 1:
        raise ShapeError(f"signal has shape {x.shape}; expected a 1-D (T,) signal such as the hand height "
                         f"(e.g. hand[:, 2])")
    if mode not in ("cycle", "up", "down"):
        raise ParameterError(f"mode = {mode!r}; expected 'cycle', 'up' or 'down'")
    if on_short not in ("raise", "drop"):
        raise ParameterError(f"on_short = {on_short!r}; expected 'raise' or 'drop'")
    lo_t, hi_t = (float(v) for v in threshold)
    if not 0.0 <= lo_t < hi_t <= 1.0:
        raise ParameterError(f"threshold = {threshold}; expected 0 <= low < high <= 1 (fractions of the range)")
    if not 0.0 < onset < 1.0:
        raise ParameterError(f"onset = {onset}; expected a fraction in (0, 1)")
    T = x.shape[0]
    if T < 3:
        raise ShapeError(f"signal has {T} samples; expected at least 3")
    bad = ~np.isfinite(x)
    if bad.any():
        idx = np.flatnonzero(bad)
        raise DataFormatError(f"signal has {idx.size} NaN/inf samples (first at {idx[:5].tolist()}); "
                              f"expected finite values (fill gaps first, e.g. torchmove.data.fill_gaps)")
    xs = smooth_signal(x, int(smooth))
    p5, p95 = np.percentile(xs, [5, 95])
    rng = p95 - p5
    if not rng > 1e-12 * max(1.0, abs(p95)):
        raise DataFormatError("signal is flat (no rise and fall); expected one excursion per repetition")
    z = (xs - p5) / rng
    v = np.gradient(z)
    # --- hysteresis excursions [a, b): z > lo from a to b, reaching hi in between
    exc: list[tuple[int, int]] = []
    armed = bool(z[0] < lo_t)
    above_lo_start = None
    reached = False
    for t in range(T):
        if z[t] > lo_t:
            if above_lo_start is None:
                above_lo_start = t
            if z[t] > hi_t and armed:
                reached = True
        else:
            if above_lo_start is not None and reached:
                exc.append((above_lo_start, t))
            above_lo_start, reached = None, False
            armed = True
    if above_lo_start is not None and reached:
        exc.append((above_lo_start, T))
    if not exc:
        raise DataFormatError(
            f"no repetition found: the signal never rises from below {lo_t:.2f} to above {hi_t:.2f} of its "
            f"range and back; expected a take of repeated executions (check the signal or threshold)"
        )
    segs: list[tuple[int, int]] = []
    prev_end = 0
    for k, (a, b) in enumerate(exc):
        peak = a + int(np.argmax(z[a:b]))
        # rise start: walk back from the excursion start while rising faster than onset * peak rise speed
        rise_lo = prev_end
        vr = v[rise_lo: peak + 1]
        vmax_r = float(vr.max()) if vr.size else 0.0
        s = a
        while s > rise_lo and v[s - 1] > onset * vmax_r:
            s -= 1
        # fall end: walk forward from the excursion end while falling faster than onset * peak fall speed
        nxt = exc[k + 1][0] if k + 1 < len(exc) else T
        vf = -v[peak: nxt]
        vmax_f = float(vf.max()) if vf.size else 0.0
        e = min(b, T - 1)
        while e < nxt - 1 and -v[e] > onset * vmax_f:
            e += 1
        # top: the rise ends at the first sample after its speed peak where the rising speed falls below
        # onset * peak; the fall starts at the last sample before its speed peak where the falling speed
        # is still below onset * peak (a pause at the top belongs to neither)
        ipk = rise_lo + int(np.argmax(vr)) if vr.size else peak
        rise_top = ipk
        while rise_top < peak and v[rise_top] >= onset * vmax_r:
            rise_top += 1
        jpk = peak + int(np.argmax(vf)) if vf.size else peak
        fall_top = jpk
        while fall_top > peak and -v[fall_top] >= onset * vmax_f:
            fall_top -= 1
        if mode == "up":
            seg = (s, rise_top + 1)
        elif mode == "down":
            seg = (fall_top, e + 1)
        else:
            seg = (s, e + 1)
        prev_end = e
        segs.append(seg)
    short = [(k, sg) for k, sg in enumerate(segs) if sg[1] - sg[0] < min_length]
    if short:
        if on_short == "raise":
            desc = ", ".join(f"#{k} {sg} ({sg[1] - sg[0]} samples)" for k, sg in short[:8])
            raise DataFormatError(
                f"{len(short)} segment(s) shorter than min_length={min_length}: {desc}; expected longer "
                f"repetitions (lower min_length, smooth more, or pass on_short='drop' to skip them)"
            )
        segs = [sg for sg in segs if sg[1] - sg[0] >= min_length]
    if expected is not None and len(segs) != int(expected):
        raise DataFormatError(
            f"found {len(segs)} repetitions {segs}; expected {int(expected)} (adjust threshold / smooth, or check the take)"
        )
    return segs
