"""The one writer of a grown model's folder, whatever grew it: every part of the source comes
along — the model (a pool stays a pool; its grown affordances, categories and appearance
conditions are in its weights), its continuous affordances, the metadata with one more entry in
``extensions``, the model card with the new section, the card's picture, and the ONNX export
when the source had one, made again and checked against PyTorch before anything is kept.
Written beside ``--out`` and renamed into place, so a failure leaves nothing.

A kind of growth that cannot carry a part refuses before it starts (its ``check``); a grown
model that lost its source's continuous affordances, or holds ones that do not fit it, is
refused here, so no folder names on its card what it does not hold.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import torch

from cap_torch.errors import CapError
from cap_torch.extend.card import first_card
from cap_torch.extend.source import Source, Spec
from cap_torch.model_card import FIGURE
from cap_torch.models import conditions, ood
from cap_torch.models.checkpoint import write_folder_atomic
from cap_torch.models.export import export_onnx, onnx_session

#: Keys of a folder's metadata that the model itself writes (the rest is carried over).
OWN_KEYS = ("format", "format_version", "cap_torch_version", "model", "members", "category_temperature",
            "affordance_temperature", "track_correlation", "affordance_prior", "affordance_correlation")
#: The ONNX check's tolerance, relative to the size of the numbers an output is computed from
#: (:func:`frame_sizes`): float32 keeps 2^-24 of each, and onnxruntime sums and fuses in other
#: orders than PyTorch, so a correct graph stays within some hundred roundings (1e-5 is 84 of
#: 2^-23); a wrong one (a stale export, a head or component off by a thousandth) is far past it.
ATOL = 1e-5


def strict_json(obj):
    """``obj`` with every non-finite float as None, so the folder's JSON is strict JSON."""
    if isinstance(obj, dict):
        return {str(k): strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


@torch.no_grad()
def member_sizes(member, images) -> np.ndarray:
    """``(B,)`` per frame, the size of the numbers one fit's log p(c | x) is a difference of,
    over its category temperature where that is below 1: log p(z) and, for a fit adapted to
    appearance conditions, each condition's log p_k(z) weighed by the frame's condition weight
    and the condition gate's score (-1/2 Mahalanobis^2 of the stage features to the closest of
    its Gaussians: thousands on a frame far from all of them, where the gate can be undecided)."""
    head = member.category_head
    if member.config.conditions == 1:
        size = head.log_p_z(member.embed(images)).abs()  # (B,)
    else:
        feats, z = member.batched(images, lambda p: ood.stage_features(member.encoder, p, with_z=True), 512)  # (B, F), (B, D)
        joint = head.log_prior()[:, None] + conditions.condition_log_p_z_given_c(z, head, member.component_condition)  # (B, N, K)
        per_condition = member.log_condition(feats).exp() * torch.logsumexp(joint, 1).abs()  # (B, K) g_k |log p_k(z)|
        white = (feats.unsqueeze(1) - member.ood_feature_mean) @ member.condition_whiten.T  # (B, R, F), as the gate computes it
        gate = 0.5 * white.square().sum(-1).amin(1)  # (B,)
        size = torch.maximum(head.log_p_z(z).abs(), per_condition.sum(1)) + gate
    return size.double().numpy() / min(float(member.category_temperature), 1.0)


def frame_sizes(model, images) -> np.ndarray:
    """``(B,)``: :func:`member_sizes`, the largest over a pool's members and over the pool's own
    temperature; 0 for DP (log p(c | x) = 0)."""
    if not model.has_categories:
        return np.zeros(len(images))
    members = getattr(model, "members", None)
    if members is None:
        return member_sizes(model, images)
    return np.max([member_sizes(m, images) for m in members], 0) / min(float(model.category_temperature), 1.0)


def check_export(model, path: Path, images: np.ndarray, *, atol: float = ATOL) -> float:
    """Largest difference between onnxruntime's and PyTorch's factors on ``images`` (frames of
    the dataset and as many random ones), relative to the size of what they are computed from;
    raises :class:`CapError` above ``atol``.

    log p(c | x) is compared relative to 1 + |log p(c | x)| + :func:`frame_sizes`, the logits
    relative to 1 + |logit|. A category fitted to a few frames is narrow (log-densities in the
    hundreds away from it), a pool's fitted temperature can be small, and an adapted model's
    condition gate scores random frames in the thousands: float32 rounds each of these by ~1e-7
    of its size, which a check relative to the output alone would take for a wrong graph.
    """
    rng = np.random.default_rng(0)
    images = np.concatenate([images, rng.integers(0, 256, images.shape, dtype=np.uint8)])
    lp_o, lg_o = onnx_session(path).run(None, {"images": images})
    lp_t, lg_t = (t.numpy().astype(np.float64) for t in model.factors(images))
    scale = 1.0 + np.abs(lp_t) + frame_sizes(model, images)[:, None]  # (B, N)
    diff = max(float((np.abs(lp_o - lp_t) / scale).max()), float((np.abs(lg_o - lg_t) / (1.0 + np.abs(lg_t))).max()))
    if not diff <= atol:
        raise CapError(f"the ONNX export of the extended model differs from PyTorch by {diff:.3g} of the size of what it is "
                       f"computed from (> {atol}); nothing was written")
    return diff


def carried_continuous(source: Source, model, out: Path):
    """The continuous affordances the grown folder holds: the grown model's, refused when they
    drop the source's or do not fit the grown model."""
    heads = getattr(model, "continuous", None)
    if heads is None and source.continuous is not None:
        raise CapError(f"growing {source.path} would leave out its continuous affordances ({', '.join(source.continuous.names)}); "
                       "nothing was written: learn them again with --continuous NAME on the grown folder")
    if heads is not None:
        heads.check_fits(model, str(out))
    return heads


def write(source: Source, model, record: dict, section: str, out: Path, spec: Spec, images: np.ndarray) -> Path:
    """Write ``model`` grown from ``source`` as ``record`` says, with every part of the source and
    the card's new ``section``, to ``out``, atomically; its ONNX export, when the source had one,
    is checked by :func:`check_export` on ``images``."""
    extensions = source.extensions + [{**record, "dataset": str(spec.dataset), "seed": spec.seed, "source": str(source.path)}]
    extra = {k: v for k, v in source.meta.items() if k not in OWN_KEYS}
    extra["extensions"] = extensions
    old_card = source.path / "README.md"
    card = old_card.read_text() if old_card.is_file() and not old_card.is_symlink() else first_card(source.model)
    card = card.rstrip("\n") + "\n\n" + section
    heads = carried_continuous(source, model, out)
    figure = source.path / FIGURE  # the card's picture (train.py's predictions), a plain file only

    def fill(tmp: Path) -> None:
        model.save_pretrained(tmp, extra=strict_json(extra))
        if heads is not None:
            heads.write(tmp)
        (tmp / "README.md").write_text(card)
        if figure.is_file() and not figure.is_symlink():
            shutil.copyfile(figure, tmp / FIGURE)
        if (source.path / "model.onnx").is_file():
            export_onnx(model, tmp / "model.onnx", check=False)
            check_export(model, tmp / "model.onnx", images)  # a failure writes nothing

    return write_folder_atomic(out, fill, then="nothing was written; free some space and run the command again")
