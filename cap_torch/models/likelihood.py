"""The training objectives of chapter V as pure, batched functions in log space.

Inputs are a model's two factors, ``log_post`` = log p(c | x) ``(B, N)`` and ``logits`` =
logit p(a^k = 1 | c, x) ``(B, N, K)``, plus the frame labels: ``targets (B, K)`` in {0, 1}
where ``mask (B, K)`` is true (anything elsewhere) and ``category (B,)`` (-1 = not given).
Unobserved affordances never enter a sum, so their gradient is exactly zero.
"""

from __future__ import annotations

import torch

from cap_torch import inference

#: The terms of :func:`ca_objective` that are sums over a batch's frames (the others are means).
SUMMED_TERMS = ("cll_weak", "cll_strong", "n_weak", "n_strong")


def affordance_log_lik(*, logits: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor,
                       value_weight: torch.Tensor | None = None) -> torch.Tensor:
    """log p(a_n | c, x_n) over the observed affordances only: ``(B, N)``.

    The per-affordance terms are the Bernoulli log-likelihoods of eq. 42, summed over the
    observed set of each frame (the S_k of eq. 40, seen from the frame's side).

    ``value_weight (N, K, 2)`` (see :func:`balance_weights`) weighs the term of value a of
    affordance k under category c by ``w[c, k, a]`` and scores it on the logit shifted by
    ``log(w[c, k, 1] / w[c, k, 0])``. For one frame with p = p(a^k = 1 | c, x) the expected
    term, w1 p log s(l + d) + w0 (1 - p) log s(-l - d) with d that shift, is largest where
    s(l + d) = w1 p / (w1 p + w0 (1 - p)), i.e. at l = logit p: the weights change how much
    each frame's gradient counts, not what the logits estimate (no correction after training).
    """
    mask = mask.bool()
    y = _observed(targets, mask, logits)  # (B, K)
    if value_weight is None:
        ll = inference.log_affordance_terms(logits, y)  # (B, N, K) eq. 42
    else:
        w = value_weight.to(logits)  # (N, K, 2)
        shift = (w[..., 1] / w[..., 0]).log()  # (N, K)
        ll = inference.log_affordance_terms(logits + shift, y)  # (B, N, K) eq. 42 on the shifted logits
        ll = ll * (w[..., 0] + y.unsqueeze(1) * (w[..., 1] - w[..., 0]))  # (B, N, K) times w[c, k, a_k]
    ll = torch.where(mask.unsqueeze(1), ll, torch.zeros((), dtype=ll.dtype, device=ll.device))  # (B, N, K)
    return ll.sum(-1)  # (B, N)


def balance_weights(targets: torch.Tensor, mask: torch.Tensor, category: torch.Tensor, n_categories: int,
                    power: float, *, min_rate: float = 0.05) -> torch.Tensor:
    """Weights ``(N, K, 2)`` for :func:`affordance_log_lik` that make the rare value of each
    affordance within a category count more: ``w[c, k, a] = r^-power`` with r the rate of
    value a among the category-c frames where a^k is observed (clipped to ``[min_rate, 1]``),
    scaled so the weights of those frames average 1. ``power`` 0 gives all ones, 1 weighs both
    values equally in total (a bolted box counts as much as all free boxes together).

    Rates come from the frames with a category label (``category (B,)``, -1 = none); with
    ``n_categories`` 1 (DP) every frame is category 0. A value never seen gets the other's
    weight (no shift).
    """
    mask = mask.bool()
    cat = torch.zeros_like(category) if n_categories == 1 else category
    known = (cat >= 0).unsqueeze(1) & mask  # (B, K)
    onehot = torch.nn.functional.one_hot(cat.clamp_min(0).long(), n_categories).to(torch.float64)  # (B, N)
    y = (targets > 0.5).to(torch.float64) * known
    n1 = onehot.T @ y  # (N, K)
    n = onehot.T @ known.to(torch.float64)  # (N, K)
    rate1 = torch.where(n > 0, n1 / n.clamp_min(1), torch.full_like(n, 0.5))
    rates = torch.stack([1 - rate1, rate1], -1)  # (N, K, 2)
    w = rates.clamp(min_rate, 1.0) ** -power
    seen = rates > 0
    w = torch.where(seen, w, w.flip(-1))  # an unseen value takes the seen one's weight
    mean = (w * rates).sum(-1, keepdim=True)  # (N, K, 1)
    return (w / mean).float()


def _observed(targets: torch.Tensor, mask: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    """``targets`` where observed and 0 elsewhere (whatever they held), in the logits' dtype: ``(B, K)``."""
    return torch.where(mask, targets.to(logits.dtype), torch.zeros((), dtype=logits.dtype, device=logits.device))


def cll_per_frame(*, log_post: torch.Tensor, aff_ll: torch.Tensor) -> torch.Tensor:
    """log p(a_n | x_n) = logsumexp_c(log p(c | x_n) + log p(a_n | c, x_n)): ``(B,)`` (eq. 28)."""
    return torch.logsumexp(log_post + aff_ll, dim=1)  # (B,) eq. 28


def fixed_label_per_frame(*, log_post: torch.Tensor, aff_ll: torch.Tensor, category: torch.Tensor) -> torch.Tensor:
    """Per-frame terms of eq. 57: log p(a_n, c_n | x_n) where the category is given (eq. 55,
    i.e. the posterior fixed to the label, eq. 58) and log p(a_n | x_n) (eq. 28) elsewhere: ``(B,)``."""
    strong = category >= 0  # (B,)
    idx = category.clamp_min(0).long().unsqueeze(1)  # (B, 1)
    labelled = (log_post + aff_ll).gather(1, idx).squeeze(1)  # (B,) eq. 55 with eq. 58
    return torch.where(strong, labelled, cll_per_frame(log_post=log_post, aff_ll=aff_ll))  # eq. 57


def ll_per_frame(*, cll: torch.Tensor, log_p_x: torch.Tensor) -> torch.Tensor:
    """log p(a_n, x_n) = log p(a_n | x_n) + log p(x_n) (eq. 29, so eq. 27 from eq. 28): ``(B,)``."""
    return cll + log_p_x  # eq. 29


def marginal_nll(*, log_post: torch.Tensor, logits: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean -log p(a^k | x) (eq. 60's probability) over the frames where a^k is observed: ``(K,)``.

    NaN for an affordance observed nowhere in the batch. A diagnostic, not a training term.
    """
    mask = mask.bool()
    ll = inference.log_affordance_terms(logits, _observed(targets, mask, logits))  # (B, N, K) eq. 42
    lp = torch.logsumexp(log_post.unsqueeze(-1) + ll, dim=1)  # (B, K)
    lp = torch.where(mask, lp, torch.zeros((), dtype=lp.dtype, device=lp.device))
    n = mask.sum(0)  # (K,)
    return torch.where(n > 0, -lp.sum(0) / n.clamp_min(1), torch.full_like(lp[0], float("nan")))


def ca_objective(
    *,
    log_post: torch.Tensor,
    logits: torch.Tensor,
    targets: torch.Tensor,
    mask: torch.Tensor,
    category: torch.Tensor | None = None,
    fixed_labels: bool = False,
    log_p_x: torch.Tensor | None = None,
    value_weight: torch.Tensor | None = None,
    n_frames: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Negative mean objective over contributing frames, and its terms.

    With ``fixed_labels`` (and ``category`` given) the objective is eq. 57, else eq. 28 for every
    frame. A frame contributes when it has an observed affordance, or (eq. 57 only) a category
    label. ``log_p_x (B,)``, the log p(x) of eq. 29, is averaged over the same frames and
    reported, not trained on (the CLL plus it is the LL of eq. 27 / eq. 56). ``value_weight
    (N, K, 2)`` weighs the affordance terms (:func:`affordance_log_lik`). A batch with nothing
    to learn gives loss 0. ``n_frames`` (a scalar) replaces the count of contributing frames the
    objective and ``log_p_x`` are divided by: a share of a larger batch passes that batch's count
    over the number of shares, so the shares' mean loss is the whole batch's (a mean over the
    contributing frames of each share would weigh the frames of a share with fewer more).

    Returns ``(loss, terms)`` with ``terms`` holding (detached) ``cll_weak`` and ``cll_strong``
    (sums over their frames), ``n_weak``, ``n_strong``, ``log_p_x`` (mean) and ``nll`` ``(K,)``.
    """
    mask = mask.bool()
    b = log_post.shape[0]
    if category is None:
        category = torch.full((b,), -1, dtype=torch.long, device=log_post.device)
    aff_ll = affordance_log_lik(logits=logits, targets=targets, mask=mask, value_weight=value_weight)  # (B, N)
    has_aff = mask.any(1)  # (B,)
    if fixed_labels:
        strong = category >= 0
        per = fixed_label_per_frame(log_post=log_post, aff_ll=aff_ll, category=category)  # (B,)
    else:
        strong = torch.zeros_like(has_aff)
        per = cll_per_frame(log_post=log_post, aff_ll=aff_ll)  # (B,)
    weak = has_aff & ~strong
    used = weak | strong  # (B,)
    zero = torch.zeros((), dtype=per.dtype, device=per.device)
    n_used = used.sum().clamp_min(1) if n_frames is None else n_frames.to(per.dtype)
    objective = torch.where(used, per, zero).sum() / n_used
    terms = {
        "cll_weak": torch.where(weak, per, zero).sum().detach(),
        "cll_strong": torch.where(strong, per, zero).sum().detach(),
        "n_weak": weak.sum().detach(),
        "n_strong": strong.sum().detach(),
        "nll": marginal_nll(log_post=log_post.detach(), logits=logits.detach(), targets=targets, mask=mask),
    }
    if log_p_x is not None:
        terms["log_p_x"] = (torch.where(used, log_p_x, zero).sum() / n_used).detach()
    return -objective, terms
