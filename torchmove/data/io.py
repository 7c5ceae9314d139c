"""CSV and NPZ files of :class:`~torchmove.data.Demonstrations`.

CSV (``.csv``, text, one row per sample)::

    # torchmove-demonstrations 1
    # duration: 1.0
    # metadata: {"kind": "hand_raise"}
    execution,sample,shoulder_abduction,shoulder_flexion,shoulder_rotation,elbow_flexion
    0,0,0.1012,0.0487,...
    0,1,...

* lines starting with ``#`` before the header are optional ``key: value`` comments (``duration`` in
  seconds, ``metadata`` as JSON); files without them load with duration 1.0;
* ``execution``: integer id of the execution; rows of one execution are contiguous;
* ``sample``: 0, 1, ..., M_i - 1 within the execution (uniform in time);
* then one column per joint (radians), named by the joint. Values are written with ``repr`` precision
  (float64 round-trips exactly).

NPZ (``.npz``, ``numpy.savez_compressed``, loaded with ``allow_pickle=False``): ``format_version`` (int),
``q`` (N, M_max, J) float zero-padded, ``lengths`` (N,) int64, ``joint_names`` (J,) str, ``duration``
(float), ``metadata_json`` (str, JSON).
"""
from __future__ import annotations

import csv
import json
import zipfile
import math
import os
import pathlib
from typing import Any

import numpy as np
import torch

from torchmove.data.demonstrations import Demonstrations
from torchmove.errors import DataFormatError, ParameterError

__all__ = ["load", "save", "FORMAT_VERSION"]

FORMAT_VERSION = 1
_MAGIC = "torchmove-demonstrations"


def _format(path: pathlib.Path, format: str | None) -> str:
    fmt = (format or path.suffix.lstrip(".")).lower()
    if fmt not in ("csv", "npz"):
        raise ParameterError(f"cannot tell the file format of {str(path)!r} (format={format!r}); expected a "
                             f".csv or .npz path, or format='csv' / 'npz'")
    return fmt


def _json_metadata(meta: dict) -> str:
    clean = {}
    for k, v in meta.items():
        try:
            json.dumps(v)
        except (TypeError, ValueError):
            continue  # not representable (arrays, objects): dropped
        clean[str(k)] = v
    return json.dumps(clean)


def save(demos: Demonstrations, path: str | os.PathLike, format: str | None = None) -> pathlib.Path:
    """Write ``demos`` to ``path`` as CSV or NPZ (by ``format`` or the suffix). Returns the path.

    Metadata entries that are not JSON-serialisable are dropped; the robot is not stored (its name is
    kept in the metadata as ``"robot"``).
    """
    if not isinstance(demos, Demonstrations):
        raise ParameterError(f"save() got {type(demos).__name__}; expected a torchmove.data.Demonstrations")
    path = pathlib.Path(path)
    fmt = _format(path, format)
    meta = dict(demos.metadata)
    if demos.robot is not None and "robot" not in meta:
        meta["robot"] = getattr(demos.robot, "name", None)
    execs = demos.numpy()
    if fmt == "csv":
        with open(path, "w", newline="") as fh:
            fh.write(f"# {_MAGIC} {FORMAT_VERSION}\n")
            fh.write(f"# duration: {demos.duration!r}\n")
            fh.write(f"# metadata: {_json_metadata(meta)}\n")
            w = csv.writer(fh)
            w.writerow(["execution", "sample", *demos.joint_names])
            for i, x in enumerate(execs):
                for m, row in enumerate(x.astype(np.float64)):
                    w.writerow([i, m, *(repr(float(v)) for v in row)])
    else:
        lengths = demos.lengths.numpy().astype(np.int64)
        q = np.zeros((len(execs), int(lengths.max()), demos.n_joints), dtype=execs[0].dtype)
        for i, x in enumerate(execs):
            q[i, : x.shape[0]] = x
        with open(path, "wb") as fh:
            np.savez_compressed(
                fh, format_version=np.int64(FORMAT_VERSION), q=q, lengths=lengths,
                joint_names=np.array(demos.joint_names, dtype=str), duration=np.float64(demos.duration),
                metadata_json=np.array(_json_metadata(meta)),
            )
    return path


def _load_csv(path: pathlib.Path) -> tuple[list[np.ndarray], list[str], float, dict]:
    duration, meta = 1.0, {}
    with open(path, newline="") as fh:
        lines = fh.read().splitlines()
    k = 0
    while k < len(lines) and (lines[k].startswith("#") or not lines[k].strip()):
        line = lines[k].lstrip("#").strip()
        if line.startswith(_MAGIC):
            try:
                ver = int(line.split()[1])
            except (IndexError, ValueError):
                raise DataFormatError(f"{path}: malformed version line {lines[k]!r}") from None
            if ver > FORMAT_VERSION:
                raise DataFormatError(f"{path}: format version {ver} is newer than this torchmove reads "
                                      f"({FORMAT_VERSION}); upgrade torchmove")
        elif line.startswith("duration:"):
            try:
                duration = float(line.split(":", 1)[1])
            except ValueError:
                raise DataFormatError(f"{path} line {k + 1}: bad duration {line!r}; expected a number") from None
        elif line.startswith("metadata:"):
            try:
                meta = json.loads(line.split(":", 1)[1])
            except json.JSONDecodeError as exc:
                raise DataFormatError(f"{path} line {k + 1}: metadata is not valid JSON ({exc})") from None
        k += 1
    if k >= len(lines):
        raise DataFormatError(f"{path}: no header row; expected 'execution,sample,<joint names...>'")
    header = next(csv.reader([lines[k]]))
    header = [h.strip() for h in header]
    if len(header) < 3 or header[0] != "execution" or header[1] != "sample":
        raise DataFormatError(f"{path} line {k + 1}: header {header}; expected 'execution,sample,<joint names...>'")
    names = header[2:]
    J = len(names)
    rows = list(csv.reader(lines[k + 1:]))
    execs: list[np.ndarray] = []
    cur_id, cur = None, []
    seen = set()
    for n, row in enumerate(rows):
        lineno = k + 2 + n
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != J + 2:
            raise DataFormatError(f"{path} line {lineno}: {len(row)} fields; expected {J + 2} "
                                  f"(execution, sample, {J} joints) — the file may be truncated")
        try:
            ex, sm = int(row[0]), int(row[1])
            vals = [float(c) for c in row[2:]]
        except ValueError:
            raise DataFormatError(f"{path} line {lineno}: non-numeric field in {row}; expected integers "
                                  f"then joint angles") from None
        if ex != cur_id:
            if cur_id is not None:
                execs.append(np.array(cur, dtype=np.float64))
            if ex in seen:
                raise DataFormatError(f"{path} line {lineno}: execution {ex} appears twice; expected the rows "
                                      f"of each execution to be contiguous")
            seen.add(ex)
            cur_id, cur = ex, []
        if sm != len(cur):
            raise DataFormatError(f"{path} line {lineno}: execution {ex} sample {sm}; expected sample {len(cur)} "
                                  f"(samples must be 0, 1, 2, ... in order)")
        cur.append(vals)
    if cur_id is not None:
        execs.append(np.array(cur, dtype=np.float64))
    if not execs:
        raise DataFormatError(f"{path}: no data rows; expected at least one execution")
    return execs, names, duration, meta


def _load_npz(path: pathlib.Path) -> tuple[list[np.ndarray], list[str], float, dict]:
    try:
        with np.load(path, allow_pickle=False) as z:
            files = set(z.files)
            need = {"format_version", "q", "lengths", "joint_names", "duration"}
            if not need <= files:
                raise DataFormatError(f"{path}: missing arrays {sorted(need - files)}; expected a torchmove "
                                      f"demonstrations NPZ with {sorted(need)}")
            ver = int(z["format_version"])
            if ver > FORMAT_VERSION:
                raise DataFormatError(f"{path}: format version {ver} is newer than this torchmove reads "
                                      f"({FORMAT_VERSION}); upgrade torchmove")
            q = np.asarray(z["q"])
            lengths = np.asarray(z["lengths"]).astype(np.int64)
            names = [str(s) for s in z["joint_names"].tolist()]
            duration = float(z["duration"])
            meta = json.loads(str(z["metadata_json"])) if "metadata_json" in files else {}
    except DataFormatError:
        raise
    except (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
        raise DataFormatError(f"{path}: not a readable torchmove demonstrations NPZ ({type(exc).__name__}: {exc})") from None
    if q.ndim != 3 or lengths.shape != (q.shape[0],) or (lengths > q.shape[1]).any() or (lengths < 0).any():
        raise DataFormatError(f"{path}: q {q.shape} and lengths {lengths.shape} are inconsistent; expected "
                              f"q (N, M_max, J) and lengths (N,) <= M_max")
    return [q[i, : lengths[i]] for i in range(q.shape[0])], names, duration, meta


def load(path: str | os.PathLike, format: str | None = None, robot: Any = None) -> Demonstrations:
    """Read :class:`Demonstrations` from a CSV or NPZ file written by :func:`save` (or by hand, CSV).

    Args:
        path: the file.
        format: ``"csv"`` or ``"npz"`` (default: from the suffix).
        robot: optional Robot to attach (validated against the joint names).

    Raises:
        DataFormatError: missing file, wrong header, truncated/inconsistent rows, newer format version.
        plus the validation errors of :class:`Demonstrations` (NaN, fewer than 2 samples, ...).
    """
    path = pathlib.Path(path)
    fmt = _format(path, format)
    if not path.is_file():
        raise DataFormatError(f"demonstrations file {str(path)!r} does not exist; expected a .{fmt} file written by "
                              f"torchmove.data.save")
    execs, names, duration, meta = _load_csv(path) if fmt == "csv" else _load_npz(path)
    if not (math.isfinite(duration) and duration > 0):
        raise DataFormatError(f"{path}: duration {duration}; expected a positive number of seconds")
    qs = [torch.as_tensor(x) for x in execs]
    if len({x.shape[0] for x in qs}) == 1:
        q: Any = torch.stack(qs)
    else:
        q = qs
    return Demonstrations(q, names, duration=duration, robot=robot, metadata=meta)
