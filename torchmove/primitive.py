"""MovementPrimitive: the joint-space PCA basis + the task-space HMM of one movement class.

Learn it once from demonstrations, save it, share it, load it, score candidate movements with it:

>>> import torchmove as tm
>>> demos = tm.data.synthetic("hand_raise", n=50)
>>> prim = tm.MovementPrimitive.learn(demos, tm.robots.load("human_arm"), n_states=5)
>>> prim.log_likelihood(demos.to_tensor()[:3], tm.robots.load("humanoid2"))   # (3,)
>>> prim.save("hand_raise.tmp"); prim2 = tm.MovementPrimitive.load("hand_raise.tmp")

File format (``save`` / ``load``): one ``torch.save`` file holding only a dict of plain data:
``{"format": "torchmove.MovementPrimitive", "format_version": 1, "metadata": <JSON text>,
"tensors": {name: tensor}, "checksum": <sha256 hex of the metadata text and every tensor's name, dtype,
shape and bytes>}``. It is read with ``torch.load(weights_only=True)``, which never executes code; a
foreign file, a file from a newer format version, or a file whose checksum does not match (modified or
corrupted) raises :class:`torchmove.errors.DataFormatError`. Round trips are bit-exact.

Format versions: 1 (torchmove 0.1); 2 adds the tensor ``demonstrations`` (N, M, J), the training
demonstrations resampled to M (radians), which :meth:`MovementPrimitive.retarget` needs. Version-1 files
load (``demonstrations`` is then None).

Untrusted files: ``load`` checks every size the metadata states against the shape of a tensor the file
holds *before* building anything from it (a file cannot make it allocate more than it holds), and refuses
internally inconsistent files with the field named: NaN/inf parameters, transition rows or start
probabilities that do not sum to 1, covariances that are not symmetric positive definite, non-finite or
negative weight bounds (``projection_max_``), demonstrations of the wrong shape. The checksum is an
*unkeyed* SHA-256: it detects accidental corruption (truncation, bit flips, a partial copy), but anyone
who edits a file can recompute it, so it is no authentication: it does not tell who wrote a file nor that
it was not tampered with. ``torch.load(weights_only=True)`` keeps a file from running code; a malicious
file can still hold a wrong (but consistent) model. Share primitive files over channels you trust, or
sign them separately.
"""
from __future__ import annotations

import hashlib
import inspect
import json
import math
import pickle
from numbers import Integral, Real
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .basis import FORMAT as BASIS_FORMAT
from .basis import FORMAT_VERSION as BASIS_FORMAT_VERSION
from . import defaults
from .basis import PCABasis
from .errors import (DataFormatError, IncompatibleError, ParameterError, ShapeError, require_finite)

__all__ = ["MovementPrimitive", "FORMAT", "FORMAT_VERSION"]

FORMAT = "torchmove.MovementPrimitive"
FORMAT_VERSION = 2
MAX_M = 2000   # time samples per movement: the basis fit holds (M, M) matrices


def _as_path(path: Any, name: str) -> Path:
    if isinstance(path, bytes):
        path = path.decode(errors="replace")
    if not isinstance(path, (str, Path)) or str(path) == "":
        raise ParameterError(f"{name} is {path!r}; expected a file name (str or pathlib.Path)")
    return Path(path)


def _load_robot(robot: Any):
    if isinstance(robot, str):
        from . import robots
        return robots.load(robot)
    if not (hasattr(robot, "joint_names") and hasattr(robot, "task_features")):
        raise IncompatibleError(f"demonstrator/robot is {type(robot).__name__}; expected a torchmove.Robot "
                                f"(or a bundled robot's name such as 'human_arm')")
    return robot


def _robot_record(robot: Any) -> dict[str, Any]:
    """A JSON-able description of the demonstrator (its URDF dict when the Robot provides one)."""
    rec: dict[str, Any] = {"name": getattr(robot, "name", None),
                           "joint_names": list(getattr(robot, "joint_names", []))}
    to_dict = getattr(robot, "to_dict", None)
    if callable(to_dict):
        try:
            d = to_dict()
            json.dumps(d)
            rec["robot"] = d
        except Exception:  # noqa: BLE001 - optional: a robot we cannot serialise is stored by name only
            pass
    return rec


def _robot_from_record(rec: dict[str, Any] | None):
    if not rec:
        return None
    try:
        from .kinematics import Robot
        if "robot" in rec and hasattr(Robot, "from_dict"):
            return Robot.from_dict(rec["robot"])
        from . import robots
        if rec.get("name") in robots.names():
            r = robots.load(rec["name"])
            if list(r.joint_names) == list(rec.get("joint_names", [])):
                return r
    except Exception as exc:  # noqa: BLE001 - the demonstrator is optional metadata: warn, keep loading
        import warnings

        warnings.warn(f"the primitive's demonstrator robot {rec.get('name')!r} could not be rebuilt ({exc}); "
                      f"pass a robot to log_likelihood explicitly", RuntimeWarning, stacklevel=3)
        return None
    return None


def _tensor_bytes(t: torch.Tensor) -> bytes:
    t = t.detach().cpu().contiguous().reshape(-1)
    if t.dtype == torch.bool:
        t = t.to(torch.uint8)
    return t.view(torch.uint8).numpy().tobytes()


def _checksum(metadata_text: str, tensors: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    h.update(FORMAT.encode())
    h.update(metadata_text.encode("utf-8"))
    for k in sorted(tensors):
        t = tensors[k]
        h.update(f"\0{k}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        h.update(_tensor_bytes(t))
    return h.hexdigest()


def _split_hmm_kwargs(hmm_cls, hmm_kwargs: dict[str, Any] | None) -> tuple[dict, dict]:
    hmm_kwargs = dict(hmm_kwargs or {})
    ctor = set(inspect.signature(hmm_cls.__init__).parameters) - {"self", "n_states", "n_features",
                                                                   "topology", "dtype", "device"}
    fit = set(inspect.signature(hmm_cls.fit).parameters) - {"self", "obs", "lengths", "progress"}
    c, f, bad = {}, {}, []
    for k, v in hmm_kwargs.items():
        if k in ctor:
            c[k] = v
        elif k in fit:
            f[k] = v
        else:
            bad.append(k)
    if bad:
        raise ParameterError(f"hmm_kwargs has unknown keys {bad}; expected GaussianHMM constructor arguments "
                             f"{sorted(ctor)} or fit arguments {sorted(fit)}")
    return c, f


def _fit_basis_at_least(q: torch.Tensor, variance: float, min_components: int, degree: Any,
                        fit_tol: float) -> PCABasis:
    """PCABasis of q (N, M, J) keeping per joint ``max(min_components, p_j(variance))`` components.

    PCABasis.fit keeps either a variance-selected count per joint or one fixed count for all; this takes
    the per-joint counts of the first (degree 0: the counts do not depend on the degree), fits with the
    largest needed count, and masks each joint's slots beyond its own need (masked slots are zero and
    bounded to [0, 0], PCABasis's convention for unused slots).
    """
    n, m, _ = q.shape
    p_var = PCABasis.fit(q, variance=variance, degree=0).n_components_per_joint_
    cap = min(n - 1, m)
    need = torch.clamp(p_var.clamp_min(min_components), max=cap)
    need = torch.where(p_var == 0, torch.zeros_like(need), need)   # constant joints keep none
    p = max(int(need.max()), 1)
    basis = PCABasis.fit(q, n_components=p, degree=degree, fit_tol=fit_tol)
    keep = torch.arange(p, device=need.device)[None, :] < need[:, None]          # (J, p)
    if bool((basis.component_mask & ~keep).any()):
        st = basis.to_dict()
        t = st["tensors"]
        mask = t["component_mask"] & keep.to(t["component_mask"].device)
        mf = mask.to(t["component_coef_"].dtype)
        t["component_mask"] = mask
        t["component_coef_"] = t["component_coef_"] * mf
        t["eigenvectors_"] = t["eigenvectors_"] * mf[:, None, :]
        t["explained_variance_ratio_"] = t["explained_variance_ratio_"] * mf
        t["projection_max_"] = t["projection_max_"] * mf
        t["fit_error_"] = torch.cat([t["fit_error_"][:, :1], t["fit_error_"][:, 1:] * mf], -1)
        t["n_components_per_joint_"] = mask.sum(-1).to(torch.int64)
        st["metadata"] = {**st["metadata"], "variance": float(variance), "min_components": int(min_components)}
        basis = PCABasis.from_dict(st)
    return basis


def _bad(where: str, field: str, what: str) -> DataFormatError:
    return DataFormatError(f"{where!r}: field {field} {what}; refusing to load the primitive file")


def _int_field(md: dict, key: str, where: str, field: str, lo: int = 1) -> int:
    v = md.get(key) if isinstance(md, dict) else None
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise _bad(where, field, f"is {v!r}; expected an integer >= {lo}")
    return v


def _validate_payload(md: Any, tensors: dict[str, torch.Tensor], where: str) -> None:
    """Check a primitive file's metadata against its tensors, and the tensors' own consistency, before
    anything is built (allocated) from the metadata: every size the metadata states must be the shape of a
    tensor the file holds, so no size is larger than what the file holds."""
    if not isinstance(md, dict):
        raise _bad(where, "metadata", f"is {type(md).__name__}; expected a JSON object")
    names = md.get("joint_names")
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names) \
            or len(set(names)) != len(names):
        raise _bad(where, "metadata.joint_names", "is not a non-empty list of distinct joint names")
    J = len(names)
    M = _int_field(md, "M", where, "metadata.M", 2)
    dur = md.get("duration")
    if isinstance(dur, bool) or not isinstance(dur, (int, float)) or not math.isfinite(dur) or dur <= 0:
        raise _bad(where, "metadata.duration", f"is {dur!r}; expected a positive finite number of seconds")
    hc = md.get("hmm")
    if not isinstance(hc, dict):
        raise _bad(where, "metadata.hmm", "is missing; expected the HMM's configuration")
    K = _int_field(hc, "n_states", where, "metadata.hmm.n_states")
    D = _int_field(hc, "n_features", where, "metadata.hmm.n_features")
    Mx = _int_field(hc, "n_mix", where, "metadata.hmm.n_mix") if "n_mix" in hc else 1
    ctype = hc.get("covariance_type", "full")
    if ctype not in ("full", "diag"):
        raise _bad(where, "metadata.hmm.covariance_type", f"is {ctype!r}; expected 'full' or 'diag'")
    lead = (K,) if Mx == 1 else (K, Mx)
    expect = {"hmm.log_startprob": (K,), "hmm.log_transmat": (K, K), "hmm.means": lead + (D,),
              "hmm.covars": lead + ((D, D) if ctype == "full" else (D,)), "hmm.log_weights": (K, Mx),
              "hmm.transmat_mask": (K, K), "hmm.startprob_mask": (K,), "basis.mean_": (M, J),
              "mean_log_likelihood": ()}
    if isinstance(hc.get("topology"), dict):
        expect["hmm_topology"] = (K, K)
    for k, shape in expect.items():
        if k not in tensors:
            raise _bad(where, f"tensors.{k}", "is missing")
        if tuple(tensors[k].shape) != shape:
            raise _bad(where, f"tensors.{k}", f"has shape {tuple(tensors[k].shape)}; the metadata "
                                               f"(n_states={K}, n_features={D}, n_mix={Mx}, M={M}, J={J}) "
                                               f"expects {shape}")
    if "demonstrations" in tensors:
        t = tensors["demonstrations"]
        if t.dim() != 3 or tuple(t.shape[1:]) != (M, J) or t.shape[0] < 1:
            raise _bad(where, "tensors.demonstrations", f"has shape {tuple(t.shape)}; expected (N, {M}, {J}) "
                                                        f"from the metadata")
    bmd = (md.get("basis") or {}).get("metadata") if isinstance(md.get("basis"), dict) else None
    if not isinstance(bmd, dict):
        raise _bad(where, "metadata.basis", "is missing; expected the PCA basis description")
    for key, want in (("n_joints", J), ("M", M)):
        if bmd.get(key) != want:
            raise _bad(where, f"metadata.basis.metadata.{key}", f"is {bmd.get(key)!r}; expected {want}")
    tl = tensors.get("training_log_likelihood")
    if tl is None or tl.dim() != 1:
        raise _bad(where, "tensors.training_log_likelihood", "is missing or not 1-D")
    for k, t in tensors.items():
        if k in ("hmm.transmat_mask", "hmm.startprob_mask", "basis.component_mask", "hmm_topology",
                 "basis.n_components_per_joint_"):
            continue
        if not t.is_floating_point():
            raise _bad(where, f"tensors.{k}", f"has dtype {t.dtype}; expected floating point")
        if k in ("hmm.log_startprob", "hmm.log_transmat", "hmm.log_weights"):
            if bool(torch.isnan(t).any()) or bool((t == float("inf")).any()):
                raise _bad(where, f"tensors.{k}", "holds NaN or +inf; expected log-probabilities")
        elif k == "mean_log_likelihood":
            if bool(torch.isinf(t).any()):
                raise _bad(where, f"tensors.{k}", "is infinite")
        elif not bool(torch.isfinite(t).all()):
            raise _bad(where, f"tensors.{k}", "holds NaN or inf; expected finite values")
    for k in ("hmm.transmat_mask", "hmm.startprob_mask"):
        if tensors[k].dtype != torch.bool:
            raise _bad(where, f"tensors.{k}", f"has dtype {tensors[k].dtype}; expected bool")
    tol = 1e-6
    A = tensors["hmm.log_transmat"].to(torch.float64).exp() * tensors["hmm.transmat_mask"]
    if bool(((A.sum(-1) - 1).abs() > tol).any()):
        raise _bad(where, "tensors.hmm.log_transmat", f"has rows summing to "
                                                      f"{[round(float(x), 6) for x in A.sum(-1)]}; expected "
                                                      f"a stochastic matrix (rows sum to 1)")
    p0 = tensors["hmm.log_startprob"].to(torch.float64).exp() * tensors["hmm.startprob_mask"]
    if abs(float(p0.sum()) - 1) > tol:
        raise _bad(where, "tensors.hmm.log_startprob", f"sums to {float(p0.sum()):.6g}; expected 1")
    w = tensors["hmm.log_weights"].to(torch.float64).exp()
    if bool(((w.sum(-1) - 1).abs() > tol).any()):
        raise _bad(where, "tensors.hmm.log_weights", "rows do not sum to 1; expected mixture weights")
    C = tensors["hmm.covars"].to(torch.float64)
    if ctype == "full":
        Cf = C.reshape(-1, D, D)
        if float((Cf - Cf.transpose(-1, -2)).abs().max()) > 1e-8 * max(float(Cf.abs().max()), 1e-300):
            raise _bad(where, "tensors.hmm.covars", "are not symmetric; expected covariance matrices")
        _, info = torch.linalg.cholesky_ex(Cf)
        if bool((info != 0).any()):
            raise _bad(where, "tensors.hmm.covars", f"component {int((info != 0).nonzero()[0, 0])} is not "
                                                    f"positive definite; expected covariance matrices")
    elif bool((C <= 0).any()):
        raise _bad(where, "tensors.hmm.covars", "hold a non-positive variance")
    pm = tensors.get("basis.projection_max_")
    if pm is not None and bool((pm < 0).any()):
        raise _bad(where, "tensors.basis.projection_max_", "is negative; expected weight bounds >= 0")


def _rotated_hmm(hmm: nn.Module, R: torch.Tensor) -> nn.Module:
    """A copy of ``hmm`` scoring features of a frame rotated by R (x_source = R x_robot, per 3-vector block):
    means ``R^T mu``, covariances ``R^T S R`` (block-diagonal R over position and velocity). A Gaussian's
    density is invariant under the rotation (det R = 1), so every likelihood is unchanged."""
    import copy

    new = copy.deepcopy(hmm)
    if bool((R == torch.eye(3, dtype=R.dtype)).all()):
        return new
    D = hmm.n_features
    if D % 3:
        raise IncompatibleError(f"the HMM has {D} features; a frame rotation needs 3-vector blocks")
    Rb = torch.block_diag(*([R] * (D // 3))).to(hmm.dtype)
    if getattr(hmm, "covariance_type", "full") == "diag" and bool(((Rb != 0).sum(0) > 1).any()):
        raise ParameterError("base_rotation is not an axis permutation, so a 'diag' covariance HMM cannot be "
                             "expressed in the robot's frame; use covariance_type='full'")
    new.means_ = hmm.means_ @ Rb
    new.covars_ = Rb.T @ hmm.covars_ @ Rb
    new.requires_grad_(False)
    return new


class MovementPrimitive(nn.Module):
    """A learned movement class: joint-space :class:`PCABasis` + task-space :class:`GaussianHMM`.

    Attributes:
        basis (PCABasis), hmm (GaussianHMM), joint_names (list[str]), M (training instants),
        duration (seconds of a movement; the time scale of the HMM's velocity features),
        training_log_likelihood ((N,) log-likelihood of each training demonstration),
        mean_log_likelihood (0-d: log-likelihood of the mean demonstration, i.e. of the task features of
        the joint-space mean trajectory ``basis.mean_``; ``summary()`` also gives the log-likelihood of
        the mean of the observation sequences), demonstrator (Robot or None),
        demonstrator_name (str or None), info (dict: JSON-able learning settings and summary).

    The HMM of a primitive is a trained, fixed model: its parameters are frozen (``requires_grad=False``)
    so that scores and losses built on :meth:`log_likelihood` differentiate only with respect to the
    trajectories (and twice as fast). Call ``primitive.hmm.requires_grad_(True)`` to fine-tune it.
    """

    def __init__(self, basis: PCABasis, hmm: nn.Module, joint_names: list[str], M: int, duration: float = 1.0,
                 *, training_log_likelihood: torch.Tensor | None = None,
                 mean_log_likelihood: torch.Tensor | None = None, demonstrator: Any = None,
                 demonstrator_record: dict[str, Any] | None = None, info: dict[str, Any] | None = None,
                 hmm_config: dict[str, Any] | None = None, demonstrations: torch.Tensor | None = None):
        super().__init__()
        self.basis = basis
        self.hmm = hmm
        hmm.requires_grad_(False)
        self.joint_names = list(joint_names)
        self.M = int(M)
        self.duration = float(duration)
        if basis.n_joints != len(self.joint_names) or basis.M != self.M:
            raise IncompatibleError(f"basis has {basis.n_joints} joints and M={basis.M}; expected "
                                    f"{len(self.joint_names)} joints {self.joint_names} and M={self.M}")
        dt, dev = basis.dtype, basis.device
        self.register_buffer("training_log_likelihood", torch.zeros(0, dtype=dt, device=dev)
                             if training_log_likelihood is None else training_log_likelihood)
        self.register_buffer("mean_log_likelihood", torch.tensor(float("nan"), dtype=dt, device=dev)
                             if mean_log_likelihood is None else mean_log_likelihood)
        if demonstrations is not None:
            if not isinstance(demonstrations, torch.Tensor) or demonstrations.dim() != 3 or tuple(
                    demonstrations.shape[1:]) != (self.M, len(self.joint_names)) or demonstrations.shape[0] < 1:
                raise ShapeError(f"demonstrations have shape {tuple(getattr(demonstrations, 'shape', ()))}; "
                                 f"expected (N, M={self.M}, J={len(self.joint_names)})")
        self.register_buffer("demonstrations", demonstrations)
        self.demonstrator = demonstrator
        self.demonstrator_record = dict(demonstrator_record or {})
        self.info = dict(info or {})
        self.hmm_config = dict(hmm_config or {})

    # ------------------------------------------------------------------ learning
    @classmethod
    def learn(cls, demos: Any, demonstrator: Any, n_states: int | None = None, topology: Any = "left-right",
              variance: float | None = None, M: int | None = None, hmm_kwargs: dict[str, Any] | None = None, *,
              n_components: int | None = None, min_components: int | None = None, degree: int | str = "auto",
              fit_tol: float = 1e-3, duration: float | None = None,
              progress: bool = False) -> "MovementPrimitive":
        """Learn a primitive from demonstrations (paper Sec. II and III-A).

        The defaults are :mod:`torchmove.defaults` (the paper's, shared with the CLI and the demo): with no
        component count every joint keeps ``max(min_components, p_j)`` components, ``min_components =
        defaults.N_COMPONENTS = 4`` and ``p_j`` the smallest count whose eigenvalues explain ``variance``
        (eq. 2, ``defaults.VARIANCE = 0.8``) of joint j's variance. The paper's case studies keep four
        components per joint; the 1-2 that the 80 % threshold alone keeps on smooth data give a weight box
        that rarely reaches new boundary values (generation then ends away from the requested goal).
        Counts are capped by what the data support (N - 1 demonstrations, M samples, the joint's rank;
        a constant joint keeps none).

        Args:
            demos: :class:`torchmove.data.Demonstrations`, or an (N, M_i, J) tensor/array or a list of
                (M_i, J) executions (joint names are then the demonstrator's, duration ``duration`` or 1 s).
            demonstrator: the :class:`torchmove.Robot` that performed the demonstrations (or a bundled
                robot's name); its forward kinematics gives the HMM's task-space features.
            n_states: HMM states; None = ``defaults.N_STATES_BY_MOVEMENT`` for a movement whose
                ``demos.metadata["kind"]`` it names (5 for hand raising, 7 for the figure "3", the paper's
                choices), else ``defaults.N_STATES`` (5).
            topology: HMM topology ("left-right", "ergodic", ... as GaussianHMM accepts).
            variance: PCA threshold of eq. (2) in (0, 1]; None = ``defaults.VARIANCE`` (ignored when
                ``n_components`` is given).
            M: number of time samples the demonstrations are resampled to (>= 3); None = ``defaults.M``.
            hmm_kwargs: GaussianHMM constructor arguments (covariance_type, n_mix, min_covar, ...) and/or
                fit arguments (n_iter, tol, init, n_init, ...), told apart by name.
            n_components: a fixed number of components for every joint (then ``variance`` and
                ``min_components`` are not used), passed to :meth:`PCABasis.fit`.
            min_components: the least number of components per joint when ``n_components`` is None
                (default ``defaults.N_COMPONENTS``); 1 keeps exactly what the variance threshold asks.
            degree, fit_tol: passed to :meth:`PCABasis.fit`.
            duration: seconds per movement when ``demos`` is not a Demonstrations (default 1.0); for a
                Demonstrations it must be None or equal to ``demos.duration``.
            progress: show EM progress.

        Raises:
            IncompatibleError: the demonstrations' joint names differ from the demonstrator's.
            ShapeError / NonFiniteError / ParameterError: bad demonstrations or settings (see PCABasis.fit
                and Demonstrations).
        """
        from .data import Demonstrations
        from .hmm import GaussianHMM

        robot = _load_robot(demonstrator)
        if M is None:
            M = defaults.M
        if n_states is None:
            kind = getattr(demos, "metadata", None) or {}
            kind = kind.get("kind") if isinstance(kind, dict) else None
            n_states = defaults.N_STATES_BY_MOVEMENT.get(kind, defaults.N_STATES) if isinstance(kind, str) \
                else defaults.N_STATES
        if variance is None:
            variance = defaults.VARIANCE
        if min_components is None:
            min_components = defaults.N_COMPONENTS
        if isinstance(min_components, bool) or not isinstance(min_components, Integral) or min_components < 1:
            raise ParameterError(f"min_components is {min_components!r}; expected an integer >= 1")
        if isinstance(M, bool) or not isinstance(M, Integral) or not 3 <= M <= MAX_M:
            raise ParameterError(f"M is {M!r}; expected an integer in [3, {MAX_M}] (time samples per demonstration; "
                                 f"the paper uses 100)")
        M = int(M)
        if isinstance(n_states, bool) or not isinstance(n_states, Integral) or not 1 <= n_states <= M:
            raise ParameterError(f"n_states is {n_states!r}; expected an integer in [1, M={M}]")
        if duration is not None and (isinstance(duration, bool) or not isinstance(duration, Real)
                                     or not math.isfinite(float(duration)) or float(duration) <= 0):
            raise ParameterError(f"duration is {duration!r}; expected a positive number of seconds or None")
        if isinstance(demos, Demonstrations):
            if duration is not None and float(duration) != demos.duration:
                raise IncompatibleError(f"duration={duration} differs from the demonstrations' duration "
                                        f"{demos.duration}; pass duration=None or rebuild the Demonstrations")
        else:
            if isinstance(demos, torch.Tensor) and demos.dim() == 3 and demos.shape[-1] != len(robot.joint_names):
                raise IncompatibleError(
                    f"demonstrations have {demos.shape[-1]} joints; the demonstrator "
                    f"{getattr(robot, 'name', '?')!r} has {len(robot.joint_names)} joints {list(robot.joint_names)}")
            demos = Demonstrations(demos, list(robot.joint_names), duration=1.0 if duration is None else duration)
        if list(demos.joint_names) != list(robot.joint_names):
            raise IncompatibleError(
                f"demonstration joints {list(demos.joint_names)} do not match the demonstrator "
                f"{getattr(robot, 'name', '?')!r} joints {list(robot.joint_names)}; expected the same names in "
                f"the same order")
        if demos.is_ragged or demos.M != M:
            demos = demos.resample(M)
        q = demos.to_tensor(torch.float64)
        if n_components is None:
            basis = _fit_basis_at_least(q, variance, int(min_components), degree, fit_tol)
        else:
            basis = PCABasis.fit(q, variance=variance, n_components=n_components, degree=degree, fit_tol=fit_tol)
        dur = float(demos.duration)
        feats = robot.task_features(q, dur).to(torch.float64)
        require_finite(feats, "task features of the demonstrations")
        ctor, fitkw = _split_hmm_kwargs(GaussianHMM, hmm_kwargs)
        if isinstance(topology, torch.Tensor):
            topo_cfg: Any = {"tensor": True}
        else:
            topo_cfg = topology
        hmm = GaussianHMM(int(n_states), feats.shape[-1], topology=topology, dtype=torch.float64,
                          device=q.device, **ctor)
        hmm.fit(feats, progress=progress, **fitkw)
        with torch.no_grad():
            train_ll = hmm.log_prob(feats)
            mean_feats = robot.task_features(basis.mean_.to(torch.float64), dur).to(torch.float64)
            mean_ll = hmm.log_prob(mean_feats)
            mean_obs_ll = float(hmm.log_prob(feats.mean(0)))
        info = {
            "n_demonstrations": int(q.shape[0]), "variance": variance, "n_components": n_components,
            "min_components": None if n_components is not None else int(min_components),
            "degree": degree, "fit_tol": float(fit_tol), "n_states": int(n_states),
            "mean_observation_log_likelihood": mean_obs_ll,
            "hmm_kwargs": {k: v for k, v in (hmm_kwargs or {}).items()
                           if isinstance(v, (int, float, str, bool, type(None)))},
        }
        hmm_config = {"n_states": int(n_states), "n_features": int(feats.shape[-1]), "topology": topo_cfg,
                      **{k: hmm.config().get(k, v) for k, v in ctor.items()}}   # JSON values (per-feature floors as lists)
        prim = cls(basis, hmm, list(robot.joint_names), M, dur, training_log_likelihood=train_ll.detach(),
                   mean_log_likelihood=mean_ll.detach(), demonstrator=robot,
                   demonstrator_record=_robot_record(robot), info=info, hmm_config=hmm_config,
                   demonstrations=q.detach().clone())
        if isinstance(topology, torch.Tensor):
            prim._topology_tensor = topology.detach().clone()
        return prim

    def to(self, *args, **kwargs) -> "MovementPrimitive":
        """nn.Module.to; also moves the demonstrator robot (if any) to the new dtype/device.
        Only float32 and float64 are supported (the HMM's Cholesky factors need them)."""
        try:
            device, dtype, _, _ = torch._C._nn._parse_to(*args, **kwargs)
        except (TypeError, RuntimeError) as exc:
            raise ParameterError(f"MovementPrimitive.to{args!r}: {exc}; expected a device such as 'cpu' and/or "
                                 f"torch.float32 / torch.float64") from exc
        if dtype is not None and dtype not in (torch.float32, torch.float64):
            raise ParameterError(f"MovementPrimitive.to: dtype {dtype} is not supported; expected torch.float32 or "
                                 f"torch.float64")
        if device is not None and device.type == "cuda" and not torch.cuda.is_available():
            raise IncompatibleError(f"MovementPrimitive.to: device {str(device)!r}, but this torch build has no "
                                    f"usable CUDA device; expected 'cpu'")
        out = super().to(*args, **kwargs)
        if self.demonstrator is not None and (device is not None or dtype is not None):
            self.demonstrator = self.demonstrator.to(
                dtype=dtype if dtype is not None and dtype.is_floating_point else None, device=device)
        return out

    # ------------------------------------------------------------------ properties
    @property
    def dtype(self) -> torch.dtype:
        return self.basis.dtype

    @property
    def device(self) -> torch.device:
        return self.basis.device

    @property
    def demonstrator_name(self) -> str | None:
        return self.demonstrator_record.get("name")

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    def summary(self) -> dict[str, Any]:
        """Training summary: N, the mean demonstration's log-likelihood, training mean/max/min and the
        indices of the most and least likely training demonstrations."""
        ll = self.training_log_likelihood
        out: dict[str, Any] = {"n_demonstrations": int(ll.numel()),
                               "mean_demonstration_log_likelihood": float(self.mean_log_likelihood)}
        if ll.numel():
            out.update(training_mean=float(ll.mean()), training_max=float(ll.max()),
                       training_min=float(ll.min()), most_likely=int(ll.argmax()),
                       least_likely=int(ll.argmin()))
        if "mean_observation_log_likelihood" in self.info:
            out["mean_observation_log_likelihood"] = self.info["mean_observation_log_likelihood"]
        out.update(n_components=self.basis.n_components, degree=self.basis.degree,
                   explained_variance=[float(x) for x in self.basis.explained_variance_ratio_.sum(-1)])
        return out

    def extra_repr(self) -> str:
        return (f"joints={self.joint_names}, M={self.M}, duration={self.duration}, "
                f"demonstrator={self.demonstrator_name!r}")

    # ------------------------------------------------------------------ scoring
    def _check(self, q: Any, robot: Any):
        robot = self.demonstrator if robot is None else _load_robot(robot)
        if robot is None:
            raise ParameterError("no robot given and the primitive has no demonstrator; pass robot=")
        names = list(robot.joint_names)
        if names != self.joint_names:
            raise IncompatibleError(f"robot {getattr(robot, 'name', '?')!r} joints {names} do not match the "
                                    f"primitive's joints {self.joint_names}; expected the same names in the "
                                    f"same order")
        if not isinstance(q, torch.Tensor):
            try:
                q = torch.as_tensor(q, dtype=self.dtype, device=self.device)
            except (TypeError, ValueError, RuntimeError) as exc:
                raise ShapeError(f"q could not be read as joint trajectories ({exc}); expected (..., {self.M}, "
                                 f"{self.n_joints}) joint values (rad)") from exc
        if q.dim() < 2 or tuple(q.shape[-2:]) != (self.M, self.n_joints):
            raise ShapeError(f"q has shape {tuple(q.shape)}; expected (..., {self.M}, {self.n_joints}) = "
                             f"(..., M time samples, joints): resample to the primitive's M={self.M}")
        require_finite(q.detach(), "q")
        return q, robot

    def features(self, q: Any, robot: Any = None) -> torch.Tensor:
        """Task-space features (..., M, 6) of joint trajectories q (..., M, J) on ``robot``
        (default: the demonstrator): ``robot.task_features(q, self.duration)``. Differentiable."""
        q, robot = self._check(q, robot)
        return robot.task_features(q, self.duration)

    def log_likelihood(self, q: Any, robot: Any = None) -> torch.Tensor:
        """Naturalness score: ``hmm.log_prob(robot.task_features(q, duration))`` -> (...,).

        q (..., M, J) joint trajectories (radians) at the M training instants; ``robot`` any Robot with
        the primitive's joint names (default: the demonstrator). Differentiable w.r.t. q.
        """
        from .generation.objective import log_likelihood   # the one naturalness objective

        q, robot = self._check(q, robot)
        return log_likelihood(self.hmm, robot, q, self.duration)

    def cross_validated_log_likelihood(self) -> torch.Tensor:
        """(N,) each stored training demonstration's log-likelihood under the HMM refitted without it
        (:func:`torchmove.prior.cross_validated_log_likelihood`): the range a new demonstration of the same
        movement is comparable with (``training_log_likelihood`` is in-sample, hence optimistic).
        Computed on first use (N HMM fits with the primitive's EM settings) and kept for this object.

        Raises:
            ParameterError: the primitive stores fewer than 3 training demonstrations.
        """
        cached = getattr(self, "_cv_log_likelihood", None)
        if cached is None:
            from .prior import cross_validated_log_likelihood

            if self.demonstrations is None:
                raise ParameterError("the primitive stores no training demonstrations (a format-1 file?), so "
                                     "its cross-validated scores cannot be computed; expected a primitive "
                                     "made by MovementPrimitive.learn")
            cached = cross_validated_log_likelihood(self, self.demonstrator).to(self.dtype)
            self._cv_log_likelihood = cached
        return cached

    def typicality(self, q: Any, robot: Any = None) -> torch.Tensor:
        """How typical of the demonstrations trajectories q (..., M, J) are: conformal p-values (...,) of
        their log-likelihood against :meth:`cross_validated_log_likelihood`
        (:func:`torchmove.typicality.conformal_p_value`). A typical movement gets ``p <= alpha`` with
        probability <= alpha; the smallest value is ``1 / (N + 1)`` (below every training take). Useful to
        flag generated or recorded movements outside the human range (e.g. ``p <= 0.1``) with a known
        error rate. Not differentiable (a rank); use :meth:`log_likelihood` as a loss."""
        from .typicality import conformal_p_value

        with torch.no_grad():
            ll = self.log_likelihood(q, robot)
        return conformal_p_value(ll, self.cross_validated_log_likelihood().to(ll.device))

    def weight_prior(self, shrinkage: float = 0.2, eps: float = 1e-4):
        """The demonstrations' weight distribution (:func:`torchmove.prior.weight_prior` of the stored
        training demonstrations on this primitive's basis), for ``generate(..., prior=...)``.

        Raises:
            IncompatibleError: the primitive stores no demonstrations (a format-1 file) or fewer than 2.
        """
        from .prior import weight_prior

        if self.demonstrations is None or self.demonstrations.shape[0] < 2:
            raise IncompatibleError("this primitive stores fewer than 2 training demonstrations (a format-1 "
                                    "file?); build the prior with torchmove.prior.weight_prior(basis, demos)")
        return weight_prior(self.basis, self.demonstrations, shrinkage=shrinkage, eps=eps)

    @property
    def hmm_dtype(self) -> torch.dtype:
        for t in list(self.hmm.parameters()) + list(self.hmm.buffers()):
            if t.is_floating_point():
                return t.dtype
        return self.dtype

    # ------------------------------------------------------------------ retargeting
    def retarget(self, robot: Any, correspondence: Any = None, wrist_posture: dict[str, float] | None = None, *,
                 base_rotation: Any = None, direction_weight: float = 0.1,
                 continuity: float = 0.1, limit_tol: float = 0.02) -> "MovementPrimitive":
        """A primitive for ``robot``'s own joints (any arm: other joint order, conventions, limits, wrists).

        The training demonstrations (kept in the primitive) are carried into ``robot``'s joint space by
        :func:`torchmove.retarget.retarget_trajectories` (posture matching: the same normalised hand path as
        far as the robot's limits allow, and the same upper-arm and forearm directions; continuous in time;
        the joints that do not move the wrist centre held at ``wrist_posture``), or by an explicit
        ``correspondence`` ``{demonstrator joint: (robot joint, sign, offset)}``; the joint-space basis is
        learned from them with the component rule this primitive was learned with; the task-space HMM is
        this one, unchanged (expressed in the robot's base frame when ``base_rotation`` (3, 3), robot base ->
        demonstrator base, is not the identity: rotated means and covariances, the same likelihoods).

        ``continuity`` weighs the squared joint steps between instants against the posture match (see
        :func:`~torchmove.retarget.retarget_trajectories`): near the robot's own shoulder singularities or
        its limits a humanlike posture can ask for a near-instant flip of a joint, which no few-component
        basis represents. Where the limits bind over a stretch, the clipped demonstrations have kinks that
        few components overshoot, and a request on such a stretch may have no weights meeting the limits;
        so while some demonstration's own request (its start and goal) has none (the exact LP of
        :mod:`torchmove.generation.feasible`), the overshooting joint sides are held a little inside their
        limits and the demonstrations solved again (:func:`torchmove.retarget.fit_within_limits`). The
        basis keeps at least the component count of this primitive's rule, and more (the same count for
        every moving joint, up to N - 1) until every retargeted demonstration projected onto it stays
        within the robot's limits to ``limit_tol`` rad; the count reached, the remaining overshoot and the
        margins are in ``info["retarget"]``.

        Returns a new primitive whose ``demonstrator`` is ``robot``, whose ``demonstrations`` are the
        retargeted ones, whose ``training_log_likelihood`` is this primitive's (the HMM's training range)
        and whose ``info["retarget"]`` records the source, settings, the hand-path error (fraction of the
        reach) and the retargeted demonstrations' own log-likelihoods ("replay").

        Raises:
            IncompatibleError: the primitive keeps no demonstrations (a format-1 file) or no demonstrator.
            ParameterError / IncompatibleError: bad correspondence, wrist posture or rotation.
        """
        from . import retarget as rt

        dst = _load_robot(robot)
        if self.demonstrations is None:
            raise IncompatibleError("this primitive keeps no training demonstrations (a file of format "
                                    "version 1); learn it again with this torchmove to retarget it")
        if self.demonstrator is None:
            raise IncompatibleError("this primitive has no demonstrator robot to carry its demonstrations from")
        R = rt._check_rotation(base_rotation)
        q_src = self.demonstrations.to(torch.float64)
        q = rt.retarget_trajectories(q_src, self.demonstrator.to(torch.float64), dst, correspondence=correspondence,
                                     wrist_posture=wrist_posture, base_rotation=R,
                                     direction_weight=direction_weight, continuity=continuity)
        if isinstance(limit_tol, bool) or not isinstance(limit_tol, (int, float)) or not limit_tol >= 0 \
                or not math.isfinite(float(limit_tol)):
            raise ParameterError(f"limit_tol is {limit_tol!r}; expected a finite number >= 0 (rad)")
        info = dict(self.info)
        lim = dst.joint_limits.to(torch.float64)

        def fit(k, q):
            if info.get("n_components") is not None:
                return PCABasis.fit(q, n_components=min(max(int(info["n_components"]), k), q.shape[0] - 1),
                                    degree=info.get("degree", "auto"), fit_tol=info.get("fit_tol", 1e-3))
            return _fit_basis_at_least(q, float(info.get("variance") or defaults.VARIANCE),
                                       max(int(info.get("min_components") or defaults.N_COMPONENTS), k),
                                       info.get("degree", "auto"), float(info.get("fit_tol", 1e-3)))

        def resolve(margin):
            return rt.retarget_trajectories(q_src, self.demonstrator.to(torch.float64), dst,
                                            correspondence=correspondence, wrist_posture=wrist_posture,
                                            base_rotation=R, direction_weight=direction_weight,
                                            continuity=continuity, limit_margin=margin, init=q)

        basis, q, over, margin, rounds = rt.fit_within_limits(q, fit, lim, float(limit_tol), resolve, q.shape[0] - 1)
        basis = basis.to(self.dtype)
        hmm = _rotated_hmm(self.hmm, R)
        hdt = self.hmm_dtype
        with torch.no_grad():
            feats = dst.task_features(q, self.duration).to(hdt)
            replay = hmm.log_prob(feats)
            mean_ll = hmm.log_prob(dst.task_features(basis.mean_.to(torch.float64), self.duration).to(hdt))
            err = rt.hand_error(q, dst, q_src, self.demonstrator.to(torch.float64), base_rotation=R)
        corr = None
        if correspondence is not None:
            corr = [[q_src_name, dn, s_, o_] for q_src_name, (dn, s_, o_) in
                    ((self.joint_names[a], (dst.joint_names[b], sg, of))
                     for a, b, sg, of in rt._parse_correspondence(correspondence, self.demonstrator, dst))]
        info["retarget"] = {
            "from": self.demonstrator_name, "from_joints": list(self.joint_names), "to": getattr(dst, "name", None),
            "base_rotation": R.tolist(), "correspondence": corr,
            "wrist_posture": {k: float(v) for k, v in (wrist_posture or {}).items()},
            "direction_weight": float(direction_weight), "continuity": float(continuity),
            "limit_tol": float(limit_tol), "n_components": int(basis.n_components),
            "projected_limit_overshoot": over, "limit_margin": margin.tolist(), "margin_rounds": int(rounds),
            "hand_error_median": float(err.median()), "hand_error_max": float(err.max()),
            "replay_log_likelihood": [float(v) for v in replay],
        }
        prim = type(self)(basis, hmm, list(dst.joint_names), self.M, self.duration,
                          training_log_likelihood=self.training_log_likelihood.detach().clone(),
                          mean_log_likelihood=mean_ll.detach().to(self.dtype), demonstrator=dst,
                          demonstrator_record=_robot_record(dst), info=info, hmm_config=dict(self.hmm_config),
                          demonstrations=q.to(self.dtype))
        topo = getattr(self, "_topology_tensor", None)
        if topo is not None:
            prim._topology_tensor = topo.clone()
        return prim

    # ------------------------------------------------------------------ persistence
    def _payload(self, format_version: int = FORMAT_VERSION) -> dict[str, Any]:
        tensors: dict[str, torch.Tensor] = {}
        bd = self.basis.to_dict()
        for k, v in bd["tensors"].items():
            tensors[f"basis.{k}"] = v.detach().cpu().clone()
        hmm_extra = {}
        for k, v in self.hmm.state_dict().items():
            if isinstance(v, torch.Tensor):
                tensors[f"hmm.{k}"] = v.detach().cpu().clone()
            else:
                hmm_extra[k] = v   # e.g. GaussianHMM's extra state (topology name, min_covar): JSON
        topo = getattr(self, "_topology_tensor", None)
        if topo is not None:
            tensors["hmm_topology"] = topo.detach().cpu().clone()
        tensors["training_log_likelihood"] = self.training_log_likelihood.detach().cpu().clone()
        tensors["mean_log_likelihood"] = self.mean_log_likelihood.detach().cpu().clone()
        if format_version >= 2 and self.demonstrations is not None:
            tensors["demonstrations"] = self.demonstrations.detach().cpu().clone()
        import torchmove
        metadata = {"joint_names": self.joint_names, "M": self.M, "duration": self.duration,
                    "basis": {"format": bd["format"], "format_version": bd["format_version"],
                              "metadata": bd["metadata"]},
                    "hmm": self.hmm_config, "hmm_extra_state": hmm_extra, "demonstrator": self.demonstrator_record, "info": self.info,
                    "torchmove_version": getattr(torchmove, "__version__", None)}
        try:
            text = json.dumps(metadata, sort_keys=True)
        except TypeError as exc:
            raise ParameterError(f"primitive metadata is not JSON-serialisable ({exc})") from exc
        return {"format": FORMAT, "format_version": int(format_version), "metadata": text, "tensors": tensors,
                "checksum": _checksum(text, tensors)}

    def save(self, path: str | Path) -> Path:
        """Write the primitive to one file (see the module docstring for the format); returns the path."""
        import os

        path = _as_path(path, "path")
        parent = path.parent if str(path.parent) else Path(".")
        if path.is_dir():
            raise ParameterError(f"path {str(path)!r} is a folder; expected a file name such as "
                                 f"{str(path / 'primitive.pt')!r}")
        if not parent.is_dir():
            raise ParameterError(f"path {str(path)!r}: the folder {str(parent)!r} does not exist; create it first")
        if not os.access(parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
            raise ParameterError(f"path {str(path)!r} is not writable (permissions of {str(parent)!r})")
        payload = self._payload()
        try:
            torch.save(payload, path)
        except OSError as exc:
            raise ParameterError(f"path {str(path)!r} could not be written: {exc}") from exc
        return path

    @classmethod
    def load(cls, path: str | Path, map_location: Any = None) -> "MovementPrimitive":
        """Read a file written by :meth:`save` without executing code.

        Raises:
            DataFormatError: missing / truncated / foreign file, newer format version, checksum mismatch.
        """
        path = _as_path(path, "path")
        if map_location is not None:
            try:
                dev = torch.device(map_location) if isinstance(map_location, (str, torch.device)) else None
            except RuntimeError as exc:
                raise ParameterError(f"map_location is {map_location!r}; expected a device such as 'cpu' or "
                                     f"'cuda' ({exc})") from exc
            if dev is None:
                raise ParameterError(f"map_location is {type(map_location).__name__}; expected a device name "
                                     f"or torch.device")
            if dev.type == "cuda" and not torch.cuda.is_available():
                raise IncompatibleError(f"map_location={map_location!r}, but this torch build has no usable CUDA "
                                        f"device; load with map_location='cpu' (the default)")
        if path.is_dir():
            raise DataFormatError(f"primitive file {str(path)!r} is a folder; expected a file written by "
                                  f"MovementPrimitive.save")
        if not path.is_file():
            raise DataFormatError(f"primitive file {str(path)!r} does not exist; expected a file written by "
                                  f"MovementPrimitive.save")
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as exc:
            raise DataFormatError(f"{str(path)!r} was refused: it holds objects other than tensors and plain "
                                  f"data, so it is not a torchmove primitive file ({str(exc)[:200]})") from exc
        except Exception as exc:  # noqa: BLE001 - any failure to unpickle means: not our file
            raise DataFormatError(f"{str(path)!r} is not a readable torchmove primitive file (truncated, "
                                  f"corrupted or another format): {type(exc).__name__}: {str(exc)[:200]}") from exc
        prim = cls._from_payload(payload, str(path))
        if map_location is not None:
            prim = prim.to(map_location)
        return prim

    @classmethod
    def _from_payload(cls, payload: Any, where: str = "payload") -> "MovementPrimitive":
        if not isinstance(payload, dict) or payload.get("format") != FORMAT:
            got = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
            raise DataFormatError(f"{where!r} is not a torchmove primitive file (format {got!r}); expected "
                                  f"format {FORMAT!r} written by MovementPrimitive.save")
        ver = payload.get("format_version")
        if isinstance(ver, bool) or not isinstance(ver, int) or ver < 1:
            raise DataFormatError(f"{where!r} has format_version {ver!r}; expected an integer >= 1")
        if ver > FORMAT_VERSION:
            raise DataFormatError(f"{where!r} has format_version {ver}, newer than this torchmove supports "
                                  f"({FORMAT_VERSION}); upgrade torchmove to load it")
        text, tensors, checksum = payload.get("metadata"), payload.get("tensors"), payload.get("checksum")
        if not isinstance(text, str) or not isinstance(tensors, dict) or not isinstance(checksum, str) or not all(
                isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in tensors.items()):
            raise DataFormatError(f"{where!r} lacks metadata (JSON text), tensors (dict of tensors) or checksum")
        if _checksum(text, tensors) != checksum:
            raise DataFormatError(f"{where!r} failed its checksum: the file was modified or corrupted after "
                                  f"it was saved; refusing to load it")
        try:
            md = json.loads(text)
        except (ValueError, RecursionError) as exc:
            raise _bad(where, "metadata", f"is not valid JSON ({exc})") from exc
        _validate_payload(md, tensors, where)
        try:
            basis_md = md["basis"]
            basis = PCABasis.from_dict({
                "format": basis_md.get("format", BASIS_FORMAT),
                "format_version": basis_md.get("format_version", BASIS_FORMAT_VERSION),
                "metadata": basis_md["metadata"],
                "tensors": {k[len("basis."):]: v for k, v in tensors.items() if k.startswith("basis.")}})
            from .hmm import GaussianHMM
            hcfg = dict(md["hmm"])
            topo = hcfg.pop("topology")
            if isinstance(topo, dict):
                topo = tensors["hmm_topology"]
            hmm = GaussianHMM(topology=topo, dtype=basis.dtype, **hcfg)
            sd = {k[len("hmm."):]: v for k, v in tensors.items() if k.startswith("hmm.")}
            sd.update(md.get("hmm_extra_state") or {})
            hmm.load_state_dict(sd)
            prim = cls(basis, hmm, md["joint_names"], md["M"], md["duration"],
                       training_log_likelihood=tensors["training_log_likelihood"],
                       mean_log_likelihood=tensors["mean_log_likelihood"],
                       demonstrator=_robot_from_record(md.get("demonstrator")),
                       demonstrator_record=md.get("demonstrator"), info=md.get("info"),
                       hmm_config=md["hmm"], demonstrations=tensors.get("demonstrations"))
            if "hmm_topology" in tensors:
                prim._topology_tensor = tensors["hmm_topology"]
        except DataFormatError:
            raise
        except (KeyError, TypeError, ValueError, RuntimeError, json.JSONDecodeError) as exc:
            raise DataFormatError(f"{where!r} has a malformed primitive description: {type(exc).__name__}: "
                                  f"{str(exc)[:300]}") from exc
        return prim
