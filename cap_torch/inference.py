"""Affordance inference from a category-affordance model's two factors (section 5.6).

Every CA model, learned or classic, reduces at test time to two tensors per frame:

- ``log_post``: log p(c | x), shape ``(B, N)``;
- ``logits``: logit p(a^k = 1 | c, x), shape ``(B, N, K)``. CA-chain's Bernoulli parameters
  are the same value for every frame; DP is the one-category case ``N = 1``.

These functions are pure, batched and in log space, and accept NumPy arrays or tensors.
"""

from __future__ import annotations

import itertools

import torch
import torch.nn.functional as F

from cap_torch.errors import CapError

#: Largest K for the exact joint prediction of eq. 62 (2**K configurations).
MAX_JOINT_K = 12


def _as_tensors(log_post, logits) -> tuple[torch.Tensor, torch.Tensor]:
    log_post = torch.as_tensor(log_post)
    logits = torch.as_tensor(logits)
    if not torch.is_floating_point(log_post):
        log_post = log_post.double()
    logits = logits.to(log_post.dtype)
    if log_post.ndim != 2 or logits.ndim != 3 or logits.shape[:2] != log_post.shape:
        raise CapError(
            f"expected log_post (B, N) and logits (B, N, K), got {tuple(log_post.shape)} "
            f"and {tuple(logits.shape)}"
        )
    return log_post, logits


def log_affordance_terms(logits: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """log p(a^k = values^k | c, x) for every category: ``(B, N, K)`` from logits ``(B, N, K)``.

    ``values`` is ``(B, K)`` in {0, 1} (or a probability for soft targets).
    """
    v = torch.as_tensor(values, dtype=logits.dtype).unsqueeze(1)  # (B, 1, K)
    return -F.binary_cross_entropy_with_logits(logits, v.expand_as(logits), reduction="none")


def category_posterior(log_post, logits, observed=None, mask=None) -> torch.Tensor:
    """p(c | x, a^S): the category posterior after measuring affordances S (eq. 61's weights).

    ``observed`` (B, K) holds measured values and ``mask`` (B, K) marks which are measured;
    with neither, this is p(c | x). Returns ``(B, N)`` probabilities.
    """
    log_post, logits = _as_tensors(log_post, logits)
    score = log_post
    if observed is not None:
        m = torch.ones_like(logits[:, 0]) if mask is None else torch.as_tensor(mask).to(logits.dtype)
        terms = log_affordance_terms(logits, observed) * m.unsqueeze(1)  # (B, N, K)
        score = score + terms.sum(-1)
    return torch.softmax(score, dim=-1)


def marginal(log_post, logits) -> torch.Tensor:
    """p(a^k = 1 | x) = sum_c p(c | x) p(a^k = 1 | c, x) (eq. 60); ``(B, K)``."""
    log_post, logits = _as_tensors(log_post, logits)
    return torch.logsumexp(log_post.unsqueeze(-1) + F.logsigmoid(logits), dim=1).exp()


def conditional(log_post, logits, observed, mask) -> torch.Tensor:
    """p(a^k = 1 | x, a^{S minus k}) (eq. 61); ``(B, K)``.

    Each affordance k is predicted from the appearance and every *other* measured affordance,
    so a measured k is never used to predict itself.
    """
    log_post, logits = _as_tensors(log_post, logits)
    m = torch.as_tensor(mask).to(logits.dtype).unsqueeze(1)  # (B, 1, K)
    terms = log_affordance_terms(logits, observed) * m  # (B, N, K)
    score = log_post.unsqueeze(-1) + terms.sum(-1, keepdim=True) - terms  # (B, N, K)
    log_w = score - torch.logsumexp(score, dim=1, keepdim=True)
    return torch.logsumexp(log_w + F.logsigmoid(logits), dim=1).exp()


def all_configurations(k: int, dtype=torch.float64) -> torch.Tensor:
    """Every binary vector of length ``k`` as rows, ``(2**k, k)``."""
    return torch.tensor(list(itertools.product((0.0, 1.0), repeat=k)), dtype=dtype).reshape(-1, k)


def joint_log_prob(log_post, logits, configs: torch.Tensor) -> torch.Tensor:
    """log p(a | x) for each row ``a`` of ``configs`` (A, K): ``(B, A)`` (eq. 62's objective)."""
    log_post, logits = _as_tensors(log_post, logits)
    configs = configs.to(logits.dtype)
    log1 = F.logsigmoid(logits)  # (B, N, K)
    log0 = F.logsigmoid(-logits)
    per_c = torch.einsum("ak,bnk->ban", configs, log1) + torch.einsum("ak,bnk->ban", 1 - configs, log0)
    return torch.logsumexp(log_post.unsqueeze(1) + per_c, dim=-1)  # (B, A)


def joint_map(log_post, logits, batch_size: int = 512) -> tuple[torch.Tensor, torch.Tensor]:
    """The most likely affordance set argmax_a p(a | x) by exact enumeration (eq. 62).

    Returns ``(a_hat, log_p)``: ``(B, K)`` in {0, 1} and the log-probability of that set.
    """
    log_post, logits = _as_tensors(log_post, logits)
    k = logits.shape[-1]
    if k > MAX_JOINT_K:
        raise CapError(
            f"joint prediction enumerates 2**K sets and is limited to K <= {MAX_JOINT_K}, got "
            f"K={k}; predict affordances one at a time with marginal() instead"
        )
    configs = all_configurations(k, logits.dtype)
    best, best_lp = [], []
    for start in range(0, logits.shape[0], batch_size):
        lp = joint_log_prob(log_post[start : start + batch_size], logits[start : start + batch_size], configs)
        v, i = lp.max(dim=1)
        best.append(configs[i])
        best_lp.append(v)
    if not best:
        return torch.zeros(0, k, dtype=logits.dtype), torch.zeros(0, dtype=logits.dtype)
    return torch.cat(best), torch.cat(best_lp)
