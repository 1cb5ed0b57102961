"""A fitted model's errors on the objects that break their category's rule (:mod:`cap_torch.rules`),
per frame and per fused object track, per variant and by distance to the object."""

from __future__ import annotations

import numpy as np
import torch

from cap_torch import inference, rules
from cap_torch.models import ood
from cap_torch.models.calibration import fusion
from cap_torch.models.cap_model import CAPModel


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
    ids, fused_post, fused_logits = inference.fuse_tracks(log_post, logits, data.track,
                                                          **fusion(model, affordance_correlation=affordance_correlation))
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


class Encoded:
    """``model`` (a :class:`~cap_torch.models.CAPModel`) that runs its encoder once per set of
    frames: the embedding z and the stage features of each ``images`` it is asked about are kept
    (:func:`cap_torch.models.ood.stage_features` gives both from one pass), and the heads, the
    temperatures, the category mixtures and the flag's Gaussians are applied to them on every call.
    So scoring a fitted model on the same frames many times (raw, then calibrated; the flag; the
    per-variant breakdowns) costs one encoder pass per set, and calibrating ``model`` between
    calls is seen. Every other attribute is ``model``'s. The encoder's weights must not change
    while it is in use. A model whose z is not the shared encoder's (``dp_mode="separate"``) or
    whose factors read the stage features (``conditions > 1``) is passed through uncached."""

    def __init__(self, model: CAPModel, *, batch_size: int = 512):
        self.model, self.batch_size, self._kept = model, batch_size, {}
        self.cached = not model.separate and model.config.conditions == 1

    def __getattr__(self, name):
        return getattr(self.model, name)

    def _encoded(self, images) -> tuple[torch.Tensor, torch.Tensor]:
        """``(stage features (F, S), z (F, D))`` of ``images``, computed on first use. Frames are
        known by their buffer (an array or a tensor: its address, shape and element size) or by the
        object (a :class:`~cap_torch.data.MappedImages`), which is held so that its id stays its own."""
        if isinstance(images, torch.Tensor):  # a tensor from_numpy of an array is that array's set
            key = ("buffer", images.data_ptr(), tuple(images.shape), images.element_size())
        elif isinstance(images, np.ndarray):
            key = ("buffer", images.__array_interface__["data"][0], images.shape, images.itemsize)
        else:
            key = ("object", id(images), len(images))
        if key not in self._kept:
            enc = self.model.encoder
            feats, z = self.model.batched(images, lambda p: ood.stage_features(enc, p, with_z=True), self.batch_size)
            self._kept[key] = (images, feats, z)
        return self._kept[key][1:]

    @torch.no_grad()
    def factors(self, images, *, batch_size: int = 512) -> tuple[torch.Tensor, torch.Tensor]:
        """As :meth:`CAPModel.factors`."""
        if not self.cached:
            return self.model.factors(images, batch_size=batch_size)
        return self.model.factors_from_z(self._encoded(images)[1])

    @torch.no_grad()
    def log_p_z(self, images, *, batch_size: int = 512) -> torch.Tensor:
        """As :meth:`CAPModel.log_p_z`."""
        if not self.cached or not self.model.has_categories:
            return self.model.log_p_z(images, batch_size=batch_size)
        return self.model.category_head.log_p_z(self._encoded(images)[1])

    @torch.no_grad()
    def feature_log_density(self, images, *, batch_size: int = 512) -> torch.Tensor:
        """As :meth:`CAPModel.feature_log_density`."""
        if not self.cached:
            return self.model.feature_log_density(images, batch_size=batch_size)
        return ood.gaussian_score(self._encoded(images)[0], self.model.ood_feature_mean, self.model.ood_feature_chol)

    # the flag from the kept densities, as the model decides it
    ood_margin = CAPModel.ood_margin
    out_of_distribution = CAPModel.out_of_distribution
