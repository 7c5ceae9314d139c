"""CSV and NPZ files of joint trajectories (array level; :mod:`torchmove.data.demonstrations` builds the
:class:`~torchmove.data.Demonstrations` from them, so this module imports nothing of the container).

torchmove CSV (``.csv``, UTF-8 text, one row per sample)::

    # torchmove-demonstrations 1
    # duration: 1.0
    # metadata: {"kind": "hand_raise"}
    execution,sample,shoulder_abduction,shoulder_flexion,shoulder_rotation,elbow_flexion
    0,0,0.1012,0.0487,...
    0,1,...

* lines starting with ``#`` before the header are optional ``key: value`` comments (``duration`` in
  seconds, ``metadata`` as JSON); other ``#`` lines are comments; files without them load with duration 1.0;
* ``execution``: integer id of the execution; rows of one execution are contiguous;
* ``sample``: 0, 1, ..., M_i - 1 within the execution (uniform in time);
* then one column per joint (radians), named by the joint. Values are written with ``repr`` precision
  (float64 round-trips exactly).

Plain CSV (one execution per file): rows of J joint values (radians), optionally after a header row of J
joint names (``metadata["plain_csv_header"]`` then holds it; :func:`torchmove.data.load` accepts such a
header only together with ``joint_names=``, so a mistyped torchmove header is not taken for joint names);
``#`` lines are comments.

torchmove NPZ (``.npz``, ``numpy.savez_compressed``, loaded with ``allow_pickle=False``): ``format_version``
(int), ``q`` (N, M_max, J) float zero-padded, ``lengths`` (N,) int64, ``joint_names`` (J,) str, ``duration``
(float), ``metadata_json`` (str, JSON).

Plain NPZ: only ``q``, (N, M, J) (N executions) or (M, J) (one execution); optional ``joint_names``
(J,) str, ``duration`` (a scalar) and ``lengths`` (N,).
"""
from __future__ import annotations

import csv
import json
import math
import os
import pathlib
import zipfile
from typing import Any

import numpy as np

from torchmove.errors import DataFormatError, ParameterError

__all__ = ["read_arrays", "write_arrays", "file_format", "FORMAT_VERSION"]

FORMAT_VERSION = 1
_MAGIC = "torchmove-demonstrations"


def file_format(path: pathlib.Path, format: str | None) -> str:
    """``"csv"`` or ``"npz"`` from ``format`` or the suffix (ParameterError otherwise)."""
    fmt = (format or path.suffix.lstrip(".")).lower() if isinstance(format, (str, type(None))) else None
    if fmt not in ("csv", "npz"):
        raise ParameterError(f"format = {format!r} for {str(path)!r}: cannot tell the file format; expected a "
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


def write_arrays(path: str | os.PathLike, execs: list[np.ndarray], names: list[str], duration: float,
                 meta: dict, format: str | None = None) -> pathlib.Path:
    """Write executions (each (M_i, J)) in the torchmove CSV / NPZ format. Returns the path.

    Raises DataFormatError when the folder is missing or the file cannot be written.
    """
    path = pathlib.Path(path)
    fmt = file_format(path, format)
    if not path.parent.is_dir():
        raise DataFormatError(f"path {str(path)!r}: folder {str(path.parent)!r} does not exist; expected an "
                              f"existing folder to write the .{fmt} file into")
    try:
        if fmt == "csv":
            with open(path, "w", newline="", encoding="utf-8") as fh:
                fh.write(f"# {_MAGIC} {FORMAT_VERSION}\n")
                fh.write(f"# duration: {float(duration)!r}\n")
                fh.write(f"# metadata: {_json_metadata(meta)}\n")
                w = csv.writer(fh)
                w.writerow(["execution", "sample", *names])
                for i, x in enumerate(execs):
                    for m, row in enumerate(np.asarray(x, dtype=np.float64)):
                        w.writerow([i, m, *(repr(float(v)) for v in row)])
        else:
            lengths = np.array([x.shape[0] for x in execs], dtype=np.int64)
            q = np.zeros((len(execs), int(lengths.max()), len(names)), dtype=execs[0].dtype)
            for i, x in enumerate(execs):
                q[i, : x.shape[0]] = x
            with open(path, "wb") as fh:
                np.savez_compressed(
                    fh, format_version=np.int64(FORMAT_VERSION), q=q, lengths=lengths,
                    joint_names=np.array(names, dtype=str), duration=np.float64(duration),
                    metadata_json=np.array(_json_metadata(meta)),
                )
    except OSError as exc:
        raise DataFormatError(f"path {str(path)!r} cannot be written ({exc.strerror or exc}); expected a writable "
                              f"file path") from None
    return path


def _number(value: str, path: pathlib.Path, lineno: int, field: str) -> float:
    try:
        v = float(value)
    except ValueError:
        raise DataFormatError(f"{path} line {lineno}: {field} = {value.strip()!r} is not a number; expected a "
                              f"number") from None
    return v


def _read_csv(path: pathlib.Path) -> tuple[list[np.ndarray], list[str] | None, float | None, dict]:
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            text = fh.read()
    except UnicodeDecodeError as exc:
        raise DataFormatError(f"{path}: byte {exc.start} is not UTF-8 text ({exc.reason}); expected a UTF-8 CSV "
                              f"file of joint angles") from None
    if "\x00" in text:
        raise DataFormatError(f"{path}: contains NUL bytes (a binary file?); expected a UTF-8 CSV file")
    lines = text.splitlines()
    duration: float | None = None
    meta: dict = {}
    torchmove_file = False
    k = 0
    while k < len(lines) and (lines[k].startswith("#") or not lines[k].strip()):
        line = lines[k].lstrip("#").strip()
        if line.startswith(_MAGIC):
            torchmove_file = True
            parts = line.split()
            try:
                ver = int(parts[1])
            except (IndexError, ValueError):
                raise DataFormatError(f"{path} line {k + 1}: format_version in {lines[k]!r} is not an integer; "
                                      f"expected '# {_MAGIC} {FORMAT_VERSION}'") from None
            if ver > FORMAT_VERSION:
                raise DataFormatError(f"{path}: format_version {ver} is newer than this torchmove reads "
                                      f"({FORMAT_VERSION}); upgrade torchmove")
        elif line.startswith("duration:"):
            duration = _number(line.split(":", 1)[1], path, k + 1, "duration")
        elif line.startswith("metadata:"):
            try:
                meta = json.loads(line.split(":", 1)[1])
            except json.JSONDecodeError as exc:
                raise DataFormatError(f"{path} line {k + 1}: metadata is not valid JSON ({exc}); expected "
                                      f"'# metadata: {{...}}'") from None
            if not isinstance(meta, dict):
                raise DataFormatError(f"{path} line {k + 1}: metadata is a JSON {type(meta).__name__}; expected "
                                      f"a JSON object")
        k += 1
    if k >= len(lines):
        raise DataFormatError(f"{path}: no data rows; expected a header 'execution,sample,<joint names...>' or "
                              f"rows of joint angles")
    try:
        rows = list(csv.reader(lines[k:]))
    except csv.Error as exc:
        raise DataFormatError(f"{path}: malformed CSV ({exc}); expected comma-separated values") from None
    header = [h.strip() for h in rows[0]]
    if len(header) >= 2 and header[0] == "execution" and header[1] == "sample":
        return _read_csv_executions(path, rows, header, k, duration, meta)
    if torchmove_file:
        raise DataFormatError(f"{path} line {k + 1}: header {header}; expected 'execution,sample,<joint names...>'")
    # plain CSV: one execution, an optional header of joint names
    names: list[str] | None = None
    first = 0
    try:
        [float(c) for c in header]
    except ValueError:
        names, first = header, 1
        if any(not n for n in names):
            raise DataFormatError(f"{path} line {k + 1}: header {header} has an empty joint name; expected one "
                                  f"name per column")
    vals = []
    J = len(names) if names is not None else None
    for n, row in enumerate(rows[first:]):
        lineno = k + 1 + first + n
        if not row or all(not c.strip() for c in row) or row[0].lstrip().startswith("#"):
            continue
        if J is None:
            J = len(row)
        if len(row) != J:
            raise DataFormatError(f"{path} line {lineno}: {len(row)} fields; expected {J} joint values — the file "
                                  f"may be truncated")
        vals.append([_number(c, path, lineno, f"column {i + 1}") for i, c in enumerate(row)])
    if not vals:
        raise DataFormatError(f"{path}: no data rows; expected rows of joint angles")
    if names is not None:
        meta = dict(meta, plain_csv_header=names)
    return [np.array(vals, dtype=np.float64)], names, duration, meta


def _read_csv_executions(path, rows, header, k, duration, meta):
    names = header[2:]
    if not names:
        raise DataFormatError(f"{path} line {k + 1}: header {header} names no joint; expected "
                              f"'execution,sample,<joint names...>'")
    J = len(names)
    execs: list[np.ndarray] = []
    cur_id, cur = None, []
    seen = set()
    for n, row in enumerate(rows[1:]):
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


def _scalar(z: Any, key: str, path: pathlib.Path, kind: type) -> Any:
    a = np.asarray(z[key])
    if a.shape != () or a.dtype.kind not in ("i", "u", "f") or (kind is int and a.dtype.kind == "f"
                                                                and float(a) != int(a)):
        raise DataFormatError(f"{path}: {key} has shape {a.shape} and dtype {a.dtype}; expected a single "
                              f"{'integer' if kind is int else 'number'}")
    return kind(a)


def _read_npz(path: pathlib.Path) -> tuple[list[np.ndarray], list[str] | None, float | None, dict]:
    try:
        zf = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise DataFormatError(f"{path}: not a readable NPZ (zip of .npy arrays) file ({type(exc).__name__}: "
                              f"{exc}); expected a .npz file holding q") from None
    if not isinstance(zf, np.lib.npyio.NpzFile):
        raise DataFormatError(f"{path}: a single .npy array, not an NPZ archive; expected a .npz file holding q "
                              f"(numpy.savez(path, q=...))")
    try:
        with zf as z:
            files = set(z.files)
            if "q" not in files:
                raise DataFormatError(f"{path}: missing arrays ['q'] (it holds {sorted(files)}); expected q (N, M, J) or "
                                      f"(M, J) joint angles")
            torchmove_file = "format_version" in files
            if torchmove_file:
                ver = _scalar(z, "format_version", path, int)
                if ver > FORMAT_VERSION:
                    raise DataFormatError(f"{path}: format_version {ver} is newer than this torchmove reads "
                                          f"({FORMAT_VERSION}); upgrade torchmove")
                need = {"q", "lengths", "joint_names", "duration"}
                if not need <= files:
                    raise DataFormatError(f"{path}: missing arrays {sorted(need - files)}; expected a torchmove "
                                          f"demonstrations NPZ with {sorted(need | {'format_version'})}")
            q = np.asarray(z["q"])
            if q.dtype.kind not in ("f", "i", "u"):
                raise DataFormatError(f"{path}: q has dtype {q.dtype}; expected real numbers (joint angles, rad)")
            if q.ndim == 2 and not torchmove_file:
                q = q[None]
            if q.ndim != 3:
                raise DataFormatError(f"{path}: q has shape {q.shape}; expected (N, M, J) or (M, J) joint angles")
            q = q.astype(np.float64) if q.dtype.kind != "f" else q
            lengths = np.full(q.shape[0], q.shape[1], dtype=np.int64)
            if "lengths" in files:
                lengths = np.asarray(z["lengths"])
                if lengths.dtype.kind not in ("i", "u") or lengths.shape != (q.shape[0],):
                    raise DataFormatError(f"{path}: lengths has shape {lengths.shape} and dtype {lengths.dtype}; "
                                          f"expected ({q.shape[0]},) integers")
                lengths = lengths.astype(np.int64)
                if (lengths > q.shape[1]).any() or (lengths < 0).any():
                    raise DataFormatError(f"{path}: lengths {lengths.tolist()[:10]} outside [0, {q.shape[1]}]; "
                                          f"expected the samples of each execution in q (N, M_max, J)")
            names = None
            if "joint_names" in files:
                jn = np.asarray(z["joint_names"])
                if jn.dtype.kind not in ("U", "S") or jn.shape != (q.shape[2],):
                    raise DataFormatError(f"{path}: joint_names has shape {jn.shape} and dtype {jn.dtype}; "
                                          f"expected ({q.shape[2]},) strings, one per joint of q")
                names = [str(s) for s in jn.tolist()]
            duration = _scalar(z, "duration", path, float) if "duration" in files else None
            meta = {}
            if "metadata_json" in files:
                mj = np.asarray(z["metadata_json"])
                if mj.dtype.kind != "U" or mj.shape != ():
                    raise DataFormatError(f"{path}: metadata_json has shape {mj.shape} and dtype {mj.dtype}; "
                                          f"expected one JSON string")
                try:
                    meta = json.loads(str(mj))
                except json.JSONDecodeError as exc:
                    raise DataFormatError(f"{path}: metadata_json is not valid JSON ({exc})") from None
                if not isinstance(meta, dict):
                    raise DataFormatError(f"{path}: metadata_json is a JSON {type(meta).__name__}; expected an object")
    except DataFormatError:
        raise
    except (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile, TypeError) as exc:
        raise DataFormatError(f"{path}: not a readable NPZ of joint trajectories ({type(exc).__name__}: {exc}); "
                              f"expected arrays without pickled objects, q among them") from None
    return [q[i, : lengths[i]] for i in range(q.shape[0])], names, duration, meta


def read_arrays(path: str | os.PathLike, format: str | None = None
                ) -> tuple[list[np.ndarray], list[str] | None, float | None, dict]:
    """Read a torchmove or plain CSV / NPZ file (see the module docstring).

    Returns:
        (executions: list of (M_i, J) float arrays, joint names or None when the file has none,
        duration in seconds or None, metadata dict).

    Raises:
        DataFormatError naming the field: missing file, not UTF-8 / not a zip, wrong header, truncated or
        inconsistent rows, non-numeric values, wrongly shaped fields, a newer format version.
        ParameterError: an unknown format.
    """
    path = pathlib.Path(path)
    fmt = file_format(path, format)
    if not path.is_file():
        raise DataFormatError(f"path {str(path)!r} does not exist (or is not a file); expected a .{fmt} file of "
                              f"joint trajectories")
    execs, names, duration, meta = _read_csv(path) if fmt == "csv" else _read_npz(path)
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        raise DataFormatError(f"{path}: duration = {duration}; expected a positive number of seconds")
    return execs, names, duration, meta
