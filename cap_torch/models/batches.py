"""The batches of a fit, a deterministic function of ``(seed, step)``: :func:`batch_indices`
(a fresh permutation of the labelled frames per epoch), :func:`make_batch` (the frames of step s,
augmented by draws from a generator seeded per step) and :func:`make_shard` (one rank's share
of that batch in a data-parallel fit, augmented as in the whole batch). A resumed run draws
what an uninterrupted one would."""

from __future__ import annotations

import torch

from cap_torch.models.cap_model import loss_frames
from cap_torch.models.config import ModelConfig
from cap_torch.models.distributed import World
from cap_torch.models.encoder import apply_augment, augment, augment_draws
from cap_torch.models.frames import FrameTensors


def batch_indices(step: int, n: int, batch_size: int, seed: int) -> torch.Tensor:
    """Frame indices of batch ``step``: a fresh permutation per epoch, seeded by ``(seed, epoch)``."""
    b = min(batch_size, n)
    per_epoch = n // b
    epoch, j = divmod(step, per_epoch)
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed * 1_000_003 + epoch))
    return perm[j * b : (j + 1) * b]


def _augment_generator(seed: int, step: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed * 7_919 + step + 1)


def make_batch(data: FrameTensors, idx: torch.Tensor, cfg: ModelConfig, step: int, seed: int, device) -> dict[str, torch.Tensor]:
    """The augmented batch for ``step`` (augmentation drawn from a generator seeded per step)."""
    g = _augment_generator(seed, step)
    pixels = torch.as_tensor(data.images[idx]).to(device).permute(0, 3, 1, 2).float().div_(255.0)  # (B, 3, H, W)
    return {
        "pixels": augment(pixels, cfg.augment, g, cfg.n_views),
        "affordance": data.affordance[idx].to(device),
        "affordance_mask": data.mask[idx].to(device),
        "category": data.category[idx].to(device),
    }


def make_shard(data: FrameTensors, idx: torch.Tensor, cfg: ModelConfig, step: int, seed: int, device,
               world: World) -> dict[str, torch.Tensor]:
    """This rank's share of :func:`make_batch`'s batch ``idx``: its contiguous frames, changed by
    the augmentation drawn for the whole batch (so a frame is changed as in one process), and
    ``loss_frames``, the whole batch's counts of contributing frames over the world's size."""
    draws = augment_draws(len(idx), cfg.augment, _augment_generator(seed, step))
    share = world.share(len(idx))
    mine = idx[share]
    pixels = torch.as_tensor(data.images[mine]).to(device).permute(0, 3, 1, 2).float().div_(255.0)  # (B / N, 3, H, W)
    return {
        "pixels": apply_augment(pixels, cfg.augment, {k: v[share] for k, v in draws.items()}, cfg.n_views),
        "affordance": data.affordance[mine].to(device),
        "affordance_mask": data.mask[mine].to(device),
        "category": data.category[mine].to(device),
        "loss_frames": (loss_frames(cfg, data.mask[idx], data.category[idx]) / world.size).to(device),  # (2,)
    }
