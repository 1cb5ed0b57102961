"""Training on object tracks as bags of frames: attention-based multiple-instance learning.

Every frame of an object's track carries the object's measured outcomes, but only a few frames
can show what makes an object break its category's rule (a bolted box's brackets are cut off
near it and a pixel wide far from it). A frame loss asks every frame to predict the outcome; a
bag loss asks it of the track. The frames of one track are a bag, the bag's log-odds of each
affordance are an attention-weighted pool of its frames' log-odds, and the bag is scored on the
object's outcome (Ilse, Tomczak and Welling, ICML 2018, with the pool taken over the frames'
log-odds instead of their embeddings, so that the bag speaks the language of eq. 60).

The attention of a frame is gated (Ilse et al.'s eq. 9): a score ``w_k^T (tanh(V z) * sigmoid(U z))``
per affordance k on the frame's embedding z, a softmax over the frames of a bag. At inference
the same scores weigh a track's frames in :func:`cap_torch.inference.fuse_tracks`.

A batch of bags is ``B = G * T`` frames laid out track by track: frames ``g * T .. g * T + T - 1``
are bag g. Everything here is a pure, batched function of tensors except :class:`GatedAttention`
(the module) and the index sampling, which is deterministic in ``(seed, step)``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class GatedAttention(nn.Module):
    """Per-frame attention scores ``(B, K)`` on embeddings ``(B, D)``: one gated score per affordance."""

    def __init__(self, embed_dim: int, n_affordances: int, hidden: int) -> None:
        super().__init__()
        self.V = nn.Linear(embed_dim, hidden)
        self.U = nn.Linear(embed_dim, hidden)
        self.w = nn.Linear(hidden, n_affordances)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return gated_scores(z=z, V=self.V, U=self.U, w=self.w)


def gated_scores(*, z: torch.Tensor, V, U, w) -> torch.Tensor:
    """``w(tanh(V z) * sigmoid(U z))``: the unnormalised log-attention ``(B, K)`` of each frame
    ``z (B, D)`` (Ilse et al.'s eq. 9, one row of ``w`` per affordance); ``V``, ``U`` map D to L
    and ``w`` maps L to K."""
    return w(torch.tanh(V(z)) * torch.sigmoid(U(z)))  # (B, K)


def frame_log_odds(*, log_post: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    """logit p(a^k = 1 | x) of each frame ``(B, K)`` from ``log_post (B, N)`` and ``logits
    (B, N, K)``: the log-odds of eq. 60's marginal, in log space."""
    lp = log_post.unsqueeze(-1)  # (B, N, 1)
    return torch.logsumexp(lp + F.logsigmoid(logits), 1) - torch.logsumexp(lp + F.logsigmoid(-logits), 1)  # (B, K) eq. 60


def bag_log_attention(*, scores: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """log a_tk: the softmax of ``scores (G, T, K)`` over the frames of each bag, among the
    frames where ``mask (G, T, K)`` is true (-inf elsewhere; a bag with no such frame gets
    uniform weights, and its outcome is not scored)."""
    neg = torch.full((), float("-inf"), dtype=scores.dtype, device=scores.device)
    m = mask.bool() | ~mask.bool().any(1, keepdim=True)  # (G, T, K): an unobserved bag keeps every frame
    return torch.log_softmax(torch.where(m, scores, neg), dim=1)  # (G, T, K)


def bag_logits(*, frame_logits: torch.Tensor, log_attention: torch.Tensor) -> torch.Tensor:
    """The bag's log-odds ``(G, K)``: sum_t a_tk l_tk over ``frame_logits (G, T, K)``."""
    return (log_attention.exp() * frame_logits).sum(1)  # (G, K)


def bag_targets(*, targets: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The bag's outcome and where it is measured: ``(y (G, K), m (G, K))`` from the frames'
    ``targets (G, T, K)`` and ``mask (G, T, K)``. A track's frames carry the object's one
    outcome; should they disagree, y is the share of 1s among them (a soft target)."""
    mask = mask.bool()
    n = mask.sum(1)  # (G, K)
    y = torch.where(mask, targets, torch.zeros_like(targets)).sum(1) / n.clamp_min(1)  # (G, K)
    return y, n > 0


def bag_nll(*, log_post: torch.Tensor, logits: torch.Tensor, scores: torch.Tensor, targets: torch.Tensor,
            mask: torch.Tensor, bag_frames: int, category: torch.Tensor | None = None,
            value_weight: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Mean over bags of the Bernoulli negative log-likelihood of each bag's measured outcomes,
    summed over its affordances (as the frame objective sums them over a frame's): a scalar,
    and its terms.

    ``log_post (B, N)``, ``logits (B, N, K)``, attention ``scores (B, K)``, ``targets`` and
    ``mask (B, K)``, ``B = G * bag_frames`` frames laid out bag by bag. ``value_weight
    (N, K, 2)`` (:func:`cap_torch.models.likelihood.balance_weights`) weighs each bag's term of
    value a by ``w[c, k, a]`` and scores it on the log-odds shifted by ``log(w[c, k, 1] /
    w[c, k, 0])``, as the frame objective does, with c the bag's category: the label where a
    frame has one (``category (B,)``, -1 = none), else the frames' mean posterior. A batch
    without a measured bag gives 0.
    """
    b, k = targets.shape
    if b % bag_frames:
        raise ValueError(f"a batch of {b} frames is not made of bags of {bag_frames}")
    g = b // bag_frames
    mask = mask.bool()
    lo = frame_log_odds(log_post=log_post, logits=logits).view(g, bag_frames, k)  # (G, T, K)
    m3 = mask.view(g, bag_frames, k)
    log_a = bag_log_attention(scores=scores.view(g, bag_frames, k), mask=m3)  # (G, T, K)
    logit = bag_logits(frame_logits=lo, log_attention=log_a)  # (G, K)
    y, known = bag_targets(targets=torch.where(mask, targets, torch.zeros_like(targets)).view(g, bag_frames, k).to(logit), mask=m3)
    weight = torch.ones_like(logit)
    if value_weight is not None:
        q = log_post.detach().exp()  # (B, N)
        if category is not None:
            labelled = category >= 0
            onehot = F.one_hot(category.clamp_min(0).long(), q.shape[1]).to(q)
            q = torch.where(labelled.unsqueeze(1), onehot, q)
        q = q.view(g, bag_frames, -1).mean(1)  # (G, N) the bag's category
        w = value_weight.to(logit)  # (N, K, 2)
        w0, w1 = q @ w[..., 0], q @ w[..., 1]  # (G, K)
        logit = logit + (q @ (w[..., 1] / w[..., 0]).log())  # (G, K) shifted as the frame objective's
        weight = w0 + y * (w1 - w0)  # (G, K)
    nll = F.binary_cross_entropy_with_logits(logit, y, reduction="none") * weight  # (G, K) eq. 42 on the bag
    nll = torch.where(known, nll, torch.zeros_like(nll))
    used = known.any(1)  # (G,)
    loss = nll.sum() / used.sum().clamp_min(1)
    return loss, {"bag_nll": loss.detach(), "n_bags": used.sum().detach(),
                  "bag_attention_max": log_a.exp().amax(1).mean().detach()}


def track_groups(track: torch.Tensor, used: torch.Tensor) -> list[torch.Tensor]:
    """The frames ``used (U,)`` (indices into ``track (F,)``) grouped by track, tracks in
    ascending id order, each group's frames in ascending order."""
    t = track[used]
    order = torch.argsort(t, stable=True)
    _, counts = torch.unique_consecutive(t[order], return_counts=True)
    return list(torch.split(used[order], counts.tolist()))


def bag_indices(step: int, groups: list[torch.Tensor], *, bag_frames: int, batch_size: int, seed: int) -> torch.Tensor:
    """Frame indices ``(B,)`` of batch ``step``: ``batch_size // bag_frames`` tracks (a fresh
    permutation of ``groups`` per epoch, as :func:`cap_torch.models.training.batch_indices`
    draws frames), then ``bag_frames`` frames of each, drawn without replacement from tracks
    that have that many and with replacement from shorter ones, from a generator seeded by
    ``(seed, step)``. The frames come bag by bag."""
    from cap_torch.models.training import batch_indices

    chosen = batch_indices(step, len(groups), max(1, batch_size // bag_frames), seed)
    gen = torch.Generator().manual_seed(seed * 1_000_033 + step + 7)
    out = []
    for t in chosen.tolist():
        frames = groups[t]
        if len(frames) >= bag_frames:
            pick = torch.randperm(len(frames), generator=gen)[:bag_frames]
        else:
            pick = torch.randint(len(frames), (bag_frames,), generator=gen)
        out.append(frames[pick])
    return torch.cat(out)
