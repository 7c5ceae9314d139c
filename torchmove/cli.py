"""The ``torchmove`` command: a thin layer over the Python API.

    torchmove demo                      the whole pipeline on the embedded synthetic demonstrator
    torchmove robots                    the bundled robots and their numbers
    torchmove learn  --out prim.pt ...  learn a primitive from demonstrations (synthetic, NPZ or CSV)
    torchmove info   prim.pt            what a saved primitive holds
    torchmove generate prim.pt ...      natural movements for a robot, saved as NPZ (+ a figure)
    torchmove generate-many CONFIG      a large generation job on Lightning (when the build has it)

Units: joint values and limits in radians everywhere; normalised time in [0, 1].
Exit codes: 0 done; 2 bad input (one line on stderr naming the option, what was wrong and what is
expected); 3 some requests infeasible (their reasons on stderr, the best effort saved).
"""
from __future__ import annotations

import argparse
import contextlib
import inspect
import math
import os
import re
import sys
import zipfile
from pathlib import Path

from . import defaults
from .errors import TorchmoveError

TWO_PI = 2.0 * math.pi
NPZ_SUFFIXES = (".npz",)
PRIMITIVE_SUFFIXES = (".pt", ".pth")
FIGURE_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg")
MAX_REASONS = 10  # reasons printed per run on exit 3 (the rest are counted)


class UsageError(TorchmoveError, ValueError):
    """A command-line argument or path is wrong (the message starts with the option's name)."""


class _ParseError(Exception):
    """argparse's own complaint (unknown option, missing value, bad type), kept to one line."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse prints usage + message and exits; we want one line
        raise _ParseError(f"{self.prog}: error: {message}")


def _bad(option: str, what: str, expected: str) -> UsageError:
    return UsageError(f"{option}: {what}; expected {expected}")


# ------------------------------------------------------------------------------------------- value types
_NUMBER_START = re.compile(r"^-(\d|\.\d|nan\b|inf)", re.IGNORECASE)
# options whose value may start with "-" (a negative number or a list starting with one)
_NUMERIC_OPTIONS = {"--start", "--goal", "--via", "--via-hand", "--elbow-limit", "--delta"}
VIA_HAND_TOL = 0.01   # default tolerance of --via-hand (m)


def _join_negative_values(argv: list[str]) -> list[str]:
    """``--start -0.1,0,0,0`` -> ``--start=-0.1,0,0,0`` (argparse takes "-0.1,0,0,0" for an option)."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        tok = argv[i]
        if tok in _NUMERIC_OPTIONS and i + 1 < len(argv) and _NUMBER_START.match(argv[i + 1]):
            out.append(f"{tok}={argv[i + 1]}")
            i += 2
            continue
        out.append(tok)
        i += 1
    return out


def _number(text: str, what: str, allow_nan: bool = False) -> float:
    t = text.strip()
    if allow_nan and t.lower() in ("", "nan"):
        return math.nan
    try:
        v = float(t)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{t!r} is not a number; expected {what}") from None
    if not math.isfinite(v) and not (allow_nan and math.isnan(v)):
        raise argparse.ArgumentTypeError(f"{t!r} is not finite; expected {what}")
    return v


def joint_values(text: str) -> list[float]:
    """``"0.1,-0.2,0,0"`` -> [0.1, -0.2, 0.0, 0.0] (finite radians, one per joint)."""
    parts = text.replace(" ", "").split(",")
    if not text.strip() or any(p == "" for p in parts):
        raise argparse.ArgumentTypeError(f"{text!r} has an empty entry; expected comma-separated joint values "
                                         f"in radians, e.g. 0.1,-0.2,0,0")
    return [_number(p, "finite joint values in radians, e.g. 0.1,-0.2,0,0") for p in parts]


def via_point(text: str) -> tuple[float, list[float]]:
    """``"0.5:1.2,nan,,0.3"`` -> (0.5, [1.2, nan, nan, 0.3]): normalised time, joint values (rad; NaN = free)."""
    expected = "T:Q1,Q2,... with 0 < T < 1 (normalised time) and one value per joint in radians (nan or empty = free)"
    if text.count(":") != 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not of the form T:Q1,Q2,...; expected {expected}")
    t_text, q_text = text.split(":")
    t = _number(t_text, "a normalised time 0 < T < 1")
    if not 0.0 < t < 1.0:
        raise argparse.ArgumentTypeError(f"time {t} is outside (0, 1); expected {expected} (the start and goal "
                                         f"are --start and --goal)")
    q = [_number(p, expected, allow_nan=True) for p in q_text.split(",")]
    if all(math.isnan(v) for v in q):
        raise argparse.ArgumentTypeError(f"{text!r} fixes no joint; expected {expected}, at least one value given")
    return t, q


def via_hand_point(text: str) -> tuple[float, list[float], float]:
    """``"0.5:0.1,-0.2,0.3:0.02"`` -> (0.5, [0.1, -0.2, 0.3], 0.02): normalised time, hand position (m)
    relative to the shoulder in the robot's base frame, tolerance (m; default :data:`VIA_HAND_TOL`)."""
    expected = (f"T:X,Y,Z[:TOL] with 0 < T < 1 (normalised time), the hand position X,Y,Z in metres relative "
                f"to the shoulder (robot base frame) and an optional tolerance TOL > 0 in metres (default "
                f"{VIA_HAND_TOL:g})")
    parts = text.split(":")
    if len(parts) not in (2, 3):
        raise argparse.ArgumentTypeError(f"{text!r} is not of the form T:X,Y,Z[:TOL]; expected {expected}")
    t = _number(parts[0], "a normalised time 0 < T < 1")
    if not 0.0 < t < 1.0:
        raise argparse.ArgumentTypeError(f"time {t} is outside (0, 1); expected {expected}")
    xyz = parts[1].replace(" ", "").split(",")
    if len(xyz) != 3 or any(c == "" for c in xyz):
        raise argparse.ArgumentTypeError(f"{parts[1]!r} is not three coordinates; expected {expected}")
    x = [_number(c, "finite hand coordinates in metres") for c in xyz]
    tol = VIA_HAND_TOL
    if len(parts) == 3:
        tol = _number(parts[2], "a tolerance > 0 in metres")
        if not tol > 0:
            raise argparse.ArgumentTypeError(f"tolerance {tol} is not > 0; expected {expected}")
    return t, x, tol


def radians_limit(text: str) -> float:
    v = _number(text, "an angle in radians")
    if abs(v) > TWO_PI:
        raise argparse.ArgumentTypeError(f"{v} looks like degrees; this option is in radians (e.g. "
                                         f"{math.radians(v) if abs(v) <= 360 else 2.0944:.4f} rad = "
                                         f"{min(abs(v), 360):g} deg), at most 2 pi")
    return v


def _int_in(lo: int, hi: int | None = None, what: str = "") -> callable:
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer; expected {what}") from None
        if v < lo or (hi is not None and v > hi):
            rng = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
            raise argparse.ArgumentTypeError(f"{v} is out of range; expected {what} {rng}".replace("  ", " "))
        return v

    parse.__name__ = "integer"
    return parse


def _float_in(lo: float, hi: float, what: str, lo_open: bool = False) -> callable:
    interval = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"

    def parse(text: str) -> float:
        v = _number(text, f"{what} in {interval}")
        if v < lo or v > hi or (lo_open and v == lo):
            raise argparse.ArgumentTypeError(f"{v} is out of range; expected {what} in {interval}")
        return v

    parse.__name__ = "number"
    return parse


def _name_list(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",")]
    if not text.strip() or any(not n for n in names):
        raise argparse.ArgumentTypeError(f"{text!r} has an empty name; expected comma-separated joint names")
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"{text!r} repeats a name; expected distinct joint names")
    return names


# ------------------------------------------------------------------------------------------------ paths
def _input_file(option: str, path: str, what: str) -> Path:
    p = Path(path)
    if not str(path).strip():
        raise _bad(option, "the path is empty", what)
    if p.is_dir():
        raise _bad(option, f"{path!r} is a folder", what)
    if not p.is_file():
        raise _bad(option, f"{path!r} does not exist", what)
    if not os.access(p, os.R_OK):
        raise _bad(option, f"{path!r} is not readable", what)
    return p


def _output_file(option: str, path: str, suffixes: tuple[str, ...], what: str) -> Path:
    """Check that ``path`` can be written (before any long computation), without leaving a file behind."""
    p = Path(path)
    expected = f"a {what} path ending in {' or '.join(suffixes)} in an existing folder"
    if not str(path).strip():
        raise _bad(option, "the path is empty", expected)
    if p.is_dir():
        raise _bad(option, f"{path!r} is a folder", expected)
    if p.suffix.lower() not in suffixes:
        raise _bad(option, f"{path!r} ends in {p.suffix or 'no suffix'!r}", expected)
    parent = p.resolve().parent
    if not parent.is_dir():
        raise _bad(option, f"the folder {str(p.parent)!r} does not exist" if not parent.exists()
                   else f"{str(p.parent)!r} is not a folder", expected)
    existed = p.exists()
    try:
        with open(p, "ab"):
            pass
    except OSError as exc:
        raise _bad(option, f"cannot write {path!r} ({exc.strerror or exc})", expected) from None
    if not existed:
        with contextlib.suppress(OSError):
            p.unlink()
    return p


@contextlib.contextmanager
def _about(option: str):
    """Errors from the library inside this block are reported as being about ``option``."""
    try:
        yield
    except UsageError:
        raise
    except (TorchmoveError, OSError, ValueError) as exc:  # ValueError: e.g. a file that is not UTF-8
        raise UsageError(f"{option}: {_one_line(exc)}") from exc


def _one_line(exc: BaseException) -> str:
    text = str(exc) if not isinstance(exc, OSError) or not exc.strerror else f"{exc.strerror}: {exc.filename}"
    return " ".join(text.split())


def _set_threads(n: int | None) -> None:
    import torch

    if n:
        torch.set_num_threads(n)


# ------------------------------------------------------------------------------------------- commands
def cmd_demo(args) -> int:
    from .demo import run_demo

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise _bad("--out", f"{args.out!r} is a file", "a folder (created if missing) for the figure and primitive")
    with _about("--out"):
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".torchmove-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    with _finishing_bars():
        report = run_demo(kind=args.kind, out_dir=out, n_demos=args.demos, n_requests=args.requests,
                          seed=args.seed, progress=not args.no_progress, plot=not args.no_plot)
    print(report.render())
    return 0


def cmd_robots(args) -> int:
    from . import robots

    print(f"{'name':<11} {'dof':>3} {'links (m)':<22} {'reach (m)':>9}  limits (rad)")
    for name in robots.names():
        r = robots.load(name)
        links = ", ".join(f"{v:.3f}" for v in r.link_lengths.tolist() if v > 0)
        lim = "  ".join(f"[{lo:+.2f},{hi:+.2f}]" for lo, hi in r.joint_limits.tolist())
        print(f"{name:<11} {r.dof:>3} {links:<22} {r.reach:>9.3f}  {lim}")
    print("joints:", ", ".join(robots.load(robots.names()[0]).joint_names))
    return 0


def _robot(option: str, spec: str, end_link: str):
    """A bundled robot by name, or a URDF file."""
    from . import robots
    from .kinematics import Robot

    if spec in robots.names():
        return robots.load(spec)
    if not Path(spec).is_file():
        raise _bad(option, f"{spec!r} is neither a bundled robot nor a URDF file",
                   f"one of {', '.join(robots.names())} or the path of a .urdf file")
    with _about(option):
        return Robot.from_urdf(spec, end_link=end_link)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _plain_demos(path: Path, joint_names: list[str]):
    """Fallback for builds whose ``data.load`` has no ``joint_names``: an NPZ with ``q`` (N, M, J) or (M, J)
    radians, or a CSV of one execution: rows of J numbers (an optional header row of names, ``#`` comments)."""
    import numpy as np

    from .data import Demonstrations

    J = len(joint_names)
    expected = f"an NPZ with an array q of shape (N, M, {J}) or a CSV of {J} numeric columns (one execution)"
    try:
        if path.suffix.lower() == ".npz":
            with np.load(path, allow_pickle=False) as z:
                if "q" not in z.files:
                    raise _bad("--data", f"{str(path)!r} has no array q (it has {', '.join(z.files) or 'nothing'})",
                               expected)
                q = np.asarray(z["q"])
        else:
            rows = []
            for k, line in enumerate(path.read_text(encoding="utf-8").splitlines()):
                cells = [c.strip() for c in line.split(",")]
                if not line.strip() or line.lstrip().startswith("#") or (not rows and cells == joint_names):
                    continue  # blank, a comment or the header row
                if len(cells) != J or not all(map(_is_number, cells)):
                    raise _bad("--data", f"{str(path)!r} line {k + 1} is {line.strip()[:40]!r}", expected)
                rows.append([float(c) for c in cells])
            if not rows:
                raise _bad("--data", f"{str(path)!r} holds no rows of numbers", expected)
            q = np.array(rows, dtype=np.float64)
    except UsageError:
        raise
    except (ValueError, OSError) as exc:  # UnicodeDecodeError is a ValueError
        raise _bad("--data", f"{str(path)!r} could not be read ({_one_line(exc)})", expected) from None
    if q.dtype.kind not in "fiu":
        raise _bad("--data", f"{str(path)!r} holds {q.dtype} values", expected)
    q = q[None] if q.ndim == 2 else q
    if q.ndim != 3 or q.shape[-1] != J:
        raise _bad("--data", f"{str(path)!r} holds an array of shape {q.shape} for {J} joint names", expected)
    with _about("--data"):
        return Demonstrations(q.astype(np.float64), joint_names)


def _load_data_file(name: str, joint_names: list[str] | None):
    from . import data

    path = _input_file("--data", name, "a demonstrations file (.npz or .csv)")
    if path.suffix.lower() not in (".npz", ".csv"):
        raise _bad("--data", f"{name!r} ends in {path.suffix or 'no suffix'!r}", "a .npz or .csv file")
    if path.suffix.lower() == ".npz" and not zipfile.is_zipfile(path):
        raise _bad("--data", f"{name!r} is not an NPZ (zip) file", "a .npz written by numpy or torchmove.data.save")
    if joint_names:
        if "joint_names" in inspect.signature(data.load).parameters:
            with _about("--data"):
                return data.load(path, joint_names=joint_names)
        return _plain_demos(path, joint_names)
    try:
        return data.load(path)
    except (TorchmoveError, ValueError) as exc:
        where = "" if str(path) in str(exc) else f"{str(path)!r}: "
        raise UsageError(f"--data: {where}{_one_line(exc)} (a plain file of joint trajectories needs --joint-names "
                         f"a,b,c,...)") from exc


def _load_demos(args):
    """The demonstrations: synthetic, or every --data file's executions together."""
    from . import data
    from .data import Demonstrations

    if args.synthetic:
        if args.joint_names:
            raise _bad("--joint-names", "given with --synthetic", "it only with --data (a plain NPZ or CSV file)")
        with _about("--demos"):
            return data.synthetic(args.synthetic, n=args.demos, seed=args.seed)
    loaded = [_load_data_file(name, args.joint_names) for name in args.data]
    if len(loaded) == 1:
        return loaded[0]
    first = loaded[0]
    for name, d in zip(args.data[1:], loaded[1:]):
        if list(d.joint_names) != list(first.joint_names) or d.duration != first.duration:
            raise _bad("--data", f"{name!r} has joints {list(d.joint_names)} and duration {d.duration} s, "
                       f"{args.data[0]!r} {list(first.joint_names)} and {first.duration} s",
                       "files of the same joints and duration")
    with _about("--data"):
        return Demonstrations([e for d in loaded for e in d.executions], list(first.joint_names),
                              duration=first.duration)


def cmd_learn(args) -> int:
    from .primitive import MovementPrimitive

    out = _output_file("--out", args.out, PRIMITIVE_SUFFIXES, "primitive file")
    demonstrator = _robot("--demonstrator", args.demonstrator, args.end_link)
    demos = _load_demos(args)
    n_states = args.states or defaults.N_STATES_BY_MOVEMENT.get(args.synthetic or "", defaults.N_STATES)
    components = None if args.components == 0 else args.components
    with _about("--data" if args.data else "--synthetic"):
        prim = MovementPrimitive.learn(demos, demonstrator, n_states=n_states, variance=args.variance,
                                       n_components=components, M=args.M, progress=not args.no_progress)
    with _about("--out"):
        prim.save(out)
    print(f"learned from {len(demos)} demonstrations: {prim.hmm.n_states} states, "
          f"up to {prim.basis.n_components} components per joint; saved {out}")
    _print_summary(prim)
    return 0


def _print_summary(prim) -> None:
    ll = prim.training_log_likelihood
    print(f"joints: {', '.join(prim.joint_names)}; M = {prim.M}")
    print(f"log-likelihood: mean joint trajectory {float(prim.mean_log_likelihood):.1f}; training "
          f"demonstrations from {float(ll.min()):.1f} (least likely) to {float(ll.max()):.1f} (most likely)")
    evr = prim.basis.explained_variance_ratio_
    for j, name in enumerate(prim.joint_names):
        k = int(prim.basis.component_mask[j].sum())
        print(f"  {name:<20} {k} component{'s' if k != 1 else ''} explain {100 * float(evr[j].sum()):.1f} % "
              f"of the variance")


def _load_primitive(path: str):
    from .primitive import MovementPrimitive

    p = _input_file("primitive", path, "a primitive file written by torchmove learn (.pt)")
    with _about(f"primitive {path!r}"):
        return MovementPrimitive.load(p)


def cmd_info(args) -> int:
    prim = _load_primitive(args.primitive)
    print(f"{args.primitive}: {prim.hmm.n_states}-state HMM, {prim.basis.n_components} components per joint")
    _print_summary(prim)
    return 0


def _read_requests(path: str, n_joints: int):
    """``q_start``, ``q_goal`` (B, J) float64 arrays from an NPZ file, every defect named."""
    import numpy as np

    option = "--requests"
    expected = f"an NPZ with numeric arrays q_start and q_goal of shape (B, {n_joints}), B >= 1, in radians"
    p = _input_file(option, path, expected)
    if p.suffix.lower() != ".npz":
        raise _bad(option, f"{path!r} ends in {p.suffix or 'no suffix'!r}", expected)
    if not zipfile.is_zipfile(p):
        raise _bad(option, f"{path!r} is not an NPZ (zip) file", expected)
    try:
        with np.load(p, allow_pickle=False) as z:
            missing = [k for k in ("q_start", "q_goal") if k not in z.files]
            if missing:
                raise _bad(option, f"{path!r} lacks {', '.join(missing)} (it has: {', '.join(z.files) or 'nothing'})",
                           expected)
            arrays = {k: z[k] for k in ("q_start", "q_goal")}
    except UsageError:
        raise
    except (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        raise _bad(option, f"{path!r} could not be read ({_one_line(exc)})", expected) from None
    for k, a in arrays.items():
        if a.dtype.kind not in "fiu":
            raise _bad(option, f"{k} in {path!r} holds {a.dtype} values", expected)
        if a.ndim == 1:
            a = a[None]
        if a.ndim != 2 or a.shape[0] == 0 or a.shape[1] != n_joints:
            raise _bad(option, f"{k} in {path!r} has shape {np.shape(arrays[k])}", expected)
        bad = ~np.isfinite(a)
        if bad.any():
            i, j = (int(v) for v in np.argwhere(bad)[0])
            raise _bad(option, f"{k}[{i}, {j}] in {path!r} is {a[i, j]}", expected + " (finite)")
        arrays[k] = a.astype(np.float64)
    if arrays["q_start"].shape != arrays["q_goal"].shape:
        raise _bad(option, f"q_start {arrays['q_start'].shape} and q_goal {arrays['q_goal'].shape} in {path!r} differ",
                   expected)
    return arrays["q_start"], arrays["q_goal"]


def _match_boundary():
    """The public hand-position matching of boundary values, if this build has it."""
    import torchmove

    for name in ("match_boundary", "match_boundary_values"):
        try:
            fn = getattr(torchmove, name)
        except AttributeError:
            continue
        if callable(fn):
            return fn
    return None


def _limits_reasons(q_start, q_goal, limits, names) -> list[str | None]:
    """Per request: the first start/goal value outside the limits, as text (None when inside)."""
    out: list[str | None] = []
    for b in range(q_start.shape[0]):
        msg = None
        for which, q in (("start", q_start), ("goal", q_goal)):
            for j, n in enumerate(names):
                v, lo, hi = float(q[b, j]), float(limits[j, 0]), float(limits[j, 1])
                if v < lo - 1e-12 or v > hi + 1e-12:
                    side, lim = ("below its lower", lo) if v < lo else ("above its upper", hi)
                    msg = f"{which}_outside_limits: {which} {n} = {v:.4f} rad is {side} limit {lim:.4f} rad"
                    break
            if msg:
                break
        out.append(msg)
    return out


def _reasons(res, q_start, q_goal, limits, names, delta) -> list[tuple[int, str]]:
    """(request, reason) for every request that is not usable (not "ok" / "box_widened")."""
    status = getattr(res, "status", None)
    reason = getattr(res, "reason", None)
    B = int(res.feasible.shape[0])
    if status is not None:
        bad = [b for b in range(B) if status[b] not in ("ok", "box_widened")]
    else:
        bad = [b for b in range(B) if not bool(res.feasible[b])]
    fallback = _limits_reasons(q_start, q_goal, limits, names)
    out = []
    for b in bad:
        if reason is not None and reason[b]:
            text = f"{status[b]}: {reason[b]}" if status is not None and not str(reason[b]).startswith(status[b]) \
                else str(reason[b])
        elif fallback[b]:
            text = fallback[b]
        else:
            text = (f"not met inside the weight box |c| <= p_max (1 + delta), delta = {delta:g}: boundary error "
                    f"{float(res.boundary_error[b]):.1e} rad, limit violation {float(res.limit_violation[b]):.1e} rad"
                    f" (a larger --delta widens the box)")
        out.append((b, text))
    return out


@contextlib.contextmanager
def _finishing_bars():
    """Progress bars that stop early (the optimiser converged) end as complete: "converged at N".

    generate's bar counts up to its step limit; a run that converges at step 36 of 150 would otherwise be
    left at "24% 36/150", which reads as a crash.
    """
    try:
        import tqdm.auto as tqdm_auto
    except ImportError:  # pragma: no cover - tqdm is a dependency
        yield
        return
    original = tqdm_auto.tqdm

    class Finishing(original):
        def close(self):
            if not self.disable and self.total and self.n < self.total and not getattr(self, "_tm_done", False):
                self._tm_done = True
                self.set_description_str(f"{self.desc.rstrip(': ')}: converged at {self.n}", refresh=False)
                self.total = self.n
                self.refresh()
            super().close()

    tqdm_auto.tqdm = Finishing
    try:
        yield
    finally:
        tqdm_auto.tqdm = original


def _boundary_values(args, prim, robot):
    """(q_start, q_goal) (B, J) in the primitive's dtype, for ``robot`` (hand-matched with --match-from)."""
    import numpy as np
    import torch

    if args.requests and (args.start is not None or args.goal is not None):
        raise _bad("--requests", "given together with --start/--goal", "either --requests FILE or --start and --goal")
    source = None
    if args.match_from:
        source = _robot("--match-from", args.match_from, args.end_link)
        if _match_boundary() is None:
            raise _bad("--match-from", "not supported by this build of torchmove (no torchmove.match_boundary)",
                       "a build with hand-position matching of boundary values")
    joints_in = list(source.joint_names if source is not None else prim.joint_names)
    if args.requests:
        q_start, q_goal = _read_requests(args.requests, len(joints_in))
    else:
        for opt, vals in (("--start", args.start), ("--goal", args.goal)):
            if len(vals) != len(joints_in):
                raise _bad(opt, f"{len(vals)} value(s) given", f"{len(joints_in)} joint values in radians, one per "
                           f"joint ({', '.join(joints_in)})")
        q_start, q_goal = np.asarray([args.start], dtype=np.float64), np.asarray([args.goal], dtype=np.float64)
    q_start = torch.as_tensor(q_start, dtype=prim.dtype)
    q_goal = torch.as_tensor(q_goal, dtype=prim.dtype)
    if source is None:
        return q_start, q_goal
    with _about("--match-from"):
        matched = _match_boundary()(torch.cat([q_start, q_goal]), source, robot)
        matched = torch.as_tensor(getattr(matched, "q", matched), dtype=prim.dtype)  # a Match(q, residual) or q
    return matched[: q_start.shape[0]], matched[q_start.shape[0]:]


def _target_robot(args, prim):
    """--robot, with --elbow-limit applied, checked against the primitive's joints."""
    robot = _robot("--robot", args.robot, args.end_link)
    if args.elbow_limit is not None:
        elbow = robot.joint_names[-1]
        lo = float(robot.joint_limits[-1, 0])
        if args.elbow_limit <= lo:
            raise _bad("--elbow-limit", f"{args.elbow_limit} rad is not above the lower limit {lo:.4f} rad of {elbow}",
                       "an upper elbow limit in radians above the lower one")
        with _about("--elbow-limit"):
            robot = robot.with_limits({elbow: (lo, args.elbow_limit)})
    if list(robot.joint_names) != list(prim.joint_names):
        raise _bad("--robot", f"{args.robot!r} has the joints {list(robot.joint_names)}",
                   f"a robot with the primitive's joints {list(prim.joint_names)} (for another arm, retarget "
                   f"the primitive first: MovementPrimitive.retarget(robot) in Python)")
    return robot


def _generate_kwargs(args, prim, generate) -> dict:
    """Keyword arguments for ``generate``; the optional capabilities only when asked for and available."""
    import torch

    params = inspect.signature(generate).parameters
    kwargs = {"delta": args.delta, "progress": not args.no_progress}
    J = len(prim.joint_names)
    if args.via:
        if "via" not in params:
            raise _bad("--via", "not supported by this build of torchmove (generate has no via= argument)",
                       "a build with joint-space via-points")
        for t, vals in args.via:
            if len(vals) != J:
                raise _bad("--via", f"{len(vals)} value(s) at t = {t:g}", f"{J} values, one per joint "
                           f"({', '.join(prim.joint_names)}), nan or empty for a free joint")
        kwargs["via"] = [(t, torch.tensor(vals, dtype=prim.dtype)) for t, vals in args.via]
    if args.via_hand:
        if "via_hand" not in params:
            raise _bad("--via-hand", "not supported by this build of torchmove (generate has no via_hand= argument)",
                       "a build with task-space via-points")
        kwargs["via_hand"] = [(t, torch.tensor(x, dtype=prim.dtype), tol) for t, x, tol in args.via_hand]
    if args.strict_box:
        if "strict_box" not in params:
            raise _bad("--strict-box", "not supported by this build of torchmove (generate has no strict_box=)",
                       "a build that widens the weight box")
        kwargs["strict_box"] = True
    if args.seed is not None:
        kwargs["generator"] = torch.Generator().manual_seed(args.seed)
    if args.method is not None:
        kwargs["method"] = args.method
    return kwargs


def _objective(args, prim, generate, kwargs):
    """The generation function for ``--objective`` (adding ``prior`` to ``kwargs`` for ``--prior-weight``)."""
    if args.strength is not None and args.objective != "paced":
        default = " (the default)" if args.objective == "hmm" else ""
        raise _bad("--strength", f"given with --objective {args.objective}{default}", "--strength only with "
                   "--objective paced (the occupancy prior's strength)")
    stored = getattr(prim, "demonstrations", None)
    n_stored = 0 if stored is None else int(stored.shape[0])
    for option, used, need, why in (("--objective", args.objective != "hmm", 1, "their state occupancy"),
                                    ("--prior-weight", args.prior_weight is not None, 2, "their weight distribution")):
        if used and n_stored < need:
            what = (f"{args.primitive!r} stores no training demonstrations (a file of an older format)" if n_stored == 0
                    else f"{args.primitive!r} stores {n_stored} training demonstration(s)")
            raise _bad(option, what, f"a primitive that stores at least {need} (every file torchmove learn writes "
                       f"keeps them) for {why}")
    if args.prior_weight is not None:
        with _about("--prior-weight"):
            kwargs["prior"] = prim.weight_prior()
        kwargs["prior_weight"] = args.prior_weight
    if args.objective == "hmm":
        return generate
    from .occupancy import generate_with_occupancy, state_occupancy

    with _about("--objective"):
        occupancy = state_occupancy(prim)   # the stored demonstrations' state occupancy
    strength = None if args.objective == "occupancy" else (1.0 if args.strength is None else args.strength)
    return lambda p, r, qs, qg, **kw: generate_with_occupancy(p, r, qs, qg, occupancy=occupancy, strength=strength,
                                                              **kw)


def _print_summary_of(args, prim, res, out_path) -> None:
    ll = res.log_likelihood
    B = ll.numel()
    tr = prim.training_log_likelihood
    n_conv = int(res.converged.sum()) if getattr(res, "converged", None) is not None else B
    print(f"{B} movement(s) for {args.robot}: log-likelihood median {float(ll.median()):.1f} (training "
          f"{float(tr.min()):.1f} .. {float(tr.max()):.1f}), feasible {int(res.feasible.sum())}/{B}, boundary error "
          f"max {float(res.boundary_error.max()):.1e} rad, limit violation max {float(res.limit_violation.max()):.1e}"
          f" rad; optimiser stopped after {res.steps} iterations ({n_conv}/{B} converged); saved {out_path}")
    status = getattr(res, "status", None)
    widened = [b for b, s in enumerate(status or []) if s == "box_widened"]
    if widened:
        scale = getattr(res, "box_scale", None)
        top = f" (box scale up to {float(scale.max()):.2f})" if scale is not None else ""
        print(f"{len(widened)} request(s) needed a wider weight box than delta = {args.delta:g}{top}; "
              f"--strict-box keeps the box")


def cmd_generate(args) -> int:
    import warnings

    import numpy as np

    from .errors import TorchmoveWarning
    from .generation import generate

    out_path = _output_file("--out", args.out, NPZ_SUFFIXES, "results NPZ")
    plot_path = _output_file("--plot", args.plot, FIGURE_SUFFIXES, "figure") if args.plot else None
    if not args.requests and (args.start is None or args.goal is None):
        raise _bad("--start" if args.start is None else "--goal", "missing", "--start and --goal (comma-separated "
                   "joint values in radians, one per joint), or --requests FILE.npz with arrays q_start and q_goal "
                   "of shape (B, J)")
    prim = _load_primitive(args.primitive)
    robot = _target_robot(args, prim)
    q_start, q_goal = _boundary_values(args, prim, robot)
    kwargs = _generate_kwargs(args, prim, generate)
    generate = _objective(args, prim, generate, kwargs)
    with _finishing_bars(), warnings.catch_warnings():
        warnings.simplefilter("ignore", TorchmoveWarning)  # the CLI prints every reason itself
        with _about("generate"):
            res = generate(prim, robot, q_start, q_goal, **kwargs)
    with _about("--out"), open(out_path, "wb") as fh:  # exactly this path (np.savez would append .npz)
        np.savez(fh, **{k: v for k, v in res.to_numpy().items() if v is not None})
    _print_summary_of(args, prim, res, out_path)
    B = len(res)
    if plot_path is not None:
        from .plotting import plot_generation

        fig = plot_generation(prim, robot, res, title=f"torchmove generate: {Path(args.primitive).name} on "
                                                      f"{args.robot} ({B} request{'s' if B != 1 else ''})",
                              via=args.via)
        with _about("--plot"):
            fig.savefig(plot_path, dpi=120)
        print(f"figure: {plot_path}")
    bad = _reasons(res, q_start, q_goal, robot.joint_limits, robot.joint_names, args.delta)
    if bad:
        print(f"torchmove: warning: {len(bad)} of {B} request(s) could not be met; their best effort is saved in "
              f"{out_path}:", file=sys.stderr)
        for b, text in bad[:MAX_REASONS]:
            print(f"  request {b}: {text}", file=sys.stderr)
        if len(bad) > MAX_REASONS:
            print(f"  ... and {len(bad) - MAX_REASONS} more (see status/reason in {out_path})", file=sys.stderr)
        return 3
    return 0


def _generate_many_entry():
    """``run(config, args) -> exit code`` for torchmove.lightning's generation job, if this build has one."""
    try:
        from . import lightning as tl
    except ImportError:
        return None
    fn = getattr(tl, "generate_many", None)
    if callable(fn):  # generate_many(config=, args=) -> the output folder's index
        def run(config, args):
            fn(config=config, args=list(args))
            print(f"generate-many: {config} done")
            return 0
        return run
    fn = getattr(tl, "generate_many_main", None)
    if callable(fn):  # generate_many_main(argv) -> exit code
        return lambda config, args: int(fn([config, *args]) or 0)
    return None


def _yaml_mapping(path) -> None:
    """Refuse a CONFIG that is not UTF-8 YAML holding a mapping (before Lightning reads it)."""
    import yaml

    try:
        with open(path, encoding="utf-8") as fh:
            doc = yaml.safe_load(fh)
    except (UnicodeDecodeError, yaml.YAMLError) as exc:
        raise _bad("CONFIG", f"{str(path)!r} is not a readable YAML file ({type(exc).__name__}: "
                   f"{str(exc).splitlines()[0][:120]})", "a YAML configuration file such as "
                   "train/configs/generate_hand_raise.yaml") from exc
    if not isinstance(doc, dict):
        raise _bad("CONFIG", f"{str(path)!r} holds a YAML {type(doc).__name__}, not a mapping",
                   "a YAML mapping with model:, data: and trainer: sections")


def cmd_generate_many(args) -> int:
    _input_file("CONFIG", args.config, "a YAML configuration file for the generation job")
    _yaml_mapping(args.config)
    entry = _generate_many_entry()
    if entry is None:
        raise _bad("generate-many", "not supported by this build of torchmove (no torchmove.lightning."
                   "generate_many)", "a build with distributed generation on Lightning")
    return entry(args.config, args.rest)


# --------------------------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    robots_help = "humanoid1, humanoid2, humanoid3, kibo, human_arm"
    p = _Parser(prog="torchmove", description="Natural robot movements from human demonstrations "
                "(Kwon & Park 2008). Joint values and limits are in radians.",
                epilog="exit codes: 0 done; 2 bad input (one line naming the option); 3 some requests could not "
                       "be met (reasons printed, best effort saved)")
    p.add_argument("--version", action="version", version=f"torchmove {__version__}",
                   help="print the version and exit")
    p.add_argument("--threads", type=_int_in(1, 4096, "a number of torch threads"), default=None,
                   help="torch threads, >= 1 (default: torch's own choice)")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    d = sub.add_parser("demo", help="learn from the synthetic demonstrator and generate for the bundled robots",
                       description="The whole pipeline on the embedded synthetic demonstrator: a table and a figure.")
    d.add_argument("--kind", default="hand_raise", choices=["hand_raise", "figure3"],
                   help="the movement (default hand_raise)")
    d.add_argument("--out", default="torchmove-demo", help="folder for the figure and the saved primitive "
                   "(created if missing; default torchmove-demo)")
    d.add_argument("--demos", type=_int_in(5, 10_000, "a number of demonstrations"), default=50,
                   help="number of synthetic demonstrations, 5..10000 (default 50)")
    d.add_argument("--requests", type=_int_in(0, 100_000, "a number of requests per robot"), default=100,
                   help="random requests per robot in the batched run, 0..100000 (default 100)")
    d.add_argument("--seed", type=_int_in(0, 2**32 - 1, "a seed"), default=0, help="random seed (default 0)")
    d.add_argument("--no-progress", action="store_true", help="no progress bars")
    d.add_argument("--no-plot", action="store_true", help="no figure")
    d.set_defaults(func=cmd_demo)

    r = sub.add_parser("robots", help="list the bundled robots", description="The bundled robots and their numbers.")
    r.set_defaults(func=cmd_robots)

    le = sub.add_parser("learn", help="learn a movement primitive", description="Learn a movement primitive "
                        "(PCA basis per joint + left-right HMM of the normalised hand path).")
    src = le.add_mutually_exclusive_group(required=True)
    src.add_argument("--synthetic", choices=["hand_raise", "figure3"],
                     help="demonstrations from the embedded synthetic demonstrator")
    src.add_argument("--data", nargs="+", metavar="FILE",
                     help="demonstrations file(s): .npz or .csv written by torchmove.data.save, or plain files of "
                          "joint trajectories in radians with --joint-names (NPZ: array q (N, M, J); CSV: one "
                          "execution per file); the executions of all files are used")
    le.add_argument("--joint-names", type=_name_list, default=None,
                    help="joint names of a plain --data file, comma-separated in column order (e.g. "
                         "shoulder_abduction,shoulder_flexion,shoulder_rotation,elbow_flexion)")
    le.add_argument("--demonstrator", default="human_arm",
                    help=f"the arm that performed the demonstrations: a bundled robot ({robots_help}) or a URDF "
                         f"path (default human_arm)")
    le.add_argument("--end-link", default="hand", help="hand link when --demonstrator is a URDF path (default hand)")
    le.add_argument("--states", type=_int_in(1, 1000, "a number of HMM states"), default=None,
                    help=f"HMM states, >= 1 (default: {defaults.N_STATES_BY_MOVEMENT} for --synthetic, else "
                         f"{defaults.N_STATES})")
    le.add_argument("--components", type=_int_in(0, 1000, "a number of components per joint"),
                    default=defaults.N_COMPONENTS,
                    help=f"PCA components per joint, at least (default {defaults.N_COMPONENTS}, as in the paper; "
                         f"0 = as many as --variance asks for)")
    le.add_argument("--variance", type=_float_in(0.0, 1.0, "a fraction of the variance", lo_open=True),
                    default=defaults.VARIANCE,
                    help=f"PCA threshold of eq. (2), in (0, 1] (default {defaults.VARIANCE})")
    le.add_argument("--M", type=_int_in(3, 100_000, "a number of time samples"), default=defaults.M,
                    help=f"time samples per demonstration after resampling, >= 3 (default {defaults.M})")
    le.add_argument("--demos", type=_int_in(2, 100_000, "a number of demonstrations"), default=50,
                    help="number of synthetic demonstrations with --synthetic (default 50)")
    le.add_argument("--seed", type=_int_in(0, 2**32 - 1, "a seed"), default=0,
                    help="seed of the synthetic demonstrations (default 0)")
    le.add_argument("--out", required=True, help="where to save the primitive (.pt; its folder must exist)")
    le.add_argument("--no-progress", action="store_true", help="no progress bar")
    le.set_defaults(func=cmd_learn)

    i = sub.add_parser("info", help="describe a saved primitive", description="What a saved primitive holds.")
    i.add_argument("primitive", help="a primitive file written by torchmove learn")
    i.set_defaults(func=cmd_info)

    g = sub.add_parser("generate", help="generate natural movements for a robot",
                       description="The most humanlike movements for a robot between given joint values "
                                   "(radians), saved as NPZ; exit 3 when some request cannot be met.")
    g.add_argument("primitive", help="a primitive file written by torchmove learn")
    g.add_argument("--robot", default="humanoid1",
                   help=f"the target robot: a bundled robot ({robots_help}) or a URDF path (default humanoid1)")
    g.add_argument("--end-link", default="hand", help="hand link when --robot or --match-from is a URDF path")
    g.add_argument("--start", type=joint_values, default=None,
                   help="start joint values in radians, comma-separated, one per joint (e.g. -0.1,0,0,0)")
    g.add_argument("--goal", type=joint_values, default=None,
                   help="goal joint values in radians, comma-separated, one per joint")
    g.add_argument("--requests", default=None,
                   help="NPZ with arrays q_start, q_goal of shape (B, J) in radians (instead of --start/--goal)")
    g.add_argument("--via", type=via_point, action="append", default=None, metavar="T:Q1,Q2,...",
                   help="a joint-space via-point at normalised time 0 < T < 1, values in radians (nan or empty: "
                        "free joint); repeatable")
    g.add_argument("--via-hand", type=via_hand_point, action="append", default=None, metavar="T:X,Y,Z[:TOL]",
                   help="a task-space via-point: at normalised time 0 < T < 1 the hand within TOL metres (default "
                        f"{VIA_HAND_TOL:g}) of X,Y,Z (metres, relative to the shoulder in the robot's base frame, "
                        "as Robot.fk); repeatable")
    g.add_argument("--match-from", default=None, metavar="ROBOT",
                   help="--start/--goal (or --requests) are joint values of this robot (bundled name or URDF); "
                        "carry them to --robot by matching the normalised hand position")
    g.add_argument("--elbow-limit", type=radians_limit, default=None,
                   help="upper limit of the robot's last (elbow) joint in radians, e.g. 2.0944 (= 2 pi / 3)")
    g.add_argument("--delta", type=_float_in(0.0, 1e3, "a weight box margin"), default=defaults.DELTA,
                   help=f"weight box margin: |c_i| <= p_i,max (1 + delta) (default {defaults.DELTA}, the paper's)")
    g.add_argument("--strict-box", action="store_true",
                   help="never widen the weight box for a request whose boundary values it cannot reach")
    g.add_argument("--seed", type=_int_in(0, 2**32 - 1, "a seed"), default=None,
                   help="seed for random initialisations (default: none needed)")
    g.add_argument("--method", choices=("quasi-newton", "adam"), default=None,
                   help="optimiser: quasi-newton (default, ~28 evaluations per request) or adam (projected "
                        "Adam, the product card's optimiser, ~110 steps per request)")
    g.add_argument("--objective", choices=("hmm", "occupancy", "paced"), default="hmm",
                   help="what is maximised: hmm (default, the paper's HMM log-likelihood), occupancy (each frame "
                        "under the states the demonstrators occupy at that instant) or paced (the HMM with that "
                        "occupancy as a state prior); the last two keep the demonstrators' pace "
                        "(torchmove.occupancy, 4-6x slower, README 'Real mocap')")
    g.add_argument("--strength", type=_float_in(0.0, 1e3, "an occupancy prior strength", lo_open=True), default=None,
                   help="with --objective paced: the occupancy prior's strength a > 0 (default 1)")
    g.add_argument("--prior-weight", type=_float_in(0.0, 1e6, "a prior weight", lo_open=True), default=None,
                   help="also maximise the demonstrations' weight distribution with this weight (MAP; needs a "
                        "primitive that stores its demonstrations; default: off, the paper's objective alone)")
    g.add_argument("--out", default="movements.npz", help="results file, .npz, written exactly here "
                   "(default movements.npz)")
    g.add_argument("--plot", default=None, help="also save a figure (.png/.pdf/.svg): hand paths over the "
                   "demonstrations, joint trajectories with limits, log-likelihoods against the training range")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    g.set_defaults(func=cmd_generate)

    gm = sub.add_parser("generate-many", help="a large generation job on Lightning (sharded, resumable)",
                        description="Run a generation job described by a YAML configuration on Lightning.")
    gm.add_argument("config", metavar="CONFIG", help="YAML configuration of the job")
    gm.add_argument("rest", nargs=argparse.REMAINDER, help="further arguments for the job's LightningCLI")
    gm.set_defaults(func=cmd_generate_many)
    return p


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        args = parser.parse_args(_join_negative_values(argv))
    except _ParseError as exc:
        print(_one_line(exc), file=sys.stderr)
        return 2
    except SystemExit as exc:  # --help, --version
        return int(exc.code or 0)
    _set_threads(args.threads)
    try:
        return args.func(args)
    except SystemExit as exc:  # a command that hands over to another parser (generate-many: LightningCLI)
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    except BrokenPipeError:  # the output was piped into e.g. `head`: stop quietly, as other tools do
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except (TorchmoveError, OSError) as exc:
        print(f"torchmove: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("torchmove: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
