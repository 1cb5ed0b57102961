"""What a shard must hold before :func:`cap_torch.sim.merge.merge_shards` joins it: every file
readable (a truncated parquet file is named in one line, as :func:`cap_torch.data.load_frames`
names it), the episodes of the part it claims to be, and every copy of what its frames say
agreeing with them.

A shard's ``meta/info.json`` says which part it is; its frames say which episodes it holds.
``record`` numbers a shard's episodes from 0 and gives every frame of episode ``i`` of the recipe
the object id ``i`` (:func:`cap_torch.sim.episodes.run_episode`), so part I of N must hold the
object ids of :meth:`~cap_torch.sim.merge.Shard.episodes`, one episode each, in order. A copy of
another part relabelled in its ``meta/info.json`` holds that part's ids and is refused.

lerobot's ``aggregate_datasets`` copies what it is given: the frames, ``meta/episodes`` (each
episode's frame range, files and statistics) and ``meta/tasks.parquet``, and it trusts them. So
the frame numbers must be what ``record`` writes (``index`` 0..F-1, ``frame_index`` 0.. within
each episode, ``timestamp`` its time at the recording's fps), ``meta/episodes`` must describe
those frames, every image must decode, and each episode's statistics in ``meta/episodes`` must
be bit for bit the ones lerobot's ``compute_episode_stats`` gives on its frames (the same code
on the same values): a number changed in a frame, a flipped byte that parquet (which keeps no
checksum) reads as another value, or a damaged statistic shows as a difference. A change of a
float32 value by a few units in its last place can vanish in the rounding of those float32
statistics, and no file of a shard records anything finer, so it cannot be told from the frame
as recorded. ``meta/stats.json`` only has to be numbers of the right shapes (lerobot's
aggregation reads it, the merge computes it again from the frames). ``meta/info.json``'s counts
(the dataset card's numbers) must be well formed and, where the frames say them, be theirs.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cap_torch import schema
from cap_torch.errors import CapError

#: Columns lerobot keeps as one value per frame.
_FLAT = ("timestamp", "frame_index", "episode_index", "index", "task_index")


@dataclass
class _Frames:
    """A shard's frames as the checks read them once: ``cols`` every numeric feature ``(F, ...)``
    (the ``_FLAT`` ones ``(F,)``), ``file`` the data file of each frame ``(F,)`` as (chunk, file)."""

    cols: dict[str, np.ndarray]
    file: list[tuple[int, int]]
    paths: list[Path]


def _chunk_file(p: Path) -> tuple[int, int]:
    """``(chunk, file)`` of a file at ``.../chunk-CCC/file-FFF.parquet`` (lerobot's layout), or (-1, -1)."""
    try:
        return int(p.parent.name.removeprefix("chunk-")), int(p.stem.removeprefix("file-"))
    except ValueError:
        return -1, -1


def _read_frames(path: Path, info: Mapping, again: str) -> _Frames:
    """Every numeric column of the shard at ``path`` (whose files were checked)."""
    import pyarrow as pa

    from cap_torch.data.reader import parquet_column, read_parquet

    feats = info["features"]
    numeric = {k: v for k, v in feats.items() if v["dtype"] not in ("image", "video", "string")}
    paths = sorted((path / "data").glob("*/*.parquet"))
    tables = [read_parquet(p, again, list(numeric)) for p in paths]
    table = pa.concat_tables(tables)
    n = table.num_rows
    cols = {}
    for k, spec in numeric.items():
        col = parquet_column(table, k, spec, n, f"shard {path}", again)
        cols[k] = col.reshape(n) if k in _FLAT else col
    file = [_chunk_file(p) for p, t in zip(paths, tables) for _ in range(t.num_rows)]
    return _Frames(cols, file, paths)


def check_episodes(path: Path, part: str, parts: dict[str, range], again: str, counts=None) -> None:
    """Refuse the shard at ``path`` unless its files are sound, it holds the episodes of part
    ``part`` (``parts``: each part of the recipe, ``"I/N"``, and its episodes), its frame numbers,
    ``meta/episodes`` and statistics agree with its frames, and so do ``counts`` (its
    :class:`~cap_torch.sim.card.Counts`, when given); ``again`` says how to record it again."""
    from cap_torch.data import check_dataset

    info = check_dataset(path, f"shard {path} is damaged: {again}")
    lost = [k for k in _FLAT if k not in info["features"]]
    if lost:
        raise CapError(f"{path / 'meta' / 'info.json'} lists no feature(s) {lost}, which lerobot writes for every frame; {again}")
    frames = _read_frames(path, info, again)
    expected = parts[part]
    episode, obj = frames.cols["episode_index"], frames.cols[schema.GT_OBJECT_ID].reshape(-1)
    if not np.array_equal(np.unique(episode), np.arange(len(expected))):
        raise CapError(f"shard {path} numbers its episodes {sorted(set(episode.tolist()))[:8]} but part {part} holds "
                       f"{len(expected)} episodes numbered from 0; {again}")
    if not np.array_equal(obj, episode + expected.start):
        held = sorted(set(obj.tolist()))
        if held == list(expected):  # its episodes' ids, not each on its own episode's frames
            i = int(np.flatnonzero(obj != episode + expected.start)[0])
            raise CapError(f"shard {path}: frame {i} of episode {episode[i]} has object id {obj[i]}, but every frame of episode "
                           f"e of part {part} has the object id {expected.start} + e; {again}")
        whose = [name for name, r in parts.items() if list(r) == held]
        what = f"episodes {held[0]}..{held[-1]}" if held == list(range(held[0], held[-1] + 1)) else f"object ids {held[:8]}"
        raise CapError(f"shard {path} says it is part {part} (episodes {expected.start}..{expected.stop - 1}) but holds the frames "
                       f"of {what} of the recipe{f', part {whose[0]}' if whose else ''}: a copy of another part, or relabelled; {again}")
    tasks = _tasks(path, info, again)
    _check_numbers(path, frames.cols, float(info["fps"]), len(tasks), again)
    rows = _check_episode_table(path, frames, tasks, again)
    _check_stats(path, frames, rows, info, again)
    if counts is not None:
        _check_counts(path, counts, frames.cols, again)


def _first_difference(got: np.ndarray, want: np.ndarray) -> int | None:
    bad = np.flatnonzero(got != want)
    return int(bad[0]) if len(bad) else None


def _check_numbers(path: Path, cols: Mapping[str, np.ndarray], fps: float, n_tasks: int, again: str) -> None:
    """``index`` 0..F-1, episodes one after another, ``frame_index`` 0.. within each, ``timestamp``
    ``frame_index / fps``, ``task_index`` a task of ``meta/tasks.parquet``."""
    episode, frame = cols["episode_index"], cols["frame_index"]
    n = len(episode)
    i = _first_difference(cols["index"], np.arange(n))
    if i is not None:
        raise CapError(f"shard {path}: frame {i} has index {cols['index'][i]}, but a shard's frames are numbered 0..{n - 1}; {again}")
    starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])  # (E,) first frame of each run of one episode
    if len(starts) != len(np.unique(episode)) or np.any(np.diff(episode[starts]) < 0):
        raise CapError(f"shard {path}: the frames of its episodes are not stored one episode after another; {again}")
    want = np.arange(n) - np.repeat(starts, np.diff(np.r_[starts, n]))
    i = _first_difference(frame, want)
    if i is not None:
        raise CapError(f"shard {path}: frame {i} has frame_index {frame[i]}, but it is frame {want[i]} of episode {episode[i]}; {again}")
    stamp = np.asarray(cols["timestamp"], dtype=np.float64)
    bad = np.flatnonzero(~np.isclose(stamp, frame / fps, rtol=1e-6, atol=1e-6))
    if len(bad):
        i = int(bad[0])
        raise CapError(f"shard {path}: frame {i} has timestamp {stamp[i]:g}, but frame {frame[i]} at {fps:g} fps is at "
                       f"{frame[i] / fps:g} s; {again}")
    bad = np.flatnonzero((cols["task_index"] < 0) | (cols["task_index"] >= n_tasks))
    if len(bad):
        raise CapError(f"shard {path}: frame {int(bad[0])} has task_index {cols['task_index'][bad[0]]}, but "
                       f"meta/tasks.parquet lists {n_tasks} task(s); {again}")


def _tasks(path: Path, info: Mapping, again: str) -> list[str]:
    """The task names of ``meta/tasks.parquet`` in ``task_index`` order (checked 0..T-1, distinct)."""
    from cap_torch.data.reader import read_parquet

    where = path / "meta" / "tasks.parquet"
    table = read_parquet(where, again)
    names = [c for c in table.column_names if c != "task_index"]
    order = table.column("task_index").to_pylist() if "task_index" in table.column_names else None
    tasks = table.column(names[0]).to_pylist() if len(names) == 1 else None
    if order != list(range(table.num_rows)) or tasks is None or not all(isinstance(t, str) for t in tasks) or len(set(tasks)) != len(tasks):
        raise CapError(f"{where} is damaged: it must list distinct task names numbered 0..{table.num_rows - 1}; {again}")
    if info.get("total_tasks") != len(tasks):
        raise CapError(f"{path / 'meta' / 'info.json'} says total_tasks={info.get('total_tasks')!r} but {where} lists "
                       f"{len(tasks)}; {again}")
    return tasks


#: The columns of ``meta/episodes`` that place an episode, and what each must hold.
_PLACE = ("episode_index", "length", "dataset_from_index", "dataset_to_index", "data/chunk_index", "data/file_index",
          "meta/episodes/chunk_index", "meta/episodes/file_index", "tasks")


def _check_episode_table(path: Path, frames: _Frames, tasks: Sequence[str], again: str) -> list[dict]:
    """``meta/episodes`` row by row against the frames: one row per episode in order, its frame
    range, length, data file, its own file and its tasks; returns the rows."""
    from cap_torch.data.reader import read_parquet

    episode, task = frames.cols["episode_index"], frames.cols["task_index"]
    rows = []
    for p in sorted((path / "meta" / "episodes").glob("*/*.parquet")):
        table = read_parquet(p, again)
        lost = [c for c in _PLACE if c not in table.column_names]
        if lost:
            raise CapError(f"{p} has no column(s) {lost}; {again}")
        rows += [dict(r, _file=p) for r in table.to_pylist()]
    if len(rows) != len(np.unique(episode)):
        raise CapError(f"shard {path}: meta/episodes lists {len(rows)} episodes but its frames hold {len(np.unique(episode))}; {again}")
    for e, row in enumerate(rows):
        sel = np.flatnonzero(episode == e)
        place = {"episode_index": e, "length": len(sel), "dataset_from_index": int(sel[0]) if len(sel) else None,
                 "dataset_to_index": int(sel[-1]) + 1 if len(sel) else None,
                 "data/chunk_index": frames.file[sel[0]][0] if len(sel) else None,
                 "data/file_index": frames.file[sel[0]][1] if len(sel) else None,
                 "meta/episodes/chunk_index": _chunk_file(row["_file"])[0], "meta/episodes/file_index": _chunk_file(row["_file"])[1]}
        wrong = [f"{k}={row[k]!r} (its frames say {v!r})" for k, v in place.items() if row[k] != v]
        if len(sel) and len({frames.file[i] for i in sel}) != 1:
            wrong.append("its frames lie in several data files")
        named = row["tasks"] if isinstance(row["tasks"], list) else []
        used = {tasks[t] for t in np.unique(task[sel])}
        if not named or not set(named) <= set(tasks) or not used <= set(named):
            wrong.append(f"tasks={row['tasks']!r} (its frames' tasks are {sorted(used)}, meta/tasks.parquet lists {list(tasks)})")
        if wrong:
            raise CapError(f"{row['_file']}: episode row {e} has {wrong[0]}; {again}")
    return rows


def _close(stored, computed, exact: bool) -> bool:
    """Whether the statistic ``stored`` is ``computed``: (``exact``, a parquet cell) bit for bit,
    flattened; or (a JSON file) numbers of its shape."""
    try:
        a = np.asarray(stored, dtype=np.float64)
    except (TypeError, ValueError):
        return False
    b = np.asarray(computed, dtype=np.float64)
    if exact:
        return a.size == b.size and np.array_equal(a.reshape(-1), b.reshape(-1))
    return a.shape == b.shape


def _stat_problem(stored, computed: Mapping[str, Mapping[str, np.ndarray]], exact: bool) -> str | None:
    """The first statistic of ``stored`` (feature -> name -> value) that is not ``computed``'s
    (``exact``), or not of its shape, or None."""
    if not isinstance(stored, Mapping) or set(stored) != set(computed):
        return f"it has the statistics of {sorted(stored) if isinstance(stored, Mapping) else stored!r}, the frames {sorted(computed)}"
    for key, stats in computed.items():
        have = stored[key]
        if not isinstance(have, Mapping) or set(have) != set(stats):
            return f"{key!r} has the statistics {sorted(have) if isinstance(have, Mapping) else have!r}, not {sorted(stats)}"
        for name, value in stats.items():
            if not _close(have[name], value, exact):
                shape = "" if exact else f" of shape {list(np.shape(value))}"
                return f"{key!r} {name} is {_brief(have[name])} but its frames give {_brief(value) if exact else 'numbers'}{shape}"
    return None


def _brief(v) -> str:
    text = json.dumps(np.asarray(v).tolist() if isinstance(v, np.ndarray) else v, default=str)
    return text if len(text) <= 60 else text[:57] + "..."


def _decoded(path: Path, frames: _Frames, info: Mapping, again: str) -> dict[str, np.ndarray]:
    """Every camera's images of the shard decoded, ``(F, H, W, 3)`` uint8 by feature key."""
    import pyarrow as pa

    from cap_torch.data.reader import decode_images, read_parquet

    cams = [k for k in schema.CAMERAS if k in info["features"]]
    tables = [read_parquet(p, again, cams) for p in frames.paths]
    try:
        return {k: decode_images(pa.chunked_array([c for t in tables for c in t.column(k).chunks]),
                                 tuple(info["features"][k]["shape"]), f"shard {path}") for k in cams}
    except CapError as exc:
        raise CapError(f"{exc}; {again}") from None


def _episode_stats(frames: _Frames, info: Mapping, sel: np.ndarray) -> dict:
    """The numeric features' statistics of the frames ``sel`` (one episode), as ``save_episode``
    and :func:`cap_torch.data.exact_stats` compute them."""
    import warnings

    from lerobot.datasets.compute_stats import compute_episode_stats

    data = {k: v[sel] for k, v in frames.cols.items()}
    data["timestamp"] = data["frame_index"] / info["fps"]  # lerobot's statistics are of the float64 time
    with warnings.catch_warnings():
        # lerobot's histogram of the bool mask casts to uint8 and says so on every episode
        warnings.filterwarnings("ignore", message="Converting input from bool", category=RuntimeWarning)
        return compute_episode_stats(data, {k: info["features"][k] for k in frames.cols})


def _sampled_image_stats(images: np.ndarray) -> dict:
    """One episode's image statistics as ``save_episode`` computes them: lerobot's sample of its
    frames, channels first, in [0, 1]."""
    from lerobot.datasets.compute_stats import auto_downsample_height_width, get_feature_stats, sample_indices

    sample = np.stack([auto_downsample_height_width(images[i].transpose(2, 0, 1)) for i in sample_indices(len(images))])
    st = get_feature_stats(sample, axis=(0, 2, 3), keepdims=True)
    return {k: v if k == "count" else np.squeeze(v / 255.0, axis=0) for k, v in st.items()}


def _check_stats(path: Path, frames: _Frames, rows: Sequence[dict], info: Mapping, again: str) -> None:
    """Each episode's statistics in ``meta/episodes`` (which the merge copies) must be bit for bit
    the ones lerobot's ``save_episode`` computes from its frames, and ``meta/stats.json`` (which
    lerobot's aggregation reads and the merge then computes again from the frames) numbers of
    the shapes they have: a wrong number there is harmless, a wrong shape stops lerobot."""
    from cap_torch.data import read_json

    images = _decoded(path, frames, info, again)  # every image decoded: a damaged PNG is named here
    episode, computed = frames.cols["episode_index"], {}
    for e, row in enumerate(rows):
        sel = np.flatnonzero(episode == e)
        computed = {**_episode_stats(frames, info, sel), **{k: _sampled_image_stats(v[sel]) for k, v in images.items()}}
        stored: dict = {}
        for col, value in row.items():
            if col.startswith("stats/"):
                key, _, name = col[len("stats/"):].rpartition("/")
                stored.setdefault(key, {})[name] = value
        problem = _stat_problem(stored, computed, exact=True)
        if problem:
            raise CapError(f"{row['_file']}: the statistics of episode {e} are not those of its frames (one or the other is "
                           f"damaged): {problem}; {again}")
    where = path / "meta" / "stats.json"
    problem = _stat_problem(read_json(where, again), computed, exact=False)  # the whole's shapes are an episode's
    if problem:
        raise CapError(f"{where} is damaged: {problem}; {again}")


# -- the counts of meta/info.json -----------------------------------------------------------------

_INT_FIELDS = ("episodes", "frames", "labelled_frames", "category_labelled_frames", "strong_episodes")
_PER_NAME = ("episodes_per_category", "labelled_per_category", "measured", "positive", "wrong")


def _count(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 1 << 62


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def counts_problem(d) -> str | None:
    """What keeps ``d`` (``meta/info.json``'s ``cap_torch.counts``) from being a
    :class:`~cap_torch.sim.card.Counts`, or None: every field there, of its type, counts whole and
    at least 0, sums finite."""
    from cap_torch.sim.card import Counts

    fields = set(Counts.__dataclass_fields__)
    if not isinstance(d, dict):
        return f"they are {type(d).__name__}, not a table of counts"
    if set(d) != fields:
        odd = sorted(fields - set(d)) or sorted(set(d) - fields)
        return f"{'no' if fields - set(d) else 'an unknown'} entry {odd[0]!r}"
    bad = [k for k in _INT_FIELDS if not _count(d[k])]
    bad += [k for k in _PER_NAME if not isinstance(d[k], dict) or not all(isinstance(a, str) and _count(v) for a, v in d[k].items())]
    if not isinstance(d["timing"], dict) or not all(isinstance(k, str) and _number(v) and v >= 0 for k, v in d["timing"].items()):
        bad.append("timing")
    tp = d["true_positive_episodes"]
    if not isinstance(tp, dict) or not all(isinstance(c, dict) and all(_count(v) for v in c.values()) for c in tp.values()):
        bad.append("true_positive_episodes")
    cont = d["continuous"]
    rows = [r for per in cont.values() if isinstance(per, dict) for r in per.values()] if isinstance(cont, dict) else None
    if rows is None or not all(isinstance(r, list) and len(r) == 4 and _count(r[0]) and _count(r[1]) and r[1] <= r[0]
                               and _number(r[2]) and _number(r[3]) for r in rows):
        bad.append("continuous")
    return f"{bad[0]}={d[bad[0]]!r} is not a count of the recording" if bad else None


def _check_counts(path: Path, counts, cols: Mapping[str, np.ndarray], again: str) -> None:
    """The counts the frames say (every one but the timing, the strong episodes and the continuous
    measurements) must be the frames', counted by the recorder's own :meth:`Counts.add_episode`."""
    from types import SimpleNamespace

    from cap_torch.sim.card import Counts

    n = len(cols["episode_index"])
    keys = (schema.AFFORDANCE_MASK, schema.AFFORDANCE, schema.CATEGORY)
    flat = {k: cols[k].reshape(n, -1) for k in keys}  # (F, K) or (F, 1)
    mask = flat[schema.AFFORDANCE_MASK].astype(bool)
    truth, category = cols[schema.GT_AFFORDANCE].reshape(n, -1), cols[schema.GT_CATEGORY].reshape(-1)
    frames_say = Counts()
    for e in np.unique(cols["episode_index"]):
        sel = np.flatnonzero(cols["episode_index"] == e)
        frames = [{schema.AFFORDANCE_MASK: mask[i], schema.AFFORDANCE: flat[schema.AFFORDANCE][i],
                   schema.CATEGORY: flat[schema.CATEGORY][i]} for i in sel]
        frames_say.add_episode(SimpleNamespace(instance=SimpleNamespace(category=schema.CATEGORIES[int(category[sel[0]])]),
                                               frames=frames, strong=False, truth=truth[sel[0]], measurements=[]))
    for key in ("episodes", "frames", "labelled_frames", "category_labelled_frames", "episodes_per_category",
                "labelled_per_category", "true_positive_episodes", "measured", "positive", "wrong"):
        if getattr(counts, key) != getattr(frames_say, key):
            raise CapError(f"{path / 'meta' / 'info.json'}: its counts say {key}={_brief(getattr(counts, key))} but its frames "
                           f"give {_brief(getattr(frames_say, key))}; {again}")
