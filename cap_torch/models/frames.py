"""The tensors a fit trains on: :class:`FrameTensors`, picked out of a dataset's
:class:`~cap_torch.data.Frames` in the model's column and category order by :func:`frame_tensors`,
with every label checked against its domain, and :func:`to_pixels`, the check and conversion of
frames the inference API is given."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from cap_torch.data.mapped import MappedImages
from cap_torch.errors import CapError
from cap_torch.models.config import ModelConfig


@dataclass
class FrameTensors:
    """What the model needs from :class:`cap_torch.data.Frames`, columns in model order."""

    images: torch.Tensor | MappedImages  # (F, H, W, 3) uint8 (mapped: read on indexing, as NumPy)
    affordance: torch.Tensor  # (F, K) float, observed outcomes
    mask: torch.Tensor  # (F, K) bool
    category: torch.Tensor  # (F,) long, model category index or -1
    gt_affordance: torch.Tensor  # (F, K) float
    gt_mask: torch.Tensor  # (F, K) bool, where the truth is known
    gt_category: torch.Tensor  # (F,) long, -1 where the true category is not a model slot
    track: torch.Tensor  # (F,) long, the episode: the frames of one object's track

    def __len__(self) -> int:
        return len(self.images)

    def subset(self, idx: torch.Tensor) -> FrameTensors:
        """The frames at indices ``idx``."""
        out = {f.name: getattr(self, f.name)[idx] for f in dataclasses.fields(self) if f.name != "images"}
        images = self.images.take(idx.numpy()) if isinstance(self.images, MappedImages) else self.images[idx]
        return FrameTensors(images=images, **out)


def _category_map(names, model_names) -> np.ndarray:
    """Dataset category index -> model slot (-1 when the model has no slot of that name)."""
    return np.array([model_names.index(n) if n in model_names else -1 for n in names] + [-1], dtype=np.int64)


def _check_labels(frames, cols, aff, mask, gt) -> None:
    """Labels in their domains, one line naming the column and the value otherwise: measured
    outcomes 0 or 1, categories -1 (not given) .. N-1, true outcomes finite."""
    names = list(frames.affordance_names)
    bad = mask & (aff != 0) & (aff != 1)
    if bad.any():
        i, k = np.argwhere(bad)[0]
        raise CapError(f"dataset column 'affordance' ({names[cols[k]]!r}) holds {float(aff[i, k])!r} at frame {i}, but a "
                       "measured outcome is 0 or 1; record it again")
    if not np.isfinite(gt).all():
        i, k = np.argwhere(~np.isfinite(gt))[0]
        raise CapError(f"dataset column 'gt.affordance' ({names[cols[k]]!r}) holds {float(gt[i, k])!r} at frame {i}; "
                       "true outcomes are finite (0 or 1); record it again")
    n = len(frames.category_names)
    for key, values in (("category", frames.category), ("gt.category", frames.gt_category)):
        c = np.asarray(values, dtype=np.int64)
        out = (c < -1) | (c >= n)
        if out.any():
            i = int(np.flatnonzero(out)[0])
            raise CapError(f"dataset column {key!r} holds {int(c[i])} at frame {i}, outside -1..{n - 1} ({n} categories); "
                           "record it again")


def frame_tensors(frames, cfg: ModelConfig) -> FrameTensors:
    """Pick the model's affordance columns and category slots out of ``frames``, checked."""
    imgs = frames.images if isinstance(frames.images, MappedImages) else np.asarray(frames.images)
    if imgs.ndim != 4 or imgs.shape[1:] != (*cfg.input_size, 3) or imgs.dtype != np.uint8:
        views = "front and second-camera images side by side" if cfg.second_view else "front images"
        raise CapError(
            f"dataset images are {imgs.dtype} {tuple(imgs.shape[1:])} but the model takes uint8 "
            f"{(*cfg.input_size, 3)} ({views}); pass --model.image_size={imgs.shape[1] if imgs.ndim == 4 else '?'} "
            "or record the dataset at that size, with the model's cameras (sim.bumper)"
        )
    names = list(frames.affordance_names)
    missing = [a for a in cfg.affordances if a not in names]
    if missing:
        raise CapError(f"dataset has no affordance(s) {missing} (it has {names}); set --model.affordances to a subset of those")
    cols = [names.index(a) for a in cfg.affordances]
    cmap = _category_map(list(frames.category_names), list(cfg.categories))
    aff = np.asarray(frames.affordance, dtype=np.float32)[:, cols]
    mask = np.asarray(frames.affordance_mask, dtype=bool)[:, cols]
    gt = np.asarray(frames.gt_affordance, dtype=np.float32)[:, cols]
    if not np.isfinite(np.where(mask, aff, 0)).all():
        raise CapError("dataset has NaN or infinite observed affordance values; record it again")
    _check_labels(frames, cols, aff, mask, gt)
    return FrameTensors(
        images=imgs if isinstance(imgs, MappedImages) else torch.from_numpy(np.ascontiguousarray(imgs)),
        affordance=torch.from_numpy(np.where(mask, aff, 0.0).astype(np.float32)),
        mask=torch.from_numpy(mask),
        category=torch.from_numpy(cmap[np.asarray(frames.category, dtype=np.int64)]),
        gt_affordance=torch.from_numpy(np.clip(gt, 0, 1)),
        gt_mask=torch.from_numpy(np.isfinite(gt) & (gt >= 0)),
        gt_category=torch.from_numpy(cmap[np.asarray(frames.gt_category, dtype=np.int64)]),
        track=torch.from_numpy(np.asarray(frames.episode, dtype=np.int64)),
    )


def frame_hw(size: int | tuple[int, int]) -> tuple[int, int]:
    """``(H, W)`` of a model's frames from its side or its :attr:`ModelConfig.input_size`."""
    return (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))


def to_pixels(images, image_size: int | tuple[int, int]) -> torch.Tensor:
    """Frames as float ``(B, 3, H, W)`` in [0, 1], checked against ``image_size`` (a side, or
    ``(H, W)``: a two-camera model's frames are twice as wide, :attr:`ModelConfig.input_size`).

    Accepts uint8 arrays or tensors ``(B, H, W, 3)`` (or one frame ``(H, W, 3)``), and float
    tensors or arrays ``(B, 3, H, W)`` already in [0, 1].
    """
    x = torch.from_numpy(np.ascontiguousarray(images)) if isinstance(images, np.ndarray) else torch.as_tensor(images)
    if x.dtype == torch.uint8:
        if x.ndim == 3:
            x = x.unsqueeze(0)
        if x.ndim != 4 or x.shape[-1] != 3:
            raise CapError(f"uint8 images must be (B, H, W, 3) RGB, got shape {tuple(x.shape)}")
        x = x.permute(0, 3, 1, 2).float().div_(255.0)
    elif torch.is_floating_point(x):
        if x.ndim != 4 or x.shape[1] != 3:
            raise CapError(f"float images must be (B, 3, H, W) in [0, 1], got shape {tuple(x.shape)}")
        x = x.float()
        if not torch.isfinite(x).all():
            raise CapError("the image batch contains NaN or infinite pixels; check the frames before predicting")
    else:
        raise CapError(f"images must be uint8 (B, H, W, 3) or float (B, 3, H, W), got dtype {x.dtype}")
    h, w = frame_hw(image_size)
    if tuple(x.shape[2:]) != (h, w):
        views = " (the front and the second camera's images side by side)" if w == 2 * h else ""
        raise CapError(
            f"images are {x.shape[2]}x{x.shape[3]} but the model takes {h}x{w}{views}; "
            f"resize them (python -m cap_torch.predict --resize) or train with --model.image_size={x.shape[2]}"
        )
    return x
