"""Affordance heads: logit p(a^k = 1 | c, z) for every category, one shape for all learners.

- :class:`FullHeads`: a logistic classifier per (category, affordance) on z, batched as one
  ``(N, K, D)`` weight (eqs. 22 and 41). DP (eq. 9) is the ``N = 1`` case.
- :class:`ChainHeads`: a Bernoulli parameter per (category, affordance), independent of z
  (eq. 18); it equals :class:`FullHeads` with zero weights and the chain logits as biases.
- :class:`SeparateDPHeads`: DP with one embedding per affordance, ``z`` of shape ``(B, K, D)``.

Each returns logits ``(B, N, K)``, the input of :mod:`cap_torch.inference`.
"""

from __future__ import annotations

import torch
from torch import nn


class FullHeads(nn.Module):
    """Category-specific logistic regression on z: ``logits[b, c, k] = w_ck . z_b + b_ck``."""

    def __init__(self, n_categories: int, n_affordances: int, embed_dim: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(n_categories, n_affordances, embed_dim) * embed_dim**-0.5 * 0.1)  # (N, K, D)
        self.bias = nn.Parameter(torch.zeros(n_categories, n_affordances))  # (N, K)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return torch.einsum("bd,nkd->bnk", z, self.weight) + self.bias  # (B, N, K) eq. 41

    @torch.no_grad()
    def add_category(self, weight: torch.Tensor, bias: torch.Tensor) -> None:
        """Append one category's classifiers: ``weight (K, D)`` (its ``w_ck``), ``bias (K,)``."""
        self.weight = nn.Parameter(torch.cat([self.weight, weight.to(self.weight)[None]]))
        self.bias = nn.Parameter(torch.cat([self.bias, bias[None].to(self.bias)]))

    @torch.no_grad()
    def add_affordance(self, weight: torch.Tensor, bias: torch.Tensor) -> None:
        """Append one affordance's classifiers: ``weight (N, D)`` (its ``w_ck``), ``bias (N,)``."""
        self.weight = nn.Parameter(torch.cat([self.weight, weight[:, None].to(self.weight)], 1))
        self.bias = nn.Parameter(torch.cat([self.bias, bias[:, None].to(self.bias)], 1))


class ChainHeads(nn.Module):
    """logit P(A^k = 1 | C = c) as free parameters ``(N, K)``, the same for every frame."""

    def __init__(self, n_categories: int, n_affordances: int) -> None:
        super().__init__()
        self.logit = nn.Parameter(torch.zeros(n_categories, n_affordances))  # (N, K)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.logit.unsqueeze(0).expand(z.shape[0], -1, -1)  # (B, N, K) eq. 18

    @torch.no_grad()
    def add_category(self, weight: torch.Tensor | None, bias: torch.Tensor) -> None:
        """Append one category's Bernoulli logits ``bias (K,)`` (``weight`` is ignored)."""
        self.logit = nn.Parameter(torch.cat([self.logit, bias[None].to(self.logit)]))

    @torch.no_grad()
    def add_affordance(self, weight: torch.Tensor | None, bias: torch.Tensor) -> None:
        """Append one affordance's Bernoulli logits ``bias (N,)`` (``weight`` is ignored)."""
        self.logit = nn.Parameter(torch.cat([self.logit, bias[:, None].to(self.logit)], 1))


def grown_head(learner: str, weight: torch.Tensor | None, bias: torch.Tensor) -> nn.Module:
    """The head of one affordance added to a trained model: :class:`FullHeads` ``(N, 1, D)`` from
    ``weight (N, D)`` and ``bias (N,)``, or for CA-chain :class:`ChainHeads` ``(N, 1)`` from ``bias``."""
    n = bias.shape[0]
    if learner == "ca_chain":
        head: nn.Module = ChainHeads(n, 1)
        head.logit.data.copy_(bias[:, None])
        return head
    head = FullHeads(n, 1, weight.shape[1])
    head.weight.data.copy_(weight[:, None])
    head.bias.data.copy_(bias[:, None])
    return head


class SeparateDPHeads(nn.Module):
    """DP with an encoder per affordance: ``logits[b, 0, k] = w_k . z_bk + b_k``."""

    def __init__(self, n_affordances: int, embed_dim: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(n_affordances, embed_dim) * embed_dim**-0.5 * 0.1)  # (K, D)
        self.bias = nn.Parameter(torch.zeros(n_affordances))  # (K,)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return (torch.einsum("bkd,kd->bk", z, self.weight) + self.bias).unsqueeze(1)  # (B, 1, K) eq. 9
