"""TensorBoard views of an evaluation: the error curves and the category confusion matrix."""

from __future__ import annotations

import math

import numpy as np

from cap_torch.models.config import ModelConfig


def log_evaluation(writer, record: dict, ev, step: int, cfg: ModelConfig) -> None:
    for k, v in record.items():
        if k.startswith(("train/error", "val/")) and isinstance(v, float) and math.isfinite(v):
            writer.add_scalar(k, v, step)
    if ev is not None and ev.confusion is not None:
        writer.add_image("val/confusion", confusion_image(ev.confusion, cfg), step, dataformats="HWC")


def confusion_image(conf: np.ndarray, cfg: ModelConfig) -> np.ndarray:
    """The category confusion matrix (rows true, columns predicted) as an RGB uint8 image."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4, 4), dpi=80)
    rows = conf / np.maximum(conf.sum(1, keepdims=True), 1)
    ax.imshow(rows, cmap="Blues", vmin=0, vmax=1)
    names = list(cfg.categories)
    ax.set_xticks(range(conf.shape[1]), names[: conf.shape[1]], rotation=90)
    ax.set_yticks(range(conf.shape[0]), names[: conf.shape[0]])
    for i in range(conf.shape[0]):
        for j in range(conf.shape[1]):
            ax.text(j, i, int(conf[i, j]), ha="center", va="center", fontsize=7)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    fig.tight_layout()
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return img
