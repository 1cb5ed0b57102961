"""The grown model's folder: the model (a pool stays a pool), its model card with the new
section, the card's picture, and its ONNX export when the source had one, checked against
PyTorch before anything is kept; written beside ``--out`` and renamed into place.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cap_torch.errors import CapError
from cap_torch.extend.card import card_section, first_card
from cap_torch.model_card import FIGURE

if TYPE_CHECKING:
    from cap_torch.extend import Source

#: Keys of a folder's metadata that the model itself writes (the rest is carried over).
_OWN_KEYS = ("format", "format_version", "cap_torch_version", "model", "members", "category_temperature",
             "affordance_temperature", "track_correlation", "affordance_prior", "affordance_correlation")


def check_export(model, path: Path, images: np.ndarray, *, atol: float = 1e-5) -> float:
    """Largest difference between onnxruntime's and PyTorch's factors on ``images`` (frames of
    the dataset and as many random ones); raises :class:`CapError` above ``atol``.

    Logits are compared relative to 1 + |logit|. log p(c | x) is a difference of log-densities
    divided by the category temperature T; float32 keeps about 1e-7 of their size, so its
    difference is taken relative to (1 + max(|log p(z)|, |log p(c | x)|)) / min(T, 1). A category
    fitted to a few frames is narrow (log-densities in the hundreds away from it) and a pool's
    fitted T can be small, both of which the export's own check, relative to 1 + |log p(z)| on
    random frames, would take for a wrong graph.
    """
    from cap_torch.models.export import onnx_session

    rng = np.random.default_rng(0)
    images = np.concatenate([images, rng.integers(0, 256, images.shape, dtype=np.uint8)])
    lp_o, lg_o = onnx_session(path).run(None, {"images": images})
    lp_t, lg_t = (t.numpy().astype(np.float64) for t in model.factors(images))
    t_c = min(float(model.category_temperature), 1.0)
    log_p_z = model.log_p_z(images).numpy().astype(np.float64) if model.has_categories else np.zeros(len(images))  # DP: log p(c|x) = 0
    scale = (1.0 + np.maximum(np.abs(log_p_z)[:, None], np.abs(lp_t))) / t_c
    diff = max(float((np.abs(lp_o - lp_t) / scale).max()), float((np.abs(lg_o - lg_t) / (1.0 + np.abs(lg_t))).max()))
    if not diff <= atol:
        raise CapError(f"the ONNX export of the extended model differs from PyTorch by {diff:.3g} (> {atol}); nothing was written")
    return diff


def _finite(obj):
    """``obj`` with every non-finite float as None, so the folder's JSON is strict JSON."""
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def write(source: Source, model, record: dict, out: Path, dataset: Path, seed: int, images: np.ndarray) -> Path:
    """Write ``model`` with its card to ``out``, atomically, and its ONNX export when the source
    had one, checked by :func:`check_export` on ``images``."""
    from cap_torch.data import dataset_identity
    from cap_torch.models.checkpoint import write_folder_atomic
    from cap_torch.models.export import export_onnx

    extensions = list(source.meta.get("extensions", [])) + [{**record, "dataset": str(dataset), "seed": seed,
                                                             "source": str(source.path)}]
    extra = {k: v for k, v in source.meta.items() if k not in _OWN_KEYS}
    extra["extensions"] = extensions
    old_card = source.path / "README.md"
    card = old_card.read_text() if old_card.is_file() and not old_card.is_symlink() else first_card(source.model)
    card = card.rstrip("\n") + "\n\n" + card_section(record, len(extensions), source.path, dataset, dataset_identity(dataset), seed)

    figure = source.path / FIGURE  # the card's picture (train.py's predictions), a plain file only

    def fill(tmp: Path) -> None:
        model.save_pretrained(tmp, extra=_finite(extra))
        heads = getattr(source.model, "continuous", None)
        if heads is not None and record["kind"] == "new affordance":  # same embedding and categories: still valid
            heads.write(tmp)
        (tmp / "README.md").write_text(card)
        if figure.is_file() and not figure.is_symlink():
            shutil.copyfile(figure, tmp / FIGURE)
        if (source.path / "model.onnx").is_file():
            export_onnx(model, tmp / "model.onnx", check=False)
            check_export(model, tmp / "model.onnx", images)  # a failure writes nothing

    return write_folder_atomic(out, fill, then="nothing was written; free some space and run the command again")
