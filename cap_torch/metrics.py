"""Evaluation shared by the learned and the classic models (section 6.2).

All functions take NumPy arrays (tensors are converted) and return plain floats or arrays, so
the numbers in a report come from one place whatever produced the predictions.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from cap_torch import inference
from cap_torch.errors import CapError


def _np(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def affordance_errors(pred, truth, mask=None) -> np.ndarray:
    """Per-affordance error rate xi^k over the frames where the truth is known; ``(K,)``.

    An affordance with no known value in the set gets NaN.
    """
    pred, truth = _np(pred).astype(bool), _np(truth).astype(bool)
    m = np.ones_like(truth, dtype=bool) if mask is None else _np(mask).astype(bool)
    if pred.shape != truth.shape or m.shape != truth.shape:
        raise CapError(f"pred {pred.shape}, truth {truth.shape} and mask {m.shape} must match")
    wrong = ((pred != truth) & m).sum(0)
    n = m.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, wrong / np.maximum(n, 1), np.nan)


def average_error(pred, truth, mask=None) -> float:
    """xi_1 (eq. 63): the mean error over all known (frame, affordance) pairs."""
    pred, truth = _np(pred).astype(bool), _np(truth).astype(bool)
    m = np.ones_like(truth, dtype=bool) if mask is None else _np(mask).astype(bool)
    n = m.sum()
    return float(((pred != truth) & m).sum() / n) if n else float("nan")


def group_error(pred, truth, mask=None) -> float:
    """xi_inf (eq. 64): the fraction of frames with any affordance wrong.

    Only frames whose K affordances are all known count.
    """
    pred, truth = _np(pred).astype(bool), _np(truth).astype(bool)
    m = np.ones_like(truth, dtype=bool) if mask is None else _np(mask).astype(bool)
    full = m.all(1)
    if not full.any():
        return float("nan")
    return float((pred[full] != truth[full]).any(1).mean())


def independent_group_error(per_affordance) -> float:
    """The group error expected if affordance errors were independent (eq. 66)."""
    xi = _np(per_affordance).astype(float)
    return float(1.0 - np.prod(1.0 - xi))


def confusion_matrix(true, pred, n_true: int, n_pred: int | None = None) -> np.ndarray:
    """Counts ``F[i, j]`` of frames of true category i assigned to category j."""
    true, pred = _np(true).astype(int), _np(pred).astype(int)
    n_pred = n_true if n_pred is None else n_pred
    keep = true >= 0
    f = np.zeros((n_true, n_pred), dtype=np.int64)
    np.add.at(f, (true[keep], pred[keep]), 1)
    return f


def match_categories(conf: np.ndarray) -> np.ndarray:
    """The one-to-one map learned -> true category maximising agreement (Hungarian method).

    Used for category error when categories were learned without fixed labels, so the learned
    index carries no name. Returns ``perm`` with ``perm[j]`` the true category of learned j
    (-1 for learned categories left unmatched when there are more of them).
    """
    from scipy.optimize import linear_sum_assignment

    rows, cols = linear_sum_assignment(-conf)
    perm = np.full(conf.shape[1], -1, dtype=int)
    perm[cols] = rows
    return perm


def category_error(true, pred, n_categories: int, match: bool = False) -> float:
    """Fraction of labelled frames whose predicted category is wrong.

    With ``match=True`` learned categories are first mapped to true ones by
    :func:`match_categories` (for models trained without category labels).
    """
    true, pred = _np(true).astype(int), _np(pred).astype(int)
    keep = true >= 0
    if not keep.any():
        return float("nan")
    if match:
        n_pred = int(max(pred.max() + 1, n_categories))
        perm = match_categories(confusion_matrix(true, pred, n_categories, n_pred))
        pred = perm[pred]
    return float((pred[keep] != true[keep]).mean())


@dataclass
class Evaluation:
    """Every section 6.2 figure for one model on one set of frames."""

    affordance_error: np.ndarray  # (K,) per affordance, from the marginals (eq. 60)
    average_error: float  # xi_1, eq. 63
    group_error: float  # xi_inf, eq. 64, from the joint prediction (eq. 62)
    group_error_marginal: float  # xi_inf from per-affordance predictions
    independent_group_error: float  # eq. 66
    category_error: float  # NaN for DP
    confusion: np.ndarray | None = None  # (N_true, N_learned) counts
    extra: dict = field(default_factory=dict)

    def as_dict(self, names: list[str] | None = None) -> dict[str, float]:
        names = names or [f"a{k}" for k in range(len(self.affordance_error))]
        out = {f"error/{n}": float(e) for n, e in zip(names, self.affordance_error)}
        out.update(
            {
                "error/average": self.average_error,
                "error/group": self.group_error,
                "error/group_marginal": self.group_error_marginal,
                "error/group_independent": self.independent_group_error,
                "error/category": self.category_error,
            }
        )
        return out


def evaluate(
    log_post,
    logits,
    truth,
    mask=None,
    true_category=None,
    n_categories: int | None = None,
    match_categories: bool = False,
    joint: bool = True,
) -> Evaluation:
    """Evaluate a CA (or DP, with N = 1) model from its factors ``log p(c|x)`` and logits.

    Affordances are predicted one at a time by eq. 60 for the per-affordance errors, and as a
    set by eq. 62 for the group error (``joint=False`` uses the marginals for both).
    """
    log_post_t, logits_t = inference.as_tensors(log_post, logits)
    p1 = inference.marginal(log_post_t, logits_t)
    pred = _np(p1) > 0.5
    truth = _np(truth)
    per = affordance_errors(pred, truth, mask)
    if joint and logits_t.shape[-1] <= inference.MAX_JOINT_K:
        joint_pred = _np(inference.joint_map(log_post_t, logits_t)[0]) > 0.5
    else:
        joint_pred = pred
    cat_err, conf = float("nan"), None
    if true_category is not None and log_post_t.shape[1] > 1:
        n_true = n_categories or log_post_t.shape[1]
        learned = _np(log_post_t.argmax(1))
        conf = confusion_matrix(true_category, learned, n_true, log_post_t.shape[1])
        cat_err = category_error(true_category, learned, n_true, match=match_categories)
    return Evaluation(
        affordance_error=per,
        average_error=average_error(pred, truth, mask),
        group_error=group_error(joint_pred, truth, mask),
        group_error_marginal=group_error(pred, truth, mask),
        independent_group_error=independent_group_error(np.nan_to_num(per)),
        category_error=cat_err,
        confusion=conf,
    )


@dataclass
class Recategorization:
    """The section 6.5.2 view of a learned categorization (figure 19, table 7).

    Learned categories are compared by their *affordance signature*, the set of affordances
    each one predicts (P(A^k = 1 | C) > 0.5); categories sharing a signature are interchangeable
    for affordance prediction, so the confusion matrix is regrouped by signature.
    """

    prior: np.ndarray  # (N,) the model's P(C); NaN where the model does not expose one
    affordance_prob: np.ndarray  # (N, K) the model's P(A^k = 1 | C), posterior-weighted over frames
    posterior_frequency: np.ndarray  # (N,) mean p(c | x_n) over the frames
    signature: np.ndarray  # (N, K) bool: affordance_prob > 0.5
    groups: list[list[int]]  # learned categories sharing one signature, in column order
    correspondence: list[list[int]]  # per learned category, the true categories behind it
    confusion: np.ndarray  # (N_true, N) counts, true category x learned argmax
    column_order: np.ndarray  # (N,) learned categories, grouped by signature
    row_order: np.ndarray  # (N_true,) true categories, ordered by where their frames go

    @property
    def regrouped(self) -> np.ndarray:
        """The confusion matrix with rows and columns permuted as in figure 19."""
        return self.confusion[self.row_order][:, self.column_order]

    @property
    def by_signature(self) -> np.ndarray:
        """(N_true, G) counts with the learned categories of each signature group merged."""
        return np.stack([self.confusion[:, g].sum(1) for g in self.groups], axis=1)

    def table(self, category_names, affordance_names, eps: float | None = None) -> str:
        """Markdown in the shape of table 7 (one row per learned category, in column order)."""
        head = ["learned C", "prior P(C)", *[f"P({a}=1|C)" for a in affordance_names], "true categories", "posterior freq."]
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for c in self.column_order:
            probs = [_prob_cell(p, eps) for p in self.affordance_prob[c]]
            names = "/".join(category_names[t] for t in self.correspondence[c]) or "none"
            prior = "n/a" if np.isnan(self.prior[c]) else f"{100 * self.prior[c]:.1f}%"
            lines.append(
                f"| C={c + 1} | {prior} | " + " | ".join(probs)
                + f" | {names} | {100 * self.posterior_frequency[c]:.1f}% |"
            )
        return "\n".join(lines)


def _prob_cell(p: float, eps: float | None) -> str:
    if eps is not None and abs(p - eps) < 1e-3:
        return "eps"
    if eps is not None and abs(p - (1 - eps)) < 1e-3:
        return "1-eps"
    return f"{p:.3f}"


def recategorization(
    log_post,
    logits,
    true_category,
    n_categories: int,
    prior=None,
    min_share: float = 0.1,
) -> Recategorization:
    """Section 6.5.2's analysis of a CA model's categorization on a set of frames.

    ``log_post`` (B, N) and ``logits`` (B, N, K) are the model's factors on the frames,
    ``true_category`` (B,) their true categories (-1 where unknown), ``prior`` (N,) the model's
    P(C) if it has one. A true category is listed behind a learned one when it supplies at least
    ``min_share`` of the learned category's frames.
    """
    log_post_t, logits_t = inference.as_tensors(log_post, logits)
    q = _np(torch.softmax(log_post_t, dim=1))  # (B, N)
    p1 = _np(torch.sigmoid(logits_t))  # (B, N, K)
    n = q.shape[1]
    mass = q.sum(0)  # (N,)
    # CA-chain's P(A|C) is the same on every frame; CA-full's is averaged under the posterior
    prob = np.einsum("bn,bnk->nk", q, p1) / np.maximum(mass, 1e-12)[:, None]  # (N, K)
    prob = np.where(mass[:, None] > 1e-12, prob, p1.mean(0))
    true = _np(true_category).astype(int)
    if true.shape != (q.shape[0],):
        raise CapError(f"true_category must be ({q.shape[0]},), got {true.shape}")
    conf = confusion_matrix(true, q.argmax(1), n_categories, n)
    signature = prob > 0.5
    keys = [tuple(sig) for sig in signature.astype(int)]
    # groups sorted by signature, so columns read like table 7: traversable first, then the rest
    unique = sorted(set(keys), reverse=True)
    groups = [[c for c in range(n) if keys[c] == key] for key in unique]
    column_order = np.array([c for g in groups for c in g], dtype=int)
    share = conf / np.maximum(conf.sum(0, keepdims=True), 1)  # (N_true, N)
    correspondence = [[int(t) for t in np.argsort(-share[:, c]) if share[t, c] >= min_share] for c in range(n)]
    col_pos = np.empty(n, dtype=int)
    col_pos[column_order] = np.arange(n)
    dest = np.where(conf.sum(1) > 0, col_pos[conf.argmax(1)], n)  # empty rows last
    row_order = np.lexsort((np.arange(n_categories), dest))
    pr = np.full(n, np.nan) if prior is None else _np(prior).astype(float).reshape(-1)
    if pr.shape != (n,):
        raise CapError(f"prior must have one entry per learned category ({n}), got shape {pr.shape}")
    return Recategorization(
        prior=pr,
        affordance_prob=prob,
        posterior_frequency=q.mean(0),
        signature=signature,
        groups=groups,
        correspondence=correspondence,
        confusion=conf,
        column_order=column_order,
        row_order=row_order,
    )


def calibration_error(prob, truth, mask=None, n_bins: int = 10) -> float:
    """Expected calibration error of binary predictions ``prob (B, K)`` = p(a^k = 1 | x).

    Over every known (frame, affordance) pair, the predicted label's confidence
    max(p, 1 - p) is binned into ``n_bins`` equal-width bins on [0.5, 1]; the error is the
    count-weighted mean of |accuracy - mean confidence| over the bins.
    """
    p, y = _np(prob).astype(float), _np(truth).astype(bool)
    m = np.ones_like(y, dtype=bool) if mask is None else _np(mask).astype(bool)
    if p.shape != y.shape or m.shape != y.shape:
        raise CapError(f"prob {p.shape}, truth {y.shape} and mask {m.shape} must match")
    p, y = p[m], y[m]
    if not len(p):
        return float("nan")
    conf = np.maximum(p, 1 - p)
    correct = (p > 0.5) == y
    bins = np.clip(((conf - 0.5) * 2 * n_bins).astype(int), 0, n_bins - 1)
    total = 0.0
    for b in range(n_bins):
        sel = bins == b
        if sel.any():
            total += sel.sum() * abs(correct[sel].mean() - conf[sel].mean())
    return float(total / len(p))


def auroc(positive_scores, negative_scores) -> float:
    """Area under the ROC curve of a score that should be higher for the positives: the
    probability that a random positive outscores a random negative, ties counting one half
    (the Mann-Whitney statistic, from ranks)."""
    from scipy.stats import rankdata

    pos, neg = _np(positive_scores).astype(float).ravel(), _np(negative_scores).astype(float).ravel()
    if not len(pos) or not len(neg):
        return float("nan")
    ranks = rankdata(np.concatenate([pos, neg]))
    return float((ranks[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def track_truth(track, truth, mask=None, true_category=None):
    """Per-track truth from per-frame truth: ``(tracks (G,), truth (G, K), mask (G, K),
    category (G,))``. A track's affordance is known where any of its frames knows it; frames of
    one object must agree (the truth is a property of the object), which is checked."""
    track = _np(track).astype(np.int64).ravel()
    y = _np(truth).astype(float)
    m = np.ones_like(y, dtype=bool) if mask is None else _np(mask).astype(bool)
    ids, inverse = np.unique(track, return_inverse=True)
    g, k = len(ids), y.shape[1]
    t_out, m_out = np.zeros((g, k)), np.zeros((g, k), dtype=bool)
    for j in range(k):
        known = m[:, j]
        t_out[inverse[known], j] = y[known, j]
        m_out[inverse[known], j] = True
        again = np.zeros(g)
        np.add.at(again, inverse[known], (y[known, j] != t_out[inverse[known], j]).astype(float))
        if again.any():
            raise CapError(f"affordance column {j} changes within a track; tracks must be frames of one object")
    cat = None
    if true_category is not None:
        c = _np(true_category).astype(np.int64).ravel()
        cat = np.full(g, -1, dtype=np.int64)
        cat[inverse] = c
        if (cat[inverse] != c).any():
            raise CapError("the true category changes within a track; tracks must be frames of one object")
    return ids, t_out, m_out, cat


def evaluate_tracks(log_post, logits, track, truth, mask=None, true_category=None, *, log_prior=None, correlation: float = 0.0,
                    affordance_prior=None, affordance_correlation: float = 1.0,
                    n_categories: int | None = None, match_categories: bool = False) -> Evaluation:
    """:func:`evaluate` at the object level: the frames of each track fused by
    :func:`cap_torch.inference.fuse_tracks`, one prediction and one truth per track."""
    ids, fused_post, fused_logits = inference.fuse_tracks(log_post, logits, track, log_prior=log_prior, correlation=correlation,
                                                          affordance_prior=affordance_prior,
                                                          affordance_correlation=affordance_correlation)
    _, t, m, cat = track_truth(track, truth, mask, true_category)
    return evaluate(fused_post, fused_logits, t, m, true_category=cat, n_categories=n_categories, match_categories=match_categories)
