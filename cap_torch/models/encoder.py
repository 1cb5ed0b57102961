"""The appearance encoder: an RGB frame to an embedding z (the learned stand-in for the
hand-made colour and edge histograms of section 6.1.2), plus the training-time augmentation."""

from __future__ import annotations

import math

import torch
from torch import nn
from torchvision.ops import Conv2dNormActivation

from cap_torch.models.config import AugmentConfig

#: Pixel statistics used to centre frames; fixed, so an exported model needs no dataset stats.
PIXEL_MEAN = 0.5
PIXEL_STD = 0.25
#: Channels-last activations (NHWC) for the convolutions; a module switch for benchmarks.
CHANNELS_LAST = True
#: Luma weights (ITU-R BT.601) of the grey a saturation change blends towards.
LUMA = torch.tensor([0.299, 0.587, 0.114])


class Encoder(nn.Module):
    """Stride-2 conv stages, global average pooling and a linear map to ``embed_dim``.

    Each stage is a stride-2 conv block followed by ``blocks_per_stage`` stride-1 conv blocks.
    Takes float frames ``(B, 3, H, W)`` in [0, 1] and returns ``z`` of shape ``(B, D)``. With
    ``second_view`` the frames are ``(B, 3, H, 2H)``, the front view and the second camera's side by side:
    each view goes through a trunk of its own (``features``, ``second_features``) and the
    linear map takes both pooled outputs.
    """

    def __init__(self, channels: tuple[int, ...], embed_dim: int, blocks_per_stage: int = 1, second_view: bool = False) -> None:
        super().__init__()
        self.stage_channels = tuple(channels)
        self.features = _trunk(channels, blocks_per_stage)
        self.second_features = _trunk(channels, blocks_per_stage) if second_view else None
        self.proj = nn.Linear(channels[-1] * (2 if second_view else 1), embed_dim)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return self.proj(self.pooled(pixels))  # (B, D)

    @property
    def n_views(self) -> int:
        """Views side by side in a frame: the front one, and the second camera's with one."""
        return 1 if self.second_features is None else 2

    def stages(self, pixels: torch.Tensor) -> list[list[torch.Tensor]]:
        """Per view (:func:`split_views`), its centred image ``(B, 3, H, H)`` followed by the
        output of every stage of its trunk, from frames ``pixels`` in [0, 1]."""
        x = (pixels - PIXEL_MEAN) / PIXEL_STD  # (B, 3, H, W)
        per_stage = len(self.features) // len(self.stage_channels)
        out = []
        for view, trunk in zip(split_views(x, self.n_views), (self.features, self.second_features), strict=False):
            if CHANNELS_LAST:  # channels-last activations make the CPU convolutions about 15-20% faster
                view = view.contiguous(memory_format=torch.channels_last)
            maps = [view]
            for i, block in enumerate(trunk):
                view = block(view)
                if (i + 1) % per_stage == 0:
                    maps.append(view)
            out.append(maps)
        return out

    def pooled(self, pixels: torch.Tensor) -> torch.Tensor:
        """The last stage's mean-pooled activations ``(B, C)``, the views' side by side ``(B, 2C)``."""
        return torch.cat([maps[-1].mean(dim=(2, 3)) for maps in self.stages(pixels)], dim=1)


def split_views(x: torch.Tensor, n_views: int) -> tuple[torch.Tensor, ...]:
    """The ``n_views`` square views side by side in frames ``x (B, 3, H, n_views * H)``: the front
    one first, then the second camera's (:attr:`Encoder.n_views`)."""
    return tuple(x.split(x.shape[2], dim=3)) if n_views > 1 else (x,)


def _trunk(channels: tuple[int, ...], blocks_per_stage: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    c_in = 3
    for c_out in channels:
        layers.append(Conv2dNormActivation(c_in, c_out, kernel_size=3, stride=2))
        for _ in range(blocks_per_stage):
            layers.append(Conv2dNormActivation(c_out, c_out, kernel_size=3, stride=1))
        c_in = c_out
    return nn.Sequential(*layers)


def augment(pixels: torch.Tensor, cfg: AugmentConfig, generator: torch.Generator, n_views: int = 1) -> torch.Tensor:
    """Randomly flip, shift, turn the hue of and jitter a batch ``(B, 3, H, W)`` in [0, 1]
    (each of ``n_views`` views side by side alike, within its own frame: :func:`split_views`).

    All randomness comes from ``generator`` (a CPU generator), so a run is reproducible and a
    resumed run draws the same changes as an uninterrupted one.
    """
    return apply_augment(pixels, cfg, augment_draws(pixels.shape[0], cfg, generator), n_views)


def augment_draws(b: int, cfg: AugmentConfig, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """The random numbers :func:`augment` draws for a batch of ``b`` frames, in its order, one
    ``(b,)`` row per change: frame i's changes are row i of each, so the frames of a share of a
    batch (``{k: v[lo:hi]}``) are changed as they are in the whole batch."""
    draws = {}
    if cfg.flip:
        draws["flip"] = torch.rand(b, generator=generator) < 0.5  # (B,)
    if cfg.shift > 0:
        draws["dy"] = torch.randint(0, 2 * cfg.shift + 1, (b,), generator=generator)
        draws["dx"] = torch.randint(0, 2 * cfg.shift + 1, (b,), generator=generator)
    if cfg.hue > 0:
        draws["hue"] = 2 * torch.rand(b, generator=generator) - 1  # (B,) in [-1, 1)
    if cfg.saturation > 0:
        draws["saturation"] = 2 * torch.rand(b, generator=generator) - 1
    if cfg.brightness > 0 or cfg.contrast > 0:
        draws["brightness"] = 2 * torch.rand(b, generator=generator) - 1
        draws["contrast"] = 2 * torch.rand(b, generator=generator) - 1
    return draws


def apply_augment(pixels: torch.Tensor, cfg: AugmentConfig, draws: dict[str, torch.Tensor], n_views: int = 1) -> torch.Tensor:
    """The changes of :func:`augment_draws` applied to ``pixels (B, 3, H, W)`` in [0, 1], to each
    of ``n_views`` views side by side alike (the front and the second camera's: :func:`split_views`).

    In order: a mirror flip, a shift of up to ``cfg.shift`` pixels (edges replicated), a hue turn,
    a saturation change towards the grey, a contrast change about the view's mean and a gain, then
    the clamp to [0, 1]. The flip and shift are one gather (:func:`_moved`); the four colour
    changes are linear in the pixels, so they are one matrix and one offset per frame and view
    (:func:`_colour_map`), applied in a single pass: the same values as applying them one after
    another up to float rounding (``tests/test_models_augment.py``), at a fifth of the passes over
    the batch.
    """
    b, _, h, width = pixels.shape
    w = width // n_views
    dev = pixels.device
    out = _moved(pixels, cfg, draws, n_views) if (cfg.flip or cfg.shift > 0) else pixels  # (B, 3, H, n_views * W)
    colour = _colour_map(out.view(b, 3, h, n_views, w), cfg, draws)
    if colour is not None:
        matrix, offset = colour  # (B, 3, 3), (B, V)
        out = torch.einsum("bij,bjhvw->bihvw", matrix.to(dev), out.view(b, 3, h, n_views, w))
        out = out.add_(offset.to(dev).view(b, 1, 1, n_views, 1)).view(b, 3, h, width)
        return out.clamp_(0.0, 1.0)  # hue turns and gains can leave [0, 1]
    return out.clamp(0.0, 1.0)


def _moved(pixels: torch.Tensor, cfg: AugmentConfig, draws: dict[str, torch.Tensor], n_views: int) -> torch.Tensor:
    """Each view of ``pixels (B, 3, H, V * W)`` flipped left-right where ``draws["flip"]``, then shifted
    by ``(dy, dx) - shift`` pixels with its edge pixels replicated, in one gather: output pixel
    ``(i, j)`` of a view is its input pixel ``(clamp(i + dy - s), f(clamp(j + dx - s)))``, with
    ``f(k) = W - 1 - k`` for a flipped frame, the pixel a flip followed by a padded shift reads."""
    b, c, h, width = pixels.shape
    w, s, dev = width // n_views, cfg.shift, pixels.device
    zero = torch.zeros(b, dtype=torch.long)
    dy, dx = (draws["dy"], draws["dx"]) if s > 0 else (zero, zero)
    rows = (dy[:, None] + torch.arange(h)[None] - s).clamp_(0, h - 1)  # (B, H)
    cols = (dx[:, None] + torch.arange(w)[None] - s).clamp_(0, w - 1)  # (B, W)
    if cfg.flip:
        cols = torch.where(draws["flip"][:, None], w - 1 - cols, cols)
    views = torch.arange(n_views)[None, :, None] * w  # (1, V, 1): each view within its own frame
    cols = (views + cols[:, None, :]).reshape(b, 1, width)  # (B, 1, V * W)
    index = (rows[:, :, None] * width + cols).view(b, 1, h * width).to(dev).expand(b, c, h * width)  # (B, 3, H * V * W)
    return pixels.reshape(b, c, h * width).gather(2, index).view(b, c, h, width)


def _colour_map(views: torch.Tensor, cfg: AugmentConfig, draws: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The colour changes of :func:`apply_augment` as ``(matrix (B, 3, 3), offset (B, V))``: a pixel
    ``x`` of view ``v`` becomes ``matrix @ x + offset[v]`` (before the clamp); None when there is none.

    With the hue turn ``R`` (:func:`hue_rotation`), the saturation ``S = a I + (1 - a) 1 LUMA^T``
    (each pixel blended with its grey by ``a``), the contrast ``k`` about the view's mean ``m`` and
    the gain ``g``: ``g (k (S R x - m) + m)``, where ``m`` is the mean over channels of
    ``S R mu`` and ``mu`` the view's mean pixel, so ``matrix = g k S R``, ``offset = g (1 - k) m``."""
    b = views.shape[0]
    matrix = torch.eye(3).expand(b, 3, 3)
    if cfg.hue > 0:
        matrix = hue_rotation(cfg.hue * 2 * math.pi * draws["hue"])  # (B, 3, 3)
    if cfg.saturation > 0:
        amount = (1 + cfg.saturation * draws["saturation"]).view(b, 1, 1)  # (B, 1, 1)
        blend = amount * torch.eye(3) + (1 - amount) * LUMA.view(1, 1, 3)  # (B, 3, 3): every row adds (1 - a) LUMA
        matrix = blend @ matrix
    if cfg.brightness > 0 or cfg.contrast > 0:
        gain = (1 + cfg.brightness * draws["brightness"]).view(b, 1)  # (B, 1)
        con = (1 + cfg.contrast * draws["contrast"]).view(b, 1)
        mu = views.mean(dim=(2, 4)).cpu()  # (B, 3, V): each view's mean pixel
        mean = (matrix @ mu).mean(dim=1)  # (B, V)
        return (gain * con).view(b, 1, 1) * matrix, gain * (1 - con) * mean
    if cfg.hue > 0 or cfg.saturation > 0:
        return matrix, torch.zeros(b, views.shape[3])
    return None


def hue_rotation(angle: torch.Tensor) -> torch.Tensor:
    """RGB matrices ``(B, 3, 3)`` rotating colours by ``angle (B,)`` radians about the grey axis
    (Rodrigues' formula), which turns hue and keeps every grey pixel grey."""
    c, s = angle.cos().view(-1, 1, 1), angle.sin().view(-1, 1, 1)  # (B, 1, 1)
    third = torch.full((3, 3), 1.0 / 3.0)
    cross = torch.tensor([[0.0, -1.0, 1.0], [1.0, 0.0, -1.0], [-1.0, 1.0, 0.0]]) / math.sqrt(3.0)
    return c * torch.eye(3) + s * cross + (1 - c) * third  # (B, 3, 3)
