"""Affordance inference from a category-affordance model's two factors (section 5.6).

Every CA model, learned or classic, reduces at test time to two tensors per frame:

- ``log_post``: log p(c | x), shape ``(B, N)``;
- ``logits``: logit p(a^k = 1 | c, x), shape ``(B, N, K)``. CA-chain's Bernoulli parameters
  are the same value for every frame; DP is the one-category case ``N = 1``.

These functions are pure, batched and in log space, and accept NumPy arrays or tensors.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from cap_torch.errors import CapError

#: Largest K for the exact joint prediction of eq. 62 (2**K configurations).
MAX_JOINT_K = 12


def as_tensors(log_post, logits) -> tuple[torch.Tensor, torch.Tensor]:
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
    log_post, logits = as_tensors(log_post, logits)
    score = log_post
    if observed is not None:
        m = torch.ones_like(logits[:, 0]) if mask is None else torch.as_tensor(mask).to(logits.dtype)
        terms = log_affordance_terms(logits, observed) * m.unsqueeze(1)  # (B, N, K)
        score = score + terms.sum(-1)
    return torch.softmax(score, dim=-1)


def marginal(log_post, logits) -> torch.Tensor:
    """p(a^k = 1 | x) = sum_c p(c | x) p(a^k = 1 | c, x) (eq. 60); ``(B, K)``."""
    log_post, logits = as_tensors(log_post, logits)
    return torch.logsumexp(log_post.unsqueeze(-1) + F.logsigmoid(logits), dim=1).exp()


def conditional(log_post, logits, observed, mask) -> torch.Tensor:
    """p(a^k = 1 | x, a^{S minus k}) (eq. 61); ``(B, K)``.

    Each affordance k is predicted from the appearance and every *other* measured affordance,
    so a measured k is never used to predict itself.
    """
    log_post, logits = as_tensors(log_post, logits)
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
    log_post, logits = as_tensors(log_post, logits)
    configs = configs.to(logits.dtype)
    log1 = F.logsigmoid(logits)  # (B, N, K)
    log0 = F.logsigmoid(-logits)
    per_c = torch.einsum("ak,bnk->ban", configs, log1) + torch.einsum("ak,bnk->ban", 1 - configs, log0)
    return torch.logsumexp(log_post.unsqueeze(1) + per_c, dim=-1)  # (B, A)


def joint_map(log_post, logits, batch_size: int = 512) -> tuple[torch.Tensor, torch.Tensor]:
    """The most likely affordance set argmax_a p(a | x) by exact enumeration (eq. 62).

    Returns ``(a_hat, log_p)``: ``(B, K)`` in {0, 1} and the log-probability of that set.
    """
    log_post, logits = as_tensors(log_post, logits)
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


def fuse_tracks(log_post, logits, track, *, log_prior=None, correlation: float = 0.0, affordance_prior=None,
                affordance_correlation: float = 1.0):
    """One prediction per object track from the frames that show it (beyond the frame-by-frame
    prediction of section 5.6).

    A track is the frames ``t = 1..T`` of one object (for a recording: one episode's labelled
    frames). The object has one category ``c`` and one affordance set ``a``. If its frames were
    independent given ``c``, Bayes' rule with p(x_t | c) = p(c | x_t) p(x_t) / p(c) gives

        log p(c | x_1..x_T) = log p(c) + sum_t [log p(c | x_t) - log p(c)] + const.

    Frames of one approach are far from independent (the same object from nearby poses), so
    each frame's evidence is tempered by w = 1 / (1 + rho (T - 1)): the equicorrelated-samples
    correction that makes T frames with pairwise correlation ``rho`` count as
    T / (1 + rho (T - 1)) independent ones (``correlation=0``: independent frames, ``1``: the
    frames are copies, and the fused posterior is the normalised geometric mean of theirs).

    Given the category, each frame's affordance logits are that frame's estimate of one fixed
    property of the object; the fused logit of ``(c, k)`` is their average weighted by
    p(c | x_t), so frames that do not look like ``c`` say little about ``c``'s classifier (for
    CA-chain the logits are constants and stay so; for DP, N = 1, it is the plain mean). The
    fused factors then go through eqs. 60-62 like a frame's.

    That average lets the many frames that cannot show an object's exception (a bolted box's
    brackets are cut off near it and a pixel wide far from it) outvote the few that do. With
    ``affordance_prior (N, K)``, the logit of p(a^k = 1 | c) over all frames of ``c``, the
    affordance is fused like the category instead: by Bayes' rule, frames independent given
    ``(c, a)`` add their log-odds relative to the prior,

        logit p(a^k | c, x_1..x_T) = l_ck + w_c sum_t q_tc [logit p(a^k | c, x_t) - l_ck],

    each frame counted by ``q_tc = p(c | x_t)`` and the sum tempered by
    ``w_c = 1 / (1 + rho_a (n_c - 1))`` with ``n_c = sum_t q_tc`` frames of ``c``. A frame
    whose classifier sees nothing beyond the category says ``l_ck`` and adds nothing; one that
    sees the cue moves the object's prediction by its own confidence. ``affordance_correlation``
    ``rho_a = 1`` is the weighted average above, exactly (the default).

    ``log_post (B, N)``, ``logits (B, N, K)``, ``track (B,)`` integer ids, ``log_prior (N,)``
    (default uniform). Returns ``(tracks (G,), log_post (G, N), logits (G, N, K))`` with the
    tracks in ascending id order.
    """
    log_post, logits = as_tensors(log_post, logits)
    track = torch.as_tensor(track).long().flatten()
    if track.shape[0] != log_post.shape[0]:
        raise CapError(f"track must hold one id per frame ({log_post.shape[0]}), got {track.shape[0]}")
    if not 0.0 <= correlation <= 1.0:
        raise CapError(f"correlation={correlation!r} must be in [0, 1]")
    n = log_post.shape[1]
    lp = torch.zeros(n, dtype=log_post.dtype) if log_prior is None else torch.log_softmax(torch.as_tensor(log_prior, dtype=log_post.dtype), 0)
    ids, inverse, counts = torch.unique(track, return_inverse=True, return_counts=True)
    g = len(ids)
    w = 1.0 / (1.0 + correlation * (counts.to(log_post.dtype) - 1))  # (G,)
    evidence = torch.zeros(g, n, dtype=log_post.dtype).index_add_(0, inverse, log_post - lp)  # (G, N)
    fused_post = torch.log_softmax(lp + w[:, None] * evidence, dim=1)  # (G, N)
    q = log_post.exp() + 1e-12  # (B, N)
    return ids, fused_post, _fuse_logits(logits, q, inverse, g, affordance_prior, affordance_correlation)


def _fuse_logits(logits, q, inverse, g: int, affordance_prior, affordance_correlation: float) -> torch.Tensor:
    """The fused affordance logits ``(G, N, K)`` of :func:`fuse_tracks`: the p(c | x_t)-weighted
    average, or the tempered evidence beside ``affordance_prior``."""
    n = q.shape[1]
    if affordance_prior is None or affordance_correlation == 1.0:
        num = torch.zeros(g, *logits.shape[1:], dtype=logits.dtype).index_add_(0, inverse, q.unsqueeze(-1) * logits)  # (G, N, K)
        den = torch.zeros(g, n, dtype=logits.dtype).index_add_(0, inverse, q)  # (G, N)
        return num / den.unsqueeze(-1)
    if not 0.0 <= affordance_correlation <= 1.0:
        raise CapError(f"affordance_correlation={affordance_correlation!r} must be in [0, 1]")
    prior = torch.as_tensor(affordance_prior, dtype=logits.dtype)
    if prior.shape != logits.shape[1:]:
        raise CapError(f"affordance_prior must be (N, K) = {tuple(logits.shape[1:])}, got {tuple(prior.shape)}")
    evidence = torch.zeros(g, *logits.shape[1:], dtype=logits.dtype).index_add_(0, inverse, q.unsqueeze(-1) * (logits - prior))  # (G, N, K)
    n_c = torch.zeros(g, n, dtype=logits.dtype).index_add_(0, inverse, q)  # (G, N)
    w_c = 1.0 / (1.0 + affordance_correlation * (n_c - 1.0))  # (G, N)
    return prior + w_c.unsqueeze(-1) * evidence


#: What :func:`expected_gain` can reduce: the expected 0-1 error of eq. 60/61's decision, or
#: the binary entropy of p(a^j | x, a^S), summed over the affordances still unmeasured.
OBJECTIVES = ("error", "entropy")

#: Gains below this are the rounding of an identity (DP: p(a^j | a^k) = p(a^j)) and count as 0.
GAIN_TOL = 1e-12


def _pair_log_joint(log_post, logits, observed, mask):
    """log p(a^k = v, a^j = u | x, a^S) ``(B, K, 2, K, 2)`` and log p(a^j = u | x, a^S) ``(B, K, 2)``
    under the category posterior given the measured set S (eq. 61's weights)."""
    log_post, logits = as_tensors(log_post, logits)
    m = torch.as_tensor(mask).to(logits.dtype)  # (B, K)
    score = log_post + (log_affordance_terms(logits, torch.where(m > 0, torch.as_tensor(observed, dtype=logits.dtype), 0.0)) * m.unsqueeze(1)).sum(-1)
    log_q = torch.log_softmax(score, dim=-1)  # (B, N) log p(c | x, a^S)
    lv = torch.stack([F.logsigmoid(-logits), F.logsigmoid(logits)], dim=-1)  # (B, N, K, 2) log p(a^k = v | c, x)
    pair = log_q[:, :, None, None, None, None] + lv[:, :, :, :, None, None] + lv[:, :, None, None, :, :]  # (B, N, K, 2, K, 2)
    single = torch.logsumexp(log_q[:, :, None, None] + lv, dim=1)  # (B, K, 2)
    return torch.logsumexp(pair, dim=1), single


def _gains(log_post, logits, observed, mask, objective: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(own, others, mask)``: each affordance's current loss ``(B, K)`` and the expected
    reduction of the loss on the other unmeasured ones if it were measured ``(B, K)``."""
    if objective not in OBJECTIVES:
        raise CapError(f"objective={objective!r}; use one of {', '.join(OBJECTIVES)}")
    log_post, logits = as_tensors(log_post, logits)
    log_post, logits = log_post.double(), logits.double()  # gains are differences of near-equal sums
    b, _, k = logits.shape
    if observed is None or mask is None:
        observed = torch.zeros(b, k, dtype=logits.dtype)
        mask = torch.zeros(b, k, dtype=torch.bool)
    observed = torch.as_tensor(observed, dtype=logits.dtype).reshape(b, k)
    mask = torch.as_tensor(mask).bool().reshape(b, k)
    pair, single = _pair_log_joint(log_post, logits, observed, mask)  # (B, K, 2, K, 2), (B, K, 2)
    if objective == "error":
        before = single.exp().min(-1).values  # (B, K) min_u p(a^j = u)
        after = pair.exp().min(-1).values.sum(2)  # (B, K, K) sum_v min_u p(a^k = v, a^j = u)
    else:
        before = -(single.exp() * single).sum(-1)  # (B, K) H(a^j)
        cond = pair - single[:, :, :, None, None]  # log p(a^j = u | a^k = v)
        after = -(pair.exp() * cond).sum((2, 4))  # (B, K, K) H(a^j | a^k)
    per_pair = before[:, None, :] - after  # (B, K, K): candidate k, target j
    rest = (~mask)[:, None, :] & ~torch.eye(k, dtype=torch.bool)[None]  # j unmeasured and j != k
    others = (per_pair * rest).sum(-1)  # (B, K)
    others = torch.where(others.abs() < GAIN_TOL, torch.zeros_like(others), others)
    return before, others, mask


def expected_gain(log_post, logits, observed=None, mask=None, *, objective: str = "error", include_self: bool = True) -> torch.Tensor:
    """For each unmeasured affordance k, the expected reduction of the summed loss over the
    unmeasured affordances if k is measured next: ``(B, K)``, NaN where k is already measured.

    With S the measured set and U the unmeasured one, the outcome v of experiment k is unknown;
    its probability is eq. 61's p(a^k = v | x, a^S). Afterwards k is known (its loss goes to 0)
    and each other j in U is predicted by eq. 61 given S and a^k = v. The gain is

        L(p(a^k | x, a^S)) + sum_{j in U, j != k} [ L(p(a^j | x, a^S)) - sum_v p(a^k = v | x, a^S) L(p(a^j | x, a^S, a^k = v)) ]

    with ``objective="error"``: L = min(p, 1 - p), the error of predicting the likelier value
    (so p(v) L(p(. | v)) = min_u p(a^k = v, a^j = u | x, a^S), no division), or ``"entropy"``:
    L = the binary entropy in nats. ``include_self=False`` keeps the sum alone: what k tells
    about the others through the category (eq. 61). That part is 0 for the error when no
    outcome of k would change the decision on any j (min is piecewise linear), which the
    entropy still tells apart; both losses are concave in p, so every term is >= 0 (Jensen). A
    DP model (N = 1) has p(a^j | a^k) = p(a^j): measuring k tells nothing about the others, and
    its gain is k's own loss. The pairwise joints are one logsumexp over categories; O(B N K^2).
    """
    own, others, mask = _gains(log_post, logits, observed, mask, objective)
    gain = others + own if include_self else others
    return torch.where(mask, torch.full_like(gain, float("nan")), gain)


@dataclass(frozen=True)
class Experiment:
    """One candidate experiment of :func:`rank_experiments`."""

    affordance: int  # index k into the model's affordances
    gain: float  # expected reduction of the summed loss over the unmeasured affordances (k's own included)
    informs: float  # the part of it on the other affordances (eq. 61; 0 for DP)
    cost: float

    @property
    def gain_per_cost(self) -> float:
        return self.gain / self.cost


def rank_experiments(log_post, logits, observed=None, mask=None, *, cost=None, budget: float = math.inf,
                     objective: str = "error") -> list[Experiment]:
    """The unmeasured affordances of one frame or one fused track, best next experiment first.

    ``log_post (N,)`` and ``logits (N, K)`` (or with a leading batch axis of 1) are the frame's
    factors or :func:`fuse_tracks`'s; ``observed``/``mask`` ``(K,)`` the outcomes so far; ``cost``
    ``(K,)`` positive (default 1 each) and ``budget`` what may still be spent. Candidates are
    scored by :func:`expected_gain` (a greedy one-step look-ahead: the best single experiment
    now, not the best sequence; after measuring it, call again with its outcome and the budget
    less its cost) and ranked by gain per unit cost, then gain, then lower cost, then index.
    Experiments that cost more than ``budget`` are left out, as are measured ones.
    """
    log_post, logits = torch.as_tensor(log_post), torch.as_tensor(logits)
    if log_post.ndim == 1:
        log_post, logits = log_post[None], logits[None]
    log_post, logits = as_tensors(log_post, logits)
    if log_post.shape[0] != 1:
        raise CapError(f"rank_experiments ranks one frame or track at a time, got {log_post.shape[0]}; use expected_gain for a batch")
    k = logits.shape[-1]
    cost_t = torch.ones(k, dtype=torch.float64) if cost is None else torch.as_tensor(cost, dtype=torch.float64).flatten()
    if cost_t.shape != (k,) or not bool(torch.isfinite(cost_t).all()) or bool((cost_t <= 0).any()):
        raise CapError(f"cost must hold {k} positive finite numbers (one per affordance), got {cost_t.tolist()}")
    budget = float(budget)
    if math.isnan(budget) or budget < 0:
        raise CapError(f"budget={budget!r} must be >= 0 (inf: no limit)")
    m = torch.zeros(k, dtype=torch.bool) if mask is None else torch.as_tensor(mask).bool().flatten()
    obs = torch.zeros(k) if observed is None else torch.as_tensor(observed, dtype=torch.float64).flatten()
    own, others, _ = _gains(log_post, logits, obs[None], m[None], objective)
    out = [Experiment(j, float(own[0, j] + others[0, j]), float(others[0, j]), float(cost_t[j]))
           for j in range(k) if not m[j] and cost_t[j] <= budget]
    return sorted(out, key=lambda e: (-e.gain_per_cost, -e.gain, e.cost, e.affordance))
