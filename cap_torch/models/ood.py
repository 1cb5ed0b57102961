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

#: Shrinkage of the shared covariance towards its own diagonal, each feature's variance (keeps it
#: well conditioned without changing any feature's scale: towards the mean variance instead, the
#: frame's high-pass energy, whose variance is far below the mean, was swamped; the flag's AUROC on the
#: shifted recording, CA-full of the default preset on 3 seeds, went from 0.87 / 0.82 / 0.91 to
#: 0.998 / 0.993 / 0.997: docs/results/generalization.md).
SHRINKAGE = 0.05
#: What the covariance is shrunk towards, as the benchmarks record it beside a fitted flag.
SHRINKAGE_TARGET = "diagonal"
#: A feature constant on the training frames (a channel that never fires) keeps this share of the
#: mean variance, so the covariance stays positive definite.
VARIANCE_FLOOR = 1e-4


def high_pass_energy(x: torch.Tensor) -> torch.Tensor:
    """Mean absolute difference between each pixel and its 3x3 neighbourhood mean, per channel:
    ``(B, 3)`` from ``(B, 3, H, W)``. Sensor noise and blur move it; the encoder, trained to
    ignore them, does not see them."""
    return (x - F.avg_pool2d(x, 3, stride=1, padding=1, count_include_pad=False)).abs().mean(dim=(2, 3))


def stage_features(encoder, pixels: torch.Tensor, *, with_z: bool = False):
    """The frame's high-pass energy and the mean-pooled activations after every stride-2 stage
    of ``encoder``: ``(B, 3 + sum(channels))``, and for a two-view encoder those of both views side
    by side, ``(B, 2 * (3 + sum(channels)))``. With ``with_z``, also the embedding z ``(B, D)``
    the encoder's forward gives, from the same activations."""
    feats, last = [], []
    for maps in encoder.stages(pixels):
        pooled = [high_pass_energy(maps[0]), *(m.mean(dim=(2, 3)) for m in maps[1:])]  # (B, 3), (B, C_s) ...
        feats.extend(pooled)
        last.append(pooled[-1])
    feats = torch.cat(feats, dim=1)  # (B, F)
    if not with_z:
        return feats
    return feats, encoder.proj(torch.cat(last, dim=1))  # as Encoder.forward


def feature_count(cfg) -> int:
    """How many :func:`stage_features` a model of ``cfg`` (a ``ModelConfig``) has."""
    return (3 + sum(cfg.channels)) * cfg.n_views


class Moments:
    """Running sums for one Gaussian per class with a shared covariance, in float64, over batches
    of features: per class the count and the sum of ``f - k``, and the scatter of ``f - k`` over
    all frames, with ``k`` the first batch's mean (a shift that keeps the sums of squares
    accurate). Memory does not grow with the number of frames."""

    def __init__(self, n_classes: int) -> None:
        self.n_classes = n_classes
        self.shift: torch.Tensor | None = None  # (F,)
        self.count = torch.zeros(n_classes, dtype=torch.float64)  # (N,)
        self.sums: torch.Tensor | None = None  # (N, F)
        self.scatter: torch.Tensor | None = None  # (F, F)

    def add(self, features: torch.Tensor, labels: torch.Tensor) -> None:
        """Add a batch: ``features (B, F)``, ``labels (B,)`` in ``0..N-1``."""
        f = features.double()
        if self.shift is None:
            self.shift = f.mean(0)
            self.sums = f.new_zeros(self.n_classes, f.shape[1])
            self.scatter = f.new_zeros(f.shape[1], f.shape[1])
        d = f - self.shift
        self.count += torch.bincount(labels, minlength=self.n_classes).double()
        self.sums.index_add_(0, labels, d)
        self.scatter += d.T @ d

    def gaussians(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Class means ``(N, F)`` (a class without frames gets the overall mean) and the Cholesky
        factor ``(F, F)`` of the shared covariance, shrunk towards its diagonal."""
        n = float(self.count.sum())
        seen = self.count > 0
        means = torch.where(seen[:, None], self.sums / self.count.clamp_min(1)[:, None], self.sums.sum(0) / max(n, 1.0))
        within = self.scatter - (self.sums[seen].T / self.count[seen]) @ self.sums[seen]  # sum_c sum_i (f - mu_c)(f - mu_c)^T
        cov = within / max(1.0, n - self.n_classes)  # (F, F)
        var = cov.diagonal().clamp_min(VARIANCE_FLOOR * cov.diagonal().mean().clamp_min(1e-12))  # (F,)
        cov = (1 - SHRINKAGE) * cov + SHRINKAGE * torch.diag(var)
        return (means + self.shift).float(), torch.linalg.cholesky(cov).float()


@torch.no_grad()
def training_pass(model, images, *, batch_size: int = 512) -> tuple[Moments, torch.Tensor, torch.Tensor | None]:
    """What the two flags are fitted on, for frames ``images``: the :class:`Moments` of the stage
    features by the posterior's argmax category (0 for DP), that argmax ``(F,)`` and log p(z)
    ``(F,)`` (None for DP). One encoder pass per frame where z is the encoder's output (one
    encoder: not DP's separate ones); the features themselves are not kept."""
    enc = model.encoders[0] if model.separate else model.encoder
    moments = Moments(model.config.n_categories)

    def one_pass(p):
        if model.separate:  # DP with an encoder per affordance: no categories, so no log p(z)
            feats = stage_features(enc, p)
            labels = model.factors_from_pixels(p)[0].argmax(1)
            lpz = torch.zeros(len(p))
        else:
            feats, z = stage_features(enc, p, with_z=True)
            labels = model.factors_from_z(z)[0].argmax(1)
            lpz = model.category_head.log_p_z(z) if model.has_categories else torch.zeros(len(z))
        moments.add(feats.cpu(), labels.cpu())
        return labels, lpz

    labels, lpz = model.batched(images, one_pass, batch_size)
    return moments, labels, lpz if model.has_categories else None


def fit_gaussians(features: torch.Tensor, labels: torch.Tensor, n_classes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Class means ``(N, F)`` and the Cholesky factor ``(F, F)`` of the shared, shrunk covariance
    of ``features (F, C)`` held in memory (:class:`Moments` in one batch)."""
    moments = Moments(n_classes)
    moments.add(features, labels.long())
    return moments.gaussians()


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
    (CA models): the Gaussians from one :func:`training_pass`, the scores from a second pass, so
    the memory used does not grow with the number of frames."""
    moments, _, lpz = training_pass(model, images, batch_size=batch_size)
    if lpz is not None:
        model.ood_threshold.fill_(float(torch.quantile(lpz.double(), quantile)))
    mean, chol = moments.gaussians()
    model.ood_feature_mean.copy_(mean)
    model.ood_feature_chol.copy_(chol)
    scores = model.feature_log_density(images, batch_size=batch_size)
    model.ood_feature_threshold.fill_(float(torch.quantile(scores.double(), quantile)))
