"""GaussianHMM: a batched, differentiable hidden Markov model with Gaussian (mixture) emissions.

K states, D features, n_mix Gaussian components per state (1 = plain Gaussian). Parameters are stored
as ``nn.Parameter``s: ``log_startprob`` (K,), ``log_transmat`` (K, K) (log-probabilities, ``-inf`` at
structural zeros), ``means`` (K, D) or (K, n_mix, D), ``covars`` ((K[, n_mix], D, D) "full" or
(K[, n_mix], D) "diag") and ``log_weights`` (K, n_mix); the topology masks are buffers. ``log_prob``
renormalises the (masked) log-parameters with ``log_softmax``, so gradient steps on them stay valid
distributions and structural zeros never get mass. The hmmlearn-named properties (``startprob_``,
``transmat_``, ``means_``, ``covars_``, ``weights_``) read and (validating) write them.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np
import torch
from torch import nn

from ..errors import (IncompatibleError, ModelFormatError, NonFiniteError, ParameterError,
                      ShapeError, require_finite)
from . import fused as _fused
from . import inference as inf
from .emissions import (gaussian_log_density, gaussian_log_density_stepper_natural, gaussian_mstep,
                        gaussian_statistics, precision_cholesky)
from .init import gaussians_from_labels, global_covariance, kmeans, uniform_segmentation
from .topology import count_free, is_left_to_right, topology_masks

__all__ = ["GaussianHMM", "ConvergenceMonitor"]

_NEG_INF = float("-inf")
_MAX_PARAMETERS = 1 << 27      # ~1 GB in float64: far above any movement model, below exhausting memory


@dataclass
class ConvergenceMonitor:
    """EM progress: ``history[i]`` = total log-likelihood of the training data under the parameters
    *before* the i-th M-step (hmmlearn's convention). EM stops after ``n_iter`` iterations or when the
    mean log-likelihood per frame gains less than ``tol`` (nats per frame) in one iteration."""
    tol: float
    n_iter: int
    history: List[float] = field(default_factory=list)
    iter: int = 0
    reseeded: List[int] = field(default_factory=list)
    n_frames: int = 1

    @property
    def gain_per_frame(self) -> float:
        """Last iteration's gain of the mean log-likelihood per frame (nan before two iterations)."""
        if len(self.history) < 2:
            return float("nan")
        return (self.history[-1] - self.history[-2]) / max(self.n_frames, 1)

    @property
    def converged(self) -> bool:
        """True when the last gain per frame fell below ``tol`` (or ``n_iter`` was reached)."""
        return (self.iter == self.n_iter or
                (len(self.history) >= 2 and self.gain_per_frame < self.tol))

    @property
    def converged_by_tol(self) -> bool:
        """True when EM stopped because the gain per frame fell below ``tol``, not at ``n_iter``."""
        return len(self.history) >= 2 and self.gain_per_frame < self.tol


def _has_attr(obj, name) -> bool:
    try:
        getattr(obj, name)
    except Exception:
        return False
    return True


def _as_lengths(lengths):
    """lengths as a long tensor, or None when they are not integers (left to the usual checks)."""
    try:
        L = torch.as_tensor(np.asarray(lengths)) if not torch.is_tensor(lengths) else lengths
    except (TypeError, ValueError):
        return None
    if L.is_floating_point() or L.dtype == torch.bool or L.is_complex():
        return None
    return L.long()


def _as_tensor(x, dtype, device, name):
    if isinstance(x, np.ndarray) or isinstance(x, (list, tuple, float, int)):
        x = torch.as_tensor(np.asarray(x, dtype=np.float64))
    if not torch.is_tensor(x):
        raise ShapeError(f"{name} must be a tensor or array; got {type(x).__name__}")
    if not (x.is_floating_point() or x.dtype in (torch.int32, torch.int64)):
        raise ShapeError(f"{name} must hold real numbers; got dtype {x.dtype}")
    return x.to(dtype=dtype, device=device)


def _check_min_covar(min_covar, D):
    """A number -> float; a sequence of D numbers (list, array, tensor) -> tuple of floats; else ParameterError."""
    expect = (f"expected a finite number > 0 or a sequence of {D if D is not None else 'n_features'} finite "
              f"numbers > 0 (per-feature floors)")
    if isinstance(min_covar, bool):
        raise ParameterError(f"min_covar must be a number; got {min_covar!r}; {expect}")
    if isinstance(min_covar, (int, float, np.integer, np.floating)) or (
            torch.is_tensor(min_covar) and min_covar.dim() == 0) or (
            isinstance(min_covar, np.ndarray) and min_covar.ndim == 0):
        v = float(min_covar)
        if not (math.isfinite(v) and v > 0):
            raise ParameterError(f"min_covar must be a finite number > 0; got {min_covar!r}")
        return v
    try:
        arr = np.asarray(min_covar.detach().cpu() if torch.is_tensor(min_covar) else min_covar, dtype=np.float64)
    except (TypeError, ValueError):
        raise ParameterError(f"min_covar = {min_covar!r}; {expect}") from None
    if arr.ndim != 1 or (D is not None and arr.shape[0] != D):
        raise ParameterError(f"min_covar has shape {tuple(arr.shape)}; {expect}")
    if not (np.isfinite(arr).all() and (arr > 0).all()):
        raise ParameterError(f"min_covar = {arr.tolist()} has a value that is not finite or <= 0; {expect}")
    return tuple(float(v) for v in arr)


class GaussianHMM(nn.Module):
    """Hidden Markov model with Gaussian (or Gaussian-mixture) emissions.

    Args:
        n_states: number of hidden states K >= 1.
        n_features: observation dimension D >= 1.
        topology: "left-right" (self + next), "left-right-skip" (self, next, next-but-one),
            "ergodic", or a boolean (K, K) mask of allowed transitions.
        covariance_type: "full" or "diag".
        n_mix: Gaussian components per state.
        min_covar: floor of the covariances at every M-step and in the initialisation. A number: an
            absolute floor on every covariance eigenvalue (variance for "diag"), as hmmlearn's
            ``min_covar``. A sequence of n_features numbers (a list, array or tensor): per-feature floors
            f, applied as an eigenvalue floor in the space whitened by diag(f) (Sigma_w = F^-1/2 Sigma
            F^-1/2, eigenvalues raised to 1, mapped back); for "diag" the variance of feature d is
            raised to f_d. Equal entries give the scalar floor.
        min_covar_scale: None (default) or c > 0: a floor that follows each feature's scale, set at
            ``fit`` to ``f_d = max(c * var_d, min_covar_d)`` with var_d the variance of feature d over
            all training frames (so c = 0.01 lets no state be narrower than 1 % of the data's variance
            along any whitened direction); ``min_covar`` stays the absolute lower bound (it matters for
            features that are constant in the training data). The floor used by the last fit is
            ``covar_floor_`` ((D,), None before a fit with per-feature floors).
        dtype, device: of the parameters (float64 default; float32 works).
    """

    def __init__(self, n_states: int, n_features: int, topology="left-right",
                 covariance_type: str = "full", n_mix: int = 1, min_covar=1e-6,
                 dtype=torch.float64, device=None, min_covar_scale=None):
        super().__init__()
        for name, v in (("n_states", n_states), ("n_features", n_features), ("n_mix", n_mix)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ParameterError(f"{name} must be an integer >= 1; got {v!r}")
        if covariance_type not in ("full", "diag"):
            raise ParameterError(f"covariance_type {covariance_type!r}; expected 'full' or 'diag'")
        min_covar = _check_min_covar(min_covar, int(n_features) if isinstance(n_features, (int, np.integer))
                                     and not isinstance(n_features, bool) else None)
        if min_covar_scale is not None:
            if isinstance(min_covar_scale, bool) or not isinstance(min_covar_scale, (int, float, np.floating,
                                                                                     np.integer)) \
                    or not (math.isfinite(float(min_covar_scale)) and float(min_covar_scale) > 0):
                raise ParameterError(f"min_covar_scale must be None or a finite number > 0 (the floor as a "
                                     f"fraction of each feature's variance); got {min_covar_scale!r}")
            min_covar_scale = float(min_covar_scale)
        if dtype in (torch.float16, torch.bfloat16):
            raise ParameterError(f"dtype {dtype} is not supported (its range and precision are too small "
                                 f"for HMM inference); expected torch.float32 or torch.float64")
        if dtype not in (torch.float32, torch.float64):
            raise ParameterError(f"dtype must be torch.float32 or torch.float64; got {dtype!r}")
        K, D, Mx = int(n_states), int(n_features), int(n_mix)
        size = K * K + K * Mx * D * (D if covariance_type == "full" else 1)
        if size > _MAX_PARAMETERS:
            raise ParameterError(
                f"n_states={K}, n_features={D}, n_mix={Mx} need {size:,} parameters (transition matrix "
                f"and covariances); expected at most {_MAX_PARAMETERS:,}")
        self._K, self._D, self._M = K, D, Mx
        self.covariance_type = covariance_type
        self.min_covar = min_covar            # float, or a tuple of D floats (per-feature floors)
        self.min_covar_scale = min_covar_scale
        self.covar_floor_: Optional[torch.Tensor] = None
        self._active_floor = None             # the floor the running fit uses (float or (D,) tensor)
        self.topology = topology if isinstance(topology, str) else "mask"
        mask, start = topology_masks(topology, K, device=device)
        self.register_buffer("transmat_mask", mask.clone())
        self.register_buffer("startprob_mask", start.clone())
        fk = dict(dtype=dtype, device=device)
        sp = start.to(dtype) / start.sum()
        tm = mask.to(dtype) / mask.sum(1, keepdim=True)
        self.log_startprob = nn.Parameter(sp.log().to(**fk))
        self.log_transmat = nn.Parameter(tm.log().to(**fk))
        mshape = (K, D) if Mx == 1 else (K, Mx, D)
        self.means = nn.Parameter(torch.zeros(mshape, **fk))
        C = K * Mx
        if covariance_type == "full":
            cov = torch.eye(D, **fk).expand(C, D, D).clone()
            cshape = mshape + (D,)
        else:
            cov = torch.ones(C, D, **fk)
            cshape = mshape
        self.covars = nn.Parameter(cov.reshape(cshape))
        self.log_weights = nn.Parameter(torch.full((K, Mx), -math.log(Mx), **fk))
        self.monitor_: Optional[ConvergenceMonitor] = None

    # ------------------------------------------------------------------------------------------
    # basic attributes
    # ------------------------------------------------------------------------------------------
    @property
    def n_states(self) -> int:
        return self._K

    @property
    def n_features(self) -> int:
        return self._D

    @property
    def n_mix(self) -> int:
        return self._M

    @property
    def dtype(self):
        return self.means.dtype

    @property
    def device(self):
        return self.means.device

    def extra_repr(self) -> str:
        return (f"n_states={self._K}, n_features={self._D}, topology={self.topology!r}, "
                f"covariance_type={self.covariance_type!r}, n_mix={self._M}, "
                f"min_covar={self.min_covar}"
                + (f", min_covar_scale={self.min_covar_scale}" if self.min_covar_scale is not None else ""))

    def config(self) -> dict:
        """JSON-serialisable constructor arguments: ``GaussianHMM(**hmm.config())`` followed by
        ``load_state_dict(hmm.state_dict())`` rebuilds the model bit-exactly. (The state_dict holds
        tensors only, so it can go to safetensors as well as ``torch.save``.)"""
        topo = self.topology if self.topology != "mask" else self.transmat_mask.tolist()
        cfg = {"n_states": self._K, "n_features": self._D, "topology": topo,
               "covariance_type": self.covariance_type, "n_mix": self._M,
               "min_covar": self.min_covar if isinstance(self.min_covar, float) else list(self.min_covar)}
        if self.min_covar_scale is not None:
            cfg["min_covar_scale"] = self.min_covar_scale
        return cfg

    # ------------------------------------------------------------------------------------------
    # hmmlearn-named parameters
    # ------------------------------------------------------------------------------------------
    @property
    def startprob_(self) -> torch.Tensor:
        """(K,) initial state distribution."""
        return self.log_startprob.detach().exp()

    @startprob_.setter
    def startprob_(self, value):
        p = _as_tensor(value, self.dtype, self.device, "startprob_")
        K = self._K
        if tuple(p.shape) != (K,):
            raise ShapeError(f"startprob_ has shape {tuple(p.shape)}; expected ({K},)")
        self._check_stochastic(p[None], "startprob_")
        bad = (p != 0) & ~self.startprob_mask
        if bool(bad.any()):
            raise ModelFormatError(
                f"startprob_ puts mass on state(s) {bad.nonzero().flatten().tolist()} which the "
                f"topology does not allow as initial states (allowed: "
                f"{self.startprob_mask.nonzero().flatten().tolist()})")
        with torch.no_grad():
            self.log_startprob.copy_(p.log())

    @property
    def transmat_(self) -> torch.Tensor:
        """(K, K) transition matrix (rows sum to 1; zeros where the topology forbids)."""
        return self.log_transmat.detach().exp()

    @transmat_.setter
    def transmat_(self, value):
        A = _as_tensor(value, self.dtype, self.device, "transmat_")
        K = self._K
        if tuple(A.shape) != (K, K):
            raise ShapeError(f"transmat_ has shape {tuple(A.shape)}; expected ({K}, {K})")
        self._check_stochastic(A, "transmat_")
        bad = (A != 0) & ~self.transmat_mask
        if bool(bad.any()):
            i, j = bad.nonzero()[0].tolist()
            raise ModelFormatError(
                f"transmat_[{i}, {j}] = {float(A[i, j])} but the topology forbids the transition "
                f"{i} -> {j}; expected 0 there")
        with torch.no_grad():
            self.log_transmat.copy_(A.log())

    @staticmethod
    def _check_stochastic(P, name):
        require_finite(P, name)
        if bool((P < 0).any()):
            raise ParameterError(f"{name} has negative entries; expected probabilities >= 0")
        s = P.sum(-1)
        tol = 1e-6 if P.dtype == torch.float32 else 1e-9
        if bool(((s - 1).abs() > tol).any()):
            raise ParameterError(f"{name} rows sum to {s.tolist()}; expected each to sum to 1")

    @property
    def means_(self) -> torch.Tensor:
        """(K, D) state means ((K, n_mix, D) for mixtures)."""
        return self.means.detach().clone()

    @means_.setter
    def means_(self, value):
        m = _as_tensor(value, self.dtype, self.device, "means_")
        if m.shape != self.means.shape:
            raise ShapeError(f"means_ has shape {tuple(m.shape)}; expected {tuple(self.means.shape)}")
        require_finite(m, "means_")
        with torch.no_grad():
            self.means.copy_(m)

    @property
    def covars_(self) -> torch.Tensor:
        """Covariances in full form always: (K, D, D) (or (K, n_mix, D, D) for mixtures)."""
        c = self.covars.detach()
        return torch.diag_embed(c) if self.covariance_type == "diag" else c.clone()

    @covars_.setter
    def covars_(self, value):
        c = _as_tensor(value, self.dtype, self.device, "covars_")
        require_finite(c, "covars_")
        D = self._D
        lead = tuple(self.means.shape[:-1])
        if self.covariance_type == "diag":
            if tuple(c.shape) == lead + (D, D):
                off = c - torch.diag_embed(torch.diagonal(c, dim1=-2, dim2=-1))
                if bool((off != 0).any()):
                    raise ParameterError("covars_ of a 'diag' model must be diagonal matrices; got "
                                         "non-zero off-diagonal entries")
                c = torch.diagonal(c, dim1=-2, dim2=-1)
            if tuple(c.shape) != lead + (D,):
                raise ShapeError(f"covars_ has shape {tuple(c.shape)}; expected {lead + (D,)} or "
                                 f"{lead + (D, D)}")
            if bool((c <= 0).any()):
                raise ParameterError("covars_ (diag) must be > 0; got a non-positive variance")
        else:
            if tuple(c.shape) != lead + (D, D):
                raise ShapeError(f"covars_ has shape {tuple(c.shape)}; expected {lead + (D, D)}")
            asym = (c - c.transpose(-1, -2)).abs().amax()
            scale = c.abs().amax().clamp_min(1e-300)
            if float(asym) > 1e-10 * float(scale) * (1e4 if c.dtype == torch.float32 else 1):
                raise ParameterError(f"covars_ are not symmetric (max |C - C^T| = {float(asym):.3g});"
                                     f" expected symmetric positive definite matrices")
            _, info = torch.linalg.cholesky_ex(c.reshape(-1, D, D))
            if bool((info != 0).any()):
                bad = int((info != 0).nonzero()[0, 0])
                raise ParameterError(f"covars_ component {bad} is not positive definite; expected "
                                     f"symmetric positive definite matrices")
        with torch.no_grad():
            self.covars.copy_(c)

    @property
    def weights_(self) -> torch.Tensor:
        """(K, n_mix) mixture weights."""
        return self.log_weights.detach().exp()

    @weights_.setter
    def weights_(self, value):
        w = _as_tensor(value, self.dtype, self.device, "weights_")
        if tuple(w.shape) != (self._K, self._M):
            raise ShapeError(f"weights_ has shape {tuple(w.shape)}; expected ({self._K}, {self._M})")
        self._check_stochastic(w, "weights_")
        with torch.no_grad():
            self.log_weights.copy_(w.log())

    # ------------------------------------------------------------------------------------------
    # log-parameters and emissions
    # ------------------------------------------------------------------------------------------
    def log_params(self):
        """(log_startprob (K,), log_transmat (K, K)) normalised over the topology's allowed entries
        (differentiable w.r.t. the module's parameters)."""
        lp = torch.log_softmax(self.log_startprob.masked_fill(~self.startprob_mask, _NEG_INF), -1)
        lA = torch.log_softmax(self.log_transmat.masked_fill(~self.transmat_mask, _NEG_INF), -1)
        return lp, lA

    def _component_log_density(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, D, n) -> (B, K * n_mix, n) log-densities of every component."""
        D = self._D
        means = self.means.reshape(-1, D)
        covars = self.covars.reshape(-1, D, D) if self.covariance_type == "full" \
            else self.covars.reshape(-1, D)
        U, const = precision_cholesky(covars, self.covariance_type)
        return gaussian_log_density(x, means, U, const)

    def emission_log_likelihood(self, x: torch.Tensor) -> torch.Tensor:
        """Per-state emission log-likelihoods in the internal blocked layout.

        x: (B, D, n) observations as :func:`torchmove.hmm.inference.transpose_to_internal` lays them out
        (time-major blocks B, features D, n sequences) -> (B, K, n)."""
        lc = self._component_log_density(x)
        if self._M == 1:
            return lc
        lw = torch.log_softmax(self.log_weights, -1)
        B, _, n = lc.shape
        return torch.logsumexp(lc.view(B, self._K, self._M, n) + lw.unsqueeze(-1), 2)

    # ------------------------------------------------------------------------------------------
    # input handling
    # ------------------------------------------------------------------------------------------
    def _prepare_natural(self, obs, lengths, name="obs"):
        """-> x (N, T, D) in the model's dtype (contiguous; padding untouched), lengths (N,), batch
        shape."""
        if not isinstance(obs, (list, tuple)):
            obs, lengths = self._split_concatenated(obs, lengths)
        if isinstance(obs, (list, tuple)):
            obs, lengths = self._pad_list(obs, lengths)
        x = _as_tensor(obs, self.dtype, self.device, name)
        if x.dim() < 2:
            raise ShapeError(f"{name} has shape {tuple(x.shape)}; expected (..., T, {self._D})")
        if x.shape[-1] != self._D:
            raise ShapeError(f"{name} has shape {tuple(x.shape)}; expected its last dimension to be "
                             f"{self._D} (n_features)")
        T = x.shape[-2]
        if T < 1:
            raise ShapeError(f"{name} has no time steps (T = 0); expected T >= 1")
        batch = x.shape[:-2]
        lengths = inf.check_lengths(lengths, batch, T, x.device).reshape(-1)
        N = int(np.prod(batch)) if len(batch) else 1
        return x.reshape(N, T, self._D).contiguous(), lengths, batch

    def _prepare(self, obs, lengths, name="obs"):
        """-> zero-padded x in the internal layout (T, D, N), lengths (N,), valid (T, N), batch
        shape."""
        xf, lengths, batch = self._prepare_natural(obs, lengths, name)
        T = xf.shape[1]
        valid = inf.valid_mask(lengths, T)
        xt = inf.transpose_to_internal(xf)
        if bool((lengths < T).any()):
            xt = xt.masked_fill(~valid.unsqueeze(1), 0.0)
        return xt.contiguous(), lengths, valid, batch

    def _split_concatenated(self, obs, lengths):
        """hmmlearn's form: obs (sum T_i, D) with lengths (T_1, ...) summing to its rows -> a list of
        sequences (and lengths None). Any other input is returned unchanged."""
        if lengths is None or not hasattr(obs, "shape") or len(obs.shape) != 2:
            return obs, lengths
        Lc = _as_lengths(lengths)
        if Lc is None or Lc.dim() != 1:
            return obs, lengths
        n = int(obs.shape[0])
        if int(Lc.sum()) != n:
            if Lc.numel() == 1:
                return obs, lengths          # one padded (T, D) sequence with its true length
            raise ShapeError(f"lengths sum to {int(Lc.sum())} but obs has {n} rows; for "
                             f"concatenated sequences (hmmlearn's form) expected lengths that sum to "
                             f"the number of rows of obs")
        if bool((Lc < 1).any()):
            raise ShapeError(f"lengths must be >= 1; got {Lc.tolist()}")
        x = obs if torch.is_tensor(obs) else _as_tensor(obs, self.dtype, self.device, "obs")
        return list(torch.split(x, Lc.tolist(), 0)), None

    def _pad_list(self, seqs, lengths):
        if lengths is not None:
            raise ShapeError("lengths must be None when obs is a list of sequences")
        if len(seqs) == 0:
            raise ShapeError("obs is an empty list; expected at least one (T_i, D) sequence")
        ts = []
        for i, s in enumerate(seqs):
            s = _as_tensor(s, self.dtype, self.device, f"obs[{i}]")
            if s.dim() != 2:
                raise ShapeError(f"obs[{i}] has shape {tuple(s.shape)}; expected (T_i, {self._D})")
            if s.shape[-1] != self._D:
                raise ShapeError(f"obs[{i}] has shape {tuple(s.shape)}; expected its last dimension "
                                 f"to be {self._D} (n_features)")
            if s.shape[0] < 1:
                raise ShapeError(f"obs[{i}] has no time steps; expected T_i >= 1")
            ts.append(s)
        L = torch.tensor([s.shape[0] for s in ts], device=self.device)
        out = torch.zeros(len(ts), int(L.max()), self._D, dtype=self.dtype, device=self.device)
        for i, s in enumerate(ts):
            out[i, :s.shape[0]] = s
        return out, L

    def _check_parameters(self):
        """Refuse parameters that were tampered with (NaN/inf where numbers are needed), naming the
        field: the setters validate, but the ``nn.Parameter``s can be written directly."""
        with torch.no_grad():
            for name, p, mask in (("log_startprob (startprob_)", self.log_startprob, self.startprob_mask),
                                  ("log_transmat (transmat_)", self.log_transmat, self.transmat_mask)):
                v = p.masked_fill(~mask, 0.0)
                if bool(torch.isnan(v).any()) or bool((v == float("inf")).any()):
                    raise ParameterError(f"{name} contains NaN or +inf at allowed entries; expected "
                                         f"log-probabilities (finite or -inf)")
                rows = v.masked_fill(~mask, _NEG_INF).amax(-1)
                if bool((rows == _NEG_INF).any()):
                    raise ParameterError(f"{name} gives zero probability to every allowed entry of a "
                                         f"row; expected each row to have some mass")
            for name, p in (("means (means_)", self.means), ("covars (covars_)", self.covars),
                            ("log_weights (weights_)", self.log_weights)):
                if name.startswith("log_weights") and self._M == 1:
                    continue
                if not bool(torch.isfinite(p).all()):
                    raise ParameterError(f"{name} contains NaN or inf; expected finite numbers")

    def _check_result(self, res, xt, name="obs"):
        """Explain a non-finite result: bad parameters, bad observations, or observations so far from
        every state that their log-densities overflow."""
        if bool(torch.isfinite(res).all()):
            return
        self._check_parameters()
        require_finite(xt.permute(2, 0, 1), name)  # report the index in the (N, T, D) layout
        big = float(xt.detach().abs().amax()) if xt.numel() else 0.0
        scale = float(self.means.detach().abs().amax()) + float(self.covars_.diagonal(
            dim1=-2, dim2=-1).max().sqrt())
        raise NonFiniteError(
            f"{name}: the log-likelihood overflows: observations are too large / too far from every "
            f"state (max |{name}| = {big:.3g}; the model's means and standard deviations are within "
            f"{scale:.3g}); expected observations on the scale of the training data")

    # ------------------------------------------------------------------------------------------
    # inference
    # ------------------------------------------------------------------------------------------
    def log_prob(self, obs, lengths=None) -> torch.Tensor:
        """log P(obs | model) by the forward algorithm.

        obs: (..., T, D) (steps past ``lengths`` are ignored) or a list of (T_i, D) sequences.
        lengths: (...,) integer true lengths, or None. Returns (...,) (nats). Differentiable w.r.t.
        obs and every parameter; the backward pass is the beta recursion.
        """
        self._check_parameters()
        params_grad = torch.is_grad_enabled() and any(p.requires_grad for p in self.parameters())
        needs_grad = params_grad or (torch.is_grad_enabled() and torch.is_tensor(obs)
                                     and obs.requires_grad)
        if not params_grad and self._M == 1 and _fused.available(self.means, self._K, self._D):
            xf, lengths, batch = self._prepare_natural(obs, lengths)
            if xf.shape[0] > 0:
                res = self._log_prob_kernel(xf, lengths)
                if not bool(torch.isfinite(res.detach()).all()):
                    xt, _, _, _ = self._prepare(xf.detach(), lengths)
                    self._check_result(res.detach(), xt)
                return res.reshape(batch)
        if not needs_grad and self._M == 1:
            xf, lengths, batch = self._prepare_natural(obs, lengths)
            if xf.shape[0] == 0:                   # an empty batch: an empty result
                return torch.zeros(batch, dtype=self.dtype, device=self.device)
            res = self._log_prob_fused(xf, lengths)
            if not bool(torch.isfinite(res).all()):
                xt, _, _, _ = self._prepare(xf, lengths)
                self._check_result(res, xt)
            return res.reshape(batch)
        xt, lengths, valid, batch = self._prepare(obs, lengths)
        if xt.shape[-1] == 0:
            zero = self.means.sum() * 0.0 + (xt.sum() * 0.0 if xt.requires_grad else 0.0)
            return zero.expand(batch).to(self.dtype)
        logB = self.emission_log_likelihood(xt)
        lp, lA = self.log_params()
        res = inf.forward_time_major(lp, lA, logB, lengths)
        self._check_result(res.detach(), xt)
        return res.reshape(batch)

    @torch.no_grad()
    def _log_prob_fused(self, xf, lengths):
        """Inference-only log_prob of x (N, T, D): emissions computed step by step inside the
        recursion, straight from the user layout."""
        means, U, const, lp, lA = self._kernel_model()
        step = gaussian_log_density_stepper_natural(xf, means, U, const)

        def full(idx):
            return gaussian_log_density(inf.transpose_to_internal(xf[idx]), means, U, const)
        return inf.log_normalizer_stepped(lp, lA, step, xf.shape[1], self._K, lengths, full)

    def _kernel_model(self):
        """(means (K, D), U (K, D, D), const (K,), log startprob, log transmat), detached, in the model's dtype:
        what the fused kernel and its eager fallback evaluate."""
        D = self._D
        with torch.no_grad():
            covars = self.covars.reshape(-1, D, D) if self.covariance_type == "full" \
                else self.covars.reshape(-1, D)
            U, const = precision_cholesky(covars, self.covariance_type)
            lp, lA = (t.detach() for t in self.log_params())
            return self.means.detach().reshape(-1, D), U, const, lp, lA

    @staticmethod
    def _eager_path(xf, lengths, means, U, const, log_params):
        """``eager(idx, xs=None)``: the eager log P of the sequences idx of xf (N, T, D) (of xs when given,
        differentiably): what the kernel's flagged sequences are recomputed by. ``log_params()`` gives the
        (log startprob, log transmat) it uses."""
        T = xf.shape[1]

        def eager(idx, xs=None):
            xt = inf.transpose_to_internal(xf[idx].detach() if xs is None else xs)
            li = lengths[idx]
            if bool((li < T).any()):
                xt = xt.masked_fill(~inf.valid_mask(li, T).unsqueeze(1), 0.0)
            lp, lA = log_params()
            return inf.forward_time_major(lp, lA, gaussian_log_density(xt, means, U, const), li)
        return eager

    def _log_prob_kernel(self, xf, lengths):
        """log P (N,) of x (N, T, D) (any strides) by the fused C++ kernel, differentiable w.r.t. x
        (the parameters are constants here); sequences the kernel flags go through the eager path."""
        means, U, const, lp, lA = self._kernel_model()
        eager = self._eager_path(xf, lengths, means, U, const, lambda: (lp, lA))
        return _fused.log_prob_fused(xf, lengths, means, U, const, lp.exp(), lA.exp(), eager)

    def kernel_params(self, dtype: Optional[torch.dtype] = None):
        """The model prepared for the fused kernel (:func:`torchmove.hmm.fused.kernel_params`, in ``dtype``,
        default the model's), or None where the kernel does not serve this model (mixtures). The parameters'
        current values: prepare again after they change."""
        if self._M != 1:
            return None
        means, U, const, lp, lA = self._kernel_model()
        return _fused.kernel_params(means, U, const, lp.exp(), lA.exp(), dtype or self.dtype)

    def value_and_grad_time_major(self, xt: torch.Tensor, lengths: torch.Tensor, params=None):
        """(log P (N,), d log P / d xt (T, D, N)) of observations xt (T, D, N) (the internal layout, as
        :meth:`log_prob_time_major`, no input checks; lengths (N,) long) in one pass of the fused kernel and
        no autograd graph, the parameters held constant; ``params``: :meth:`kernel_params` in xt's dtype
        (prepared here when None). None where the kernel does not apply (then use
        :meth:`log_prob_time_major` and autograd). Values and gradients are :meth:`log_prob_time_major`'s
        and its backward's, bitwise (the same kernel call)."""
        if self._M != 1 or not _fused.available(xt, self._K, self._D) or xt.shape[-1] == 0:
            return None
        params = self.kernel_params(xt.dtype) if params is None else params
        xf = xt.permute(2, 0, 1)
        dt = xt.dtype
        # the flagged sequences (rare): the log parameters only computed then
        eager = self._eager_path(xf, lengths, params[0], params[1], params[2],
                                 lambda: tuple(t.detach().to(dt) for t in self.log_params()))
        ln, gx = _fused.value_and_grad_fused(xf, lengths.contiguous(), params, eager)
        return ln, gx.permute(1, 2, 0)

    def log_prob_time_major(self, xt: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """log P (N,) of observations already in the internal layout xt (T, D, N) with lengths (N,)
        long (no input checks; what the generation objective uses). Differentiable w.r.t. xt and the
        parameters; the fused C++ kernel serves it when no parameter needs a gradient."""
        params_grad = torch.is_grad_enabled() and any(p.requires_grad for p in self.parameters())
        if not params_grad and self._M == 1 and _fused.available(xt, self._K, self._D) \
                and xt.shape[-1] > 0:
            return self._log_prob_kernel(xt.permute(2, 0, 1), lengths)
        logB = self.emission_log_likelihood(xt)
        lp, lA = self.log_params()
        return inf.forward_time_major(lp, lA, logB, lengths)

    def forward(self, obs, lengths=None) -> torch.Tensor:
        return self.log_prob(obs, lengths)

    def score(self, obs, lengths=None) -> torch.Tensor:
        """Total log-likelihood of all sequences (hmmlearn's ``score``): a 0-dim tensor."""
        return self.log_prob(obs, lengths).sum()

    def _loglik_tm(self, obs, lengths):
        self._check_parameters()
        with torch.no_grad():
            xt, lengths, valid, batch = self._prepare(obs, lengths)
            if xt.shape[-1] == 0:
                return xt.new_zeros(xt.shape[0], self._K, 0), lengths, valid, batch
            logB = self.emission_log_likelihood(xt)
            if not bool(torch.isfinite(logB).all()):
                self._check_result(logB, xt)
        return logB, lengths, valid, batch

    def posteriors(self, obs, lengths=None) -> torch.Tensor:
        """State marginals P(z_t = k | obs): (..., T, K), zero past each sequence's end."""
        logB, lengths, valid, batch = self._loglik_tm(obs, lengths)
        if logB.shape[-1] == 0:
            return torch.zeros(*batch, logB.shape[0], self._K, dtype=self.dtype, device=self.device)
        lp, lA = (t.detach() for t in self.log_params())
        gamma, _, _ = inf.posteriors_time_major(lp, lA, logB, lengths, xi=None)
        return inf.transpose_from_internal(gamma).reshape(*batch, *gamma.shape[:2])

    def viterbi(self, obs, lengths=None):
        """Most probable state paths: ``(paths (..., T) long, -1 past each end; log P(obs, path)
        (...,))``."""
        logB, lengths, valid, batch = self._loglik_tm(obs, lengths)
        T = logB.shape[0]
        if logB.shape[-1] == 0:
            return (torch.zeros(*batch, T, dtype=torch.long, device=self.device),
                    torch.zeros(batch, dtype=self.dtype, device=self.device))
        lp, lA = (t.detach() for t in self.log_params())
        paths, logp = inf.viterbi_time_major(lp, lA, logB, lengths)
        return paths.T.reshape(*batch, T), logp.reshape(batch)

    def predict(self, obs, lengths=None):
        """Viterbi paths only (hmmlearn's ``predict``)."""
        return self.viterbi(obs, lengths)[0]

    # ------------------------------------------------------------------------------------------
    # sampling
    # ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def sample(self, n: int, T: int, generator: Optional[torch.Generator] = None):
        """Draw n sequences of length T. Returns ``(obs (n, T, D), states (n, T) long)``."""
        if not isinstance(n, (int, np.integer)) or n < 1 or not isinstance(T, (int, np.integer)) \
                or T < 1:
            raise ParameterError(f"sample needs integers n >= 1 and T >= 1; got n={n!r}, T={T!r}")
        dev, dt = self.device, self.dtype
        K, D, Mx = self._K, self._D, self._M
        lp, lA = self.log_params()
        A = lA.exp().to(torch.float64)
        states = torch.empty(n, T, dtype=torch.long, device=dev)
        states[:, 0] = torch.multinomial(lp.exp().to(torch.float64).expand(n, K), 1, True,
                                         generator=generator)[:, 0]
        for t in range(1, T):
            states[:, t] = torch.multinomial(A[states[:, t - 1]], 1, True, generator=generator)[:, 0]
        flat = states.reshape(-1)
        if Mx > 1:
            w = torch.softmax(self.log_weights, -1).to(torch.float64)
            comp = torch.multinomial(w[flat], 1, True, generator=generator)[:, 0]
            cidx = flat * Mx + comp
        else:
            cidx = flat
        means = self.means.reshape(-1, D)
        if self.covariance_type == "full":
            L = torch.linalg.cholesky(self.covars.reshape(-1, D, D))
        else:
            L = torch.diag_embed(self.covars.reshape(-1, D).sqrt())
        eps = torch.randn(flat.numel(), D, generator=generator, dtype=dt, device=dev)
        x = means[cidx] + (L[cidx] @ eps.unsqueeze(-1)).squeeze(-1)
        return x.reshape(n, T, D), states

    # ------------------------------------------------------------------------------------------
    # model selection
    # ------------------------------------------------------------------------------------------
    def n_free_parameters(self) -> int:
        """Free parameters: start (allowed - 1), transitions (per row allowed - 1), weights, means,
        covariances (D(D+1)/2 full, D diag) per component."""
        K, D, Mx = self._K, self._D, self._M
        cov = D * (D + 1) // 2 if self.covariance_type == "full" else D
        return (count_free(self.startprob_mask) + count_free(self.transmat_mask)
                + K * (Mx - 1) + K * Mx * (D + cov))

    def _n_frames(self, obs, lengths):
        if isinstance(obs, (list, tuple)):
            return sum(int(np.shape(s)[0]) for s in obs)
        if lengths is not None:
            return int(torch.as_tensor(lengths).sum())
        s = tuple(obs.shape)
        return int(np.prod(s[:-1]))

    def bic(self, obs, lengths=None) -> float:
        """-2 log L + p log(number of frames), p = free parameters only. Needs at least one frame."""
        ll = float(self.score(obs, lengths).detach())
        n = self._n_frames(obs, lengths)
        if n < 1:
            raise ShapeError("obs holds no frames; bic needs at least one sequence of length >= 1")
        return -2 * ll + self.n_free_parameters() * math.log(n)

    def aic(self, obs, lengths=None) -> float:
        """-2 log L + 2 p, p = free parameters only. Needs at least one frame."""
        ll = float(self.score(obs, lengths).detach())
        if self._n_frames(obs, lengths) < 1:
            raise ShapeError("obs holds no frames; aic needs at least one sequence of length >= 1")
        return -2 * ll + 2 * self.n_free_parameters()

    # ------------------------------------------------------------------------------------------
    # EM
    # ------------------------------------------------------------------------------------------
    def fit(self, obs, lengths=None, n_iter: int = 100, tol: float = 1e-5, init="auto",
            n_init: int = 1, progress: bool = False) -> "GaussianHMM":
        """Baum-Welch EM (statistics in float64).

        obs: (N, T, D) padded with ``lengths`` (N,), a single (T, D) sequence, a list of (T_i, D), or
        hmmlearn's form: the sequences concatenated (sum T_i, D) with ``lengths`` (T_1, T_2, ...).
        n_iter: maximum EM iterations. tol: stop when the mean log-likelihood per frame gains less than
        tol nats in one iteration (the total gain divided by the number of frames; hmmlearn's ``tol`` is
        on the total: pass ``hmmlearn_tol / n_frames`` for the same stopping rule; ``-inf`` runs all
        n_iter). init: "auto" (uniform time segmentation + segmental k-means for left-to-right
        topologies, k-means for the others) or None (continue from the current parameters).
        n_init: restarts from different initialisations (init="auto" only; seeds 0..n_init-1);
        the one with the best final log-likelihood is kept. progress: show a tqdm bar.
        ``monitor_.history`` holds the log-likelihood before each M-step (hmmlearn convention),
        ``n_iter_`` the iterations run, ``converged_`` whether the tolerance (not n_iter) stopped EM.
        """
        if isinstance(n_iter, bool) or not isinstance(n_iter, (int, np.integer)) or n_iter < 0:
            raise ParameterError(f"n_iter must be an integer >= 0; got {n_iter!r}")
        if isinstance(n_init, bool) or not isinstance(n_init, (int, np.integer)) or n_init < 1:
            raise ParameterError(f"n_init must be an integer >= 1; got {n_init!r}")
        if not (init is None or (isinstance(init, str) and init == "auto")):
            raise ParameterError(f"init must be 'auto' or None; got {init!r}")
        try:
            tol = float(tol)
        except (TypeError, ValueError):
            raise ParameterError(f"tol must be a number (nats per frame); got {tol!r}") from None
        if math.isnan(tol):
            raise ParameterError("tol must be a number (nats per frame); got NaN")
        if not isinstance(obs, (list, tuple)):
            obs, lengths = self._split_concatenated(obs, lengths)
        if isinstance(obs, (list, tuple)):
            obs, lengths = self._pad_list(obs, lengths)
        obs = _as_tensor(obs, self.dtype, self.device, "obs")
        if obs.dim() == 2:
            obs = obs[None]
            if lengths is not None:
                lengths = torch.as_tensor(lengths).reshape(1)
        if obs.dim() != 3:
            raise ShapeError(f"obs has shape {tuple(obs.shape)}; expected (N, T, {self._D}), "
                             f"(T, {self._D}) or a list of (T_i, {self._D})")
        work = copy.deepcopy(self).to(torch.float64)
        work.monitor_ = None
        xt, L, valid, _ = work._prepare(obs.to(torch.float64), lengths)
        require_finite(xt.permute(2, 0, 1), "obs")
        work._active_floor = work._resolve_floor(xt, valid)
        n_frames = int(L.sum())
        if n_frames < self._K * self._M:
            raise ShapeError(f"fit got {n_frames} frames for {self._K} states x {self._M} "
                             f"components; expected at least one frame per component")
        best = None
        inits = range(n_init) if init == "auto" else range(1)
        for seed in inits:
            cand = copy.deepcopy(work) if len(inits) > 1 else work
            if init == "auto":
                cand._initialize(xt, L, valid, torch.Generator().manual_seed(seed))
            mon = cand._em(xt, L, valid, n_iter, tol, progress)
            if len(inits) > 1:
                final = float(cand._estep(xt, L, valid, stats=False))
            else:
                final = mon.history[-1] if mon.history else 0.0
            if best is None or final > best[0]:
                best = (final, cand, mon)
        _, cand, mon = best
        with torch.no_grad():
            for name, p in self.named_parameters():
                p.copy_(dict(cand.named_parameters())[name].to(p.dtype))
        self.monitor_ = mon
        fl = work._active_floor
        self.covar_floor_ = fl.to(dtype=self.dtype, device=self.device).clone() if torch.is_tensor(fl) else None
        self.n_iter_ = mon.iter
        self.converged_ = mon.converged_by_tol
        return self

    def _em(self, xt, L, valid, n_iter, tol, progress):
        mon = ConvergenceMonitor(tol=tol, n_iter=n_iter, n_frames=int(L.sum()))
        bar = None
        if progress:
            from tqdm.auto import tqdm
            bar = tqdm(total=n_iter, desc="GaussianHMM EM", leave=False)
        try:
            for it in range(n_iter):
                stats, ll = self._estep(xt, L, valid, stats=True)
                self._mstep(stats, xt, valid, mon, it)
                mon.history.append(float(ll))
                mon.iter = it + 1
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loglik=f"{float(ll):.6g}")
                if mon.converged:
                    break
        finally:
            if bar is not None:
                bar.close()
        return mon

    @torch.no_grad()
    def _estep(self, xt, L, valid, stats=True):
        """E-step (float64 model) on x (T, D, N). Returns (stats, total log-likelihood) or just
        the latter."""
        T, D, N = xt.shape
        K, Mx = self._K, self._M
        lc = self._component_log_density(xt)                  # (T, K*Mx, N)
        if Mx > 1:
            lw = torch.log_softmax(self.log_weights, -1)
            lcw = lc.view(T, K, Mx, N) + lw.unsqueeze(-1)
            logB = torch.logsumexp(lcw, 2)
        else:
            logB = lc
        lp, lA = self.log_params()
        if not stats:
            return inf.forward_time_major(lp, lA, logB, L).sum()
        gamma, xi, log_norm = inf.posteriors_time_major(lp, lA, logB, L, xi="sum")
        ll = log_norm.sum()
        if Mx > 1:
            resp = ((lcw - logB.unsqueeze(2)).exp() * gamma.unsqueeze(2)).reshape(T, K * Mx, N)
        else:
            resp = gamma
        st = gaussian_statistics(xt, resp, self.covariance_type)
        st["start"] = gamma[0].sum(-1)
        st["trans"] = xi
        st["logB"] = lc
        return st, ll

    @torch.no_grad()
    def _mstep(self, st, xt, valid, mon, it):
        K, Mx, D = self._K, self._M, self._D
        # initial and transition probabilities (structural zeros stay exactly zero)
        start = st["start"].masked_fill(~self.startprob_mask, 0)
        self.log_startprob.copy_((start / start.sum()).log())
        trans = st["trans"].masked_fill(~self.transmat_mask, 0)
        rows = trans.sum(1, keepdim=True)
        newA = trans / rows.clamp_min(1e-300)
        old = self.log_transmat.exp()
        newA = torch.where(rows > 0, newA, old)
        self.log_transmat.copy_(newA.log())
        # emissions
        means, covars, ok = gaussian_mstep(st, self.covariance_type, self._floor())
        post = st["post"]
        dead = (~ok) | (post < 1e-6)
        if Mx > 1:
            wpost = post.view(K, Mx)
            tot = wpost.sum(1, keepdim=True)
            w = torch.where(tot > 0, wpost / tot.clamp_min(1e-300), self.log_weights.exp())
            self.log_weights.copy_(w.log())
        if bool(dead.any()):
            means, covars = self._reseed(means, covars, dead, st, xt, valid)
            self._revive_transitions(dead.view(K, Mx).all(1))
            mon.reseeded.append(it)
        self.means.copy_(means.reshape(self.means.shape))
        self.covars.copy_(covars.reshape(self.covars.shape))

    def _floor(self):
        """The covariance floor of the running fit: a float (absolute) or per-feature floors (D,)."""
        if self._active_floor is not None:
            return self._active_floor
        if isinstance(self.min_covar, float) and self.min_covar_scale is None:
            return self.min_covar
        return torch.tensor(self.min_covar, dtype=torch.float64).expand(self._D).to(self.device)

    def _resolve_floor(self, xt, valid):
        """The floor a fit on x (T, D, N) (valid (T, N)) uses: ``min_covar`` as given (the default scalar
        path, bit-for-bit), or per-feature floors max(min_covar_scale * var_d, min_covar_d)."""
        if self.min_covar_scale is None:
            if isinstance(self.min_covar, float):
                return self.min_covar
            return torch.tensor(self.min_covar, dtype=xt.dtype, device=xt.device)
        x = xt.permute(0, 2, 1)[valid]                       # (M, D) frames
        var = x.var(0) if x.shape[0] > 1 else torch.zeros(self._D, dtype=xt.dtype, device=xt.device)
        base = torch.as_tensor(self.min_covar, dtype=xt.dtype, device=xt.device).expand(self._D)
        return torch.maximum(self.min_covar_scale * var, base)

    def _revive_transitions(self, dead_states):
        """Give re-seeded states back some probability of being entered (else EM could never use
        them again): at least 10% of a uniform share in every allowed row / the start vector."""
        if not bool(dead_states.any()):
            return
        mask, smask = self.transmat_mask, self.startprob_mask
        A = self.log_transmat.exp()
        share = 0.1 / mask.sum(1, keepdim=True).to(A.dtype)
        col = mask & dead_states[None, :]
        A = torch.where(col, torch.maximum(A, share), A)
        A = torch.where(dead_states[:, None] & mask, 1.0 / mask.sum(1, keepdim=True).to(A.dtype), A)
        A = A.masked_fill(~mask, 0)
        self.log_transmat.copy_((A / A.sum(1, keepdim=True)).log())
        p = self.log_startprob.exp()
        ps = torch.where(smask & dead_states, torch.maximum(p, 0.1 / smask.sum().to(p.dtype)), p)
        self.log_startprob.copy_((ps / ps.sum()).log())

    def _reseed(self, means, covars, dead, st, xt, valid):
        """Re-seed components with (almost) no mass at the worst-explained frames, with the global
        covariance of the data."""
        T, D, N = xt.shape
        x = xt.permute(0, 2, 1).reshape(T * N, D)
        v = valid.reshape(-1)
        worst = st["logB"].amax(1).reshape(-1).masked_fill(~v, float("inf"))
        idx = dead.nonzero().flatten()
        order = worst.argsort()[: idx.numel()]
        G = global_covariance(x[v], self.covariance_type, self._floor())
        means = means.clone()
        covars = covars.clone()
        means[idx] = x[order]
        covars[idx] = G
        return means, covars

    @torch.no_grad()
    def _initialize(self, xt, L, valid, gen):
        """init="auto": segmental k-means (left-to-right masks) or k-means (others)."""
        T, D, N = xt.shape
        K, Mx = self._K, self._M
        x = xt.permute(0, 2, 1).reshape(T * N, D)
        v = valid.reshape(-1)
        xv = x[v]
        ctype = self.covariance_type
        G = global_covariance(xv, ctype, self._floor())
        mask, smask = self.transmat_mask, self.startprob_mask
        if is_left_to_right(mask) and K > 1:
            # two starting segmentations, each refined by segmental k-means; keep the better:
            # (a) uniform in time, (b) k-means clusters ranked by their mean normalised time
            uni = uniform_segmentation(L, T, K).T.contiguous()            # (T, N)
            labels, _ = kmeans(xv, K, generator=gen)
            tnorm = (torch.arange(T, device=x.device, dtype=x.dtype)[:, None]
                     / L.clamp_min(1)[None, :].to(x.dtype))[valid]
            onehot = torch.zeros(labels.numel(), K, dtype=x.dtype, device=x.device)
            onehot[torch.arange(labels.numel()), labels] = 1
            mean_t = (onehot * tnorm[:, None]).sum(0) / onehot.sum(0).clamp_min(1)
            rank = torch.empty(K, dtype=torch.long, device=x.device)
            rank[mean_t.argsort()] = torch.arange(K, device=x.device)
            km = torch.full((T, N), -1, dtype=torch.long, device=x.device)
            km[valid] = rank[labels]
            best = None
            for lab0 in (uni, km):
                means, covars, lab = self._segmental_kmeans(xt, x, L, valid, lab0, G)
                U, c = precision_cholesky(covars, ctype)      # one Gaussian per state
                lp, lA = self.log_params()
                ll = float(inf.forward_time_major(lp, lA, gaussian_log_density(xt, means, U, c),
                                                  L).sum())
                if best is None or ll > best[0]:
                    best = (ll, means, covars, lab)
            _, means, covars, lab = best
            self._set_from_labels(lab, valid, means, covars, mask, smask)
        else:
            labels, _ = kmeans(xv, K, generator=gen)
            means, covars, n = gaussians_from_labels(xv, labels, K, ctype, self._floor(), G)
            with torch.no_grad():
                sp = smask.double() / smask.sum()
                A = mask.double() / mask.sum(1, keepdim=True)
                self.log_startprob.copy_(sp.log())
                self.log_transmat.copy_(A.log())
            lab = torch.full((T, N), -1, dtype=torch.long, device=x.device)
            lab[valid] = labels
        if Mx == 1:
            self.means.copy_(means)
            self.covars.copy_(covars)
        else:
            self._init_mixture(x, lab.reshape(-1), means, covars, G, gen)

    def _segmental_kmeans(self, xt, x, L, valid, lab, G, n_rounds=10):
        """Alternate Gaussian estimates from hard labels and Viterbi re-segmentation (with one
        pooled covariance, as in k-means: state-specific covariances would let a broad state
        swallow its neighbours). Sets the parameters; returns (means, covars, labels)."""
        K, ctype = self._K, self.covariance_type
        mask, smask = self.transmat_mask, self.startprob_mask
        prev = None
        means = None
        for _ in range(n_rounds):
            means, covars, n = gaussians_from_labels(x, lab.reshape(-1), K, ctype, self._floor(),
                                                     G, old_means=means)
            self._set_from_labels(lab, valid, means, covars, mask, smask)
            if prev is not None and bool((prev == lab).all()):
                break
            prev = lab
            w = n.clamp_min(1).to(covars.dtype)
            pooled = (covars * w.view(-1, *[1] * (covars.dim() - 1))).sum(0) / w.sum()
            U, c = precision_cholesky(pooled.expand_as(covars).contiguous(), ctype)
            logB = gaussian_log_density(xt, means, U, c)            # (T, K, N)
            lp, lA = self.log_params()
            newlab, _ = inf.viterbi_time_major(lp, lA, logB, L)          # (T, N)
            if bool((torch.bincount(newlab[valid], minlength=K) == 0).any()):
                break
            lab = newlab
        return means, covars, lab

    def _set_from_labels(self, lab, valid, means, covars, mask, smask):
        K = self._K
        if self._M == 1:
            self.means.copy_(means)
            self.covars.copy_(covars)
        a, b = lab[:-1], lab[1:]
        ok = valid[1:] & (a >= 0) & (b >= 0)
        cnt = torch.zeros(K, K, dtype=torch.float64, device=lab.device)
        cnt.index_put_((a[ok], b[ok]), torch.ones(int(ok.sum()), dtype=torch.float64,
                                                  device=lab.device), accumulate=True)
        cnt = (cnt + 1.0).masked_fill(~mask, 0)
        self.log_transmat.copy_((cnt / cnt.sum(1, keepdim=True)).log())
        s = torch.bincount(lab[0][lab[0] >= 0], minlength=K).double() + 1.0
        s = s.masked_fill(~smask, 0)
        self.log_startprob.copy_((s / s.sum()).log())

    def _init_mixture(self, x, labels, means, covars, G, gen):
        K, Mx, D = self._K, self._M, self._D
        ctype = self.covariance_type
        cm = torch.empty(K, Mx, D, dtype=x.dtype, device=x.device)
        cc = torch.empty((K, Mx, D, D) if ctype == "full" else (K, Mx, D), dtype=x.dtype,
                         device=x.device)
        for k in range(K):
            xs = x[labels == k]
            if xs.shape[0] >= Mx:
                lab, _ = kmeans(xs, Mx, generator=gen)
                m, c, _ = gaussians_from_labels(xs, lab, Mx, ctype, self._floor(), covars[k])
            else:
                m = means[k].expand(Mx, D).clone()
                c = covars[k].expand(Mx, *covars.shape[1:]).clone()
            cm[k], cc[k] = m, c
        self.means.copy_(cm)
        self.covars.copy_(cc)
        self.log_weights.fill_(-math.log(Mx))

    # ------------------------------------------------------------------------------------------
    # interop
    # ------------------------------------------------------------------------------------------
    @classmethod
    def from_hmmlearn(cls, model, dtype=torch.float64, device=None) -> "GaussianHMM":
        """Copy an hmmlearn ``GaussianHMM`` / ``GMMHMM`` ("full" or "diag"). The topology mask is
        the support of its ``transmat_``; allowed initial states are the support of ``startprob_``
        plus the states without incoming transitions."""
        if not all(hasattr(model, a) for a in ("n_components", "covariance_type")):
            raise IncompatibleError(f"from_hmmlearn expects an hmmlearn GaussianHMM or GMMHMM; got "
                                    f"{type(model).__name__}")
        missing = [a for a in ("startprob_", "transmat_", "means_", "covars_")
                   if not _has_attr(model, a)]
        if missing:
            raise IncompatibleError(f"model: the hmmlearn model has no fitted parameters ({', '.join(missing)} "
                                    f"missing); expected a fitted model (call its fit, or set them)")
        ctype = getattr(model, "covariance_type", None)
        if ctype not in ("full", "diag"):
            raise IncompatibleError(f"hmmlearn covariance_type {ctype!r} is not supported; expected "
                                    f"'full' or 'diag'")
        K = int(model.n_components)
        means = np.asarray(model.means_, dtype=np.float64)
        n_mix = int(getattr(model, "n_mix", 1)) if means.ndim == 3 else 1
        D = means.shape[-1]
        transmat = np.asarray(model.transmat_, dtype=np.float64)
        startprob = np.asarray(model.startprob_, dtype=np.float64)
        mask = transmat != 0
        hm = cls(K, D, topology=mask, covariance_type=ctype, n_mix=n_mix,
                 min_covar=float(getattr(model, "min_covar", 1e-3)), dtype=dtype, device=device)
        start = hm.startprob_mask | torch.as_tensor(startprob != 0, device=hm.device)
        hm.startprob_mask.copy_(start)
        hm.startprob_ = startprob
        hm.transmat_ = transmat
        hm.means_ = means
        if n_mix > 1:
            hm.weights_ = np.asarray(model.weights_, dtype=np.float64)
            cov = np.asarray(model.covars_, dtype=np.float64)
        else:
            cov = np.asarray(model.covars_, dtype=np.float64)
        hm.covars_ = cov
        return hm

    def to_hmmlearn(self):
        """An hmmlearn model with the same parameters (hmmlearn must be installed). Its EM priors are
        switched off (covars_prior=0, covars_weight=1, means_weight=0) so that its ``fit`` matches
        this model's (except the min_covar floor and state re-seeding, which hmmlearn lacks). hmmlearn's
        ``min_covar`` is one number: a model with per-feature floors (``min_covar`` a sequence, or
        ``min_covar_scale``) passes the smallest floor (of ``covar_floor_`` after a fit)."""
        try:
            from hmmlearn import hmm as hl
        except ImportError as e:  # pragma: no cover
            raise IncompatibleError("to_hmmlearn needs hmmlearn (pip install hmmlearn)") from e
        fl = self.covar_floor_ if self.covar_floor_ is not None else self.min_covar
        mc = float(min(fl.tolist() if torch.is_tensor(fl) else fl)) if not isinstance(fl, float) else fl
        kw = dict(covariance_type=self.covariance_type, min_covar=mc,
                  init_params="", means_prior=0.0, means_weight=0.0, n_iter=10)
        if self._M == 1:
            m = hl.GaussianHMM(self._K, covars_prior=0.0, covars_weight=1.0, **kw)
        else:
            m = hl.GMMHMM(self._K, n_mix=self._M, covars_prior=0.0, covars_weight=1.0,
                          weights_prior=1.0, **kw)
        m.n_features = self._D
        m.startprob_ = self.startprob_.double().cpu().numpy()
        m.transmat_ = self.transmat_.double().cpu().numpy()
        m.means_ = self.means_.double().cpu().numpy()
        c = self.covars.detach().double().cpu().numpy()
        m.covars_ = c
        if self._M > 1:
            m.weights_ = self.weights_.double().cpu().numpy()
        return m
