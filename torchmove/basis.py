"""Per-joint PCA basis of joint trajectories, in continuous normalised time (Kwon & Park 2008, Sec. II).

For each joint j the N demonstrations sampled at M instants form X_j (M x N). Eq. (1): the sample
covariance ``C_j = 1/N sum_n (x_n - x_mean)(x_n - x_mean)^T`` (M x M, divisor N, not N - 1) is
eigen-decomposed (``torch.linalg.eigh``, eigenvalues sorted descending, clamped at 0). Eq. (2): the
smallest p_j with ``sum_{i<=p_j} l_i / sum_i l_i >= variance`` components are kept (or a fixed
``n_components`` for every joint). The basis tensor uses ``p = max_j p_j`` components for every joint so
that weights form one (J, p + 1) tensor; slots a joint does not use hold zero components, are masked out by
``component_mask`` (J, p) and get bounds [0, 0].

Conventions (units and normalisation):

* Normalised time ``t`` in [0, 1]; the training instants are ``t_k = k / (M - 1)``, k = 0..M-1.
  Derivatives (``derivative=1, 2``) are with respect to normalised time; a movement of duration ``D``
  seconds has physical derivatives ``d^k q/ds^k = D^-k d^k q/dt^k`` (the primitive applies its duration).
* Components are scaled to unit RMS over the training instants: ``b_i(t_k) = sqrt(M) v_i[k]`` with ``v_i``
  the unit eigenvector. A weight is therefore in radians (the RMS amplitude of the deviation it adds)
  and does not depend on M; the constant offset (last weight) is in radians too.
* Eigenvector signs are deterministic: the entry of largest magnitude is positive (the first entry
  within a relative 1e-6 of the largest magnitude, so that near-ties do not depend on rounding).
* The mean and the components are replaced by Legendre least-squares fits in ``x = 2 t - 1`` (QR).
  ``degree="auto"`` picks the smallest common degree d <= min(M - 1, max_degree) for which every curve's
  relative RMS fit error over the training instants is <= ``fit_tol``; the error of a component is
  RMS(fit - b_i) / RMS(b_i) (= RMS residual, since RMS(b_i) = 1); the error of the mean is
  RMS(fit - mean) / max(RMS(mean - time average of mean), sqrt(eps) max(1, max|mean|)).
  The chosen degree is ``.degree`` and the errors ``.fit_error_`` (J, p + 1): column 0 the mean,
  columns 1..p the components (masked slots 0). If no degree up to the cap reaches ``fit_tol``, the cap
  is the degree. At the full cap (``max_degree`` = 30, the highest well-conditioned degree on a uniform
  grid, or M - 1) a curve whose error there still exceeds ``warn_tol`` (5 %) is noise at the sampling
  scale (IK noise of real takes): it gets a smoothing fit at the degree minimising generalised
  cross-validation, ``GCV_d = (err_d / (1 - (d + 1) / M))^2`` (its higher Legendre coefficients are zero;
  ``metadata["smoothing_fit"]`` True, ``"smoothing_degrees"`` {"joint,curve": degree}; no warning).
  Below the full cap (a user-set ``max_degree``) such a curve gives a ``RuntimeWarning`` instead. The errors are in ``fit_error_`` and
  ``metadata["fit_error_max"]``.
* A trajectory (eq. 3): ``q_j(t) = mean_j(t) + sum_i c_ji b_ji(t) + c_j,p+1``; weights (..., J, p + 1).
* ``project(q)``: the component weights are the least-squares weights of ``q - mean`` on the fitted
  components alone at the training instants (``min_c || q_j - mean_j - B_j c ||``, pseudo-inverse with
  relative cut-off sqrt(eps)); for the (orthogonal) components that is the orthogonal projection that
  defines the weight box below, so the training demonstrations project inside ``bounds(0)`` (up to the
  polynomial fit error). The offset is then the time average of what is left,
  ``c_j[p] = mean_t(q_j - mean_j - B_j c)``. Fitting components and offset jointly would give large,
  cancelling weights, since a slowly varying component is nearly collinear with the constant.
* ``bounds``: ``|c_i| <= p_i,max (1 + delta)`` where ``p_i,max = max_n |<x_n - mean, v_i>| / sqrt(M)`` is the
  largest absolute orthogonal projection of a training demonstration on (unit-RMS) component i
  (``projection_max_``); the offset is within +-offset_bound.
* Constant joints (RMS standard deviation over the demonstrations <= 100 eps max(1, max|x|)) keep their
  mean and get no component. Components beyond a joint's numerical rank are masked as well.

Fitting is done in float64 whatever the input dtype; the result is cast to the input dtype (``.to()``
changes it later). Everything else is batched and differentiable with respect to weights / times.
"""
from __future__ import annotations

import math
import warnings
from numbers import Integral, Real
from typing import Any

import torch
from torch import nn

from .errors import (DataFormatError, IncompatibleError, ParameterError, ShapeError, require_finite)
from .polynomials import legendre_eval, legendre_fit

__all__ = ["PCABasis"]

FORMAT = "torchmove.PCABasis"
FORMAT_VERSION = 1

_PERSISTENT = ("mean_coef_", "component_coef_", "mean_", "eigenvectors_", "eigenvalues_",
               "explained_variance_ratio_", "component_mask", "projection_max_", "fit_error_",
               "n_components_per_joint_", "total_variance_")


def _as_tensor(x: Any, name: str, dtype=None, device=None) -> torch.Tensor:
    if hasattr(x, "to_tensor") and not isinstance(x, torch.Tensor):
        x = x.to_tensor()
    if isinstance(x, torch.Tensor):
        t = x
        if dtype is not None:
            t = t.to(dtype=dtype)
        if device is not None:
            t = t.to(device=device)
    else:
        try:
            t = torch.as_tensor(x, dtype=dtype, device=device)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ShapeError(f"{name} could not be converted to a tensor ({exc}); expected a numeric "
                             f"array") from exc
    if not (t.is_floating_point() or t.dtype in (torch.int32, torch.int64, torch.int16, torch.int8,
                                                   torch.uint8)):
        raise ShapeError(f"{name} has dtype {t.dtype}; expected real numbers")
    if not t.is_floating_point():
        t = t.to(torch.get_default_dtype() if dtype is None else dtype)
    return t


class PCABasis(nn.Module):
    """Per-joint PCA basis with polynomial mean and components; see the module docstring.

    Build with :meth:`fit` (or :meth:`from_dict`). All tensors are buffers, so ``.to(dtype/device)``
    moves them. Main attributes (J joints, p components, M training instants, d the degree):

    * ``mean_`` (M, J), ``eigenvectors_`` (J, M, p) unit eigenvectors (masked slots 0),
      ``eigenvalues_`` (J, M) all eigenvalues of eq. (1), descending; ``total_variance_`` (J,).
    * ``explained_variance_ratio_`` (J, p), ``component_mask`` (J, p) bool,
      ``n_components_per_joint_`` (J,) long, ``projection_max_`` (J, p) (weight units).
    * ``mean_coef_`` (d + 1, J), ``component_coef_`` (d + 1, J, p): Legendre coefficients.
    * ``degree``, ``fit_error_`` (J, p + 1), ``n_components`` (p), ``n_joints`` (J), ``M``.
    """

    def __init__(self, tensors: dict[str, torch.Tensor], metadata: dict[str, Any]):
        super().__init__()
        missing = [k for k in _PERSISTENT if k not in tensors]
        if missing:
            raise DataFormatError(f"PCABasis state is missing tensors {missing}; expected all of "
                                  f"{list(_PERSISTENT)}")
        for k in _PERSISTENT:
            self.register_buffer(k, tensors[k])
        self.metadata = dict(metadata)
        self._check_consistency()
        self._build_cache()
        # keep the derived caches in sync when tensors are replaced through load_state_dict
        self.register_load_state_dict_post_hook(lambda module, _incompatible: module._build_cache())

    # ------------------------------------------------------------------ construction
    @classmethod
    def fit(cls, q: Any, variance: float | None = 0.8, n_components: int | None = None,
            degree: int | str = "auto", *, fit_tol: float = 1e-3, max_degree: int = 30,
            warn_tol: float = 0.05) -> "PCABasis":
        """Fit the basis to demonstrations.

        Args:
            q: (N, M, J) joint trajectories (radians) at M uniform instants; a tensor, an array, or an
                object with ``to_tensor()`` (e.g. :class:`torchmove.data.Demonstrations`).
            variance: threshold T of eq. (2) in (0, 1]; used when ``n_components`` is None.
            n_components: fixed number of components for every joint (1 <= n <= N - 1, n <= M);
                joints of lower numerical rank (constant joints) get masked zero components.
            degree: ``"auto"`` or a fixed polynomial degree 0 <= degree <= M - 1.
            fit_tol: relative RMS tolerance of the automatic degree choice (> 0).
            max_degree: cap of the automatic degree (the cap is min(M - 1, max_degree)); 30 keeps the
                Legendre least squares well conditioned (cond ~13 on 100 uniform samples; ~1e4 at 50).
            warn_tol: curves still missed by more than this at the cap get the smoothing fit, or a
                RuntimeWarning below the default cap (see the module docstring; the figure "3", whose cusp
                gives ~1-3 % at degree 30, fits at the cap without either).

        Raises:
            ShapeError: q not 3-D, N < 2, M < 2, J < 1, or fewer demonstrations than needed for
                ``n_components`` (the centred data have rank <= N - 1).
            NonFiniteError: q holds NaN/inf.
            ParameterError: variance outside (0, 1], bad n_components / degree / fit_tol.
        """
        x_in = _as_tensor(q, "q")
        if x_in.dim() != 3:
            raise ShapeError(f"q has shape {tuple(x_in.shape)}; expected (N, M, J) = (demonstrations, "
                             f"time samples, joints)")
        n, m, j = x_in.shape
        if n < 2:
            raise ShapeError(f"q holds {n} demonstration(s); expected at least 2 for a PCA basis")
        if m < 2:
            raise ShapeError(f"q has {m} time sample(s) per demonstration; expected at least 2")
        if j < 1:
            raise ShapeError("q has 0 joints; expected at least 1")
        require_finite(x_in, "q")
        out_dtype = x_in.dtype if x_in.is_floating_point() else torch.float64
        device = x_in.device
        if n_components is None:
            if isinstance(variance, bool) or not isinstance(variance, Real) or not math.isfinite(
                    float(variance)) or not 0.0 < float(variance) <= 1.0:
                raise ParameterError(f"variance is {variance!r}; expected a number in (0, 1] (the "
                                     f"fraction of variance the components must explain)")
            variance = float(variance)
        else:
            if isinstance(n_components, bool) or not isinstance(n_components, Integral) or n_components < 1:
                raise ParameterError(f"n_components is {n_components!r}; expected an integer >= 1 or None")
            n_components = int(n_components)
            if n_components > n - 1:
                raise ShapeError(
                    f"n_components={n_components} needs at least {n_components + 1} demonstrations (the "
                    f"centred data of N demonstrations have rank <= N - 1); got {n}")
            if n_components > m:
                raise ShapeError(f"n_components={n_components} exceeds the {m} time samples per "
                                 f"demonstration; expected n_components <= M")
            if variance is not None and (isinstance(variance, bool) or not isinstance(variance, Real) or
                                         not 0.0 < float(variance) <= 1.0):
                raise ParameterError(f"variance is {variance!r}; expected a number in (0, 1] or None")
        if isinstance(fit_tol, bool) or not isinstance(fit_tol, Real) or not (
                math.isfinite(float(fit_tol)) and float(fit_tol) > 0):
            raise ParameterError(f"fit_tol is {fit_tol!r}; expected a positive number")
        if isinstance(max_degree, bool) or not isinstance(max_degree, Integral) or max_degree < 0:
            raise ParameterError(f"max_degree is {max_degree!r}; expected an integer >= 0")
        if degree == "auto":
            auto = True
        elif isinstance(degree, Integral) and not isinstance(degree, bool) and 0 <= degree <= m - 1:
            auto = False
            degree = int(degree)
        else:
            raise ParameterError(f"degree is {degree!r}; expected 'auto' or an integer in [0, {m - 1}] "
                                 f"(M - 1, M = {m} samples)")

        f64 = torch.float64
        x = x_in.to(f64)
        eps_in = torch.finfo(out_dtype).eps
        mean = x.mean(dim=0)                                   # (M, J)
        dev = (x - mean).permute(2, 0, 1)                      # (J, N, M)
        cov = dev.transpose(-1, -2) @ dev / n                  # (J, M, M), eq. (1)
        cov = 0.5 * (cov + cov.transpose(-1, -2))
        evals, evecs = torch.linalg.eigh(cov)
        evals = evals.flip(-1).clamp_min(0.0)                  # (J, M) descending
        evecs = evecs.flip(-1)                                 # (J, M, M) columns
        # deterministic sign: the largest-|.| entry of each eigenvector is positive; near-ties (e.g. the
        # two symmetric peaks of an antisymmetric component) resolve to the first (earliest) entry
        mag = evecs.abs()
        near = mag >= mag.amax(dim=-2, keepdim=True) * (1.0 - 1e-6)
        idx = near.to(torch.int8).argmax(dim=-2, keepdim=True)  # (J, 1, M): first near-maximal entry
        sgn = torch.sign(torch.gather(evecs, -2, idx))
        sgn = torch.where(sgn == 0, torch.ones_like(sgn), sgn)
        evecs = evecs * sgn

        total = evals.sum(-1)                                  # (J,)
        scale_x = x.abs().amax(dim=(0, 1)).clamp_min(1.0)      # (J,)
        constant = torch.sqrt(total / m) <= 100.0 * eps_in * scale_x
        lmax = evals[:, :1]
        rank = ((evals > lmax * (m * torch.finfo(f64).eps * 10.0)) & ~constant[:, None]).sum(-1)
        if n_components is None:
            ratio = evals.cumsum(-1) / torch.where(total > 0, total, torch.ones_like(total))[:, None]
            reached = ratio >= variance - 1e-10
            p_j = reached.to(torch.int64).argmax(-1) + 1
            p_j = torch.minimum(p_j, rank).clamp_min(0)
            p_j = torch.where(constant, torch.zeros_like(p_j), p_j)
            p = int(p_j.max())
        else:
            p = n_components
            p_j = torch.clamp(rank, max=p)
        if int(p_j.max()) == 0:
            raise DataFormatError(
                f"q has no variance in any joint (the {n} demonstrations are identical{' and all zero' if bool((x == 0).all()) else ''}); "
                f"expected demonstrations that differ (a PCA basis needs at least one component)")
        slots = torch.arange(p, device=device)
        mask = slots[None, :] < p_j[:, None]                   # (J, p)
        maskf = mask.to(f64)
        vec = evecs[:, :, :p] * maskf[:, None, :]              # (J, M, p)
        evr = torch.where(mask, evals[:, :p] / torch.where(total > 0, total, torch.ones_like(total))[:, None],
                          torch.zeros_like(evals[:, :p]))
        proj = torch.einsum("jnm,jmp->jnp", dev, vec) / math.sqrt(m)   # (J, N, p) weight units
        pmax = proj.abs().amax(dim=1) if p > 0 else torch.zeros(j, 0, dtype=f64, device=device)

        # ---- polynomial fits of [mean, b_1..b_p]
        t = torch.linspace(0.0, 1.0, m, dtype=f64, device=device)
        curves = torch.cat([mean[:, :, None], math.sqrt(m) * vec.transpose(0, 1)], dim=-1)  # (M, J, p+1)
        mean_rms = (mean - mean.mean(0)).pow(2).mean(0).sqrt()
        mean_scale = torch.maximum(mean_rms, math.sqrt(torch.finfo(f64).eps) *
                                   mean.abs().amax(0).clamp_min(1.0))
        scales = torch.cat([mean_scale[:, None], torch.ones(j, p, dtype=f64, device=device)], dim=-1)
        flat = curves.reshape(m, -1)

        def fit_at(d):
            coef = legendre_fit(t, flat, d)
            resid = legendre_eval(t, coef) - flat
            err = resid.pow(2).mean(0).sqrt().reshape(j, p + 1) / scales
            err = torch.cat([err[:, :1], torch.where(mask, err[:, 1:], torch.zeros_like(err[:, 1:]))], -1)
            return coef, err, resid

        smoothing, smoothing_degrees = False, {}
        if auto:
            cap = min(m - 1, int(max_degree))
            chosen, fits = None, []
            for d in range(cap + 1):
                coef, err, resid = fit_at(d)
                fits.append((coef, err, resid))
                if bool((err <= fit_tol).all()):
                    chosen = d
                    break
            if chosen is None:
                chosen = cap
                coef, err, resid = fits[cap]
                # a curve the cap misses by more than warn_tol is noisy (IK noise of real takes): it gets a
                # smoothing fit at the degree minimising generalised cross-validation,
                # (err_d / (1 - (d + 1) / M))^2 (its higher Legendre coefficients are zero)
                errs = torch.stack([e for _, e, _ in fits])                       # (cap + 1, J, p + 1)
                dof = 1.0 - torch.arange(1, cap + 2, dtype=f64, device=device) / m
                gcv = errs.pow(2) / dof.clamp_min(1e-12).pow(2)[:, None, None]
                best = gcv.argmin(0)                                              # (J, p + 1)
                # only at the full cap (30, the highest well-conditioned degree, or M - 1): a curve missed by
                # more than warn_tol there is noise at the sampling scale; a lower, user-set cap warns
                full_cap = cap >= min(m - 1, 30)
                noisy = (err > warn_tol) & full_cap
                if bool(noisy.any()):
                    smoothing = True
                    coef = coef.clone().reshape(cap + 1, j, p + 1)
                    err = err.clone()
                    for jj, kk in noisy.nonzero().tolist():
                        dj = int(best[jj, kk])
                        coef[:, jj, kk] = 0.0
                        coef[: dj + 1, jj, kk] = fits[dj][0].reshape(dj + 1, j, p + 1)[:, jj, kk]
                        err[jj, kk] = errs[dj, jj, kk]
                    coef = coef.reshape(cap + 1, -1)
                    smoothing_degrees = {f"{jj},{kk}": int(best[jj, kk]) for jj, kk in noisy.nonzero().tolist()}
                bad = (err > warn_tol) & ~noisy
                if bool(bad.any()):
                    warnings.warn(
                        f"PCABasis: no polynomial degree <= {cap} fits every curve to the relative RMS "
                        f"tolerance {fit_tol:g}; the worst error at degree {cap} is {float(err[bad].max()):.3g} "
                        f"(> {warn_tol:g}) and still falling with the degree (not noise). Raise max_degree "
                        f"or pass degree= (a much higher degree is ill-conditioned on a uniform grid).",
                        RuntimeWarning, stacklevel=2)
            degree = chosen
        else:
            coef, err, _ = fit_at(degree)
        coef = coef.reshape(degree + 1, j, p + 1)
        tensors = {
            "mean_coef_": coef[:, :, 0].contiguous(),
            "component_coef_": (coef[:, :, 1:] * maskf).contiguous(),
            "mean_": mean,
            "eigenvectors_": vec.contiguous(),
            "eigenvalues_": evals.contiguous(),
            "explained_variance_ratio_": evr.contiguous(),
            "component_mask": mask,
            "projection_max_": pmax.contiguous(),
            "fit_error_": err.contiguous(),
            "n_components_per_joint_": p_j.to(torch.int64),
            "total_variance_": total,
        }
        tensors = {k: (v.to(out_dtype) if v.is_floating_point() else v) for k, v in tensors.items()}
        metadata = {"degree": int(degree), "n_components": int(p), "M": int(m), "n_joints": int(j),
                    "n_demonstrations": int(n), "variance": None if variance is None else float(variance),
                    "n_components_requested": n_components, "degree_requested": "auto" if auto else int(degree),
                    "fit_tol": float(fit_tol), "max_degree": int(max_degree), "smoothing_fit": smoothing,
                    "smoothing_degrees": smoothing_degrees,
                    "fit_error_max": float(err.max())}
        return cls(tensors, metadata)

    def _check_consistency(self) -> None:
        md = self.metadata
        try:
            d, p, m, j = int(md["degree"]), int(md["n_components"]), int(md["M"]), int(md["n_joints"])
        except (KeyError, TypeError, ValueError) as exc:
            raise DataFormatError(f"PCABasis metadata {md!r} lacks degree/n_components/M/n_joints "
                                  f"({exc})") from exc
        expect = {"mean_coef_": (d + 1, j), "component_coef_": (d + 1, j, p), "mean_": (m, j),
                  "eigenvectors_": (j, m, p), "explained_variance_ratio_": (j, p),
                  "component_mask": (j, p), "projection_max_": (j, p), "fit_error_": (j, p + 1),
                  "n_components_per_joint_": (j,), "total_variance_": (j,)}
        for k, shape in expect.items():
            if tuple(getattr(self, k).shape) != shape:
                raise DataFormatError(f"PCABasis tensor {k} has shape {tuple(getattr(self, k).shape)}; "
                                      f"expected {shape} from the metadata")
        if self.eigenvalues_.dim() != 2 or self.eigenvalues_.shape[0] != j:
            raise DataFormatError(f"PCABasis tensor eigenvalues_ has shape {tuple(self.eigenvalues_.shape)};"
                                  f" expected ({j}, M)")
        if self.component_mask.dtype != torch.bool:
            raise DataFormatError("PCABasis tensor component_mask must be bool")

    def _build_cache(self) -> None:
        """Non-persistent buffers: basis at the training instants and the pseudo-inverses."""
        m, p = self.M, self.n_components
        dtype, device = self.mean_coef_.dtype, self.mean_coef_.device
        t = torch.linspace(0.0, 1.0, m, dtype=dtype, device=device)
        self.register_buffer("t_train", t, persistent=False)
        for d in (0, 1, 2):
            mu, comp = self._evaluate_raw(t, d)
            self.register_buffer(f"_mean_t{d}", mu, persistent=False)
            self.register_buffer(f"_comp_t{d}", comp, persistent=False)
        f64 = torch.float64
        comp = self._comp_t0.to(f64)
        self.register_buffer("_project_pinv", torch.linalg.pinv(
            comp.transpose(0, 1), rtol=math.sqrt(torch.finfo(dtype).eps)).to(dtype), persistent=False)  # (J, p, M)
        ends = torch.tensor([0.0, 1.0], dtype=f64, device=device)
        _, b0 = self._evaluate_raw(ends, 0, f64)             # (2, J, p)
        _, b1 = self._evaluate_raw(ends, 1, f64)
        one = torch.ones(2, self.n_joints, 1, dtype=f64, device=device)
        rows = torch.cat([torch.cat([b0, one], -1), torch.cat([b1, 0 * one], -1)], 0)  # (4, J, p+1)
        self.register_buffer("_interp_a", rows.transpose(0, 1).to(dtype), persistent=False)  # (J, 4, p+1)
        m0, _ = self._evaluate_raw(ends, 0, f64)
        m1, _ = self._evaluate_raw(ends, 1, f64)
        self.register_buffer("_interp_mu", torch.cat([m0, m1], 0).to(dtype), persistent=False)  # (4, J)
        self.register_buffer("_interp_pinv", torch.linalg.pinv(rows.transpose(0, 1)).to(dtype),
                             persistent=False)               # (J, p+1, 4)

    def _apply(self, fn, recurse=True):  # keep caches consistent after .to()
        out = super()._apply(fn, recurse)
        if hasattr(self, "_interp_pinv"):
            self._build_cache()
        return out

    # ------------------------------------------------------------------ properties
    @property
    def n_components(self) -> int:
        """p: the number of component slots per joint (weights have p + 1 entries per joint)."""
        return int(self.metadata["n_components"])

    @property
    def n_joints(self) -> int:
        return int(self.metadata["n_joints"])

    @property
    def M(self) -> int:  # noqa: N802 - the paper's name
        """Number of training instants."""
        return int(self.metadata["M"])

    @property
    def degree(self) -> int:
        """Degree of the Legendre fits of the mean and the components."""
        return int(self.metadata["degree"])

    @property
    def dtype(self) -> torch.dtype:
        return self.mean_coef_.dtype

    @property
    def device(self) -> torch.device:
        return self.mean_coef_.device

    def extra_repr(self) -> str:
        return (f"n_joints={self.n_joints}, n_components={self.n_components}, M={self.M}, "
                f"degree={self.degree}")

    # ------------------------------------------------------------------ evaluation
    def _evaluate_raw(self, t, derivative, dtype=None):
        mc, cc = self.mean_coef_, self.component_coef_
        if dtype is not None:
            mc, cc = mc.to(dtype), cc.to(dtype)
        return legendre_eval(t, mc, derivative), legendre_eval(t, cc, derivative)

    def _times(self, t: Any) -> torch.Tensor:
        tt = _as_tensor(t, "t", dtype=self.dtype, device=self.device)
        if tt.dim() == 0:
            tt = tt.reshape(1)
        if tt.dim() != 1:
            raise ShapeError(f"t has shape {tuple(tt.shape)}; expected (T,) normalised times")
        require_finite(tt, "t")
        if tt.numel() and (bool((tt < -1e-9).any()) or bool((tt > 1 + 1e-9).any())):
            raise ParameterError(f"t ranges over [{float(tt.min()):g}, {float(tt.max()):g}]; expected "
                                 f"normalised times in [0, 1] (the polynomials do not extrapolate)")
        return tt

    @staticmethod
    def _check_derivative(derivative: Any) -> int:
        if isinstance(derivative, bool) or derivative not in (0, 1, 2):
            raise ParameterError(f"derivative is {derivative!r}; expected 0, 1 or 2")
        return int(derivative)

    def evaluate(self, t: Any = None, derivative: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and components (or their derivatives w.r.t. normalised time) at times ``t``.

        Args:
            t: (T,) normalised times in [0, 1]; None = the M training instants.
            derivative: 0, 1 or 2.

        Returns:
            mean (T, J) and components (T, J, p) (masked slots 0).
        """
        d = self._check_derivative(derivative)
        if t is None:
            return getattr(self, f"_mean_t{d}"), getattr(self, f"_comp_t{d}")
        return self._evaluate_raw(self._times(t), d)

    def _check_weights(self, weights: Any) -> torch.Tensor:
        w = weights if isinstance(weights, torch.Tensor) else _as_tensor(weights, "weights", self.dtype,
                                                                          self.device)
        want = (self.n_joints, self.n_components + 1)
        if w.dim() < 2 or tuple(w.shape[-2:]) != want:
            raise ShapeError(f"weights have shape {tuple(w.shape)}; expected (..., {want[0]}, {want[1]}) "
                             f"= (..., joints, {self.n_components} component weights + 1 constant offset)")
        if not w.is_floating_point():
            w = w.to(self.dtype)
        if w.device != self.device:
            raise IncompatibleError(f"weights are on {w.device}; the basis is on {self.device}")
        return w

    def trajectory(self, weights: Any, t: Any = None, derivative: int = 0) -> torch.Tensor:
        """Joint trajectories of eq. (3) for weights (..., J, p + 1) -> (..., T, J) (radians).

        ``t`` (T,) normalised times (None = the M training instants); ``derivative`` 0, 1 or 2 gives the
        derivative with respect to normalised time (the offset contributes 0). The result has the dtype
        of ``weights`` and is differentiable with respect to them. Weights are not checked for NaN here
        (hot path of generation).
        """
        w = self._check_weights(weights)
        mu, comp = self.evaluate(t, derivative)
        mu, comp = mu.to(w.dtype), comp.to(w.dtype)
        p = self.n_components
        q = torch.einsum("tjp,...jp->...tj", comp, w[..., :p]) + mu
        if derivative == 0:
            q = q + w[..., None, :, p]
        return q

    def project(self, q: Any) -> torch.Tensor:
        """Weights (..., J, p + 1) of trajectories q (..., M, J) at the training instants.

        Component weights by least squares on the components, then the offset as the mean residual (see
        the module docstring); masked slots get 0.
        """
        x = _as_tensor(q, "q", dtype=None, device=self.device)
        if x.dim() < 2 or tuple(x.shape[-2:]) != (self.M, self.n_joints):
            raise ShapeError(f"q has shape {tuple(x.shape)}; expected (..., {self.M}, {self.n_joints}) = "
                             f"(..., training instants M, joints): resample to M first")
        require_finite(x, "q")
        x = x.to(self.dtype)
        r = x - self._mean_t0
        c = torch.einsum("jkm,...mj->...jk", self._project_pinv, r)                 # (..., J, p)
        offset = (r - torch.einsum("mjk,...jk->...mj", self._comp_t0, c)).mean(-2)  # (..., J)
        return torch.cat([c, offset[..., None]], -1)

    def bounds(self, delta: float = 0.3, offset_bound: float = math.pi / 2) -> tuple[torch.Tensor, torch.Tensor]:
        """Search-space box of the weights: (low, high), each (J, p + 1).

        ``|c_i| <= projection_max_[i] (1 + delta)`` for the components (masked slots [0, 0]) and
        ``|c_{p+1}| <= offset_bound`` (radians) for the constant offset.
        """
        for name, v in (("delta", delta), ("offset_bound", offset_bound)):
            if isinstance(v, bool) or not isinstance(v, Real) or not math.isfinite(float(v)) or float(v) < 0:
                raise ParameterError(f"{name} is {v!r}; expected a finite number >= 0")
        high_c = self.projection_max_ * (1.0 + float(delta))
        high_c = torch.where(self.component_mask, high_c, torch.zeros_like(high_c))
        high = torch.cat([high_c, torch.full((self.n_joints, 1), float(offset_bound), dtype=self.dtype,
                                             device=self.device)], -1)
        return -high, high

    def interpolate(self, q_start: Any, q_goal: Any, dq_start: Any = 0.0, dq_goal: Any = 0.0) -> torch.Tensor:
        """Eq. (4): weights (..., J, p + 1) whose trajectory meets q(0), q(1), dq/dt(0), dq/dt(1).

        Args:
            q_start, q_goal: (..., J) joint values (radians) at t = 0 and t = 1, e.g. (B, J).
            dq_start, dq_goal: (..., J) or scalars: velocities with respect to normalised time (multiply
                physical velocities in rad/s by the movement's duration).

        Returns:
            (..., J, p + 1) weights: per joint ``pinv(A_j) r_j`` with A_j the 4 x (p + 1) boundary matrix;
            exact when A_j is square and invertible (p = 3), the minimum-norm exact solution when p > 3,
            the least-squares solution when p < 3 (boundary values then in general not met).
        """
        qs = _as_tensor(q_start, "q_start", self.dtype, self.device)
        qg = _as_tensor(q_goal, "q_goal", self.dtype, self.device)
        vs = _as_tensor(dq_start, "dq_start", self.dtype, self.device)
        vg = _as_tensor(dq_goal, "dq_goal", self.dtype, self.device)
        j = self.n_joints
        for name, v, allow_scalar in (("q_start", qs, False), ("q_goal", qg, False), ("dq_start", vs, True),
                                      ("dq_goal", vg, True)):
            if v.dim() == 0 and allow_scalar:
                continue
            if v.dim() == 0 or v.shape[-1] != j:
                raise ShapeError(f"{name} has shape {tuple(v.shape)}; expected (..., {j}) (one value per joint)"
                                 + (" or a scalar" if allow_scalar else ""))
            require_finite(v, name)
        try:
            shape = torch.broadcast_shapes(qs.shape, qg.shape, vs.shape, vg.shape)
        except RuntimeError as exc:
            raise ShapeError(f"q_start {tuple(qs.shape)}, q_goal {tuple(qg.shape)}, dq_start {tuple(vs.shape)},"
                             f" dq_goal {tuple(vg.shape)} do not broadcast; expected (..., {j}) each") from exc
        mu = self._interp_mu                                  # (4, J): mean, mean' at t = 0, 1
        rhs = torch.stack([(qs - mu[0]).expand(shape), (qg - mu[1]).expand(shape),
                           (vs - mu[2]).expand(shape), (vg - mu[3]).expand(shape)], dim=-1)  # (..., J, 4)
        w = torch.einsum("jkr,...jr->...jk", self._interp_pinv, rhs)
        # one step of iterative refinement: the boundary matrix is often ill-conditioned (demonstrations
        # that share a start pose have components ~0 at t = 0), refinement restores full accuracy
        res = rhs - torch.einsum("jrk,...jk->...jr", self._interp_a, w)
        return w + torch.einsum("jkr,...jr->...jk", self._interp_pinv, res)

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """{"format", "format_version", "tensors": {name: tensor}, "metadata": JSON-able dict}."""
        return {"format": FORMAT, "format_version": FORMAT_VERSION,
                "tensors": {k: getattr(self, k).detach().clone() for k in _PERSISTENT},
                "metadata": dict(self.metadata)}

    @classmethod
    def from_dict(cls, state: dict[str, Any]) -> "PCABasis":
        """Inverse of :meth:`to_dict` (raises DataFormatError on a foreign / newer / malformed dict)."""
        if not isinstance(state, dict) or state.get("format") != FORMAT:
            raise DataFormatError(f"not a {FORMAT} state (format={state.get('format') if isinstance(state, dict) else type(state).__name__!r}); expected a dict from PCABasis.to_dict()")
        ver = state.get("format_version")
        if not isinstance(ver, int) or ver < 1:
            raise DataFormatError(f"{FORMAT} state has format_version {ver!r}; expected an integer >= 1")
        if ver > FORMAT_VERSION:
            raise DataFormatError(f"{FORMAT} state has format_version {ver}, newer than the supported "
                                  f"{FORMAT_VERSION}; upgrade torchmove to load it")
        tensors, md = state.get("tensors"), state.get("metadata")
        if not isinstance(tensors, dict) or not isinstance(md, dict) or not all(
                isinstance(v, torch.Tensor) for v in tensors.values()):
            raise DataFormatError(f"{FORMAT} state needs 'tensors' (dict of tensors) and 'metadata' (dict)")
        return cls(dict(tensors), md)
