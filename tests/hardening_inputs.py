"""Inputs for tests/test_hardening.py: damage to the decoded-frame cache, shards written as
``record --shard I/N`` writes them, continuous-affordance datasets and their labels rewritten."""

from __future__ import annotations

import json
import os
import shutil
import signal
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cap_torch import schema
from cap_torch.data import DatasetWriter
from cap_torch.models.synthetic import synthetic_frames

VALUE, MASK, CENSORED = schema.CONTINUOUS_VALUE, schema.CONTINUOUS_MASK, schema.CONTINUOUS_CENSORED


def corrupt_cache(path: Path, rng: np.random.Generator, scratch: Path) -> str:
    """One random damage to the cache file ``path`` or its record (or none); returns its name."""
    side = path.with_name(path.name + ".json")
    kind = ["flip", "truncate", "extend", "fill", "link", "folder", "fifo", "record gone", "record garbage",
            "record edited", "record link", "none"][rng.integers(12)]
    target = side if kind.startswith("record") and side.exists() else path
    data = path.read_bytes() if path.is_file() else b""
    if kind == "flip" and data:
        i = int(rng.integers(len(data)))
        path.write_bytes(data[:i] + bytes([data[i] ^ (1 + int(rng.integers(255)))]) + data[i + 1:])
    elif kind == "truncate":
        path.write_bytes(data[: int(rng.integers(len(data) + 1))])
    elif kind == "extend":
        path.write_bytes(data + bytes(int(rng.integers(1, 64))))
    elif kind == "fill":
        path.write_bytes(bytes([int(rng.integers(256))]) * len(data))
    elif kind in ("link", "record link", "folder", "fifo", "record gone"):
        copy = scratch / f"copy-{rng.integers(1 << 30)}"
        if target.is_file():
            shutil.copyfile(target, copy)
        remove(target)
        if kind in ("link", "record link"):
            target.symlink_to(copy)
        elif kind == "folder":
            target.mkdir()
        elif kind == "fifo":
            os.mkfifo(target)
    elif kind == "record garbage":
        remove(side)
        side.write_bytes(rng.integers(0, 256, int(rng.integers(0, 200)), dtype=np.uint8).tobytes())
    elif kind == "record edited" and side.is_file():
        meta = json.loads(side.read_text())
        key = sorted(meta)[int(rng.integers(len(meta)))]
        meta[key] = [None, 0, -1, "x", [1, 2], 1e300, {}][int(rng.integers(7))]
        side.write_text(json.dumps(meta))
    return kind


def remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p)
    elif p.exists() or p.is_symlink():
        p.unlink()


class Hang(BaseException):
    """A round ran past its :class:`Deadline`: not an ``Exception``, so no ``except Exception``
    in the code under test can take it for an error of its own (a ``TimeoutError`` is an ``OSError``)."""


class Deadline:
    """Fail a round that takes longer than ``seconds`` (a read that blocks on a FIFO)."""

    def __init__(self, seconds: int) -> None:
        self.seconds = seconds

    def __enter__(self):
        def fail(*_):
            raise Hang(f"a hang: the round took more than {self.seconds} s")

        self.old = signal.signal(signal.SIGALRM, fail)
        signal.alarm(self.seconds)

    def __exit__(self, *exc):
        signal.alarm(0)
        signal.signal(signal.SIGALRM, self.old)


def fake_shards(base: Path) -> list[Path]:
    """Parts 1 and 2 of a 4-episode recipe (seed 5), written as ``record --shard I/2`` writes them:
    episodes numbered from 0 in each part, object ids the recipe's episode numbers."""
    from cap_torch.config import to_dict
    from cap_torch.sim.card import Counts
    from cap_torch.sim.config import SimConfig
    from cap_torch.sim.parts import Shard

    cfg = SimConfig(episodes=4, image_size=16, fps=2)
    k = len(schema.AFFORDANCES)
    out = []
    for part in (1, 2):
        shard, rng = Shard(part, 2), np.random.default_rng(part)
        w = DatasetWriter(base / f"part{part}", fps=cfg.fps, image_size=16)
        for i in shard.episodes(cfg.episodes):
            w.add_episode([{schema.IMAGE: rng.integers(0, 256, (16, 16, 3), dtype=np.uint8), schema.STATE: np.zeros(6),
                            schema.ACTION: np.zeros(2), schema.AFFORDANCE: np.zeros(k), schema.AFFORDANCE_MASK: np.ones(k, bool),
                            schema.CATEGORY: [-1], schema.GT_AFFORDANCE: np.zeros(k), schema.GT_CATEGORY: [i % 7],
                            schema.GT_OBJECT_ID: [i]} for _ in range(3)])
        cats = [schema.CATEGORIES[i % 7] for i in shard.episodes(cfg.episodes)]
        zeros = dict.fromkeys(schema.AFFORDANCES, 0)
        counts = Counts(episodes=2, frames=6, labelled_frames=6, episodes_per_category=dict.fromkeys(cats, 1),
                        labelled_per_category=dict.fromkeys(cats, 3), measured=dict.fromkeys(schema.AFFORDANCES, 6),
                        positive=zeros, wrong=zeros, true_positive_episodes={c: dict(zeros) for c in cats})
        out.append(w.finalize(extra_info={"seed": 5, "config": to_dict(cfg), "counts": counts.to_json(),
                                          "shard": shard.to_json(cfg.episodes)}))
    return out


def continuous_dataset(root: Path, censored: str) -> Path:
    """14 objects of 2 frames, push_force measured on every frame: 10 + 3 * object N, or (``censored
    == "all"``) the drive's 60 N limit on every frame, censored."""
    frames = synthetic_frames(2, 2, image_size=16, seed=4)
    w = DatasetWriter(root, fps=4, image_size=16, continuous=True)
    for obj in np.unique(frames.object_id):
        value = 60.0 if censored == "all" else 10.0 + 3.0 * obj
        w.add_episode([{schema.IMAGE: frames.images[i], schema.STATE: frames.state[i], schema.ACTION: frames.action[i],
                        schema.AFFORDANCE: frames.affordance[i], schema.AFFORDANCE_MASK: frames.affordance_mask[i],
                        schema.CATEGORY: frames.category[i], schema.GT_AFFORDANCE: frames.gt_affordance[i],
                        schema.GT_CATEGORY: frames.gt_category[i], schema.GT_OBJECT_ID: frames.object_id[i],
                        VALUE: [value, 0.0], MASK: [True, False], CENSORED: [censored == "all", False]}
                       for i in np.flatnonzero(frames.object_id == obj)])
    return w.finalize()


def relabel(root: Path, column: str, values: np.ndarray, stored, declared: str) -> Path:
    """Store ``values (F, C)`` in ``column`` of the dataset at ``root`` as ``stored`` numbers, with
    ``meta/info.json`` declaring the feature ``declared``."""
    path = sorted((root / "data").glob("*/*.parquet"))[0]
    table = pq.read_table(path)
    i = table.schema.get_field_index(column)
    col = pa.array(values.tolist(), type=pa.list_(stored, values.shape[1]))
    pq.write_table(table.set_column(i, pa.field(column, col.type), col), path)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["features"][column]["dtype"] = declared
    (root / "meta" / "info.json").write_text(json.dumps(info))
    return root


def label_columns(root: Path) -> dict:
    table = pq.read_table(sorted((root / "data").glob("*/*.parquet"))[0], columns=[VALUE, MASK, CENSORED])
    return {k: np.array(table.column(k).to_pylist(), dtype=np.float64) for k in (VALUE, MASK, CENSORED)}
