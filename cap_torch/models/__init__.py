"""Learned category-affordance models (chapters IV-V) on a CNN encoder.

Public API (used by ``train.py``, ``cap_torch.prediction`` and ``cap_torch.experiments``):

- :class:`ModelConfig`, :class:`TrainConfig`, :class:`JobConfig`: settings (``cap_torch.models.config``).
  ``ModelConfig.learner`` is ``"ca_full"`` (eq. 22), ``"ca_chain"`` (eq. 18) or ``"dp"`` (eq. 9);
  ``dp_mode`` is ``"shared"`` (one encoder, a head per affordance) or ``"separate"`` (an encoder
  per affordance). Frames whose category is given are trained with eq. 57 (posterior fixed to
  the label, eq. 58), the others with eq. 28.
- :class:`CAPModel`: ``forward(batch) -> (loss, info)``; ``factors(images) -> (log_post (B, N),
  logits (B, N, K))`` for uint8 ``(B, H, W, 3)`` arrays or float ``(B, 3, H, W)`` tensors
  (``log_post`` is zeros ``(B, 1)`` for DP); ``embed(images) -> z (B, D)``; ``log_p_z(images)``;
  ``add_category(images, name=...)`` (section 8.2.3); ``save_pretrained(path)`` /
  ``CAPModel.from_pretrained(path)``.
- :class:`CAPEnsemble`: several fits of one learner pooled log-linearly, with the same
  ``factors`` / ``log_p_z`` / ``out_of_distribution`` / ``save_pretrained`` interface;
  ``load_pretrained(path)`` reads a model folder or an ensemble folder (``train.py``'s
  ``members``).
- ``fit(train: Frames, val: Frames | None, model_cfg, train_cfg, *, log_dir=None, progress=True,
  checkpoint_dir=None, resume=True) -> (CAPModel, history: list[dict])``, plus the pieces
  ``update(model, batch, optimizer, cfg)`` and ``evaluate(model, data)``.
- ``learn_new_affordance(model, frames, affordance, *, eps=0.05, ...) -> NewAffordanceHead`` with
  ``.factors(images) -> (log_post, logits (B, N, 1))`` (section 6.6, eqs. 67-68).
- ``learn_continuous_affordance(model, images, targets, mask, censored, ...) -> RegressionHead``
  (eq. 87, right-censored targets one-sided); ``load_pretrained(path).continuous`` holds a
  folder's stored continuous affordances (:mod:`cap_torch.models.continuous`), None without.
- ``export_onnx(model, path)`` / ``check_onnx(model, path, images)``.

Category slot i is ``ModelConfig.categories[i]``.
"""

from cap_torch.models.cap_model import CAPModel
from cap_torch.models.config import AugmentConfig, JobConfig, ModelConfig, TrainConfig
from cap_torch.models.ensemble import CAPEnsemble, load_pretrained
from cap_torch.models.export import check_onnx, export_onnx
from cap_torch.models.new_affordance import NewAffordanceHead, learn_new_affordance
from cap_torch.models.regression import RegressionHead, learn_continuous_affordance
from cap_torch.models.training import evaluate, fit, update

__all__ = [
    "AugmentConfig",
    "CAPEnsemble",
    "CAPModel",
    "JobConfig",
    "ModelConfig",
    "NewAffordanceHead",
    "RegressionHead",
    "TrainConfig",
    "check_onnx",
    "evaluate",
    "export_onnx",
    "fit",
    "learn_continuous_affordance",
    "learn_new_affordance",
    "load_pretrained",
    "update",
]
