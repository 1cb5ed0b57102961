"""Continuous-valued affordances (section 8.2.2): category-indexed regression heads.

The categorization stays as learned; each category c gets a regression f^k(z; c) and the
prediction is the posterior-weighted mean sum_c p(c | x) f^k(z; c). Training minimises the sum
of squared residuals of eq. 87 over the observed values. Targets are given scaled to [0, 1] (the
caller divides by a scale of its quantity); f is affine, so a prediction may leave [0, 1], as
it must for a value known only to lie above the top of the scale.

Right-censored values. A probe that hits its limit (a push at the drive's full force that does
not move the object) reports only a lower bound u: the true value lies above u. In eq. 87 such a
value enters as a one-sided residual, max(0, u - prediction)^2: a prediction above the bound
costs nothing, one below it costs as much as it would for an exact value u (the censored least
squares of :func:`censored_squares`). This is chosen over a Tobit likelihood, which would add a
noise scale and, for a category whose every value is censored (a bolted cabinet), push the
prediction without limit; the squared hinge keeps eq. 87's least squares and its minimiser for
such a category is the bound itself. Treating the bound as the value (censoring ignored) pulls
every prediction near the limit down towards it.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from cap_torch.errors import CapError
from cap_torch.models import conditions


def mixture_prediction(*, log_post: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """sum_c p(c | x) f^k(x; c): ``(B, K)`` from ``log_post (B, N)`` and ``values (B, N, K)``."""
    return torch.einsum("bn,bnk->bk", log_post.exp(), values)  # (B, K)


def censored_squares(*, pred: torch.Tensor, targets: torch.Tensor, censored: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 87's squared residuals ``(B, K)``; where ``censored`` (B, K) the target is a lower
    bound and only a prediction below it is a residual: max(0, target - pred)^2."""
    res = targets.to(pred.dtype) - pred  # (B, K)
    if censored is not None:
        res = torch.where(censored.bool(), res.clamp_min(0.0), res)
    return res.square()


def ssr(*, log_post: torch.Tensor, values: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor | None = None,
        censored: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 87: sum over frames and observed affordances of |a - sum_c p(c|x) f(x; c)|^2, the
    residual of a right-censored ``a`` counted only below it (:func:`censored_squares`)."""
    pred = mixture_prediction(log_post=log_post, values=values)  # (B, K)
    res = censored_squares(pred=pred, targets=targets, censored=censored)  # (B, K) eq. 87
    if mask is not None:
        res = torch.where(mask.bool(), res, torch.zeros((), dtype=res.dtype, device=res.device))
    return res.sum()


def regression_values(z: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """f^k(z; c) = w_ck . z + b_ck for every category: ``(B, N, K)`` from ``z (B, D)``,
    ``weight (N, K, D)`` and ``bias (N, K)``."""
    return torch.einsum("bd,nkd->bnk", z, weight) + bias


class RegressionHead(nn.Module):
    """``f^k(z; c) = w_ck . z + b_ck`` on a frozen :class:`CAPModel` (DP: one category, p = 1)."""

    def __init__(self, base, n_categories: int, n_outputs: int, embed_dim: int) -> None:
        super().__init__()
        self.base = base
        self.weight = nn.Parameter(torch.zeros(n_categories, n_outputs, embed_dim))  # (N, K, D)
        self.bias = nn.Parameter(torch.zeros(n_categories, n_outputs))  # (N, K)

    def values(self, z: torch.Tensor) -> torch.Tensor:
        """f^k(z; c) for every category: ``(B, N, K)`` in the targets' scaled units."""
        return regression_values(z, self.weight, self.bias)

    def predict_from_pixels(self, pixels: torch.Tensor) -> torch.Tensor:
        """The scaled predictions ``(B, K)`` from float frames ``(B, 3, H, W)``."""
        z, (log_post, _) = conditions.z_and_factors(self.base, pixels)  # z (B, D), (B, K, D) for DP with separate encoders
        return mixture_prediction(log_post=log_post, values=self.values(z.flatten(1)))

    def predict(self, images, *, batch_size: int = 512) -> torch.Tensor:
        """The continuous affordance values ``(B, K)`` (scaled units)."""
        return self.base.batched(images, self.predict_from_pixels, batch_size)


def check_targets(targets, mask=None, censored=None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``targets (S, K)`` (or (S,)) in [0, 1] where observed, with the ``mask`` and ``censored``
    flags as bool tensors of its shape; observed values outside [0, 1] are refused."""
    t = torch.as_tensor(np.asarray(targets, dtype=np.float32))
    if t.ndim == 1:
        t = t.unsqueeze(1)
    m = torch.ones_like(t, dtype=torch.bool) if mask is None else torch.as_tensor(np.asarray(mask, dtype=bool)).reshape(t.shape)
    c = torch.zeros_like(m) if censored is None else torch.as_tensor(np.asarray(censored, dtype=bool)).reshape(t.shape) & m
    vals = torch.where(m, t, torch.zeros(()))
    if not torch.isfinite(vals).all() or (vals < 0).any() or (vals > 1).any():
        raise CapError("continuous affordance targets must be finite values in [0, 1] (rescale them first)")
    if not m.any():
        raise CapError("no observed continuous affordance value; nothing to learn from")
    return vals, m, c


def fit_regression(z: torch.Tensor, log_post: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor,
                   censored: torch.Tensor | None = None, *, l2: float = 1e-3, max_iter: int = 200) -> tuple[torch.Tensor, torch.Tensor]:
    """The weights ``(N, K, D)`` and biases ``(N, K)`` minimising eq. 87 (per observed value,
    censored values one-sided) plus ``l2 * |w|^2`` for frozen ``z (S, D)`` and ``log_post (S, N)``.

    The objective is convex in (w, b) (a convex loss of an affine prediction), so L-BFGS finds
    its minimiser; biases start at the mean scaled target, unpenalised.
    """
    n, k, d = log_post.shape[1], targets.shape[1], z.shape[1]
    z = z.detach().double()
    log_post = log_post.detach().double()
    y = targets.double()
    start = (torch.where(mask, y, 0).sum(0) / mask.sum(0).clamp_min(1))  # (K,)
    w = torch.zeros(n, k, d, dtype=torch.float64, requires_grad=True)
    b = start.expand(n, k).clone().requires_grad_(True)
    n_obs = mask.sum().clamp_min(1)
    opt = torch.optim.LBFGS([w, b], lr=1.0, max_iter=max_iter, tolerance_grad=1e-10, tolerance_change=1e-14,
                            history_size=20, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = ssr(log_post=log_post, values=regression_values(z, w, b), targets=y, mask=mask, censored=censored) / n_obs
        loss = loss + l2 * w.square().sum()
        loss.backward()
        return loss

    opt.step(closure)
    if not (torch.isfinite(w).all() and torch.isfinite(b).all()):
        raise CapError("the continuous affordance regression did not converge to finite weights; try a larger l2")
    return w.detach().float(), b.detach().float()


def learn_continuous_affordance(
    model,
    images,
    targets,
    mask=None,
    censored=None,
    *,
    l2: float = 1e-3,
    max_iter: int = 200,
) -> RegressionHead:
    """Fit category-specific regressions for ``targets (S, K)`` in [0, 1] on frames ``images``
    by minimising eq. 87 on the frozen embeddings and posteriors (a DP model: one category
    with posterior 1, the DP regression). ``censored (S, K)`` marks values that are lower
    bounds; without it every value counts as exact."""
    vals, m, c = check_targets(targets, mask, censored)
    z = model.embed(images)  # (S, D)
    if z.shape[0] != vals.shape[0]:
        raise CapError(f"{z.shape[0]} images but {vals.shape[0]} target rows")
    log_post, _ = model.factors(images)  # (S, N)
    head = RegressionHead(model, log_post.shape[1], vals.shape[1], z.shape[1])
    w, b = fit_regression(z, log_post, vals, m, c, l2=l2, max_iter=max_iter)
    with torch.no_grad():
        head.weight.copy_(w)
        head.bias.copy_(b)
    for p in head.parameters():
        p.requires_grad_(False)
    return head.eval()
