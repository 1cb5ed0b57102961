"""Out-of-distribution scores of a trained encoder: the Gaussian density of its multi-scale
features, a stronger flag than log p(z) alone.

log p(z) under the category mixtures (eq. 49's densities) is trained to separate categories
in the low-dimensional z, so shifts that keep z inside some category (a lower camera, more
sensor noise) go unnoticed. The features of every encoder stage, mean-pooled over the image,
keep what z throws away: scale and layout statistics; the image's own high-pass energy is
added for what the encoder is trained to be blind to (sensor noise). After training, one
Gaussian per category with a shared covariance (the model's own categories, assigned by the
posterior argmax; one Gaussian for DP) is fitted to the training frames' pooled features; a
frame's score is its log density under the closest Gaussian, -1/2 min_c (f - mu_c)^T S^-1
(f - mu_c), computed through the Cholesky factor of S (no explicit inverse).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

#: Shrinkage of the shared covariance towards its mean diagonal (keeps it well conditioned).
SHRINKAGE = 0.05


def high_pass_energy(x: torch.Tensor) -> torch.Tensor:
    """Mean absolute difference between each pixel and its 3x3 neighbourhood mean, per channel:
    ``(B, 3)`` from ``(B, 3, H, W)``. Sensor noise and blur move it; the encoder, trained to
    ignore them, does not see them."""
    return (x - F.avg_pool2d(x, 3, stride=1, padding=1, count_include_pad=False)).abs().mean(dim=(2, 3))


def stage_features(encoder, pixels: torch.Tensor, *, with_z: bool = False):
    """The frame's high-pass energy and the mean-pooled activations after every stride-2 stage
    of ``encoder``: ``(B, 3 + sum(channels))``. With ``with_z``, also the embedding z ``(B, D)``
    the encoder's forward gives, from the same activations."""
    x = (pixels - 0.5) / 0.25  # as Encoder.forward
    pooled = [high_pass_energy(x)]
    blocks = list(encoder.features)
    per_stage = len(blocks) // len(encoder.stage_channels)
    for i, block in enumerate(blocks):
        x = block(x)
        if (i + 1) % per_stage == 0:
            pooled.append(x.mean(dim=(2, 3)))  # (B, C_s)
    feats = torch.cat(pooled, dim=1)  # (B, F)
    if not with_z:
        return feats
    return feats, encoder.proj(pooled[-1])  # as Encoder.forward


@torch.no_grad()
def training_pass(model, images, *, batch_size: int = 512) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """What the two flags are fitted on, for frames ``images``: the stage features ``(F, C)``,
    the posterior's argmax category ``(F,)`` (0 for DP) and log p(z) ``(F,)`` (None for DP). One
    encoder pass per frame where z is the encoder's output (one encoder: not DP's separate ones)."""
    enc = model.encoders[0] if model.separate else model.encoder
    if model.separate:
        feats = model._batched(images, lambda p: stage_features(enc, p), batch_size)
        labels = model.factors(images, batch_size=batch_size)[0].argmax(1)
        return feats, labels, model.log_p_z(images, batch_size=batch_size) if model.has_categories else None

    def one_pass(p):
        feats, z = stage_features(enc, p, with_z=True)
        labels = model.factors_from_z(z)[0].argmax(1)
        lpz = model.category_head.log_p_z(z) if model.has_categories else torch.zeros(len(z))
        return feats, labels, lpz

    feats, labels, lpz = model._batched(images, one_pass, batch_size)
    return feats, labels, lpz if model.has_categories else None


def fit_gaussians(features: torch.Tensor, labels: torch.Tensor, n_classes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Class means ``(N, F)`` and the Cholesky factor ``(F, F)`` of the shared, shrunk covariance."""
    f = features.double()
    means = torch.zeros(n_classes, f.shape[1], dtype=torch.float64)
    centred = torch.empty_like(f)
    overall = f.mean(0)
    for c in range(n_classes):
        sel = labels == c
        means[c] = f[sel].mean(0) if sel.any() else overall
        centred[sel] = f[sel] - means[c]
    cov = centred.T @ centred / max(1, len(f) - n_classes)  # (F, F)
    scale = cov.diagonal().mean().clamp_min(1e-12)
    cov = (1 - SHRINKAGE) * cov + SHRINKAGE * scale * torch.eye(len(cov), dtype=cov.dtype)
    return means.float(), torch.linalg.cholesky(cov).float()


def gaussian_score(features: torch.Tensor, means: torch.Tensor, chol: torch.Tensor) -> torch.Tensor:
    """-1/2 min_c Mahalanobis^2(f, mu_c) under the shared covariance ``chol chol^T``: ``(B,)``."""
    diff = (features.unsqueeze(1) - means.unsqueeze(0)).to(chol.dtype)  # (B, N, F)
    b, n, f = diff.shape
    white = torch.linalg.solve_triangular(chol, diff.reshape(b * n, f).T, upper=False)  # (F, B * N)
    d2 = white.square().sum(0).reshape(b, n)  # (B, N)
    return -0.5 * d2.min(dim=1).values


@torch.no_grad()
def fit_feature_density(model, images, *, quantile: float, batch_size: int = 512) -> None:
    """Fit ``model``'s out-of-distribution flags on its training frames ``images``: a Gaussian of
    the stage features per model category (posterior argmax; one for DP) with its threshold at
    ``quantile`` of the training frames' scores, and the log p(z) threshold at the same quantile
    (CA models), from one :func:`training_pass`."""
    feats, labels, lpz = training_pass(model, images, batch_size=batch_size)
    if lpz is not None:
        model.ood_threshold.fill_(float(torch.quantile(lpz.double(), quantile)))
    mean, chol = fit_gaussians(feats, labels, model.config.n_categories)
    model.ood_feature_mean.copy_(mean)
    model.ood_feature_chol.copy_(chol)
    scores = gaussian_score(feats, mean, chol)
    model.ood_feature_threshold.fill_(float(torch.quantile(scores.double(), quantile)))
