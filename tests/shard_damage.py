"""Random damage to copies of shards (as ``record --shard I/N`` writes them), for the merge fuzz of
tests/fuzzers.py: a file's bytes flipped, cut, emptied or extended; a file removed or replaced by
a link, a folder or a FIFO; meta/info.json fields given wrong types, wrong numbers, NaN or huge
values; parquet tables rewritten with episodes renumbered, frames dropped or duplicated, labels
out of range, columns dropped or retyped; meta/episodes, meta/stats.json and meta/tasks.parquet
edited; a part relabelled, passed twice, left out or passed as a link; OUT already there.

:func:`damage_round` copies the shards into a round folder and applies one to three damages;
the :class:`Round` it returns says what to pass to the merge and what each damage was."""

from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from hardening_inputs import remove

from cap_torch import schema

#: The merge's output folder in every round (the card names the folder, so one name for all).
OUT_NAME = "merged"
#: Damages after which the merge must succeed: the input is as good as undamaged.
HARMLESS = ("none", "a part passed as a link to a copy", "OUT exists, --overwrite", "a stale work folder and lock beside OUT",
            "a stray non-parquet file", "the parts passed in another order")


@dataclass
class Round:
    """One fuzz input: the shard copies ``parts`` under ``folder``, the paths ``passed`` to the
    merge, its ``out`` and ``overwrite``, and the ``kinds`` of damage applied."""

    folder: Path
    parts: list[Path]
    passed: list[Path]
    out: Path
    overwrite: bool = False
    kinds: list[str] = field(default_factory=list)
    rng: np.random.Generator | None = None

    @property
    def spare(self) -> Path:
        """Where copies that links point to are kept (inside the round folder)."""
        p = self.folder / "spare"
        p.mkdir(exist_ok=True)
        return p

    def part(self) -> Path:
        return self.parts[int(self.rng.integers(len(self.parts)))]

    def file_of(self, shard: Path, pattern: str = "**/*") -> Path | None:
        files = sorted(p for p in shard.glob(pattern) if p.is_file() and not p.is_symlink())
        return files[int(self.rng.integers(len(files)))] if files else None


def pick(rng: np.random.Generator, options):
    return options[int(rng.integers(len(options)))]


# -- bytes and file types ------------------------------------------------------------------------

def _bytes(rd: Round) -> str | None:
    path = rd.file_of(rd.part())
    if path is None:
        return None
    data, rng = bytearray(path.read_bytes()), rd.rng
    how = pick(rng, ["bytes flipped", "truncated", "zero-length", "bytes appended", "filled with one byte"])
    if how == "bytes flipped" and data:
        for _ in range(int(rng.integers(1, 5))):
            data[int(rng.integers(len(data)))] ^= 1 + int(rng.integers(255))
    elif how == "truncated":
        data = data[: int(rng.integers(len(data) + 1))]
    elif how == "zero-length":
        data = bytearray()
    elif how == "bytes appended":
        data += rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8).tobytes()
    else:
        data = bytearray([int(rng.integers(256))]) * len(data)
    path.write_bytes(bytes(data))
    return f"{how}: {_where(path)}"


def _where(path: Path) -> str:
    """A shard file's kind, for the tables (its name without the chunk folders)."""
    return {"data": "data parquet", "episodes": "meta/episodes parquet"}.get(path.parent.parent.name, path.name)


def _file_type(rd: Round) -> str | None:
    path = rd.file_of(rd.part())
    if path is None:
        return None
    how = pick(rd.rng, ["removed", "a link to a copy", "a dangling link", "a folder", "a FIFO"])
    copy = rd.spare / f"copy-{rd.rng.integers(1 << 30)}"
    shutil.copyfile(path, copy)
    path.unlink()
    if how == "a link to a copy":
        path.symlink_to(copy)
    elif how == "a dangling link":
        path.symlink_to(rd.spare / "nothing-here")
    elif how == "a folder":
        path.mkdir()
    elif how == "a FIFO":
        os.mkfifo(path)
    return f"file {how}: {_where(path)}" if how != "removed" else f"file removed: {_where(path)}"


def _stray(rd: Round) -> str:
    shard = rd.part()
    how = pick(rd.rng, ["data", "episodes", "text"])
    if how == "text":
        (shard / "data" / "chunk-000" / "notes.txt").write_text("not a parquet file")
        return "a stray non-parquet file"
    src = shard / ("data" if how == "data" else "meta/episodes") / "chunk-000" / "file-000.parquet"
    if src.is_file():
        shutil.copyfile(src, src.with_name("file-001.parquet"))
    return f"an extra parquet file: {how}"


# -- meta/info.json -------------------------------------------------------------------------------

_INFO_KEYS = ("total_frames", "total_episodes", "fps", "robot_type", "codebase_version", "total_tasks", "chunks_size",
              "data_path", "splits", "cap_torch.seed", "cap_torch.config.episodes", "cap_torch.config.fps",
              "cap_torch.config.image_size", "cap_torch.counts.frames", "cap_torch.counts.episodes",
              "cap_torch.counts.labelled_frames", "cap_torch.counts.measured", "cap_torch.counts.timing",
              "cap_torch.shard.index", "cap_torch.shard.count", "cap_torch.shard.episodes", "cap_torch.shard",
              "cap_torch.affordances", "features.observation.state.shape", "features.action.dtype",
              "features.gt.object_id", "features.affordance.names", "features.frame_index", "features.timestamp.dtype")


def _info_value(rd: Round, old):
    """A replacement for the value ``old``: a wrong type, a wrong number, NaN, a huge value, or removal."""
    rng = rd.rng
    how = pick(rng, ["wrong type", "wrong number", "NaN", "huge", "removed"])
    if how == "wrong type":
        return how, pick(rng, [None, "x", [1, 2], {}, True, "3", [], 2.5])
    if how == "wrong number":
        base = old if isinstance(old, (int, float)) and not isinstance(old, bool) else 1
        return how, pick(rng, [base + 1, base - 1, 0, -1, base * 2, -base])
    if how == "NaN":
        return how, pick(rng, [math.nan, math.inf, -math.inf])
    if how == "huge":
        return how, pick(rng, [1e300, 10**30, 2**63, -(2**63), 1e308 * 10])
    return how, KeyError


#: Fields whose change in every part at once the frames still contradict (a seed, a robot type or a task
#: name changed alike in every part is another recording's claim, which no check of the files can refute).
_EVERYWHERE = ("total_frames", "total_episodes", "fps", "codebase_version", "cap_torch.config.episodes", "cap_torch.config.fps",
               "cap_torch.config.image_size", "cap_torch.counts.frames", "cap_torch.counts.episodes",
               "cap_torch.counts.labelled_frames", "cap_torch.counts.measured", "cap_torch.shard.index", "cap_torch.shard.count",
               "cap_torch.shard.episodes", "cap_torch.shard", "features.observation.state.shape", "features.action.dtype",
               "features.gt.object_id", "features.frame_index", "features.timestamp.dtype")


def _info_field(rd: Round) -> str | None:
    key = pick(rd.rng, _INFO_KEYS)
    everywhere = key in _EVERYWHERE and rd.rng.random() < 0.3  # the same edit in every part: their comparison cannot catch it
    how, value = None, None
    for shard in rd.parts if everywhere else [rd.part()]:
        path = shard / "meta" / "info.json"
        info = json.loads(path.read_text())
        *head, last = key.split(".") if not key.startswith("features.") else ["features", *_feature_key(key)]
        node = info
        for k in head:
            node = node[k]
        if how is None:
            how, value = _info_value(rd, node.get(last))
        if value is KeyError:
            node.pop(last, None)
        else:
            node[last] = value
        path.write_text(json.dumps(info))
    return f"info.json field {how}{' (every part)' if everywhere else ''}"


def _feature_key(key: str) -> list[str]:
    rest = key[len("features."):]
    for attr in ("shape", "dtype", "names"):
        if rest.endswith("." + attr):
            return [rest[: -len(attr) - 1], attr]
    return [rest]


def _relabel(rd: Round) -> str:
    """A part's meta/info.json says it is another part (a copy relabelled)."""
    a, b = rd.parts[0], rd.parts[-1]
    own = json.loads((b / "meta" / "info.json").read_text())["cap_torch"]["shard"]
    path = a / "meta" / "info.json"
    info = json.loads(path.read_text())
    info["cap_torch"]["shard"] = own
    path.write_text(json.dumps(info))
    return "a part relabelled as another"


# -- parquet tables -------------------------------------------------------------------------------

def rewrite_table(path: Path, edit) -> None:
    table = pq.read_table(path)
    meta = table.schema.metadata
    pq.write_table(edit(table).replace_schema_metadata(meta), path)


def set_column(table: pa.Table, name: str, values, type_=None) -> pa.Table:
    i = table.schema.get_field_index(name)
    f = table.schema.field(i)
    col = pa.array(values, type=type_ or f.type)
    return table.set_column(i, pa.field(name, col.type), col)


def _column(table: pa.Table, name: str) -> list:
    return table.column(name).to_pylist()


def _data(rd: Round) -> str | None:
    path = rd.file_of(rd.part(), "data/*/*.parquet")
    if path is None:
        return None
    rng = rd.rng
    how = pick(rng, ["episodes renumbered", "object ids changed", "a frame column changed", "frames dropped",
                     "a frame duplicated", "a label out of range", "a column dropped", "a column retyped", "a number changed"])
    rows = pq.read_metadata(path).num_rows
    i = int(rng.integers(rows))

    def edit(t: pa.Table) -> pa.Table:
        if how == "episodes renumbered":
            ep = np.asarray(_column(t, "episode_index"))
            new = pick(rng, [ep + 1, ep.max() - ep, np.where(np.arange(len(ep)) == i, 1 - ep, ep)])
            return set_column(t, "episode_index", new.tolist())
        if how == "object ids changed":
            obj = _column(t, schema.GT_OBJECT_ID)
            obj[i] = obj[i] + pick(rng, [1, -1, 2])
            return set_column(t, schema.GT_OBJECT_ID, obj)
        if how == "a frame column changed":
            name = pick(rng, ["index", "frame_index", "timestamp", "task_index"])
            v = _column(t, name)
            v[i] = v[i] + pick(rng, [1, 3, -1])
            return set_column(t, name, v)
        if how == "frames dropped":
            return t.take([j for j in range(t.num_rows) if j != i])
        if how == "a frame duplicated":
            return pa.concat_tables([t, t.slice(i, 1)])
        if how == "a label out of range":
            name, bad = pick(rng, [(schema.AFFORDANCE, 2.0), (schema.GT_AFFORDANCE, 0.5), (schema.CATEGORY, 99),
                                   (schema.GT_CATEGORY, -3), (schema.CONTINUOUS_VALUE, math.nan)])
            if name not in t.column_names:
                return t
            v = _column(t, name)
            v[i] = [bad, *v[i][1:]] if isinstance(v[i], list) else bad
            return set_column(t, name, v)
        if how == "a column dropped":
            return t.drop([pick(rng, [c for c in t.column_names if c != "index"])])
        if how == "a column retyped":
            name = pick(rng, [schema.STATE, schema.GT_OBJECT_ID, "episode_index", "timestamp"])
            to = {schema.STATE: pa.list_(pa.float64()), schema.GT_OBJECT_ID: pa.int32(), "episode_index": pa.float64(),
                  "timestamp": pa.float64()}[name]
            return set_column(t, name, _column(t, name), to)
        name = pick(rng, [schema.STATE, schema.ACTION, schema.CONTINUOUS_VALUE])
        if name not in t.column_names:
            return t
        v = _column(t, name)
        # a change the episode's statistics (lerobot's, in float32) can show: one of a few ULPs may vanish in their rounding
        v[i][0] = pick(rng, [v[i][0] + 1e-3, -v[i][0] - 1.0, math.nan, math.inf, v[i][0] * 1.001 + 1e-4])
        return set_column(t, name, v)

    rewrite_table(path, edit)
    return f"data: {how}"


def _episodes(rd: Round) -> str | None:
    path = rd.file_of(rd.part(), "meta/episodes/*/*.parquet")
    if path is None:
        return None
    rng = rd.rng
    how = pick(rng, ["a row dropped", "a length changed", "a frame range changed", "a data file index changed",
                     "episode numbers swapped", "a task renamed", "a statistic changed"])

    def edit(t: pa.Table) -> pa.Table:
        if how == "a row dropped":
            return t.slice(1)
        if how in ("a length changed", "a frame range changed", "a data file index changed"):
            name = {"a length changed": "length", "a frame range changed": pick(rng, ["dataset_from_index", "dataset_to_index"]),
                    "a data file index changed": pick(rng, ["data/file_index", "data/chunk_index", "meta/episodes/file_index"])}[how]
            v = _column(t, name)
            v[0] += pick(rng, [1, -1, 5])
            return set_column(t, name, v)
        if how == "episode numbers swapped":
            return set_column(t, "episode_index", _column(t, "episode_index")[::-1])
        if how == "a task renamed":
            return set_column(t, "tasks", [["something else"] for _ in range(t.num_rows)])
        name = pick(rng, [c for c in t.column_names if c.startswith("stats/")])
        v = _column(t, name)
        v[0] = _scale(v[0], pick(rng, [2.0, -1.0, math.nan, 1.0 + 2**-20]))
        return set_column(t, name, v)

    rewrite_table(path, edit)
    return f"meta/episodes: {how}"


def _scale(v, by: float):
    return [_scale(x, by) for x in v] if isinstance(v, list) else v * by + (1.0 if v == 0 else 0.0)


def _stats(rd: Round) -> str | None:
    path = rd.part() / "meta" / "stats.json"
    if not path.is_file() or path.is_symlink():
        return None
    stats, rng = json.loads(path.read_text()), rd.rng
    key = pick(rng, sorted(stats))
    how = pick(rng, ["a number changed", "a wrong type", "a wrong shape", "a feature removed", "NaN"])
    stat = pick(rng, sorted(stats[key]))
    if how == "a number changed":
        stats[key][stat] = _scale(stats[key][stat], pick(rng, [2.0, -1.0, 1e300]))
    elif how == "a wrong type":
        stats[key][stat] = pick(rng, ["x", None, {}, True])
    elif how == "a wrong shape":
        stats[key][stat] = pick(rng, [[], [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0], [[[1.0]]], 1.0])
    elif how == "a feature removed":
        stats.pop(key)
    else:
        stats[key][stat] = _scale(stats[key][stat], math.nan)
    path.write_text(json.dumps(stats))
    return f"stats.json: {how}"


def _tasks(rd: Round) -> str | None:
    path = rd.part() / "meta" / "tasks.parquet"
    if not path.is_file() or path.is_symlink():
        return None
    how = pick(rd.rng, ["a task renamed", "a task added", "task_index changed"])

    def edit(t: pa.Table) -> pa.Table:
        name = [c for c in t.column_names if c != "task_index"]
        if how == "a task renamed" and name:
            return set_column(t, name[0], ["something else"] * t.num_rows)
        if how == "a task added":
            return pa.concat_tables([t, t.slice(0, 1)])
        return set_column(t, "task_index", [v + 1 for v in _column(t, "task_index")])

    rewrite_table(path, edit)
    return f"tasks.parquet: {how}"


# -- which parts are passed, OUT ------------------------------------------------------------------

def _passed(rd: Round) -> str:
    rng = rd.rng
    how = pick(rng, ["a part passed twice", "a part missing", "a copy of a part passed too", "a part passed as a link to a copy",
                     "a part's folder removed", "a part's folder made a file", "an empty folder passed too",
                     "the parts passed in another order"])
    p = rd.part()
    if how == "a part passed twice":
        rd.passed.append(p)
    elif how == "a part missing":
        rd.passed.remove(p) if p in rd.passed and len(rd.passed) > 1 else None
    elif how == "a copy of a part passed too":
        copy = rd.folder / f"copy-of-{p.name}"
        shutil.copytree(p, copy, symlinks=True)
        rd.passed.append(copy)
    elif how == "a part passed as a link to a copy":
        copy = rd.spare / f"{p.name}-copy"
        shutil.copytree(p, copy, symlinks=True)
        remove(p)
        p.symlink_to(copy)
    elif how == "a part's folder removed":
        remove(p)
    elif how == "a part's folder made a file":
        remove(p)
        p.write_text("not a dataset")
    elif how == "an empty folder passed too":
        (rd.folder / "empty").mkdir(exist_ok=True)
        rd.passed.append(rd.folder / "empty")
    else:
        rd.passed.reverse()
    return how


def _out(rd: Round) -> str:
    how = pick(rd.rng, ["OUT exists, --overwrite", "OUT exists, no --overwrite", "OUT a link to a folder, --overwrite",
                        "OUT a file, --overwrite", "a stale work folder and lock beside OUT"])
    if how == "a stale work folder and lock beside OUT":
        work = rd.out.with_name(f".{rd.out.name}.merging")
        (work / "dataset").mkdir(parents=True, exist_ok=True)
        (work / "dataset" / "junk").write_text("left by a killed merge")
        rd.out.with_name(f".{rd.out.name}.lock").write_text("999999999\n")
        return how
    rd.overwrite = "no --overwrite" not in how
    if how.startswith("OUT exists"):
        rd.out.mkdir(exist_ok=True)
        (rd.out / "notes.txt").write_text("an earlier dataset")
    elif how.startswith("OUT a link"):
        (rd.spare / "elsewhere").mkdir(exist_ok=True)
        (rd.spare / "elsewhere" / "keep").write_text("where the link points")
        if not os.path.lexists(rd.out):
            rd.out.symlink_to(rd.spare / "elsewhere")
    elif not os.path.lexists(rd.out):
        rd.out.write_text("a file where OUT goes")
    return how


#: (stage, weight, damage): damages run in stage order, so a later one never meets a file an earlier one removed
#: before it could edit it; weights are how often each is drawn.
DAMAGES = ((0, 3, _info_field), (0, 1, _relabel), (0, 3, _data), (0, 2, _episodes), (0, 2, _stats), (0, 1, _tasks),
           (1, 4, _bytes), (2, 2, _file_type), (2, 1, _stray), (3, 2, _passed), (3, 1, _out))


def damage_round(shards: list[Path], folder: Path, rng: np.random.Generator) -> Round:
    """Copies of ``shards`` in ``folder`` with one to three random damages (none, now and then)."""
    folder.mkdir(parents=True)
    parts = []
    for s in shards:
        shutil.copytree(s, folder / s.name, symlinks=True)
        parts.append(folder / s.name)
    rd = Round(folder, parts, list(parts), folder / OUT_NAME, rng=rng)
    if rng.random() < 0.04:
        rd.kinds.append("none")
        return rd
    weights = np.array([w for _, w, _ in DAMAGES], dtype=float)
    chosen = rng.choice(len(DAMAGES), size=int(rng.integers(1, 4)), p=weights / weights.sum())
    for i in sorted(chosen, key=lambda i: DAMAGES[i][0]):
        try:
            kind = DAMAGES[i][2](rd)
        except (OSError, KeyError, TypeError, IndexError, ValueError, pa.ArrowException):
            kind = "an edit that met an earlier damage"  # it may have written part of its change
        if kind is not None:
            rd.kinds.append(kind)
    if not rd.kinds:
        rd.kinds.append("none")
    return rd
