"""lerobot 0.4.4's ``save_episode`` with three of its per-frame steps done in bulk.

:func:`faster_save_episode` swaps them in while one episode is saved, and only for the lerobot
and datasets versions in :data:`SHIM_VERSIONS`; the parquet files, schema metadata and
statistics it writes are byte for byte those of lerobot's own code (``tests/test_data.py``).
With any other version lerobot's code runs unchanged.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

#: Versions whose internals :func:`faster_save_episode` reproduces; others use lerobot's own.
SHIM_VERSIONS = {"lerobot": "0.4.4", "datasets": "4.8.5"}


@functools.cache
def shim_applies() -> bool:
    from importlib.metadata import version

    return all(version(name) == v for name, v in SHIM_VERSIONS.items())


def map_fingerprint(dataset, function) -> str:
    """The fingerprint ``dataset.map(function, batched=False)`` gives its result (datasets 4.8.5).

    The fingerprint ends up in the parquet schema metadata, so it is computed exactly as
    ``Dataset.map`` does, from ``map``'s default arguments.
    """
    from datasets import Dataset, fingerprint

    kwargs = {
        "shard": dataset, "function": function, "with_indices": False, "with_rank": False,
        "input_columns": None, "batched": False, "batch_size": 1000, "drop_last_batch": False,
        "remove_columns": None, "keep_in_memory": False, "writer_batch_size": 1000, "features": None,
        "disable_nullable": False, "fn_kwargs": {}, "try_original_type": True, "on_mixed_types": "use_json",
    }  # fmt: skip
    for_fp = fingerprint.format_kwargs_for_fingerprint(Dataset._map_single, (), kwargs)
    for_fp["fingerprint_name"] = "new_fingerprint"
    transform = fingerprint.format_transform_for_fingerprint(Dataset._map_single)
    return fingerprint.update_fingerprint(dataset._fingerprint, transform, for_fp)


def embed_images_batched(dataset):
    """lerobot 0.4.4's ``embed_images`` in one ``map`` batch instead of one call per frame.

    lerobot maps ``embed_table_storage`` row by row, which rebuilds the features from the arrow
    schema for every frame (half of ``save_episode``'s time at 64x64). One batch over the
    whole episode with the fingerprint the row-by-row map would have produced gives the same
    table, schema metadata and parquet bytes (``tests/test_data.py`` compares them).
    """
    from datasets.table import embed_table_storage

    fmt = dataset.format
    arrow = dataset.with_format("arrow")
    fingerprint = map_fingerprint(arrow, embed_table_storage)
    out = arrow.map(embed_table_storage, batched=True, batch_size=None, new_fingerprint=fingerprint)
    return out.with_format(**fmt)


def uint8_update(own):
    """``RunningQuantileStats.update`` that counts uint8 pixels per value instead of sorting them.

    For the first batch of uint8 pixels every statistic follows from the (channel, value)
    counts: sums of integers are exact in float64 in any order, so the mean, the mean of the
    squares (squared in uint8, as lerobot 0.4.4 does), min, max and the histogram of the 256
    levels weighted by their counts equal lerobot's to the bit. Other batches go to ``own``.
    """
    levels = np.arange(256)  # (256,)

    def update(self, batch: np.ndarray) -> None:
        if batch.dtype != np.uint8 or self._count != 0:
            return own(self, batch)
        batch = batch.reshape(-1, batch.shape[-1])  # (N, C)
        n, c = batch.shape
        counts = np.stack([np.bincount(batch[:, i], minlength=256) for i in range(c)])  # (C, 256)
        seen = counts > 0  # (C, 256)
        self._mean = (counts @ levels).astype(np.float64) / n  # (C,)
        self._mean_of_squares = (counts @ (levels * levels % 256)).astype(np.float64) / n  # (C,)
        self._min = np.argmax(seen, axis=1).astype(np.uint8)  # (C,)
        self._max = (255 - np.argmax(seen[:, ::-1], axis=1)).astype(np.uint8)  # (C,)
        self._bin_edges = [
            np.linspace(self._min[i] - 1e-10, self._max[i] + 1e-10, self._num_quantile_bins + 1) for i in range(c)
        ]
        self._histograms = [np.histogram(levels, bins=e, weights=k)[0].astype(np.float64) for e, k in zip(self._bin_edges, counts)]
        self._count = n

    return update


def sample_from_memory(images: Mapping[str, Sequence[np.ndarray]], own):
    """``compute_stats.sample_images`` that takes the episode's frames of each camera (feature
    key -> frames) from memory: the camera is the one whose key names the PNGs' folder.

    lerobot decodes the PNGs it has just written; PNG is lossless, so the arrays are the same.
    """
    from lerobot.datasets.compute_stats import auto_downsample_height_width, sample_indices

    def sample(image_paths: list[str]) -> np.ndarray:
        folder = Path(str(image_paths[0])).parent.parent.name if image_paths else None  # images/<key>/episode-*/frame-*.png
        frames = images.get(folder)
        if frames is None or len(image_paths) != len(frames):
            return own(image_paths)
        picked = [auto_downsample_height_width(frames[i].transpose(2, 0, 1)) for i in sample_indices(len(frames))]
        return np.stack(picked)  # (S, C, H, W) uint8

    return sample


@contextlib.contextmanager
def faster_save_episode(images: Mapping[str, Sequence[np.ndarray]]):
    """lerobot's ``save_episode`` with three of its steps replaced, for this episode's ``images``.

    ``embed_images`` runs one batch (:func:`embed_images_batched`), the image statistics count
    pixels per value (:func:`uint8_update`) and read the frames from memory
    (:func:`sample_from_memory`). Together they halve the writer's time per 64x64 frame.
    Only for the versions in ``SHIM_VERSIONS``; with any other version lerobot's own
    code runs unchanged.
    """
    if not shim_applies():
        yield
        return
    import lerobot.datasets.compute_stats as compute_stats
    import lerobot.datasets.lerobot_dataset as lerobot_dataset

    stats_cls = compute_stats.RunningQuantileStats
    own = (lerobot_dataset.embed_images, compute_stats.sample_images, stats_cls.update)
    lerobot_dataset.embed_images = embed_images_batched
    compute_stats.sample_images = sample_from_memory(images, own[1])
    stats_cls.update = uint8_update(own[2])
    try:
        yield
    finally:
        lerobot_dataset.embed_images, compute_stats.sample_images, stats_cls.update = own
