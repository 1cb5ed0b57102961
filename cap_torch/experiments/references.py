"""References from the simulator's truth: label noise, the true-category oracle, Table 10's utilities.

They cost nothing next to training, so the runner recomputes them on every run.
"""

from __future__ import annotations

import numpy as np

from cap_torch import metrics, utility
from cap_torch.data import Frames
from cap_torch.experiments import protocols as P


def label_noise(frames: Frames) -> dict:
    """Fraction of measured (frame, affordance) pairs whose outcome differs from the truth."""
    m = frames.affordance_mask
    wrong = (frames.affordance != frames.gt_affordance) & m
    per = np.where(m.sum(0) > 0, wrong.sum(0) / np.maximum(m.sum(0), 1), np.nan)
    return {"affordance": per.tolist(), "overall": float(wrong.sum() / max(m.sum(), 1)), "n": int(m.sum()),
            "wrong_per": wrong.sum(0).tolist(), "n_per": m.sum(0).tolist()}


def oracle(pool: Frames, test: Frames, names) -> dict:
    """eq. 73's ceiling: predict by P(A|C) of the true category, estimated on the training truth."""
    cols = P.columns(pool, names)
    n = len(pool.category_names)
    prior_k, dist = utility.estimate_parameters(labels=pool.gt_category, values=pool.gt_affordance[:, cols].astype(int),
                                                n_categories=n)
    p = np.clip(dist[:, :, 1], 1e-6, 1 - 1e-6)  # (N, K)
    log_post = np.where(np.eye(n)[test.gt_category] > 0, 0.0, -1e4)  # (B, N): the true category
    logits = np.broadcast_to(np.log(p) - np.log1p(-p), (len(test), n, len(cols))).copy()
    ev = metrics.evaluate(log_post, logits, test.gt_affordance[:, cols], None)
    return {"affordance": ev.affordance_error.tolist(), "average": ev.average_error, "group": ev.group_error,
            "chain_error": utility.chain_error(prior=prior_k[0], dist=dist),
            "bound": utility.chain_error_bound(prior=prior_k[0], dist=dist),
            "model_utility": utility.model_utility(prior=prior_k[0], dist=dist)}


#: Section 7.1.4's two-category example: furniture (cabinet, chair, shelf, table) vs the rest.
FURNITURE = ("cabinet", "chair", "shelf", "table")


def true_categorization(pool: Frames, names) -> dict:
    """Table 10's comparison on the recording's truth: model utilities of 7 vs 2 categories."""
    cols = P.columns(pool, names)
    values = pool.gt_affordance[:, cols].astype(int)
    furniture = np.array([pool.category_names[c] in FURNITURE for c in pool.gt_category], dtype=int)
    out = {}
    for label, lab, n in (("7 categories", pool.gt_category, len(pool.category_names)), ("furniture / other", furniture, 2)):
        prior_k, dist = utility.estimate_parameters(labels=lab, values=values, n_categories=n)
        out[label] = {"model": utility.model_utility(prior=prior_k[0], dist=dist),
                      "gluck": utility.gluck_utility(prior=prior_k[0], dist=dist),
                      "prior": prior_k[0].tolist(), "s": dist[:, :, 1].tolist()}
    return out
