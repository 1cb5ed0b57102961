"""The training augmentation and the batch's finiteness check written out step by step: the
references ``tests/test_models_augment.py`` holds ``cap_torch.models.encoder.apply_augment`` and
``cap_model.all_finite`` to, and the previous step's code that ``benchmarks/speed_levers.py`` times
beside the preset's."""

from __future__ import annotations

import math

import torch
from torch import nn

from cap_torch.models.encoder import LUMA, hue_rotation, split_views


def one_change_after_another(pixels, cfg, draws, n_views=1):
    """The augmentation written out change by change: each view flipped, padded with its edge pixels
    and cropped, its colours turned, blended with their grey, its contrast changed about its mean
    and scaled by the gain, then clamped."""
    if n_views > 1:
        return torch.cat([one_change_after_another(v, cfg, draws) for v in split_views(pixels, n_views)], dim=3)
    b, _, h, w = pixels.shape
    out = pixels
    if cfg.flip:
        out = torch.where(draws["flip"][:, None, None, None], out.flip(-1), out)
    if cfg.shift > 0:
        s = cfg.shift
        padded = nn.functional.pad(out, (s, s, s, s), mode="replicate")  # (B, 3, H+2s, W+2s)
        out = torch.stack([padded[i, :, dy : dy + h, dx : dx + w] for i, (dy, dx) in enumerate(zip(draws["dy"].tolist(), draws["dx"].tolist()))])
    if cfg.hue > 0:
        out = torch.einsum("bij,bjhw->bihw", hue_rotation(cfg.hue * 2 * math.pi * draws["hue"]), out)
    if cfg.saturation > 0:
        grey = (out * LUMA.view(1, 3, 1, 1)).sum(1, keepdim=True)
        out = grey + (out - grey) * (1 + cfg.saturation * draws["saturation"]).view(b, 1, 1, 1)
    if cfg.brightness > 0 or cfg.contrast > 0:
        mean = out.mean(dim=(1, 2, 3), keepdim=True)
        out = (out - mean) * (1 + cfg.contrast * draws["contrast"]).view(b, 1, 1, 1) + mean
        out = out * (1 + cfg.brightness * draws["brightness"]).view(b, 1, 1, 1)
    return out.clamp(0.0, 1.0)


def each_element_finite(x: torch.Tensor) -> bool:
    """The finiteness check element by element."""
    return bool(torch.isfinite(x).all())
