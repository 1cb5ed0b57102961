"""Sharded recording: ``record --shard I/N`` parts joined by ``merge`` equal a one-process
recording (frames, labels, statistics, episode metadata, card), read by cap_torch and by plain
lerobot; bad shard specs and bad merge inputs are one line; a killed shard is reported and a
rerun with --resume completes it."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

import cap_torch.sim.merge as merge
import cap_torch.sim.record as rec
from cap_torch.config import load_config
from cap_torch.data import datasets_cache, load_frames
from cap_torch.errors import CapError, run_cli
from cap_torch.sim.__main__ import main as sim_main
from cap_torch.sim.config import SimConfig
from cap_torch.sim.merge import merge_shards
from cap_torch.sim.parts import Shard

REPO = Path(__file__).resolve().parent.parent
SMOKE = ["--episodes=7", "--image_size=32", "--fps=2"]  # the smoke preset, smaller still
CFG = load_config(SimConfig, "sim", "smoke", SMOKE)
SEED = 5
FIELDS = ("images", "state", "action", "affordance", "affordance_mask", "category", "gt_affordance", "gt_category",
          "object_id", "episode")


def _snapshot(*folders: Path) -> dict:
    """Every file under ``folders`` with its size and modification time."""
    return {p: (p.stat().st_size, p.stat().st_mtime_ns) for f in folders for p in sorted(f.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """The one-process recording ``one/ds`` and the two shards of the same recipe and seed."""
    base = tmp_path_factory.mktemp("shards")
    rec.record(CFG, base / "one" / "ds", seed=SEED, workers=1, progress=False)
    shards = [base / f"part{i}" for i in (1, 2)]
    for i, path in enumerate(shards, 1):  # part 2 through the simulation worker processes
        rec.record(CFG, path, seed=SEED, workers=i, progress=False, shard=Shard(i, 2))
    return base, base / "one" / "ds", shards


@pytest.fixture(scope="module")
def merged(recorded):
    base, one, shards = recorded
    before = _snapshot(*shards)
    out = base / "merged" / "ds"  # the reference's folder name: the card names the folder
    (base / "merged").mkdir()
    counts = merge_shards(out, list(reversed(shards)))  # any order: parts go in episode order
    assert _snapshot(*shards) == before  # the shards are only read
    assert sorted(p.name for p in (base / "merged").iterdir()) == ["ds"]  # no work folder, no lock
    return out, counts


def _info(root: Path) -> dict:
    info = json.loads((root / "meta" / "info.json").read_text())
    info["cap_torch"]["counts"].pop("timing")
    return info


def _episodes(root: Path):
    return pq.read_table(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")


@pytest.mark.parametrize(
    ("total", "count", "want"),
    [
        (7, 2, [range(0, 3), range(3, 7)]),
        (14, 3, [range(0, 4), range(4, 9), range(9, 14)]),
        (5, 5, [range(i, i + 1) for i in range(5)]),
        (287, 1, [range(0, 287)]),
    ],
)
def test_parts_are_contiguous_disjoint_and_cover_the_recipe(total, count, want):
    assert [Shard(i, count).episodes(total) for i in range(1, count + 1)] == want


@pytest.mark.slow
def test_shards_record_their_part_with_the_recipe_numbers(recorded):
    _, one, shards = recorded
    full = load_frames(one)
    for i, path in enumerate(shards, 1):
        part = load_frames(path)
        episodes = Shard(i, 2).episodes(CFG.episodes)
        assert part.episode.max() + 1 == len(episodes)  # lerobot numbers a shard's episodes from 0
        sel = np.isin(full.object_id, list(episodes))  # the simulator's object id is the recipe's episode index
        assert np.array_equal(part.images, full.images[sel]) and np.array_equal(part.affordance, full.affordance[sel])
        own = json.loads((path / "meta" / "info.json").read_text())["cap_torch"]
        assert own["shard"] == {"index": i, "count": 2, "episodes": [episodes.start, episodes.stop]}
        assert f"part {i}/2 of the recipe" in (path / "README.md").read_text()


@pytest.mark.slow
def test_merged_shards_equal_the_one_process_recording(recorded, merged):
    _, one, _ = recorded
    out, counts = merged
    a, b = load_frames(one), load_frames(out)
    for name in FIELDS:
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.properties.keys() == b.properties.keys()
    assert all(np.array_equal(a.properties[k], b.properties[k]) for k in a.properties)
    assert _info(one) == _info(out)  # lerobot's fields, cap_torch's recipe, seed and counts
    assert "shard" not in _info(out)["cap_torch"]
    assert (one / "README.md").read_text() == (out / "README.md").read_text()
    assert counts.frames == len(a) and counts.episodes == CFG.episodes
    sa, sb = (json.loads((r / "meta" / "stats.json").read_text()) for r in (one, out))
    assert sa.keys() == sb.keys()
    for key in sa:
        assert sa[key].keys() == sb[key].keys(), key
        for stat in sa[key]:
            np.testing.assert_allclose(sb[key][stat], sa[key][stat], rtol=1e-9, atol=1e-12, err_msg=f"{key}/{stat}")
    # per-episode metadata, statistics of episode_index and index included (lerobot's
    # aggregation leaves those in each shard's numbering)
    ea, eb = _episodes(one), _episodes(out)
    assert ea.column_names == eb.column_names
    for name in ea.column_names:
        assert ea.column(name).to_pylist() == eb.column(name).to_pylist(), name
    assert eb.column("stats/episode_index/max").to_pylist()[-1] == [CFG.episodes - 1]
    # the frames table lerobot reads: the same rows, schema and features (the writer's
    # metadata also holds its datasets cache fingerprint, which names no content)
    da, db = (pq.read_table(r / "data" / "chunk-000" / "file-000.parquet") for r in (one, out))
    assert da.equals(db)
    hf = [json.loads(t.schema.metadata[b"huggingface"])["info"] for t in (da, db)]
    assert hf[0] == hf[1] and "observation.images.front" in hf[0]["features"]


@pytest.mark.slow
def test_merged_shards_read_the_same_through_plain_lerobot(recorded, merged, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    _, one, _ = recorded
    out, _ = merged
    with datasets_cache(tmp_path / "cache"):
        a, b = LeRobotDataset("cap_torch/ds", root=one), LeRobotDataset("cap_torch/ds", root=out)
        assert (len(a), a.num_episodes) == (len(b), b.num_episodes) == (len(load_frames(one)), CFG.episodes)
        for i in range(len(a)):
            x, y = a[i], b[i]
            assert x.keys() == y.keys()
            for k in x:
                if hasattr(x[k], "shape"):
                    assert (x[k] == y[k]).all(), (i, k)
                else:
                    assert x[k] == y[k], (i, k)
        for key in a.meta.stats:
            for stat in a.meta.stats[key]:
                np.testing.assert_allclose(b.meta.stats[key][stat], a.meta.stats[key][stat], rtol=1e-9)
        assert a.meta.episodes["dataset_to_index"] == b.meta.episodes["dataset_to_index"]


@pytest.mark.slow
def test_shards_merge_to_the_bytes_of_a_chunked_one_process_recording(tmp_path):
    """A recording of several chunks is itself joined by ``aggregate_datasets``; three shards
    cut elsewhere (episodes 0-1, 2-3, 4-6 against chunks 0-1, 2-3, 4-5, 6) give the same files,
    so :func:`cap_torch.data.dataset_identity` cannot tell them apart."""
    from cap_torch.data import dataset_identity

    cfg = load_config(SimConfig, "sim", "smoke", [*SMOKE, "--chunk_episodes=2"])
    one = tmp_path / "one" / "ds"
    rec.record(cfg, one, seed=SEED, progress=False)
    parts = [tmp_path / f"part{i}" for i in (1, 2, 3)]
    for i, path in enumerate(parts, 1):
        rec.record(cfg, path, seed=SEED, progress=False, shard=Shard(i, 3))
    out = tmp_path / "merged" / "ds"
    merge_shards(out, parts)
    files = sorted(p.relative_to(one) for p in one.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    for f in files:
        if f.as_posix() != "meta/info.json":  # which holds the recorder's timings
            assert (one / f).read_bytes() == (out / f).read_bytes(), f
    assert _info(one) == _info(out)
    assert {k: v for k, v in dataset_identity(one).items() if k != "path"} == {
        k: v for k, v in dataset_identity(out).items() if k != "path"
    }


def _one_line(argv: list[str], capsys) -> str:
    assert run_cli(sim_main, argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


@pytest.mark.parametrize(
    ("spec", "fragment"),
    [
        ("0/2", "must lie in 1..2"),
        ("3/2", "must lie in 1..2"),
        ("a/b", "must be PART/PARTS"),
        ("1/0", "at least 1"),
        ("1", "must be PART/PARTS"),
        ("-1/2", "must be PART/PARTS"),
        ("1/8", "splits 7 episode(s) into 8 parts; use at most 7"),
    ],
)
def test_bad_shard_specs_are_one_line(spec, fragment, tmp_path, capsys):
    out = tmp_path / "x"
    line = _one_line(["record", "--config", "smoke", *SMOKE, "--out", str(out), "--quiet", f"--shard={spec}"], capsys)
    assert fragment in line, line
    assert not any(tmp_path.iterdir())  # refused before any folder was made


def test_bad_shard_spec_from_the_command_line(tmp_path):
    res = subprocess.run(
        [sys.executable, "-m", "cap_torch.sim", "record", "--out", str(tmp_path / "x"), "--shard", "3/2"],
        capture_output=True, text=True, cwd=REPO, timeout=120,
    )
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1 and "--shard=3/2: the part must lie in 1..2" in lines[0], res.stderr


@pytest.fixture(scope="module")
def strays(recorded):
    """Shards that do not belong with ``recorded``'s: another seed, image size and split."""
    base, _, _ = recorded
    out = {
        "seed": base / "seed" / "part2",
        "size": base / "size" / "part2",
        "split": base / "split" / "part1",
    }
    rec.record(CFG, out["seed"], seed=SEED + 1, progress=False, shard=Shard(2, 2))
    rec.record(load_config(SimConfig, "sim", "smoke", [*SMOKE, "--image_size=16"]), out["size"], seed=SEED, progress=False,
               shard=Shard(2, 2))
    rec.record(CFG, out["split"], seed=SEED, progress=False, shard=Shard(1, 3))
    copy = base / "copy" / "part1"
    shutil.copytree(base / "part1", copy)
    out["copy"] = copy
    return out


@pytest.mark.slow
def test_bad_merge_inputs_are_one_line_and_leave_nothing(recorded, strays, tmp_path, capsys):
    base, one, (p1, p2) = recorded
    before = _snapshot(base)
    out = tmp_path / "out"
    cases = [
        ([p1], f"part 2/2 (episodes 3..6) is missing; record it with `python -m cap_torch.sim record --shard 2/2 --seed {SEED}"),
        ([p1, p1, p2], "both part 1/2 (episodes 0..2), the same folder twice; pass each part once"),
        ([p1, strays["copy"], p2], "two recordings of one part"),
        ([p1, strays["seed"]], f"--seed {SEED + 1} but shard {p1} with --seed {SEED}"),
        ([p1, strays["size"]], "has image size 16 but shard"),
        ([p1, strays["split"], p2], "pass the parts of one split (all --shard I/2)"),
        ([p1, one], "is a whole recording, not a shard"),
        ([p1, tmp_path / "nowhere"], "does not exist; record it with"),
    ]
    for shards, fragment in cases:
        line = _one_line(["merge", str(out), *map(str, shards)], capsys)
        assert fragment in line, line
        assert not any(tmp_path.iterdir()), line  # no OUT, no work folder, no lock file
    line = _one_line(["merge", str(p1), str(p1), str(p2)], capsys)
    assert "overlaps shard" in line
    line = _one_line(["merge", str(one), str(p1), str(p2)], capsys)
    assert "already exists; choose another OUT, or pass --overwrite" in line
    assert _snapshot(base) == before


@contextlib.contextmanager
def _small_disk(where: Path, size: str):
    """A tmpfs of ``size`` at ``where`` (skips where mounting is refused)."""
    where.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs for the full-disk case: {res.stderr.strip() or 'mount refused'}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


@pytest.mark.slow
def test_a_merge_onto_a_full_disk_is_one_line_and_leaves_nothing(recorded, tmp_path):
    _, _, shards = recorded
    with _small_disk(tmp_path / "disk", "400k") as disk:  # less than the merge needs
        with pytest.raises(CapError, match=r"could not write .*the disk is full \(.* free\); nothing at .* was changed") as err:
            merge_shards(disk / "ds", shards)
        assert "\n" not in str(err.value)
        assert list(disk.iterdir()) == []  # no OUT, no .ds.merging, no lock


@pytest.mark.slow
def test_a_failed_merge_leaves_nothing(recorded, tmp_path, monkeypatch):
    _, _, shards = recorded

    def disk_full(root):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(merge, "renumber_episode_stats", disk_full)  # after lerobot has written everything
    with pytest.raises(CapError, match=r"the disk is full .*nothing at .* was changed; free some space and merge again"):
        merge_shards(tmp_path / "ds", shards)
    assert not any(tmp_path.iterdir())


@pytest.mark.slow
def test_a_killed_shard_is_reported_and_resume_completes_it(recorded, tmp_path, capsys):
    """Merging while part 2 records says so; after kill -9 merge names it and the fix; the
    rerun with --resume finishes it and the merge equals the one-process recording."""
    _, one, _ = recorded
    chunked = [*SMOKE, "--chunk_episodes=1"]  # part 2 is four one-episode chunks
    cfg = load_config(SimConfig, "sim", "smoke", chunked)
    p1, p2 = tmp_path / "part1", tmp_path / "part2"
    rec.record(cfg, p1, seed=SEED, progress=False, shard=Shard(1, 2))
    cmd = [sys.executable, "-m", "cap_torch.sim", "record", "--config", "smoke", *chunked, "--seed", str(SEED),
           "--shard", "2/2", "--out", str(p2), "--quiet"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    first = tmp_path / ".part2.chunks" / "chunk_00000" / "meta" / "info.json"
    deadline = time.monotonic() + 120
    while not first.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    try:
        line = _one_line(["merge", str(tmp_path / "ds"), str(p1), str(p2)], capsys)  # 3 of its 4 chunks to go
        assert f"shard {p2} is still being recorded (process {proc.pid}); wait for it to finish" in line
    finally:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not p2.exists(), "the shard finished before it could be killed"
    line = _one_line(["merge", str(tmp_path / "ds"), str(p1), str(p2)], capsys)
    assert f"shard {p2} (part 2/2, episodes 3..6) is unfinished: its recording stopped after" in line
    assert f"of 4 chunk(s); finish it with `python -m cap_torch.sim record --shard 2/2 --seed {SEED} --out {p2} --resume`" in line
    assert not (tmp_path / "ds").exists()
    with pytest.raises(CapError, match="another seed, config or shard"):
        rec.record(cfg, p2, seed=SEED, progress=False, shard=Shard(1, 2), resume=True)
    rec.record(cfg, p2, seed=SEED, progress=False, shard=Shard(2, 2), resume=True)
    out = tmp_path / "ds"
    assert run_cli(sim_main, ["merge", str(out), str(p2), str(p1)]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].startswith(f"wrote {out} from 2 shards in ") and printed[1].startswith("episodes 7, frames ")
    a, b = load_frames(one), load_frames(out)  # one chunk in one process vs 3 + 4 chunks in two shards
    for name in FIELDS:
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    sa, sb = (json.loads((r / "meta" / "stats.json").read_text()) for r in (one, out))
    for key in sa:
        for stat in sa[key]:
            np.testing.assert_allclose(sb[key][stat], sa[key][stat], rtol=1e-9, atol=1e-12, err_msg=f"{key}/{stat}")
    ea, eb = _episodes(one), _episodes(out)
    for name in ea.column_names:
        assert ea.column(name).to_pylist() == eb.column(name).to_pylist(), name
    assert (one / "README.md").read_text() == (out / "README.md").read_text()
