"""What a shard must hold before :func:`cap_torch.sim.merge.merge_shards` joins it: every file
readable (a truncated parquet file is named in one line, as :func:`cap_torch.data.load_frames`
names it), and the episodes of the part it claims to be.

A shard's ``meta/info.json`` says which part it is; its frames say which episodes it holds.
``record`` numbers a shard's episodes from 0 and gives every frame of episode ``i`` of the recipe
the object id ``i`` (:func:`cap_torch.sim.episodes.run_episode`), so part I of N must hold the
object ids of :meth:`~cap_torch.sim.merge.Shard.episodes`, one episode each, in order. A copy of
another part relabelled in its ``meta/info.json`` holds that part's ids and is refused.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cap_torch import schema
from cap_torch.errors import CapError


def _frames_of(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Every frame's ``episode_index`` and object id ``(F,)`` in the shard at ``path`` (whose files
    were checked)."""
    import pyarrow.parquet as pq

    episode, obj = [], []
    for p in sorted((path / "data").glob("*/*.parquet")):
        t = pq.read_table(p, columns=["episode_index", schema.GT_OBJECT_ID])
        episode.append(np.asarray(t.column("episode_index").to_pylist(), dtype=np.int64).reshape(-1))
        obj.append(np.asarray(t.column(schema.GT_OBJECT_ID).to_pylist(), dtype=np.int64).reshape(-1))
    return np.concatenate(episode), np.concatenate(obj)


def check_episodes(path: Path, part: str, parts: dict[str, range], again: str) -> None:
    """Refuse the shard at ``path`` unless its files are sound and it holds the episodes of part
    ``part`` (``parts``: each part of the recipe, ``"I/N"``, and its episodes); ``again`` says how
    to record it again."""
    from cap_torch.data import check_dataset

    check_dataset(path, f"shard {path} is damaged: {again}")
    expected = parts[part]
    episode, obj = _frames_of(path)
    if not np.array_equal(np.unique(episode), np.arange(len(expected))):
        raise CapError(f"shard {path} numbers its episodes {sorted(set(episode.tolist()))[:8]} but part {part} holds "
                       f"{len(expected)} episodes numbered from 0; {again}")
    if np.array_equal(obj, episode + expected.start):
        return
    held = sorted(set(obj.tolist()))
    whose = [name for name, r in parts.items() if list(r) == held]
    what = f"episodes {held[0]}..{held[-1]}" if held == list(range(held[0], held[-1] + 1)) else f"object ids {held[:8]}"
    raise CapError(f"shard {path} says it is part {part} (episodes {expected.start}..{expected.stop - 1}) but holds the frames "
                   f"of {what} of the recipe{f', part {whose[0]}' if whose else ''}: a copy of another part, or relabelled; {again}")
