"""Parameter initialisation for EM: uniform time segmentation, segmental k-means, k-means."""
from __future__ import annotations

import torch

from .emissions import floor_covariance

__all__ = ["uniform_segmentation", "kmeans", "gaussians_from_labels", "global_covariance"]


def uniform_segmentation(lengths: torch.Tensor, T: int, K: int) -> torch.Tensor:
    """(N, T) long: frame t of a sequence of length L goes to state floor(t K / L); -1 past the end."""
    t = torch.arange(T, device=lengths.device)[None, :]
    lab = (t * K) // lengths[:, None]
    return torch.where(t < lengths[:, None], lab.clamp_max(K - 1), torch.full_like(lab, -1))


def global_covariance(x: torch.Tensor, covariance_type: str, min_covar) -> torch.Tensor:
    """Covariance (D, D) or variances (D,) of all frames x (M, D), floored (also relative to its
    scale, so that constant features do not give singular matrices). ``min_covar``: a number or
    per-feature floors (D,) (:func:`~torchmove.hmm.emissions.floor_covariance`)."""
    D = x.shape[1]
    xc = x - x.mean(0)
    cov = xc.T @ xc / max(x.shape[0] - 1, 1) if x.shape[0] > 1 else torch.eye(D, dtype=x.dtype,
                                                                             device=x.device)
    scale = float(torch.diagonal(cov).mean()) if D else 1.0
    if torch.is_tensor(min_covar) and min_covar.dim() == 1:
        floor = min_covar.to(dtype=x.dtype, device=x.device).clamp_min(max(1e-6 * scale, 1e-12))
        if covariance_type == "diag":
            return torch.maximum(torch.diagonal(cov), floor).clone()
        return floor_covariance(cov[None], floor, "full")[0]
    floor = max(float(min_covar), 1e-6 * scale, 1e-12)
    if covariance_type == "diag":
        return torch.diagonal(cov).clamp_min(floor).clone()
    return floor_covariance(cov[None], floor, "full")[0]


def gaussians_from_labels(x, labels, C, covariance_type, min_covar, G, old_means=None):
    """Means (C, D) and covariances from hard labels (M,), shrunk towards G with weight D + 2
    (so that states with few frames get sensible covariances). Components without frames keep
    ``old_means`` (or the global mean) and get G."""
    M, D = x.shape
    onehot = torch.zeros(M, C, dtype=x.dtype, device=x.device)
    ok = labels >= 0
    onehot[ok.nonzero().flatten(), labels[ok]] = 1.0
    n = onehot.sum(0)
    sums = onehot.T @ x
    means = sums / n.clamp_min(1)[:, None]
    empty = n == 0
    if bool(empty.any()):
        fill = old_means if old_means is not None else x.mean(0).expand(C, D)
        means = torch.where(empty[:, None], fill, means)
    w0 = D + 2.0
    xc = x[:, None, :] - means[None]                    # (M, C, D)
    if covariance_type == "full":
        S = torch.einsum("mc,mcd,mce->cde", onehot, xc, xc)
        covars = (S + w0 * G) / (n + w0)[:, None, None]
    else:
        S = torch.einsum("mc,mcd->cd", onehot, xc * xc)
        covars = (S + w0 * G) / (n + w0)[:, None]
    return means, floor_covariance(covars, min_covar, covariance_type), n


def kmeans(x: torch.Tensor, k: int, generator=None, n_iter: int = 50, max_points: int = 20000):
    """Lloyd's k-means with k-means++ seeding. x (M, D) -> (labels (M,), centers (k, D))."""
    M, D = x.shape
    if M > max_points:
        sel = torch.randperm(M, generator=generator)[:max_points].to(x.device)
        xs = x[sel]
    else:
        xs = x
    # k-means++
    first = int(torch.randint(xs.shape[0], (1,), generator=generator))
    centers = [xs[first]]
    d2 = ((xs - centers[0]) ** 2).sum(-1)
    for _ in range(1, k):
        tot = d2.sum()
        if float(tot) <= 0:
            idx = int(torch.randint(xs.shape[0], (1,), generator=generator))
        else:
            idx = int(torch.multinomial((d2 / tot).cpu().float(), 1, generator=generator))
        centers.append(xs[idx])
        d2 = torch.minimum(d2, ((xs - xs[idx]) ** 2).sum(-1))
    C = torch.stack(centers)
    for _ in range(n_iter):
        lab = torch.cdist(xs, C).argmin(1)
        onehot = torch.zeros(xs.shape[0], k, dtype=x.dtype, device=x.device)
        onehot[torch.arange(xs.shape[0]), lab] = 1
        n = onehot.sum(0)
        newC = torch.where(n[:, None] > 0, (onehot.T @ xs) / n.clamp_min(1)[:, None], C)
        if bool(torch.allclose(newC, C)):
            C = newC
            break
        C = newC
    return torch.cdist(x, C).argmin(1), C
