"""Sharded recording: the parts of one recipe recorded apart, joined by lerobot's aggregation.

Episode ``i`` depends only on ``(seed, i)`` (:func:`cap_torch.sim.episodes.episode_rng`), so
``record --shard I/N`` records part ``I`` of ``N``, the contiguous episodes
``[(I-1)·E//N, I·E//N)`` of the recipe's ``E``, and N machines can record one dataset.
:func:`merge_shards` checks that the shards are one recipe and seed with every part exactly
once and hold the episodes of their part, every file sound and everything lerobot copies from it
(frame numbers, ``meta/episodes``, statistics) and the counts agreeing with the frames
(:mod:`cap_torch.sim.shard_check`), so a damaged shard is one line before lerobot runs, and
joins them in part order (which is episode order) with lerobot's own ``aggregate_datasets``.
The result equals a one-process recording of the recipe: the same frames, labels and episode
numbering, and after the post-processing below the same statistics, ``meta/info.json`` and
dataset card. Where ``aggregate_datasets`` leaves something else:

- ``meta/stats.json``: lerobot averages the shards' statistics, so quantiles come out
  approximate and ``index`` / ``episode_index`` keep each shard's numbering;
  :func:`cap_torch.data.exact_stats` recomputes them as one uninterrupted recording does.
- ``meta/episodes``: lerobot offsets each episode's ``episode_index`` and frame range but not
  the episode's statistics of those two columns, which keep the shard's numbering;
  :func:`renumber_episode_stats` recomputes them from the final numbers.
- ``meta/info.json``'s ``cap_torch`` entry (written by cap_torch, unknown to lerobot): the
  shards' counts summed and the shard's part dropped; ``README.md``: the whole recipe's card.

A merge writes nothing outside ``OUT`` but its hidden work folder beside it (``.OUT.merging``,
which also holds the ``datasets`` cache lerobot fills) and ``.OUT.lock``, both removed at the
end, failed or not; ``OUT`` appears in one rename. The shards are only read.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cap_torch import schema
from cap_torch.atomic import WriteFailed, os_error_in, remove_tree, write_error, write_text_atomic
from cap_torch.config import to_dict
from cap_torch.errors import CapError
from cap_torch.sim.card import Counts, dataset_card
from cap_torch.sim.config import SimConfig
from cap_torch.sim.parts import Shard

#: The command every message about a missing or unfinished shard points to.
RECORD = "python -m cap_torch.sim record"


def _span(r: range) -> str:
    return f"episodes {r.start}..{r.stop - 1}"


def aggregate(roots: Sequence[Path], repo_ids: Sequence[str], out_repo_id: str, out_root: Path, cache: Path) -> None:
    """lerobot's ``aggregate_datasets`` of ``roots`` (in that order) into ``out_root``, quietly;
    the ``datasets`` cache it fills goes to ``cache`` (removed afterwards), not the home folder."""
    import io
    import logging

    from lerobot.datasets.aggregate import aggregate_datasets

    import datasets
    from cap_torch.data import datasets_cache

    datasets.disable_progress_bars()
    level = logging.getLogger().level
    logging.getLogger().setLevel(logging.WARNING)
    try:
        # lerobot's own progress bars go to stderr
        with contextlib.redirect_stderr(io.StringIO()), datasets_cache(cache):
            aggregate_datasets(repo_ids=list(repo_ids), aggr_repo_id=out_repo_id, roots=list(roots), aggr_root=out_root)
    finally:
        logging.getLogger().setLevel(level)


def renumber_episode_stats(root: Path) -> None:
    """Recompute each episode's statistics of ``episode_index`` and ``index`` in
    ``meta/episodes`` from its final numbers, as ``save_episode`` computes them in one recording.

    ``aggregate_datasets`` offsets the columns ``episode_index`` and ``dataset_from_index`` /
    ``dataset_to_index`` of each source's episodes but copies their ``stats/...`` columns, so an
    episode of a later source would keep that source's own numbering there.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets.compute_stats import compute_episode_stats

    info = json.loads((root / "meta" / "info.json").read_text())
    feats = {k: info["features"][k] for k in ("episode_index", "index")}
    for path in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        table = pq.read_table(path)
        rows = table.select(["episode_index", "dataset_from_index", "dataset_to_index"]).to_pylist()
        stats = [
            compute_episode_stats(
                {
                    "episode_index": np.full(r["dataset_to_index"] - r["dataset_from_index"], r["episode_index"]),  # (F,)
                    "index": np.arange(r["dataset_from_index"], r["dataset_to_index"]),  # (F,)
                },
                feats,
            )
            for r in rows
        ]
        for key in feats:
            for stat in stats[0][key] if stats else ():
                name = f"stats/{key}/{stat}"
                i = table.schema.get_field_index(name)
                if i < 0:
                    continue
                field = table.schema.field(i)
                column = pa.array([np.asarray(s[key][stat]).reshape(-1).tolist() for s in stats], type=field.type)
                table = table.set_column(i, field, column)
        pq.write_table(table, path)


@dataclass
class _Part:
    """A shard folder as read from its ``meta/info.json``."""

    path: Path
    shard: Shard
    seed: int
    config: dict
    counts: Counts
    lerobot: dict  # what lerobot's aggregation requires equal in every part: fps, robot type, features


def _recording_now(path: Path) -> int | None:
    """The PID of a live ``record`` that holds ``path``'s lock, if any (read, never locked: a
    merge writes nothing beside the shards). A killed one leaves its lock file with a dead PID."""
    from cap_torch.atomic import pid_alive
    from cap_torch.locks import lock_path

    lock = lock_path(path)
    try:
        pid = lock.read_text().strip() if lock.is_file() and not lock.is_symlink() else ""
    except OSError:
        return None
    return int(pid) if pid.isdigit() and pid_alive(int(pid)) else None


def _unfinished(path: Path) -> str | None:
    """The one line for a shard folder that a ``record`` has not finished, if it is one."""
    work = path.with_name(f".{path.name}.chunks")
    if not work.is_dir():
        return None
    pid = _recording_now(path)
    if pid is not None:
        return f"shard {path} is still being recorded (process {pid}); wait for it to finish, then merge again"
    try:
        manifest = json.loads((work / "manifest.json").read_text())
        part, seed = Shard(*manifest["shard"]), int(manifest["seed"])
        episodes = part.episodes(int(manifest["config"]["episodes"]))
        chunk = int(manifest["config"]["chunk_episodes"])
    except (OSError, ValueError, KeyError, TypeError, CapError):
        return (
            f"shard {path} is unfinished ({work} holds an interrupted recording); finish it with its "
            "record command plus --resume, then merge again"
        )
    done = len(list(work.glob("chunk_*/meta/info.json")))
    return (
        f"shard {path} (part {part}, {_span(episodes)}) is unfinished: its recording stopped after {done} of "
        f"{-(-len(episodes) // chunk)} chunk(s); finish it with `{RECORD} --shard {part} --seed {seed} --out {path} "
        "--resume` plus its other options, then merge again"
    )


def _read_part(path: Path) -> _Part:
    from cap_torch.data import check_dataset_root, read_json
    from cap_torch.sim.shard_check import counts_problem

    if not path.exists():
        raise CapError(_unfinished(path) or f"shard {path} does not exist; record it with `{RECORD} --shard I/N ... --out {path}`")
    check_dataset_root(path)
    where = path / "meta" / "info.json"
    info = read_json(where, f"record shard {path} again with `{RECORD} --shard I/N ... --overwrite`")
    own = info.get("cap_torch")
    if not isinstance(own, dict) or not isinstance(own.get("config"), dict) or "seed" not in own or "counts" not in own:
        raise CapError(f"{path} was not recorded by `{RECORD}`; merge only shards recorded with `{RECORD} --shard I/N`")
    if "shard" not in own:
        raise CapError(
            f"{path} is a whole recording, not a shard (it was recorded without --shard); "
            f"merge only shards recorded with `{RECORD} --shard I/N`"
        )
    try:
        shard = Shard(int(own["shard"]["index"]), int(own["shard"]["count"]))
        expected = shard.episodes(int(own["config"]["episodes"]))
    except (KeyError, TypeError, ValueError, OverflowError, CapError) as exc:
        raise CapError(f"{where} has a damaged shard entry ({exc}); record the shard again with --overwrite") from None
    if info.get("total_episodes") != len(expected) or own["shard"].get("episodes") != [expected.start, expected.stop]:
        raise CapError(
            f"shard {path} holds {info.get('total_episodes')} episodes but part {shard} of "
            f"{own['config']['episodes']} is {_span(expected)} ({len(expected)}); record the shard again with --overwrite"
        )
    seed = own["seed"]
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise CapError(f"{where} has a damaged seed {seed!r} (a whole number, at least 0); record the shard again with --overwrite")
    problem = counts_problem(own["counts"])
    if problem:
        raise CapError(f"{where} has damaged counts: {problem}; record the shard again with --overwrite")
    size = own["config"].get("image_size")
    for key, says, recipe in (("fps", info["fps"], own["config"].get("fps")),
                              (f"{schema.IMAGE} shape", info["features"][schema.IMAGE]["shape"], [size, size, 3])):
        if says != recipe:
            raise CapError(f"{where} says {key}={says!r} but its recipe (sim.fps, sim.image_size) gives {recipe!r}; "
                           "record the shard again with --overwrite")
    if not isinstance(info.get("robot_type"), str):
        raise CapError(f"{where} says robot_type={info.get('robot_type')!r}, not a name; record the shard again with --overwrite")
    lerobot = {k: info.get(k) for k in ("codebase_version", "robot_type", "fps", "features")}
    return _Part(path, shard, seed, own["config"], Counts.from_json(own["counts"]), lerobot)


def _in_order(parts: list[_Part]) -> list[_Part]:
    """``parts`` sorted by part after checking they are one recipe, each part exactly once."""
    first = parts[0]
    same = "record every shard of one dataset with the same --config, overrides, --episodes and --seed"
    for p in parts[1:]:
        if p.seed != first.seed:
            raise CapError(f"shard {p.path} was recorded with --seed {p.seed} but shard {first.path} with --seed {first.seed}; {same}")
        for key in sorted(set(first.config) | set(p.config)):
            a, b = first.config.get(key), p.config.get(key)
            if a != b:
                what = "image size" if key == "image_size" else f"sim.{key}"
                raise CapError(f"shard {p.path} has {what} {b!r} but shard {first.path} has {a!r}; {same}")
        for key, a in first.lerobot.items():
            if p.lerobot[key] != a:
                b = p.lerobot[key]
                what = "features" if key == "features" else f"{key} {b!r}"
                raise CapError(f"shard {p.path}/meta/info.json has {what} but shard {first.path} has "
                               f"{'others' if key == 'features' else repr(a)}; {same}")
        if p.shard.count != first.shard.count:
            raise CapError(
                f"shard {p.path} is part {p.shard} but shard {first.path} is part {first.shard}; "
                f"pass the parts of one split (all --shard I/{first.shard.count})"
            )
    seen: dict[int, _Part] = {}
    for p in parts:
        if p.shard.index in seen:
            q = seen[p.shard.index]
            how = "the same folder twice" if p.path.resolve() == q.path.resolve() else "two recordings of one part"
            raise CapError(
                f"shards {q.path} and {p.path} are both part {p.shard} ({_span(p.shard.episodes(p.config['episodes']))}), "
                f"{how}; pass each part once"
            )
        seen[p.shard.index] = p
    total = int(first.config["episodes"])
    for i in range(1, first.shard.count + 1):
        if i not in seen:
            part = Shard(i, first.shard.count)
            raise CapError(
                f"part {part} ({_span(part.episodes(total))}) is missing; record it with `{RECORD} --shard {part} "
                f"--seed {first.seed} --out DIR` and the same options as {first.path}, and pass DIR too"
            )
    return [seen[i] for i in range(1, first.shard.count + 1)]


def _check_frames(p: _Part) -> None:
    """Refuse shard ``p`` unless its files are sound and its frames are its part's episodes
    (:func:`cap_torch.sim.shard_check.check_episodes`)."""
    from cap_torch.sim.shard_check import check_episodes

    total, n = int(p.config["episodes"]), p.shard.count
    parts = {str(Shard(i, n)): Shard(i, n).episodes(total) for i in range(1, n + 1)}
    check_episodes(p.path, str(p.shard), parts, f"record it again with `{RECORD} --shard {p.shard} --seed {p.seed} --out {p.path} "
                   "--overwrite` and its other options", counts=p.counts)


def _check_out(out: Path, paths: Sequence[Path], overwrite: bool) -> None:
    for p in paths:
        a, b = out.resolve(), p.resolve()
        if a == b or a in b.parents or b in a.parents:
            raise CapError(f"OUT {out} overlaps shard {p}; merge into a new folder beside the shards")
    if out.exists() and not overwrite:
        raise CapError(f"output folder {out} already exists; choose another OUT, or pass --overwrite to replace it")


def merge_shards(out: str | Path, shards: Sequence[str | Path], *, overwrite: bool = False):
    """Join the shard datasets ``shards`` (any order) into one dataset at ``out``, equal to a
    one-process recording of their recipe and seed; returns its :class:`~cap_torch.sim.card.Counts`
    (``timing`` sums the shards' stages, plus ``merging``)."""
    import time

    from cap_torch.config import from_dict
    from cap_torch.data import recover_swap
    from cap_torch.locks import exclusive

    out, paths = Path(out), [Path(s) for s in shards]
    if not paths:
        raise CapError("merge needs the shard folders to join: python -m cap_torch.sim merge OUT SHARD...")
    _check_out(out, paths, overwrite)
    parts = _in_order([_read_part(p) for p in paths])
    for p in parts:  # the frames themselves, not only what each shard's meta/info.json says
        _check_frames(p)
    try:
        cfg = from_dict(SimConfig, parts[0].config, prefix="sim.")
    except CapError as exc:
        raise CapError(f"{parts[0].path / 'meta' / 'info.json'} holds a recipe that is not one: {exc}; record the shards again") from None
    seed = parts[0].seed
    counts = Counts()
    for p in parts:
        counts.merge(p.counts)
    t0 = time.perf_counter()
    with exclusive(out, "merge", "wait for it to finish or choose another OUT"):
        recover_swap(out)
        _check_out(out, paths, overwrite)  # again, now that nobody else can write there
        work = out.with_name(f".{out.name}.merging")
        remove_tree(work)
        then = f"nothing at {out} was changed; free some space and merge again"
        try:
            aggregate(
                [p.path for p in parts],
                [f"cap_torch/{p.path.name}" for p in parts],
                f"cap_torch/{out.name}",
                work / "dataset",
                work / "cache",
            )
            finish_recording(work / "dataset", out, cfg, seed, counts, overwrite=overwrite, aggregated=True)
        except WriteFailed as exc:
            raise write_error(out, exc, then) from None
        except Exception as exc:
            cause = os_error_in(exc)
            if cause is None or isinstance(exc, CapError):
                raise
            raise write_error(out, cause, then) from None
        finally:
            remove_tree(work)
    counts.timing["merging"] = time.perf_counter() - t0
    return counts


def finish_recording(folder: Path, out: Path, cfg: SimConfig, seed: int, counts: Counts, *, overwrite: bool,
                     aggregated: bool, shard: Shard | None = None) -> None:
    """Give the finished dataset in the hidden ``folder`` cap_torch's metadata and card, then
    rename it to ``out``.

    ``aggregated``: ``folder`` was made by lerobot's ``aggregate_datasets`` (of chunks or of
    shards), whose statistics are recomputed as one uninterrupted recording writes them
    (:func:`cap_torch.data.exact_stats`, :func:`~cap_torch.sim.merge.renumber_episode_stats`).
    """
    from lerobot.datasets.utils import write_stats

    from cap_torch.data import exact_stats, move_into_place

    if aggregated:
        write_stats(exact_stats(folder), folder)
        renumber_episode_stats(folder)
    info_path = folder / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["cap_torch"] = {
        "affordances": list(schema.AFFORDANCES),
        "categories": list(schema.CATEGORIES),
        "seed": int(seed),
        "config": to_dict(cfg),
        "counts": counts.to_json(),
    }
    if shard is not None:
        info["cap_torch"]["shard"] = shard.to_json(cfg.episodes)
    write_text_atomic(info_path, json.dumps(info, indent=2))
    write_text_atomic(folder / "README.md", dataset_card(out.name, cfg, seed, counts, shard))
    move_into_place(folder, out, overwrite=overwrite)
