"""Dataset statistics as one uninterrupted recording writes them.

:func:`image_stats` gives the per-channel statistics of the images over every pixel, which
:class:`~cap_torch.data.writer.DatasetWriter` stores; :func:`exact_stats` recomputes the whole of
``meta/stats.json`` for a dataset joined from chunks.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np

from cap_torch import schema
from cap_torch.data.reader import decode_images, parquet_column, read_parquet
from cap_torch.data.root import check_dataset_root, record_command


def image_stats(images: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel statistics in [0, 1], shaped (3, 1, 1) as lerobot expects.

    Computed in float64 over every pixel: lerobot 0.4.4 sums uint8 images in their own dtype.
    """
    # uint8 pixels take 256 values: per-channel histograms give the same numbers as sorting
    # every pixel (np.quantile's linear method included) at a fraction of the cost
    flat = images.reshape(-1, 3)  # (F*H*W, 3) uint8
    hist = np.stack([np.bincount(flat[:, c], minlength=256) for c in range(3)])  # (3, 256)
    levels = np.arange(256, dtype=np.float64) / 255.0  # (256,)
    n = flat.shape[0]
    mean = hist @ levels / n  # (3,)
    cum = np.cumsum(hist, axis=1)  # (3, 256)
    stats = {
        "min": levels[np.argmax(hist > 0, axis=1)],
        "max": levels[255 - np.argmax(hist[:, ::-1] > 0, axis=1)],
        "mean": mean,
        "std": np.sqrt(np.maximum(hist @ levels**2 / n - mean**2, 0.0)),
    }
    for q in (0.01, 0.10, 0.50, 0.90, 0.99):
        pos = q * (n - 1)
        lo, frac = int(np.floor(pos)), pos - np.floor(pos)
        v_lo = levels[[np.searchsorted(cum[c], lo, side="right") for c in range(3)]]
        v_hi = levels[[np.searchsorted(cum[c], min(lo + 1, n - 1), side="right") for c in range(3)]]
        stats[f"q{int(round(q * 100)):02d}"] = v_lo + frac * (v_hi - v_lo)
    out = {k: v.reshape(3, 1, 1) for k, v in stats.items()}
    out["count"] = np.array([len(images)])
    return out


#: Features whose episode buffer lerobot keeps as one value per frame (not ``(F, 1)``).
_FLAT_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def exact_stats(root: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """``meta/stats.json`` of the dataset at ``root`` as one uninterrupted recording writes it.

    lerobot's ``aggregate_datasets`` averages the chunks' statistics: quantiles come out
    approximate and ``index`` / ``episode_index`` keep each chunk's own numbering. This
    recomputes every episode's statistics as ``save_episode`` does and aggregates them in the
    same order, and the image statistics over every pixel, so the file does not depend on how
    the recording was chunked.
    """
    import pyarrow as pa
    from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats

    root = check_dataset_root(root)
    again = f"record the dataset again with `{record_command(root)} --overwrite`"
    info = json.loads((root / "meta" / "info.json").read_bytes())
    feats = info["features"]
    paths = sorted((root / "data").glob("*/*.parquet"))
    table = pa.concat_tables([read_parquet(p, again) for p in paths])
    n = table.num_rows
    numeric = {k: v for k, v in feats.items() if v["dtype"] not in ("image", "video", "string")}
    cols = {}
    for k, spec in numeric.items():
        col = parquet_column(table, k, spec, n, f"dataset at {root}")
        cols[k] = col.reshape(n) if k in _FLAT_FEATURES else col
    # lerobot's add_frame computes the timestamp as frame_index / fps in float64 and takes the
    # statistics of that, before the parquet file rounds it to float32
    cols["timestamp"] = cols["frame_index"] / info["fps"]
    episode = cols["episode_index"]
    stats = None
    with warnings.catch_warnings():
        # lerobot's histogram of the bool mask casts to uint8 and says so on every episode
        warnings.filterwarnings("ignore", message="Converting input from bool", category=RuntimeWarning)
        for e in np.unique(episode):  # in episode order, as they were saved
            sel = episode == e
            ep_stats = compute_episode_stats({k: v[sel] for k, v in cols.items()}, numeric)
            stats = aggregate_stats([stats, ep_stats]) if stats is not None else ep_stats
    stats = dict(stats or {})
    for key in (k for k in schema.CAMERAS if k in feats):
        stats[key] = image_stats(decode_images(table.column(key), tuple(feats[key]["shape"]), f"dataset at {root}"))
    return stats
