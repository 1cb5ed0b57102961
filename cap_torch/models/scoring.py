"""A fitted model's errors on the objects that break their category's rule (:mod:`cap_torch.rules`),
per frame and per fused object track, per variant and by distance to the object."""

from __future__ import annotations

import numpy as np

from cap_torch import inference, rules
from cap_torch.models.calibration import fusion, track_attention


def rule_breakdown(model, data, rule: np.ndarray, *, distance=None, batch_size: int = 512, affordance_correlation: float | None = None) -> dict:
    """:func:`cap_torch.rules.breakdown` of ``model`` (a CAPModel or a pool) on ``data`` (a
    ``FrameTensors``): each frame's set by eq. 62, each track's fused set
    (:func:`cap_torch.inference.fuse_tracks` with the model's calibration, its affordance
    correlation replaced by ``affordance_correlation`` when given), the variants named by the
    category ``rule`` ``(N, K)`` of the training frames, ``distance (F,)`` in metres
    (:func:`cap_torch.rules.camera_distance`). Adds ``"object_group"``, the share of all objects
    whose fused set is wrong, and ``"exception_error"``, the share of rule-breaking pairs wrong."""
    log_post, logits = model.factors(data.images, batch_size=batch_size)
    frame_pred = inference.joint_map(log_post, logits)[0].numpy() > 0.5  # (F, K) eq. 62
    att = track_attention(model, data.images, batch_size=batch_size)  # None without bag attention
    ids, fused_post, fused_logits = inference.fuse_tracks(log_post, logits, data.track,
                                                          **fusion(model, affordance_correlation=affordance_correlation, attention=att))
    fused_pred = inference.joint_map(fused_post, fused_logits)[0].numpy() > 0.5  # (G, K)
    cats, truth, known = data.gt_category.numpy(), data.gt_affordance.numpy(), data.gt_mask.numpy()
    names = rules.variants(rule, cats, truth, known, model.config.categories, model.config.affordances)
    odd = rules.breaks(rule, cats, truth, known)
    out = rules.breakdown(frame_pred, truth, known, data.track.numpy(), names, fused_pred=fused_pred, fused_tracks=ids.numpy(),
                          distance=distance, exceptions=odd)
    rows = out["variants"].values()
    out["object_group"] = float(sum(r["objects"] * r["object_error"] for r in rows) / max(sum(r["objects"] for r in rows), 1))
    out["exception_error"] = float(((frame_pred != (truth > 0.5)) & odd).sum() / odd.sum()) if odd.any() else float("nan")
    return out


def training_rule(config, data) -> np.ndarray:
    """The category rule ``(N, K)`` of a model of ``config`` (its category slots) on the training
    frames ``data`` (a ``FrameTensors``)."""
    return rules.category_rule(data.gt_category.numpy(), data.gt_affordance.numpy(), data.gt_mask.numpy(),
                               n_categories=len(config.categories))
