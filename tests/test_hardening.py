"""What a damaged or odd input becomes: a correct result or one ``error:`` line, never a traceback,
and nothing already written lost. The decoded-frame cache (rebuilt unless it is the frames),
datasets with no frames, shards that are not the part they claim to be, a leftover ``.OUT.old``,
continuous affordances with no censored (or no exact) test value and labels out of range; the
three fuzzers of tests/fuzzers.py (frame cache, shards and merge, continuous labels), a few inputs
each here and 500 or more in the slow tier (``benchmarks/bench_fuzz.py`` prints their counts)."""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from fuzzers import fuzz_cache, fuzz_labels, fuzz_shards, record_shards
from hardening_inputs import (
    CENSORED,
    MASK,
    VALUE,
    Deadline,
    continuous_dataset,
    corrupt_cache,
    fake_shards,
    label_columns,
    relabel,
)
from test_train import write_dataset

from cap_torch.data import load_frames
from cap_torch.errors import CapError, run_cli
from cap_torch.models import CAPModel, ModelConfig
from cap_torch.models.synthetic import synthetic_frames

TINY = dict(image_size=16, channels=(4, 8), blocks_per_stage=0, embed_dim=3)


def _cli(capsys, module: str, *args):
    """``python -m MODULE ARGS`` in this process: (exit code, stdout, stderr)."""
    from cap_torch.extend.__main__ import main as extend
    from cap_torch.prediction import main as predict
    from cap_torch.sim.__main__ import main as sim

    rc = run_cli({"extend": extend, "predict": predict, "sim": sim}[module], [str(a) for a in args])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _one_line(rc: int, err: str, *words: str) -> None:
    assert rc == 2 and err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    for w in words:
        assert w in err, err


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("tiny") / "ds", synthetic_frames(1, 1, image_size=16, seed=3))


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    torch.manual_seed(0)
    return CAPModel(ModelConfig(**TINY)).save_pretrained(tmp_path_factory.mktemp("model") / "model")


# -- 1. the decoded-frame cache -------------------------------------------------------------------

@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CAP_TORCH_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def _cache_file(cache: Path) -> Path:
    files = [p for p in cache.iterdir() if p.suffix == ".u8"]
    assert len(files) == 1, files
    return files[0]


@pytest.mark.parametrize("kind", ["all 0xFF", "link to another file", "truncated"])
def test_a_damaged_cache_is_rebuilt_not_served(tiny, cache, tmp_path, kind):
    fresh = load_frames(tiny, mapped=False).images
    load_frames(tiny, mapped=True)
    path = _cache_file(cache)
    size = path.stat().st_size
    other = tmp_path / "other.bin"
    other.write_bytes(bytes(range(256)) * (size // 256 + 1))
    with open(other, "r+b") as f:
        f.truncate(size)
    if kind == "all 0xFF":
        path.write_bytes(b"\xff" * size)
    elif kind == "link to another file":
        path.unlink()
        path.symlink_to(other)
    else:
        with open(path, "r+b") as f:
            f.truncate(size // 2)
    frames = load_frames(tiny, mapped=True)
    np.testing.assert_array_equal(np.asarray(frames.images), fresh)
    assert not path.is_symlink() and path.stat().st_size == size
    assert other.read_bytes()[:256] == bytes(range(256))  # the link's target is not written


def _no_failures(tally) -> None:
    assert not tally.failures, "\n".join(tally.failures[:5])


def test_cache_fuzz(tmp_path):
    tally = fuzz_cache(tmp_path, 40, seed=0)
    _no_failures(tally)
    assert tally.total["correct"] == 40 and tally.kinds["none"]["correct"] >= 1


@pytest.mark.slow
def test_cache_fuzz_many(tmp_path):
    _no_failures(fuzz_cache(tmp_path, 600, seed=1))


def test_cache_fuzz_through_load_frames(tiny, cache, tmp_path):
    fresh = load_frames(tiny, mapped=False).images
    rng = np.random.default_rng(2)
    for r in range(4):
        with Deadline(60):
            got = np.asarray(load_frames(tiny, mapped=True).images)
            assert np.array_equal(got, fresh), r
            corrupt_cache(_cache_file(cache), rng, tmp_path)


# -- 2. datasets with no frames -------------------------------------------------------------------

@pytest.fixture(scope="module")
def empty(tiny, tmp_path_factory):
    """``tiny`` with its parquet files emptied and ``meta/info.json`` counting 0 frames."""
    root = tmp_path_factory.mktemp("empty") / "ds"
    shutil.copytree(tiny, root)
    for p in [*(root / "data").glob("*/*.parquet"), *(root / "meta" / "episodes").glob("*/*.parquet")]:
        pq.write_table(pq.read_table(p).slice(0, 0), p)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["total_frames"] = info["total_episodes"] = 0
    (root / "meta" / "info.json").write_text(json.dumps(info))
    return root


@pytest.mark.parametrize("args", [["predict"], ["predict", "--per-episode"], ["extend", "--new-affordance", "magnetic"],
                                  ["extend", "--continuous", "push_force"]])
def test_a_dataset_without_frames_is_one_line(empty, model_dir, tmp_path, capsys, args):
    module, *flags = args
    where = [empty, *flags] if module == "predict" else [*flags, "--dataset", empty, "--out", tmp_path / "out"]
    rc, _, err = _cli(capsys, module, model_dir, *where)
    _one_line(rc, err, str(empty), "no frames", "record")
    assert not (tmp_path / "out").exists()


# -- 3 and 4. merging shards, and --overwrite after a leftover .OUT.old ---------------------------

@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return fake_shards(tmp_path_factory.mktemp("shards"))


def _tree(folder: Path) -> dict:
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _kept(out: Path) -> dict:
    out.mkdir(parents=True)
    (out / "notes.txt").write_text("an earlier dataset")
    return _tree(out)


def test_a_copy_of_part_1_relabelled_as_part_2_is_refused(shards, tmp_path, capsys):
    one, two = shards
    fake = tmp_path / "fake2"
    shutil.copytree(one, fake)
    info = json.loads((fake / "meta" / "info.json").read_text())
    info["cap_torch"]["shard"] = json.loads((two / "meta" / "info.json").read_text())["cap_torch"]["shard"]
    (fake / "meta" / "info.json").write_text(json.dumps(info))
    out = tmp_path / "merged"
    before = _kept(out)
    rc, _, err = _cli(capsys, "sim", "merge", out, one, fake, "--overwrite")
    _one_line(rc, err, str(fake), "part 2/2", "episodes 2..3")
    assert _tree(out) == before and sorted(p.name for p in tmp_path.iterdir()) == ["fake2", "merged"]
    rc, _, err = _cli(capsys, "sim", "merge", out, one, two, "--overwrite")  # the true parts still merge
    assert rc == 0, err
    frames = load_frames(out)
    assert frames.object_id.tolist() == [0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3] and frames.episode.max() == 3


@pytest.mark.parametrize("which", ["data", "meta/episodes"])
def test_a_shard_with_a_truncated_parquet_file_is_one_line(shards, tmp_path, capsys, which):
    one, two = shards
    bad = tmp_path / "part2"
    shutil.copytree(two, bad)
    damaged = sorted((bad / which).glob("*/*.parquet"))[0]
    damaged.write_bytes(damaged.read_bytes()[: damaged.stat().st_size // 2])
    out = tmp_path / "merged"
    before = _kept(out)
    rc, _, err = _cli(capsys, "sim", "merge", out, one, bad, "--overwrite")
    _one_line(rc, err, str(damaged), "truncated")
    assert _tree(out) == before and sorted(p.name for p in tmp_path.iterdir()) == ["merged", "part2"]


@pytest.mark.parametrize("leftover", ["link", "file", "read-only folder"])
def test_a_leftover_old_never_blocks_the_next_overwrite(tmp_path, leftover):
    from cap_torch.data import move_into_place, recover_swap

    root, trash, real = tmp_path / "ds", tmp_path / ".ds.old", tmp_path / "elsewhere"
    real.mkdir()
    (real / "keep").write_text("a dataset the link points to")
    if leftover == "link":
        trash.symlink_to(real)
    elif leftover == "file":
        trash.write_text("x")
    else:
        (trash / "sub").mkdir(parents=True)
        (trash / "sub" / "f").write_text("x")
        (trash / "sub").chmod(0o500)
    root.mkdir()
    for run in range(2):
        work = tmp_path / f".ds.work{run}"
        work.mkdir()
        (work / "run").write_text(str(run))
        recover_swap(root)
        move_into_place(work, root, overwrite=True)
        assert (root / "run").read_text() == str(run) and not os.path.lexists(trash)
    assert (real / "keep").is_file()  # a link is removed, never followed


def test_overwriting_a_linked_out_twice(shards, tmp_path, capsys):
    one, two = shards
    real, out = tmp_path / "real", tmp_path / "merged"
    real.mkdir()
    (real / "keep").write_text("where the link pointed")
    out.symlink_to(real)
    for _ in range(2):
        rc, _, err = _cli(capsys, "sim", "merge", out, one, two, "--overwrite")
        assert rc == 0, err
        assert not os.path.lexists(tmp_path / ".merged.old") and len(load_frames(out)) == 12
    assert (real / "keep").read_text() == "where the link pointed"


def test_a_killed_swap_is_put_back(tmp_path):
    from cap_torch.data import recover_swap

    root, trash = tmp_path / "ds", tmp_path / ".ds.old"
    trash.mkdir()
    (trash / "f").write_text("the previous dataset")
    recover_swap(root)  # killed between the two renames: the previous one goes back
    assert (root / "f").read_text() == "the previous dataset" and not trash.exists()


def _edit_info(root: Path, edit) -> None:
    path = root / "meta" / "info.json"
    info = json.loads(path.read_text())
    edit(info)
    path.write_text(json.dumps(info))


def _edit_stats(root: Path, edit) -> None:
    path = root / "meta" / "stats.json"
    stats = json.loads(path.read_text())
    edit(stats)
    path.write_text(json.dumps(stats))


def _edit_table(root: Path, which: str, edit) -> None:
    from shard_damage import rewrite_table

    rewrite_table(sorted(root.glob(f"{which}/*/*.parquet"))[0] if which != "meta/tasks" else root / "meta" / "tasks.parquet", edit)


def _edit_column(root: Path, which: str, name: str, edit) -> None:
    from shard_damage import set_column

    _edit_table(root, which, lambda t: set_column(t, name, edit(t.column(name).to_pylist())))


def _nudge(values: list) -> list:
    values[1] = [values[1][0] * (1 + 2**-20) + 2**-30, *values[1][1:]]
    return values


def _flip_png(values: list) -> list:
    data = bytearray(values[2]["bytes"])
    data[len(data) // 2] ^= 0x40
    values[2] = {**values[2], "bytes": bytes(data)}
    return values


def _counts(key: str, value):
    def edit(info: dict) -> None:
        counts = info["cap_torch"]["counts"]
        if value is KeyError:
            counts.pop(key)
        else:
            counts[key] = value(counts[key]) if callable(value) else value
    return edit


# Each was a traceback or a merge that succeeded with a wrong result before the fuzz found it:
# (what the second part gets, the words its one line must hold).
SHARD_DAMAGES = {
    "stats.json: a statistic of another shape": (lambda r: _edit_stats(r, lambda s: s["observation.state"].update(mean=1.0)),
                                                ["meta/stats.json", "'observation.state' mean"]),
    "stats.json: a table made a list": (lambda r: _edit_stats(r, lambda s: s.update(action=[1.0])), ["meta/stats.json", "'action'"]),
    "counts: a table made a number": (lambda r: _edit_info(r, _counts("measured", 3)), ["meta/info.json", "measured=3"]),
    "counts: an entry removed": (lambda r: _edit_info(r, _counts("labelled_frames", KeyError)), ["no entry 'labelled_frames'"]),
    "counts: a number the frames contradict": (lambda r: _edit_info(r, _counts("labelled_frames", lambda v: v + 1)),
                                               ["labelled_frames=7", "give 6"]),
    "another robot type": (lambda r: _edit_info(r, lambda i: i.update(robot_type="another_robot")), ["robot_type 'another_robot'"]),
    "the part -1/2": (lambda r: _edit_info(r, lambda i: i["cap_torch"]["shard"].update(index=-1)), ["meta/info.json", "-1/2"]),
    "a task renamed": (lambda r: _edit_column(r, "meta/tasks", "__index_level_0__", lambda v: ["something else"] * len(v)),
                       ["meta/episodes", "tasks="]),
    "an episode's statistic changed": (lambda r: _edit_column(r, "meta/episodes", "stats/observation.state/max", lambda v: [[1.0] * 6] * len(v)),
                                       ["meta/episodes", "statistics of episode 0"]),
    "a timestamp changed": (lambda r: _edit_column(r, "data", "timestamp", lambda v: [v[0], v[1] + 1, *v[2:]]), ["frame 1 has timestamp"]),
    "an index changed": (lambda r: _edit_column(r, "data", "index", lambda v: [v[0], 7, *v[2:]]), ["frame 1 has index 7"]),
    "a frame's state changed by 2**-30": (lambda r: _edit_column(r, "data", "observation.state", _nudge), ["'observation.state'"]),
    "an episode's tiny statistic doubled": (lambda r: _edit_column(r, "meta/episodes", "stats/task_index/q99", lambda v: [[2 * v[0][0]], *v[1:]]),
                                            ["meta/episodes", "'task_index' q99"]),
    "a byte of an image flipped": (lambda r: _edit_column(r, "data", "observation.images.front", _flip_png), ["image of frame 2"]),
    "an episode's length changed": (lambda r: _edit_column(r, "meta/episodes", "length", lambda v: [v[0] + 1, *v[1:]]), ["length=4"]),
}


@pytest.mark.parametrize("damage", sorted(SHARD_DAMAGES))
def test_a_damaged_shard_is_one_line_before_lerobot_runs(shards, tmp_path, capsys, damage):
    one, two = shards
    bad = tmp_path / "part2"
    shutil.copytree(two, bad)
    edit, words = SHARD_DAMAGES[damage]
    edit(bad)
    rc, _, err = _cli(capsys, "sim", "merge", tmp_path / "merged", one, bad)
    _one_line(rc, err, str(bad), *words)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["part2"]


def _edited_copies(shards, tmp_path, edit) -> list:
    """A copy of each shard in ``tmp_path`` with ``edit`` applied to its ``meta/info.json``."""
    copies = []
    for s in shards:
        copies.append(tmp_path / s.name)
        shutil.copytree(s, copies[-1])
        _edit_info(copies[-1], edit)
    return copies


def test_a_recipe_that_is_not_one_names_the_shard(shards, tmp_path, capsys):
    copies = _edited_copies(shards, tmp_path, lambda i: i["cap_torch"]["config"].update(clutter_max=-1))
    rc, _, err = _cli(capsys, "sim", "merge", tmp_path / "merged", *copies)
    _one_line(rc, err, str(copies[0] / "meta" / "info.json"), "sim.clutter_max=-1")


def test_a_robot_type_that_is_not_a_name_is_one_line_even_in_every_part(shards, tmp_path, capsys):
    copies = _edited_copies(shards, tmp_path, lambda i: i.update(robot_type=float("inf")))
    rc, _, err = _cli(capsys, "sim", "merge", tmp_path / "merged", *copies)
    _one_line(rc, err, str(copies[0] / "meta" / "info.json"), "robot_type=inf")


def test_a_frame_column_missing_from_every_part_is_one_line(shards, tmp_path, capsys):
    copies = _edited_copies(shards, tmp_path, lambda i: i["features"].pop("frame_index"))
    rc, _, err = _cli(capsys, "sim", "merge", tmp_path / "merged", *copies)
    _one_line(rc, err, str(copies[0] / "meta" / "info.json"), "'frame_index'")


def test_merge_fuzz(shards, tmp_path):
    tally = fuzz_shards(shards, tmp_path, 20, seed=0)
    _no_failures(tally)
    assert tally.inputs == 20 and tally.total["one line"] > 0


@pytest.mark.slow
def test_merge_fuzz_many(tmp_path):
    """150 inputs from shards recorded by ``python -m cap_torch.sim record --shard I/2`` (about 0.6 s
    each: CI's time; ``benchmarks/bench_fuzz.py`` runs 500 of each fuzzer and prints the counts)."""
    tally = fuzz_shards(record_shards(tmp_path / "recorded"), tmp_path / "fuzz", 150, seed=1)
    _no_failures(tally)
    assert tally.total["correct"] > 0 and tally.total["one line"] > 0


# -- 5. continuous affordances --------------------------------------------------------------------

@pytest.fixture(scope="module")
def measured(tmp_path_factory):
    return continuous_dataset(tmp_path_factory.mktemp("cont") / "ds", "none")


@pytest.mark.parametrize("censored", ["all", "none"])
def test_a_test_split_without_censored_or_exact_values_writes_the_figure_as_absent(tmp_path, model_dir, capsys, censored):
    dataset = continuous_dataset(tmp_path / "ds", censored)
    out = tmp_path / "grown"
    rc, _, err = _cli(capsys, "extend", model_dir, "--continuous", "push_force", "--dataset", dataset, "--out", out)
    assert rc == 0, err
    meta = json.loads((out / "continuous.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in continuous.json"))
    fig = meta["records"][-1]["test"]["regression"]
    assert fig["rmse" if censored == "all" else "censored_above"] is None
    assert fig["censored_frames" if censored == "all" else "frames"] > 0
    card = (out / "README.md").read_text()
    assert "| regression |" in card and not re.search(r"\bnan\b", card, re.I)


@pytest.mark.parametrize("column, value, stored, declared, named", [
    (CENSORED, 0.25, pa.float32(), "bool", "0.25"), (CENSORED, 0.25, pa.float32(), "float32", "0.25"),
    (CENSORED, 2, pa.int64(), "int64", "2"), (MASK, 0.5, pa.float32(), "bool", "0.5"),
    (VALUE, 3e38, pa.float32(), "float32", "3e+38"), (VALUE, -5.0, pa.float32(), "float32", "-5"),
    (VALUE, float("inf"), pa.float32(), "float32", "inf"), (VALUE, float("nan"), pa.float32(), "float32", "nan"),
])
def test_bad_continuous_labels_are_refused_on_read(measured, model_dir, tmp_path, capsys, column, value, stored, declared, named):
    root = tmp_path / "ds"
    shutil.copytree(measured, root)
    values = label_columns(root)[column]
    values[3, 0] = value
    relabel(root, column, values, stored, declared)
    rc, _, err = _cli(capsys, "extend", model_dir, "--continuous", "push_force", "--dataset", root, "--out", tmp_path / "out")
    _one_line(rc, err, column, named, "frame 3")
    assert not (tmp_path / "out").exists()


def test_continuous_label_fuzz(measured, tmp_path):
    tally = fuzz_labels(measured, tmp_path, 40, seed=0)
    _no_failures(tally)
    assert tally.total["correct"] > 0 and tally.total["one line"] > 0


@pytest.mark.slow
def test_continuous_label_fuzz_many(measured, tmp_path):
    _no_failures(fuzz_labels(measured, tmp_path, 500, seed=1))


def test_figures_of_any_censoring_are_strict_json():
    from cap_torch.extend.continuous import card_section, figures

    rng = np.random.default_rng(0)
    for _ in range(60):
        n = int(rng.integers(0, 6))
        value, censored = rng.uniform(0, 60, n), rng.random(n) < rng.random()
        fig = figures(rng.uniform(0, 60, n), value, censored, 6.0)
        text = json.dumps(fig, allow_nan=False)
        assert (fig["rmse"] is None) == (fig["within"] is None) == bool(censored.all())  # no exact value
        assert (fig["censored_above"] is None) == (not censored.any())
        record = {"name": "push_force", "unit": "N", "scale": 60.0, "tolerance": 6.0, "l2": 1e-3, "censored_training_frames": 0,
                  "frames": {"measuring": n, "train": n, "val": 0, "test": n, "objects": n}, "test": {"regression": json.loads(text)}}
        assert not re.search(r"\bnan\b", card_section(record, 1, Path("m"), Path("d"), 0), re.I)


# -- messages: "free some space" only where the disk is full ----------------------------------------

@pytest.mark.parametrize("code, says, fix", [(errno.ENOSPC, "the disk is full (", "free some space and run"),
                                             (errno.EACCES, "Permission denied;", "fix that and run"),
                                             (errno.ENAMETOOLONG, "File name too long;", "fix that and run")])
def test_only_a_full_disk_is_told_to_free_some_space(tmp_path, code, says, fix):
    from cap_torch.atomic import write_error

    exc = OSError(code, os.strerror(code))
    msg = str(write_error(tmp_path / "model", exc, "nothing was replaced; free some space and run the command again"))
    assert says in msg and fix in msg and "\n" not in msg, msg
    assert ("free some space" in msg) == (code == errno.ENOSPC), msg


def test_an_unwritable_folder_is_not_told_to_free_some_space(tmp_path):
    from cap_torch.atomic import write_text_atomic

    if os.geteuid() == 0:
        pytest.skip("root writes into a read-only folder")
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        with pytest.raises(CapError, match=r"Permission denied; fix that and run the command again") as err:
            write_text_atomic(folder / "x.txt", "x")
        assert "free some space" not in str(err.value)
    finally:
        folder.chmod(0o700)
