"""Record a dataset: episodes simulated in parallel, written in chunks, merged atomically.

Episode ``i`` is seeded from ``(seed, i)`` and chunk ``c`` holds episodes
``[c * chunk_episodes, (c + 1) * chunk_episodes)``, so the result does not depend on how many
workers record it. With ``workers >= 2``, that many processes (:mod:`cap_torch.sim.workers`)
run physics and rendering while this process writes the episodes in order through
:class:`cap_torch.data.DatasetWriter`; with one worker everything runs here. Each chunk is
written into ``.<out>.chunks/chunk_NNNNN`` (a chunk folder exists only once complete); lerobot's
``aggregate_datasets`` merges several chunks into ``.<out>.merging`` and a final rename puts the
result at ``out``. A killed run leaves only hidden work folders; ``resume`` skips finished chunks.
With ``shard`` (``--shard I/N``) the same happens for one contiguous part of the episodes, and
:func:`cap_torch.sim.merge.merge_shards` later joins the parts into the whole recording.

One recording at a time writes into an ``out``: the folder is locked
(:func:`cap_torch.locks.exclusive`) from the first check to the final rename, which checks once
more that ``out`` did not appear meanwhile. A failed write (a full disk) ends in one line naming
the free space; finished chunks stay for ``--resume`` and the half-written ones are removed.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import shutil
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from cap_torch.atomic import WriteFailed, os_error_in, remove_tree, write_error, write_text_atomic
from cap_torch.config import MAX_SEED, to_dict
from cap_torch.errors import CapError
from cap_torch.locks import exclusive
from cap_torch.sim.card import Counts
from cap_torch.sim.config import SimConfig
from cap_torch.sim.episodes import Timing, run_episode
from cap_torch.sim.merge import aggregate, finish_recording
from cap_torch.sim.objects import PROPERTY_FEATURES
from cap_torch.sim.parts import Shard
from cap_torch.sim.workers import EpisodeStream

_RENDERER = None  # one GL context per process


def _renderer(size: int):
    global _RENDERER
    if _RENDERER is None or _RENDERER.width != size:
        from cap_torch.sim.gl import OffscreenRenderer

        _RENDERER = OffscreenRenderer(size, size)
    return _RENDERER


def _chunk_root(work: Path, chunk: int) -> Path:
    return work / f"chunk_{chunk:05d}"


def _chunk_done(work: Path, chunk: int) -> bool:
    return (_chunk_root(work, chunk) / "meta" / "info.json").is_file()


def _chunk_episodes(cfg: SimConfig, chunk: int, episodes: range | None = None) -> range:
    """The episodes of chunk ``chunk`` of ``episodes`` (default: the whole recipe)."""
    episodes = range(cfg.episodes) if episodes is None else episodes
    return episodes[chunk * cfg.chunk_episodes : (chunk + 1) * cfg.chunk_episodes]


def record_chunk(
    chunk: int, cfg: SimConfig, seed: int, work: Path, episodes: Iterator | None = None, bar=None, indices: range | None = None
) -> Counts:
    """Record chunk ``chunk`` into ``work/chunk_NNNNN`` (skipped if already complete).

    ``indices`` are the chunk's episodes (default: chunk ``chunk`` of the whole recipe; a shard
    passes its own). ``episodes`` yields them in order (from :class:`~cap_torch.sim.workers.
    EpisodeStream`); without it they are simulated here. ``bar`` is told each written episode.
    """
    from cap_torch.data import DatasetWriter  # lerobot: seconds to import, so only when writing

    root = _chunk_root(work, chunk)
    indices = _chunk_episodes(cfg, chunk) if indices is None else indices
    if _chunk_done(work, chunk):
        if bar is not None:
            bar.update(len(indices))
        return Counts.from_json(json.loads((root / "meta" / "info.json").read_text())["cap_torch"]["counts"])
    if episodes is None:
        renderer = _renderer(cfg.image_size)
        episodes = (run_episode(i, seed, cfg, renderer) for i in indices)
    counts, timing = Counts(), Timing()
    writer = DatasetWriter(
        root, fps=cfg.fps, image_size=cfg.image_size, property_features=PROPERTY_FEATURES, continuous=True,
        second_camera=cfg.second_camera, repo_id=f"cap_torch/chunk_{chunk:05d}", overwrite=True
    )
    write_s = 0.0
    for i, ep in zip(indices, itertools.islice(episodes, len(indices)), strict=True):
        if ep.index != i:
            raise RuntimeError(f"chunk {chunk} expected episode {i}, got {ep.index}")
        counts.add_episode(ep)
        timing.add(ep.timing)
        t0 = time.perf_counter()
        writer.add_episode(ep.frames)
        write_s += time.perf_counter() - t0
        if bar is not None:
            bar.update(1)
    t0 = time.perf_counter()
    counts.timing = {"physics": timing.physics, "rendering": timing.rendering, "scene": timing.scene}
    counts.timing["writing"] = write_s + (time.perf_counter() - t0)
    writer.finalize(extra_info={"counts": counts.to_json()})
    return counts


def _manifest(cfg: SimConfig, seed: int, shard: Shard | None) -> dict:
    manifest = {"seed": int(seed), "config": to_dict(cfg), "version": 1}
    if shard is not None:  # absent for whole recordings, so their older work folders still resume
        manifest["shard"] = [shard.index, shard.count]
    return manifest


def record(
    cfg: SimConfig,
    out: str | Path,
    *,
    seed: int = 0,
    workers: int = 1,
    overwrite: bool = False,
    resume: bool = False,
    progress: bool = True,
    shard: Shard | None = None,
) -> Counts:
    """Record ``cfg.episodes`` episodes into a LeRobot dataset at ``out``; returns the counts.

    ``shard`` records only that part of the episodes (:class:`~cap_torch.sim.merge.Shard`);
    :func:`~cap_torch.sim.merge.merge_shards` joins the parts. ``workers >= 2`` simulates in
    that many processes while this one writes (and simulates whatever they have not taken when
    it needs it); ``workers=1`` does everything here.
    ``counts.timing`` holds seconds per stage, the seconds spent waiting for workers and the
    number of episodes simulated in this process (``episodes_here``).
    """
    out = Path(out)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed <= MAX_SEED:
        raise CapError(f"--seed={seed!r} must be an integer in 0..{MAX_SEED}")
    if workers < 1:
        raise CapError(f"--workers={workers} must be at least 1")
    if shard is not None:
        shard.episodes(cfg.episodes)  # more parts than episodes: fail before any folder is made
    if out.exists() and not overwrite:
        raise CapError(f"output folder {out} already exists; choose another --out, or pass --overwrite to replace it")
    from cap_torch.sim.gl import select_backend

    select_backend()  # fail before any folder is made
    with exclusive(out, "recording", "wait for it to finish or choose another --out"):
        from cap_torch.data import recover_swap

        recover_swap(out)
        if out.exists() and not overwrite:
            raise CapError(f"output folder {out} already exists; choose another --out, or pass --overwrite to replace it")
        work = out.with_name(f".{out.name}.chunks")
        try:
            return _record_locked(
                cfg, out, work, seed=seed, workers=workers, overwrite=overwrite, resume=resume, progress=progress, shard=shard
            )
        except WriteFailed as exc:
            raise write_error(out, exc, _resume_hint(work)) from None
        except Exception as exc:
            cause = os_error_in(exc)
            if cause is None or isinstance(exc, CapError):
                raise
            raise write_error(out, cause, _resume_hint(work)) from None
        finally:
            remove_tree(out.with_name(f".{out.name}.merging"))
            if work.exists():
                for partial in work.glob(".*.partial"):
                    remove_tree(partial)


def _resume_hint(work: Path) -> str:
    done = sorted(work.glob("chunk_*")) if work.exists() else []
    if not done:
        return "nothing was kept; free some space and run the command again"
    return (f"the {len(done)} finished chunk(s) are kept in {work}; free some space and run the same "
            "command with --resume to continue (or delete that folder)")


def _record_locked(cfg: SimConfig, out: Path, work: Path, *, seed: int, workers: int, overwrite: bool, resume: bool,
                   progress: bool, shard: Shard | None) -> Counts:
    from tqdm import tqdm

    manifest = _manifest(cfg, seed, shard)
    if work.exists():
        try:
            old = json.loads((work / "manifest.json").read_text())
        except (OSError, ValueError):  # missing or damaged: not a recording that can be resumed
            old = None
        if not resume:
            shutil.rmtree(work)
        elif old != manifest:
            raise CapError(
                f"cannot resume into {work}: it was started with another seed, config or shard; "
                f"run with the same --seed/--config/--shard, or without --resume to start over"
            )
    work.mkdir(parents=True, exist_ok=True)
    _write_json_atomic(work / "manifest.json", manifest)
    episodes = range(cfg.episodes) if shard is None else shard.episodes(cfg.episodes)
    n_chunks = -(-len(episodes) // cfg.chunk_episodes)
    chunks = [_chunk_episodes(cfg, c, episodes) for c in range(n_chunks)]
    todo = [i for c in range(n_chunks) if not _chunk_done(work, c) for i in chunks[c]]
    results: dict[int, Counts] = {}
    tqdm.set_lock(threading.RLock())  # tqdm's default multiprocessing lock starts a resource tracker
    bar = tqdm(total=len(episodes), desc="episodes", unit="ep", disable=not progress)
    t0 = time.perf_counter()
    parallel = workers > 1 and len(todo) > 1
    with EpisodeStream(cfg, seed, min(workers, len(todo))) if parallel else contextlib.nullcontext() as stream:
        # this process simulates what no worker has taken yet rather than wait (see workers.py)
        here = lambda i: run_episode(i, seed, cfg, _renderer(cfg.image_size))  # noqa: E731
        source = stream.run(todo, here) if parallel else None
        for c in range(n_chunks):
            results[c] = record_chunk(c, cfg, seed, work, source, bar, chunks[c])
    bar.close()
    t1 = time.perf_counter()
    counts = Counts()
    for c in sorted(results):
        counts.merge(results[c])
    _merge(work, n_chunks, out, cfg, seed, counts, overwrite=overwrite, shard=shard)
    counts.timing["merging"] = time.perf_counter() - t1
    counts.timing["waiting"] = stream.waited if parallel else 0.0
    counts.timing["episodes_here"] = stream.here if parallel else len(todo)
    counts.timing["total"] = time.perf_counter() - t0
    shutil.rmtree(work, ignore_errors=True)
    return counts


def _merge(work: Path, n_chunks: int, out: Path, cfg: SimConfig, seed: int, counts: Counts, *, overwrite: bool,
           shard: Shard | None = None) -> None:
    """Aggregate the chunks into ``out`` through a hidden folder and one rename."""
    merging = out.with_name(f".{out.name}.merging")
    if merging.exists():
        shutil.rmtree(merging)
    roots = [work / f"chunk_{c:05d}" for c in range(n_chunks)]
    if n_chunks == 1:  # already a complete dataset with exact statistics
        os.replace(roots[0], merging)
    else:
        aggregate(roots, [f"cap_torch/chunk_{c:05d}" for c in range(n_chunks)], f"cap_torch/{out.name}", merging,
                  work / "datasets_cache")
    finish_recording(merging, out, cfg, seed, counts, overwrite=overwrite, aggregated=n_chunks > 1, shard=shard)


def _write_json_atomic(path: Path, obj) -> None:
    write_text_atomic(path, json.dumps(obj, indent=2))
