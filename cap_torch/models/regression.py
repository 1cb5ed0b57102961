"""Continuous-valued affordances (section 8.2.2): category-indexed regression heads.

The categorization stays as learned; each category c gets a regression f^k(z; c) in [0, 1]
and the prediction is the posterior-weighted mean sum_c p(c | x) f^k(z; c). Training minimises
the sum of squared residuals of eq. 87 over the observed values.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from cap_torch.errors import CapError


def mixture_prediction(*, log_post: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """sum_c p(c | x) f^k(x; c): ``(B, K)`` from ``log_post (B, N)`` and ``values (B, N, K)``."""
    return torch.einsum("bn,bnk->bk", log_post.exp(), values)  # (B, K)


def ssr(*, log_post: torch.Tensor, values: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 87: sum over frames and observed affordances of |a - sum_c p(c|x) f(x; c)|^2."""
    pred = mixture_prediction(log_post=log_post, values=values)  # (B, K)
    res = (targets.to(pred.dtype) - pred).square()  # (B, K) eq. 87
    if mask is not None:
        res = torch.where(mask.bool(), res, torch.zeros((), dtype=res.dtype, device=res.device))
    return res.sum()


class RegressionHead(nn.Module):
    """``f^k(z; c) = sigmoid(w_ck . z + b_ck)`` on a frozen :class:`CAPModel`."""

    def __init__(self, base, n_categories: int, n_outputs: int, embed_dim: int) -> None:
        super().__init__()
        self.base = base
        self.weight = nn.Parameter(torch.zeros(n_categories, n_outputs, embed_dim))  # (N, K, D)
        self.bias = nn.Parameter(torch.zeros(n_categories, n_outputs))  # (N, K)

    def values(self, z: torch.Tensor) -> torch.Tensor:
        """f^k(z; c) for every category: ``(B, N, K)`` in (0, 1)."""
        return torch.sigmoid(torch.einsum("bd,nkd->bnk", z, self.weight) + self.bias)

    def predict(self, images, *, batch_size: int = 512) -> torch.Tensor:
        """The continuous affordance values ``(B, K)``."""

        def fn(pixels):
            z = self.base.embed_pixels(pixels)
            log_post, _ = self.base.factors_from_z(z)
            return mixture_prediction(log_post=log_post, values=self.values(z))

        return self.base._batched(images, fn, batch_size)


def learn_continuous_affordance(
    model,
    images,
    targets,
    mask=None,
    *,
    steps: int = 300,
    lr: float = 0.05,
    l2: float = 1e-3,
) -> RegressionHead:
    """Fit category-specific regressions for ``targets (S, K)`` in [0, 1] on frames ``images``
    by minimising eq. 87 (full-batch Adam on the frozen embeddings and posteriors)."""
    t = torch.as_tensor(np.asarray(targets, dtype=np.float32))
    if t.ndim == 1:
        t = t.unsqueeze(1)
    m = torch.ones_like(t, dtype=torch.bool) if mask is None else torch.as_tensor(np.asarray(mask, dtype=bool)).reshape(t.shape)
    vals = torch.where(m, t, torch.zeros(()))
    if not torch.isfinite(vals).all() or (vals < 0).any() or (vals > 1).any():
        raise CapError("continuous affordance targets must be finite values in [0, 1] (rescale them first)")
    if not m.any():
        raise CapError("no observed continuous affordance value; nothing to learn from")
    z = model.embed(images)  # (S, D)
    if z.shape[0] != t.shape[0]:
        raise CapError(f"{z.shape[0]} images but {t.shape[0]} target rows")
    log_post, _ = model.factors(images)  # (S, N)
    head = RegressionHead(model, log_post.shape[1], t.shape[1], z.shape[1])
    for p in model.parameters():
        p.requires_grad_(False)
    opt = torch.optim.Adam([head.weight, head.bias], lr=lr)
    n_obs = m.sum().clamp_min(1)
    for _ in range(steps):
        loss = ssr(log_post=log_post, values=head.values(z), targets=vals, mask=m) / n_obs + l2 * head.weight.square().sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return head.eval()
