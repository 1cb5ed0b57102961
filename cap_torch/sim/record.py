"""Record a dataset: episodes in parallel chunks, merged into one LeRobot dataset atomically.

Episode ``i`` is seeded from ``(seed, i)`` and chunk ``c`` holds episodes
``[c * chunk_episodes, (c + 1) * chunk_episodes)``, so the result does not depend on how many
workers record it. Each chunk is written by :class:`cap_torch.data.DatasetWriter` into
``.<out>.chunks/chunk_NNNNN`` (a chunk folder exists only once complete), then lerobot's
``aggregate_datasets`` merges the chunks into ``.<out>.merging`` and a final rename puts it at
``out``. A killed run leaves only hidden work folders; ``resume`` skips the finished chunks.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cap_torch import features as ft
from cap_torch.config import to_dict
from cap_torch.errors import CapError
from cap_torch.sim.config import SimConfig
from cap_torch.sim.objects import PROPERTY_FEATURES

_RENDERER = None  # one GL context per process


def _renderer(size: int):
    global _RENDERER
    if _RENDERER is None or _RENDERER.width != size:
        from cap_torch.sim.gl import OffscreenRenderer

        _RENDERER = OffscreenRenderer(size, size)
    return _RENDERER


@dataclass
class Counts:
    """Counts behind the dataset card; chunks add up."""

    episodes: int = 0
    frames: int = 0
    labelled_frames: int = 0
    category_labelled_frames: int = 0
    strong_episodes: int = 0
    episodes_per_category: dict[str, int] = field(default_factory=dict)
    labelled_per_category: dict[str, int] = field(default_factory=dict)
    measured: dict[str, int] = field(default_factory=dict)  # frames with an outcome, per affordance
    positive: dict[str, int] = field(default_factory=dict)  # of those, outcome 1
    wrong: dict[str, int] = field(default_factory=dict)  # of those, outcome != A(Y)
    true_positive_episodes: dict[str, dict[str, int]] = field(default_factory=dict)  # [category][aff]
    timing: dict[str, float] = field(default_factory=dict)  # seconds per stage

    def add_episode(self, ep) -> None:
        cat = ep.instance.category
        self.episodes += 1
        self.frames += len(ep.frames)
        self.strong_episodes += int(ep.strong)
        self.episodes_per_category[cat] = self.episodes_per_category.get(cat, 0) + 1
        mask = np.stack([f[ft.AFFORDANCE_MASK] for f in ep.frames])  # (F, K)
        values = np.stack([f[ft.AFFORDANCE] for f in ep.frames])  # (F, K)
        labelled = int(mask.any(1).sum())
        self.labelled_frames += labelled
        self.labelled_per_category[cat] = self.labelled_per_category.get(cat, 0) + labelled
        self.category_labelled_frames += sum(int(f[ft.CATEGORY][0] >= 0) for f in ep.frames)
        tp = self.true_positive_episodes.setdefault(cat, {})
        for k, a in enumerate(ft.AFFORDANCES):
            m = mask[:, k]
            self.measured[a] = self.measured.get(a, 0) + int(m.sum())
            self.positive[a] = self.positive.get(a, 0) + int((values[m, k] == 1).sum())
            self.wrong[a] = self.wrong.get(a, 0) + int((values[m, k] != ep.truth[k]).sum())
            tp[a] = tp.get(a, 0) + int(ep.truth[k])

    def merge(self, other: Counts) -> None:
        for name in ("episodes", "frames", "labelled_frames", "category_labelled_frames", "strong_episodes"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        for name in ("episodes_per_category", "labelled_per_category", "measured", "positive", "wrong", "timing"):
            mine = getattr(self, name)
            for k, v in getattr(other, name).items():
                mine[k] = mine.get(k, 0) + v
        for c, d in other.true_positive_episodes.items():
            mine = self.true_positive_episodes.setdefault(c, {})
            for a, v in d.items():
                mine[a] = mine.get(a, 0) + v

    @property
    def noise_rate(self) -> float:
        """Share of recorded outcomes that differ from the true affordance."""
        n = sum(self.measured.values())
        return sum(self.wrong.values()) / n if n else 0.0

    def to_json(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    @classmethod
    def from_json(cls, d: dict) -> Counts:
        return cls(**d)


def record_chunk(chunk: int, cfg: SimConfig, seed: int, work: Path) -> Counts:
    """Record chunk ``chunk`` into ``work/chunk_NNNNN`` (skipped if already complete)."""
    from cap_torch.data import DatasetWriter
    from cap_torch.sim.episodes import Timing, run_episode

    root = work / f"chunk_{chunk:05d}"
    done = root / "meta" / "info.json"
    if done.is_file():
        return Counts.from_json(json.loads(done.read_text())["cap_torch"]["counts"])
    first = chunk * cfg.chunk_episodes
    last = min(cfg.episodes, first + cfg.chunk_episodes)
    renderer = _renderer(cfg.image_size)
    counts, timing = Counts(), Timing()
    writer = DatasetWriter(
        root, fps=cfg.fps, image_size=cfg.image_size, property_features=PROPERTY_FEATURES, repo_id=f"cap_torch/chunk_{chunk:05d}", overwrite=True
    )
    write_s = 0.0
    for i in range(first, last):
        ep = run_episode(i, seed, cfg, renderer)
        counts.add_episode(ep)
        timing.add(ep.timing)
        t0 = time.perf_counter()
        writer.add_episode(ep.frames)
        write_s += time.perf_counter() - t0
    t0 = time.perf_counter()
    counts.timing = {"physics": timing.physics, "rendering": timing.rendering, "scene": timing.scene}
    counts.timing["writing"] = write_s + (time.perf_counter() - t0)
    writer.finalize(extra_info={"counts": counts.to_json()})
    return counts


def _chunk_job(args) -> tuple[int, dict]:
    chunk, cfg, seed, work = args
    return chunk, record_chunk(chunk, cfg, seed, work).to_json()


def _manifest(cfg: SimConfig, seed: int) -> dict:
    return {"seed": int(seed), "config": to_dict(cfg), "version": 1}


def record(
    cfg: SimConfig,
    out: str | Path,
    *,
    seed: int = 0,
    workers: int = 1,
    overwrite: bool = False,
    resume: bool = False,
    progress: bool = True,
) -> Counts:
    """Record ``cfg.episodes`` episodes into a LeRobot dataset at ``out``; returns the counts."""
    from tqdm import tqdm

    out = Path(out)
    if out.exists() and not overwrite:
        raise CapError(f"output folder {out} already exists; choose another --out, or pass --overwrite to replace it")
    if workers < 1:
        raise CapError(f"--workers={workers} must be at least 1")
    from cap_torch.sim.gl import select_backend

    select_backend()  # fail before any folder is made
    work = out.with_name(f".{out.name}.chunks")
    manifest = _manifest(cfg, seed)
    if work.exists():
        old = json.loads((work / "manifest.json").read_text()) if (work / "manifest.json").is_file() else None
        if not resume:
            shutil.rmtree(work)
        elif old != manifest:
            raise CapError(
                f"cannot resume into {work}: it was started with another seed or config; "
                f"run with the same --seed/--config, or without --resume to start over"
            )
    work.mkdir(parents=True, exist_ok=True)
    _write_json_atomic(work / "manifest.json", manifest)
    n_chunks = -(-cfg.episodes // cfg.chunk_episodes)
    jobs = [(c, cfg, seed, work) for c in range(n_chunks)]
    results: dict[int, Counts] = {}
    tqdm.set_lock(threading.RLock())  # its default multiprocessing lock leaks under forkserver
    bar = tqdm(total=cfg.episodes, desc="episodes", unit="ep", disable=not progress)
    t0 = time.perf_counter()
    if workers == 1 or n_chunks == 1:
        for job in jobs:
            c, d = _chunk_job(job)
            results[c] = Counts.from_json(d)
            bar.update(results[c].episodes)
    else:
        # never plain fork: the parent may hold a GL context or library threads
        if "forkserver" in mp.get_all_start_methods():
            ctx = mp.get_context("forkserver")
            ctx.set_forkserver_preload(["cap_torch.sim.record", "cap_torch.sim.episodes", "cap_torch.data"])
        else:
            ctx = mp.get_context("spawn")
        with ctx.Pool(min(workers, n_chunks)) as pool:
            for c, d in pool.imap_unordered(_chunk_job, jobs):
                results[c] = Counts.from_json(d)
                bar.update(results[c].episodes)
            pool.close()
            pool.join()
    bar.close()
    t1 = time.perf_counter()
    counts = Counts()
    for c in sorted(results):
        counts.merge(results[c])
    _merge(work, n_chunks, out, cfg, seed, counts)
    counts.timing["merging"] = time.perf_counter() - t1
    counts.timing["total"] = time.perf_counter() - t0
    shutil.rmtree(work, ignore_errors=True)
    return counts


def _merge(work: Path, n_chunks: int, out: Path, cfg: SimConfig, seed: int, counts: Counts) -> None:
    """Aggregate the chunks into ``out`` through a hidden folder and one rename."""
    import contextlib
    import io
    import logging

    from lerobot.datasets.aggregate import aggregate_datasets

    import datasets

    datasets.disable_progress_bars()
    merging = out.with_name(f".{out.name}.merging")
    if merging.exists():
        shutil.rmtree(merging)
    roots = [work / f"chunk_{c:05d}" for c in range(n_chunks)]
    if n_chunks == 1:  # already a complete dataset with exact statistics
        os.replace(roots[0], merging)
    else:
        level = logging.getLogger().level
        logging.getLogger().setLevel(logging.WARNING)
        try:
            with contextlib.redirect_stderr(io.StringIO()):  # lerobot's own progress bars
                aggregate_datasets(
                    repo_ids=[f"cap_torch/chunk_{c:05d}" for c in range(n_chunks)],
                    aggr_repo_id=f"cap_torch/{out.name}",
                    roots=roots,
                    aggr_root=merging,
                )
        finally:
            logging.getLogger().setLevel(level)
    info_path = merging / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["cap_torch"] = {
        "affordances": list(ft.AFFORDANCES),
        "categories": list(ft.CATEGORIES),
        "seed": int(seed),
        "config": to_dict(cfg),
        "counts": counts.to_json(),
    }
    _write_json_atomic(info_path, info)
    _write_text_atomic(merging / "README.md", dataset_card(out.name, cfg, seed, counts))
    if out.exists():
        trash = out.with_name(f".{out.name}.old")
        shutil.rmtree(trash, ignore_errors=True)
        os.replace(out, trash)
        os.replace(merging, out)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(merging, out)


def summary_lines(counts: Counts) -> list[str]:
    """Counts per category and affordance, label noise and category-label share, as text rows."""
    lines = [
        f"episodes {counts.episodes}, frames {counts.frames}, labelled frames {counts.labelled_frames} "
        f"({counts.labelled_frames / max(counts.frames, 1):.1%})",
        f"category labels on {counts.category_labelled_frames} frames "
        f"({counts.category_labelled_frames / max(counts.labelled_frames, 1):.1%} of labelled frames; "
        f"{counts.strong_episodes}/{counts.episodes} episodes strongly labelled)",
        f"label noise (outcome != true affordance): {counts.noise_rate:.2%}",
        "",
        "| category | episodes | labelled frames | " + " | ".join(f"P({a}=1)" for a in ft.AFFORDANCES) + " |",
        "|---" * (3 + len(ft.AFFORDANCES)) + "|",
    ]
    for c in ft.CATEGORIES:
        n = counts.episodes_per_category.get(c, 0)
        if not n:
            continue
        tp = counts.true_positive_episodes.get(c, {})
        probs = " | ".join(f"{tp.get(a, 0) / n:.3f}" for a in ft.AFFORDANCES)
        lines.append(f"| {c} | {n} | {counts.labelled_per_category.get(c, 0)} | {probs} |")
    lines += ["", "| affordance | frames with outcome | outcome = 1 | outcome != truth |", "|---|---|---|---|"]
    for a in ft.AFFORDANCES:
        m = counts.measured.get(a, 0)
        lines.append(
            f"| {a} | {m} | {counts.positive.get(a, 0) / max(m, 1):.1%} | {counts.wrong.get(a, 0) / max(m, 1):.2%} |"
        )
    return lines


def dataset_card(name: str, cfg: SimConfig, seed: int, counts: Counts) -> str:
    feats = ", ".join(f"`gt.{k}`" for k in PROPERTY_FEATURES)
    return "\n".join(
        [
            f"# cap_torch/{name}",
            "",
            "Office-robot affordance experiments recorded by `cap_torch.sim` (MuJoCo physics).",
            f"Recorded with `python -m cap_torch.sim record --seed {seed}`; image size {cfg.image_size}, {cfg.fps} Hz.",
            "",
            f"Affordances (index order of `affordance`, `affordance_mask`, `gt.affordance`): {', '.join(ft.AFFORDANCES)}.",
            f"Categories (index order of `category`, `gt.category`): {', '.join(ft.CATEGORIES)}.",
            f"`affordance` holds experiment outcomes, {ft.UNKNOWN_AFFORDANCE} where not measured; "
            f"`category` is {ft.UNKNOWN_CATEGORY} where not given. `gt.*` features are the simulator's truth "
            f"(evaluation only): `gt.affordance`, `gt.category`, `gt.object_id`, {feats}.",
            "`observation.state` is (x, y, theta, forward speed, lateral speed, yaw rate); `action` is (linear, angular) velocity.",
            "",
            "## Contents",
            "",
            *summary_lines(counts),
            "",
        ]
    )


def _write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _write_json_atomic(path: Path, obj) -> None:
    _write_text_atomic(path, json.dumps(obj, indent=2))
