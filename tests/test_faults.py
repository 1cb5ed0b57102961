"""Faults and bad inputs a new user meets: concurrent writers, stale resumes, full disks,
damaged files, and a fuzz test of the dataset and checkpoint loaders; and (section 7) planted
links, model files and labels whose numbers lie, special files, dying worker processes, nav
recordings and endless runs (the pool and label fuzz tests are in ``test_fuzz_models.py``).

Every case ends in a correct result or one clear ``error:`` line. The kill -9 cases and the
real two-process races are marked ``faults_slow`` and run only when selected
(``pytest -m faults_slow tests/test_faults.py``) or with ``CAP_TORCH_SLOW_FAULTS=1``; the rest
run in every CI run. The full-disk cases mount a small tmpfs and are skipped, with the reason,
where mounting is refused; the same cases also run everywhere with the failing write injected.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import importlib.util
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import traceback
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import cap_torch.sim.record as rec
from cap_torch import schema
from cap_torch.config import from_dict, load_config
from cap_torch.data import (
    DatasetWriter,
    Frames,
    check_dataset_root,
    dataset_identity,
    load_frames,
    move_into_place,
)
from cap_torch.errors import CapError, ConfigError, run_cli
from cap_torch.locks import exclusive, lock_path
from cap_torch.models import JobConfig, ModelConfig, TrainConfig
from cap_torch.models import checkpoint as ckpt
from cap_torch.models.cap_model import CAPModel
from cap_torch.models.synthetic import synthetic_frames
from cap_torch.models.weights import read_metadata
from cap_torch.sim.config import SimConfig

ROOT = Path(__file__).resolve().parent.parent
SIM = SimConfig(episodes=4, chunk_episodes=2, image_size=16, clutter_max=0, fps=2)
TINY_MODEL = ModelConfig(image_size=16, channels=(4, 8), blocks_per_stage=0, embed_dim=4)
#: Mutated inputs per loader in the fuzz tests, and the wall-clock bound on one load.
FUZZ_CASES = 500
FUZZ_SECONDS_PER_INPUT = 10


@pytest.fixture(autouse=True)
def _slow_only_when_selected(request):
    if request.node.get_closest_marker("faults_slow") is None:
        return
    selected = "faults_slow" in (request.config.getoption("markexpr") or "")
    if not selected and os.environ.get("CAP_TORCH_SLOW_FAULTS") != "1":
        pytest.skip("slow fault case: run with -m faults_slow or CAP_TORCH_SLOW_FAULTS=1")


# ---------------------------------------------------------------------------------------------
# helpers


def write_dataset(root: Path, frames: Frames) -> Path:
    """One episode per object, through the project's LeRobot writer."""
    w = DatasetWriter(root, fps=4, image_size=frames.images.shape[1])
    for obj in np.unique(frames.object_id):
        w.add_episode([
            {schema.IMAGE: frames.images[i], schema.STATE: frames.state[i], schema.ACTION: frames.action[i],
             schema.AFFORDANCE: frames.affordance[i], schema.AFFORDANCE_MASK: frames.affordance_mask[i],
             schema.CATEGORY: frames.category[i], schema.GT_AFFORDANCE: frames.gt_affordance[i],
             schema.GT_CATEGORY: frames.gt_category[i], schema.GT_OBJECT_ID: frames.object_id[i]}
            for i in np.flatnonzero(frames.object_id == obj)
        ])
    return w.finalize()


def tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def hidden_siblings(path: Path) -> list[str]:
    return sorted(p.name for p in path.parent.glob(f".{path.name}.*"))


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("ds") / "tiny", synthetic_frames(3, 3, image_size=16, seed=1))


@pytest.fixture(scope="module")
def train_main():
    spec = importlib.util.spec_from_file_location("train_script_faults", ROOT / "train.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


@pytest.fixture
def run_train(train_main, capsys):
    def run(*args):
        rc = run_cli(train_main, list(args))
        out = capsys.readouterr()
        return SimpleNamespace(returncode=rc, stdout=out.out, stderr=out.err)

    return run


def one_error_line(res, *needles) -> str:
    """The one ``error:`` line of ``res``; anything before it may only be progress bars."""
    assert res.returncode == 2, (res.returncode, res.stdout[-2000:], res.stderr[-2000:])
    assert "Traceback" not in res.stderr, res.stderr
    before, sep, line = res.stderr.partition("error: ")
    assert sep, res.stderr
    bars = re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", before)  # several bars move the cursor between them
    assert all("%|" in x for x in re.split(r"[\r\n]", bars) if x.strip()), res.stderr
    line = (sep + line).strip()
    assert "\n" not in line, res.stderr
    for needle in needles:
        assert needle in line, (needle, line)
    return line


TRAIN_FAST = ("--config", "smoke", "--learners=ca_full", "--fit.steps=6", "--fit.eval_every=3", "--fit.checkpoint_every=3")


@contextlib.contextmanager
def small_tmpfs(where: Path, size: str):
    """A tmpfs of ``size`` at ``where``; skips the test (with the reason) where mounting is refused."""
    where.mkdir(parents=True, exist_ok=True)
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs for the full-disk case: {res.stderr.strip() or 'mount refused'}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


def fill_disk(where: Path, leave: int = 0) -> None:
    """Fill the filesystem at ``where`` up to ``leave`` free bytes."""
    free = shutil.disk_usage(where).free - leave
    with contextlib.suppress(OSError), open(where / "filler", "wb") as f:
        while free > 0:
            n = min(free, 1 << 16)
            f.write(b"\0" * n)
            free -= n


# ---------------------------------------------------------------------------------------------
# 1. exclusive writers


def test_lock_names_the_holder_and_dies_with_it(tmp_path):
    folder = tmp_path / "run"
    with exclusive(folder, "writer") as path:
        assert path == lock_path(folder) and path.read_text().strip() == str(os.getpid())
        with pytest.raises(CapError, match=f"in use by process {os.getpid()}"):
            with exclusive(folder, "writer"):
                pass
    with exclusive(folder, "writer"):  # released: free again
        pass
    # a holder killed with -9 leaves no lock behind
    code = f"from cap_torch.locks import exclusive\nwith exclusive({str(folder)!r}, 'w'):\n    print('held', flush=True)\n    input()\n"
    holder = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(CapError, match=f"in use by process {holder.pid}"):
            with exclusive(folder, "writer"):
                pass
    finally:
        holder.kill()
        holder.wait()
    with exclusive(folder, "writer"):
        pass


def test_second_recording_into_one_out_fails_at_once(tmp_path):
    out = tmp_path / "ds"
    with exclusive(out, "recording"):
        t0 = time.perf_counter()
        with pytest.raises(CapError, match=f"{out} is in use by process {os.getpid()}.*another --out"):
            rec.record(SIM, out, seed=0, progress=False)
        assert time.perf_counter() - t0 < 30
    assert not out.exists() and hidden_siblings(out) == []


def test_final_rename_checks_out_again(tmp_path):
    root, work = tmp_path / "ds", tmp_path / ".ds.merging"
    root.mkdir()
    (root / "mine").write_text("seed 0")
    work.mkdir()
    (work / "theirs").write_text("seed 1")
    with pytest.raises(CapError, match="appeared while this recording ran"):
        move_into_place(work, root, overwrite=False)
    assert (root / "mine").read_text() == "seed 0" and not work.exists()
    work.mkdir()
    (work / "theirs").write_text("seed 1")
    move_into_place(work, root, overwrite=True)
    assert [p.name for p in root.iterdir()] == ["theirs"] and hidden_siblings(root) == []


def test_recording_keeps_a_dataset_that_appeared_meanwhile(tmp_path, monkeypatch):
    out = tmp_path / "ds"
    real = rec.record_chunk

    def another_writer_finishes_first(chunk, *args):
        if chunk == 0:
            out.mkdir()
            (out / "theirs").write_text("kept")
        return real(chunk, *args)

    monkeypatch.setattr(rec, "record_chunk", another_writer_finishes_first)
    cfg = SimConfig(episodes=2, chunk_episodes=2, image_size=16, clutter_max=0, fps=2)
    with pytest.raises(CapError, match="appeared while this recording ran"):
        rec.record(cfg, out, seed=0, progress=False)
    assert [p.name for p in out.iterdir()] == ["theirs"]
    assert [n for n in hidden_siblings(out) if n != ".ds.chunks"] == []


def test_second_train_run_with_one_name_fails_at_once(tiny_dataset, tmp_path, run_train):
    with exclusive(tmp_path / "smoke", "train.py run"):
        res = run_train(*TRAIN_FAST, f"--dataset={tiny_dataset}", f"--out_dir={tmp_path}")
    one_error_line(res, f"{tmp_path / 'smoke'} is in use by process {os.getpid()}", "--name")
    assert not (tmp_path / "smoke").exists()


# ---------------------------------------------------------------------------------------------
# 2. resume only the same run


@pytest.mark.slow
def test_resume_refuses_another_dataset_or_split(tiny_dataset, tmp_path, run_train):
    args = (*TRAIN_FAST, f"--out_dir={tmp_path}")
    ok = run_train(*args, f"--dataset={tiny_dataset}")
    assert ok.returncode == 0, ok.stderr
    run = tmp_path / "smoke"
    before = tree_bytes(run)
    assert json.loads((run / "eval.json").read_text())["identity"]["dataset"] == str(tiny_dataset.resolve())
    res = run_train(*args, f"--dataset={tiny_dataset}", "--split_seed=1")
    one_error_line(res, "identity.split_seed: checkpoint has 0, this run 1")
    copy = tmp_path / "copy"
    shutil.copytree(tiny_dataset, copy)
    res = run_train(*args, f"--dataset={copy}")
    one_error_line(res, "identity.dataset: checkpoint has")
    info = json.loads((copy / "meta" / "info.json").read_text())
    info["robot_type"] = "another robot"
    (copy / "meta" / "info.json").write_text(json.dumps(info))
    assert dataset_identity(copy)["sha256"] != dataset_identity(tiny_dataset)["sha256"]
    res = run_train(*args, f"--dataset={tiny_dataset}", "--max_train_frames=10")
    one_error_line(res, "identity.max_train_frames")
    assert tree_bytes(run) == before  # weights, config.json and eval.json untouched


def test_identity_ignores_recorder_timings(tiny_dataset, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(tiny_dataset, copy)
    info = json.loads((copy / "meta" / "info.json").read_text())
    info["cap_torch"]["counts"] = {"timing": {"physics": 1.0}}
    (copy / "meta" / "info.json").write_text(json.dumps(info))
    info["cap_torch"]["counts"] = {"timing": {"physics": 2.0}}
    a = dataset_identity(copy)
    (copy / "meta" / "info.json").write_text(json.dumps(info))
    assert dataset_identity(copy) == a


# ---------------------------------------------------------------------------------------------
# 3. full disks and other write errors


def _enospc(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


def test_checkpoint_write_on_a_full_disk_keeps_the_last_one(tmp_path, monkeypatch):
    model = CAPModel(TINY_MODEL)
    last = tmp_path / "checkpoints" / "last"
    state = {"step": 1, "history": [], "best_score": 1.0}
    ckpt.save_checkpoint(last, model, best_state=model.state_dict(), training_state=state)
    before = tree_bytes(last)
    monkeypatch.setattr(ckpt, "save_file", _enospc)
    with torch.no_grad():
        next(model.parameters()).add_(1.0)
    with pytest.raises(CapError, match=r"could not write .*last: the disk is full \(.* free\).*--resume"):
        ckpt.save_checkpoint(last, model, best_state=model.state_dict(), training_state={**state, "step": 2})
    assert tree_bytes(last) == before and hidden_siblings(last) == []


def test_checkpoint_write_on_a_real_full_disk(tmp_path):
    model = CAPModel(TINY_MODEL)
    with small_tmpfs(tmp_path / "disk", "2m") as disk:
        last = disk / "checkpoints" / "last"
        state = {"step": 1, "history": [], "best_score": 1.0}
        ckpt.save_checkpoint(last, model, best_state=model.state_dict(), training_state=state)
        before = tree_bytes(last)
        fill_disk(disk, leave=4096)
        with pytest.raises(CapError, match="could not write .*: the disk is full .*--resume") as err:
            ckpt.save_checkpoint(last, model, best_state=model.state_dict(), training_state={**state, "step": 2})
        assert "\n" not in str(err.value)
        assert tree_bytes(last) == before and hidden_siblings(last) == []
        model2 = CAPModel(TINY_MODEL)
        _, loaded, _ = ckpt.load_checkpoint(last, model2)
        assert loaded["step"] == 1


def test_recording_on_a_full_disk_is_one_line_and_leaves_no_work_folders(tmp_path):
    with small_tmpfs(tmp_path / "disk", "400k") as disk:
        out = disk / "ds"
        with pytest.raises(CapError, match=r"could not write .*the disk is full \(.* free\)") as err:
            rec.record(SIM, out, seed=0, progress=False)
        msg = str(err.value)
        assert not out.exists()
        left = hidden_siblings(out)
        assert ".ds.merging" not in left and ".ds.lock" not in left
        if ".ds.chunks" in left:  # finished chunks are kept for --resume and named
            assert ".ds.chunks" in msg and "--resume" in msg
            assert not list((disk / ".ds.chunks").glob(".*.partial"))


def test_overwrite_on_a_full_disk_keeps_the_old_dataset(tmp_path):
    cfg = SimConfig(episodes=2, chunk_episodes=1, image_size=16, clutter_max=0, fps=2)
    with small_tmpfs(tmp_path / "disk", "3m") as disk:
        out = disk / "ds"
        rec.record(cfg, out, seed=0, progress=False)
        before = tree_bytes(out)
        fill_disk(disk, leave=64 * 1024)
        with pytest.raises(CapError, match="the disk is full"):
            rec.record(cfg, out, seed=1, progress=False, overwrite=True)
        assert tree_bytes(out) == before
        assert ".ds.merging" not in hidden_siblings(out) and ".ds.old" not in hidden_siblings(out)
        load_frames(out)


def test_text_write_failure_is_one_line(tmp_path, monkeypatch):
    from cap_torch.atomic import write_text_atomic

    target = tmp_path / "eval.json"
    target.write_text("old")
    monkeypatch.setattr("cap_torch.atomic._write_all", _enospc)
    with pytest.raises(CapError, match="could not write .*eval.json: the disk is full"):
        write_text_atomic(target, "new")
    monkeypatch.undo()
    assert target.read_text() == "old" and hidden_siblings(target) == []


def test_stale_work_folders_are_removed_and_a_moved_checkpoint_put_back(tmp_path):
    model = CAPModel(TINY_MODEL)
    last = tmp_path / "last"
    ckpt.save_model(model, last)
    dead = 2**22 + 12345  # above the usual pid_max
    os.replace(last, tmp_path / f".last.old-{dead}")  # killed between the two renames
    (tmp_path / f".last.tmp-{dead}").mkdir()
    (tmp_path / f".last.tmp-{os.getpid() + 0}").mkdir()  # ours: a live writer's, left alone here
    removed = ckpt.recover_folder(last)
    assert [p.name for p in removed] == [f".last.tmp-{dead}"]
    assert CAPModel.from_pretrained(last) is not None  # the moved-aside folder is back
    shutil.rmtree(tmp_path / f".last.tmp-{os.getpid()}")
    (tmp_path / f".last.old-{dead}").mkdir()
    ckpt.save_model(model, last)
    assert hidden_siblings(last) == []


# ---------------------------------------------------------------------------------------------
# 4. validation at every boundary


@pytest.mark.parametrize("override, key", [
    ("--fit.lr=nan", "fit.lr"), ("--fit.weight_decay=nan", "fit.weight_decay"), ("--fit.lr=inf", "fit.lr"),
    ("--model.reg_covar=-inf", "model.reg_covar"), ("--fit.grad_clip=NaN", "fit.grad_clip"),
])
def test_non_finite_float_settings_are_refused(override, key):
    with pytest.raises(ConfigError, match=rf"^{key}=.*finite number"):
        load_config(JobConfig, "train", "smoke", [override])


def test_non_finite_floats_from_toml_and_dicts_are_refused():
    with pytest.raises(ConfigError, match="lr=nan.*finite"):
        from_dict(TrainConfig, {"lr": math.nan})
    with pytest.raises(ConfigError, match="sim.speed=inf"):
        from_dict(SimConfig, {"speed": math.inf}, prefix="sim.")


@pytest.mark.parametrize("override", ["--split_seed=-1", "--fit.seed=-1", f"--fit.seed={2**32}"])
def test_negative_or_huge_seeds_are_refused(override):
    with pytest.raises(ConfigError, match=r"seed=.*a seed must lie in 0\.\.4294967295"):
        load_config(JobConfig, "train", "smoke", [override])


def test_validation_helpers_name_the_section():
    from cap_torch.config import check_finite, check_positive, check_range

    with pytest.raises(ConfigError, match=r"^fit\.lr=-1\.0 must be > 0$"):
        check_positive("fit", "lr", -1.0)
    with pytest.raises(ConfigError, match=r"^fit\.lr=nan must be a finite number$"):
        check_positive("fit", "lr", math.nan)
    with pytest.raises(ConfigError, match=r"^sim\.speed=3 must lie in 0\.05\.\.2 m/s$"):
        check_range("sim", "speed", 3, 0.05, 2, "m/s")
    check_positive("fit", "weight_decay", 0.0, allow_zero=True)
    check_finite("", "x", 1)


def test_record_with_a_negative_seed_is_one_line(tmp_path, capsys):
    from cap_torch.sim.__main__ import main as sim_main

    rc = run_cli(sim_main, ["record", "--out", str(tmp_path / "ds"), "--config", "smoke", "--seed", "-1"])
    res = SimpleNamespace(returncode=rc, stdout="", stderr=capsys.readouterr().err)
    one_error_line(res, "--seed=-1")
    assert not (tmp_path / "ds").exists()


@pytest.mark.parametrize("garbage", [b"\x00\xff\xfe garbage", b"{", b"[1, 2]", b'{"features": 3}', b'{"codebase_version": "v3.0", "fps": "x"}'])
def test_garbage_info_json_names_the_file(tiny_dataset, tmp_path, garbage, run_train):
    broken = tmp_path / "broken"
    shutil.copytree(tiny_dataset, broken)
    (broken / "meta" / "info.json").write_bytes(garbage)
    with pytest.raises(CapError, match=r"meta/info\.json"):
        load_frames(broken)
    res = run_train(*TRAIN_FAST, f"--dataset={broken}", f"--out_dir={tmp_path}")
    one_error_line(res, "meta/info.json")


def test_garbage_stats_json_names_the_file(tiny_dataset, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(tiny_dataset, broken)
    (broken / "meta" / "stats.json").write_text("{not json")
    with pytest.raises(CapError, match=r"meta/stats\.json is not valid JSON"):
        load_frames(broken)


@pytest.mark.parametrize("which", ["data", "meta/episodes", "meta/tasks.parquet"])
def test_truncated_parquet_names_the_file(tiny_dataset, tmp_path, which):
    broken = tmp_path / "broken"
    shutil.copytree(tiny_dataset, broken)
    target = broken / which if which.endswith(".parquet") else sorted((broken / which).glob("*/*.parquet"))[0]
    data = target.read_bytes()
    target.write_bytes(data[: len(data) // 2])
    with pytest.raises(CapError, match=rf"{target} is damaged or truncated"):
        load_frames(broken)


def test_diverging_training_stops_at_once_and_keeps_the_last_good_checkpoint(tiny_dataset, tmp_path, run_train):
    args = ("--config", "smoke", "--learners=ca_full", f"--dataset={tiny_dataset}", f"--out_dir={tmp_path}",
            "--fit.checkpoint_every=1", "--fit.eval_every=1", "--fit.warmup_steps=0", "--fit.grad_clip=0")
    res = run_train(*args, "--fit.lr=1e30")
    line = one_error_line(res, "training diverged at step", "--fit.lr")
    last = tmp_path / "smoke" / "checkpoints" / "last"
    if last.exists():  # a step before the divergence was saved: it holds finite weights
        assert str(last) in line
        model = CAPModel(ckpt.read_config(last)[0])
        best, _, _ = ckpt.load_checkpoint(last, model)
        weights = [n for n, _ in model.named_parameters()]  # buffers such as ood_threshold start at -inf
        assert all(torch.isfinite(best[n]).all() and torch.isfinite(p).all() for n, p in zip(weights, model.parameters()))
    assert not (tmp_path / "smoke" / "model").exists() and not (tmp_path / "smoke" / "eval.json").exists()


def test_huge_config_is_refused_before_the_model_is_built(tmp_path):
    folder = tmp_path / "model"
    CAPModel(TINY_MODEL).save_pretrained(folder)
    meta = json.loads((folder / "config.json").read_text())
    meta["model"]["channels"] = [1 << 16, 1 << 16]  # ~150 GB of weights if allocated
    (folder / "config.json").write_text(json.dumps(meta))
    t0 = time.perf_counter()
    with pytest.raises(CapError, match="does not match its config.json.*other shape"):
        CAPModel.from_pretrained(folder)
    assert time.perf_counter() - t0 < 5


def test_safetensors_header_claiming_more_than_the_file_is_refused(tmp_path):
    folder = tmp_path / "model"
    CAPModel(TINY_MODEL).save_pretrained(folder)
    weights = folder / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[:8] = (len(data) * 4).to_bytes(8, "little")
    weights.write_bytes(bytes(data))
    with pytest.raises(CapError, match="model.safetensors is corrupt or truncated"):
        CAPModel.from_pretrained(folder)


def test_predict_on_a_damaged_checkpoint_is_one_line(tmp_path, capsys):
    from cap_torch.prediction import main as predict_main

    folder = tmp_path / "model"
    CAPModel(TINY_MODEL).save_pretrained(folder)
    (folder / "model.safetensors").write_bytes(b"\x08" + b"\0" * 7 + b"{broken}")
    rc = run_cli(predict_main, [str(folder), str(tmp_path / "x.png")])
    one_error_line(SimpleNamespace(returncode=rc, stdout="", stderr=capsys.readouterr().err), "model.safetensors")
    rc = run_cli(predict_main, [str(folder), str(tmp_path / "x.png"), "--limit", "-1"])
    one_error_line(SimpleNamespace(returncode=rc, stdout="", stderr=capsys.readouterr().err), "--limit=-1")


# ---------------------------------------------------------------------------------------------
# 6. rough edges


def test_missing_dataset_gives_the_exact_command(tmp_path, run_train):
    absent = tmp_path / "absent"
    res = run_train("--config", "smoke", f"--dataset={absent}", f"--out_dir={tmp_path}")
    one_error_line(res, f"`python -m cap_torch.sim record --config smoke --out {absent}`", "--record-missing")
    assert not (tmp_path / "smoke").exists()


def test_unfinished_recording_hint_names_the_chunks_folder(tmp_path):
    (tmp_path / ".ds.chunks").mkdir()
    with pytest.raises(CapError, match=r"no dataset at .*ds \(an unfinished recording; .*--resume: .*\.ds\.chunks\)"):
        check_dataset_root(tmp_path / "ds")


@pytest.fixture(scope="module")
def chunked_recordings(tmp_path_factory):
    """The same four episodes recorded in one chunk and in two, with the ``datasets`` cache
    pointed at a folder that must stay empty."""
    import datasets

    base = tmp_path_factory.mktemp("chunks")
    cache = base / "hf_cache"
    before = datasets.config.HF_DATASETS_CACHE
    datasets.config.HF_DATASETS_CACHE = cache
    try:
        one = base / "one"
        rec.record(SimConfig(episodes=4, chunk_episodes=4, image_size=16, clutter_max=0, fps=2), one, seed=5, progress=False)
        two = base / "two"
        rec.record(SimConfig(episodes=4, chunk_episodes=2, image_size=16, clutter_max=0, fps=2), two, seed=5, progress=False)
        load_frames(two)
    finally:
        datasets.config.HF_DATASETS_CACHE = before
    return one, two, cache


@pytest.mark.slow
def test_statistics_do_not_depend_on_chunking(chunked_recordings):
    one, two, _ = chunked_recordings
    a = json.loads((one / "meta" / "stats.json").read_text())
    b = json.loads((two / "meta" / "stats.json").read_text())
    assert sorted(a) == sorted(b)
    for key in a:
        for stat in a[key]:
            assert np.array_equal(a[key][stat], b[key][stat]), (key, stat)
    assert np.array_equal(np.ravel(b["index"]["max"]), [load_frames(two).episode.size - 1])


def test_recording_and_loading_leave_the_datasets_cache_empty(chunked_recordings):
    one, two, cache = chunked_recordings
    assert not cache.exists() or not any(cache.iterdir())
    assert hidden_siblings(one) == [] and hidden_siblings(two) == []


def test_dataset_card_says_what_validators_will_warn_about(chunked_recordings):
    one, _, _ = chunked_recordings
    card = (one / "README.md").read_text()
    frames = load_frames(one)
    assert "What dataset-quality validators will warn about" in card
    assert f"{len(frames) / 4:.0f} frames per episode on average at 2 Hz" in card
    assert "constant actions" in card and "near-duplicate episodes" in card


def test_setup_script_says_what_it_installs():
    text = (ROOT / "scripts" / "setup.sh").read_text()
    assert "about 4 minutes" in text and "collecting" in text and "install.log" in text


# ---------------------------------------------------------------------------------------------
# 5. fuzz: mutated files give a clear error or a correct result, never a traceback or a hang

_JUNK = [None, -1, 0, 1, 2**63, -(2**63), 1e308, -1e-308, "", "x", "v2.1", [], [0], [-1, 5], {}, {"a": 1}, True, False]


def _mutate_json(data: bytes, rng: np.random.Generator) -> bytes:
    obj = json.loads(data)
    paths: list[list] = []

    def walk(node, path):
        paths.append(path)
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, [*path, k])
        elif isinstance(node, list):
            for i, v in enumerate(node[:8]):
                walk(v, [*path, i])

    walk(obj, [])
    path = paths[int(rng.integers(1, len(paths)))] if len(paths) > 1 else []
    parent = obj
    for p in path[:-1]:
        parent = parent[p]
    if path and isinstance(parent, dict) and rng.random() < 0.25:
        del parent[path[-1]]
    elif path:
        parent[path[-1]] = _JUNK[int(rng.integers(len(_JUNK)))]
    return json.dumps(obj).encode()


def _mutate_bytes(data: bytes, rng: np.random.Generator) -> bytes:
    b = bytearray(data)
    op = int(rng.integers(5))
    if op == 0:  # flip a few bytes
        for i in rng.integers(0, len(b), int(rng.integers(1, 5))):
            b[i] ^= int(rng.integers(1, 256))
    elif op == 1:  # truncate
        b = b[: int(rng.integers(0, len(b)))]
    elif op == 2:  # overwrite a span with noise
        i = int(rng.integers(0, len(b)))
        n = int(rng.integers(1, 64))
        b[i : i + n] = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
    elif op == 3:  # zero a span
        i = int(rng.integers(0, len(b)))
        b[i : i + int(rng.integers(1, 256))] = b"\0" * len(b[i : i + int(rng.integers(1, 256))])
    else:  # the header region, where lengths and offsets live
        for i in rng.integers(0, min(len(b), 256), int(rng.integers(1, 4))):
            b[i] = int(rng.integers(0, 256))
    return bytes(b)


class _Overran(BaseException):
    """A load past its deadline; not an ``Exception``, so no loader's handler can hide the hang."""


@contextlib.contextmanager
def _deadline(seconds: float):
    def hang(signum, frame):
        raise _Overran(f"a load took longer than {seconds} s")

    old = signal.signal(signal.SIGALRM, hang)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _fuzz(folder: Path, files: list[tuple], load, check, seed: int) -> dict[str, int]:
    """Mutate one file of ``folder`` at a time, ``FUZZ_CASES`` times; ``load(folder)`` must
    raise :class:`CapError` or return something ``check`` accepts.

    ``files`` holds ``(name, weight)`` or ``(name, weight, json_share)``: how often a file is
    picked, and for a JSON file how often it is mutated as JSON rather than as bytes (0.6)."""
    rng = np.random.default_rng(seed)
    original = {entry[0]: (folder / entry[0]).read_bytes() for entry in files}
    weights = np.array([entry[1] for entry in files])
    outcome = {"error": 0, "loaded": 0}
    failures: list[str] = []
    for case in range(FUZZ_CASES):
        name, _, *share = files[int(rng.choice(len(files), p=weights / weights.sum()))]
        data = original[name]
        use_json = name.endswith(".json") and rng.random() < (share[0] if share else 0.6)
        (folder / name).write_bytes(_mutate_json(data, rng) if use_json else _mutate_bytes(data, rng))
        try:
            with _deadline(FUZZ_SECONDS_PER_INPUT):
                result = load(folder)
            check(result)
            outcome["loaded"] += 1
        except CapError as exc:
            assert str(exc) and "\n" not in str(exc).strip(), str(exc)
            outcome["error"] += 1
        except (Exception, _Overran):  # noqa: BLE001 - the point of the test: report any other exception
            failures.append(f"case {case}, {name}: {traceback.format_exc(limit=4)}")
        finally:
            (folder / name).write_bytes(data)
    assert not failures, f"{len(failures)} of {FUZZ_CASES} mutated inputs ended in a traceback; first:\n{failures[0]}"
    return outcome


@pytest.mark.slow
def test_fuzz_dataset_loader(tmp_path):
    root = write_dataset(tmp_path / "ds", synthetic_frames(1, 2, image_size=8, seed=3))
    good = load_frames(root)
    data_file = str(sorted(root.glob("data/*/*.parquet"))[0].relative_to(root))
    episodes_file = str(sorted(root.glob("meta/episodes/*/*.parquet"))[0].relative_to(root))
    # A load that passes the file checks opens the dataset through lerobot (about 0.4 s); the
    # mutations favour what the checks must catch, which a JSON mutation of meta/stats.json
    # (read by lerobot only) or of an info.json key outside the feature table never is, and
    # still let about one input in seven through to lerobot.
    files = [("meta/info.json", 4, 0.25), ("meta/stats.json", 1, 0.1), (data_file, 1), (episodes_file, 2), ("meta/tasks.parquet", 2)]

    def check(frames):
        assert isinstance(frames, Frames) and len(frames) == len(good)
        assert frames.images.shape[1:] == good.images.shape[1:] and frames.images.dtype == np.uint8

    t0 = time.perf_counter()
    outcome = _fuzz(root, files, load_frames, check, seed=0)
    seconds = time.perf_counter() - t0
    print(f"dataset loader: {FUZZ_CASES} mutated inputs in {seconds:.1f} s ({outcome})")
    assert outcome["error"] > FUZZ_CASES // 4  # the mutations do reach the checks
    assert outcome["loaded"] > 0  # and some leave a dataset lerobot reads (a hang is caught per input by _deadline)


@pytest.mark.slow
def test_fuzz_checkpoint_loaders(tmp_path):
    model = CAPModel(TINY_MODEL)
    folder = tmp_path / "model"
    model.save_pretrained(folder)
    last = tmp_path / "last"
    ckpt.save_checkpoint(last, model, best_state=model.state_dict(), training_state={"step": 3, "history": [{"step": 3}], "best_score": 0.5})

    def check_model(m):
        assert isinstance(m, CAPModel)

    def load_training(path):
        best, state, meta = ckpt.load_checkpoint(path, CAPModel(TINY_MODEL))
        return best, state

    def check_training(result):
        best, state = result
        assert set(best) == set(model.state_dict())
        assert isinstance(state, dict)

    t0 = time.perf_counter()
    a = _fuzz(folder, [("config.json", 1), ("model.safetensors", 1)], CAPModel.from_pretrained, check_model, seed=1)
    b = _fuzz(last, [("config.json", 1), ("model.safetensors", 1), ("best.safetensors", 1), ("training_state.pt", 1)],
              load_training, check_training, seed=2)
    seconds = time.perf_counter() - t0
    print(f"checkpoint loaders: 2 x {FUZZ_CASES} mutated inputs in {seconds:.1f} s ({a}, {b})")
    assert a["error"] > FUZZ_CASES // 4 and b["error"] > FUZZ_CASES // 4  # a hang is caught per input by _deadline


# ---------------------------------------------------------------------------------------------
# slow: kill -9 at random points, and real two-process races

SLOW_SIM = ["--config", "smoke", "--episodes", "6", "--image-size", "16", "--chunk_episodes=2", "--clutter_max=0", "--quiet"]


def _sim(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "cap_torch.sim", "record", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


@pytest.fixture(scope="module")
def reference_recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "ds"
    p = _sim("--out", str(out), *SLOW_SIM)
    assert p.wait(timeout=300) == 0, p.stderr.read()
    return load_frames(out)


@pytest.mark.faults_slow
@pytest.mark.parametrize("delay", [0.5, 2.0, 4.0, 6.0])
def test_kill_9_during_recording_then_resume_is_identical(request, tmp_path, delay):
    reference = request.getfixturevalue("reference_recording")  # only once the test is selected
    out = tmp_path / "ds"
    p = _sim("--out", str(out), *SLOW_SIM)
    time.sleep(delay)
    p.send_signal(signal.SIGKILL)
    p.wait()
    if not out.exists():
        with pytest.raises(CapError):
            load_frames(out)
        r = _sim("--out", str(out), *SLOW_SIM, "--resume")
        assert r.wait(timeout=300) == 0, r.stderr.read()
    got = load_frames(out)
    for name in ("images", "state", "action", "affordance", "affordance_mask", "category", "gt_affordance", "episode"):
        assert np.array_equal(getattr(got, name), getattr(reference, name)), name
    assert hidden_siblings(out) == []


@pytest.mark.faults_slow
def test_two_recordings_into_one_out_at_once(tmp_path):
    out = tmp_path / "ds"
    first = _sim("--out", str(out), *SLOW_SIM, "--seed", "0")
    deadline = time.time() + 60
    while not lock_path(out).exists() and time.time() < deadline:
        time.sleep(0.05)
    second = _sim("--out", str(out), *SLOW_SIM, "--seed", "1")
    assert second.wait(timeout=60) == 2
    err = second.stderr.read()
    assert f"in use by process {first.pid}" in err and "Traceback" not in err
    assert first.wait(timeout=300) == 0
    assert json.loads((out / "meta" / "info.json").read_text())["cap_torch"]["seed"] == 0


def _train(*args):
    return subprocess.Popen([sys.executable, str(ROOT / "train.py"), *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


@pytest.mark.faults_slow
@pytest.mark.parametrize("delay", [3.0, 6.0, 9.0])
def test_kill_9_during_training_then_resume_is_identical(tiny_dataset, tmp_path, delay):
    args = ["--config", "smoke", "--learners=ca_full", "--fit.checkpoint_every=2", f"--dataset={tiny_dataset}"]
    ref = _train(*args, f"--out_dir={tmp_path / 'ref'}")
    assert ref.wait(timeout=300) == 0, ref.stderr.read()
    p = _train(*args, f"--out_dir={tmp_path / 'killed'}")
    time.sleep(delay)
    p.send_signal(signal.SIGKILL)
    p.wait()
    again = _train(*args, f"--out_dir={tmp_path / 'killed'}")
    assert again.wait(timeout=300) == 0, again.stderr.read()
    a = json.loads((tmp_path / "ref" / "smoke" / "eval.json").read_text())["results"]["ca_full"]["test"]
    b = json.loads((tmp_path / "killed" / "smoke" / "eval.json").read_text())["results"]["ca_full"]["test"]
    assert a == b
    for sub in ("model", "checkpoints/last"):
        assert hidden_siblings(tmp_path / "killed" / "smoke" / sub) == []


def _torchrun_train(*args):
    torchrun = Path(sys.executable).with_name("torchrun")
    return subprocess.Popen([str(torchrun), "--standalone", "--nproc_per_node", "2", str(ROOT / "train.py"), *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _checkpoint_step(last: Path) -> int:
    try:
        return int(torch.load(last / ckpt.STATE_FILE, weights_only=True)["step"])
    except Exception:  # not written yet, or being swapped in
        return 0


@pytest.mark.faults_slow
@pytest.mark.parametrize("kill_after", [2, 60])
def test_kill_9_of_a_torchrun_job_then_resume_is_identical(tiny_dataset, tmp_path, kill_after):
    steps = 200
    args = ["--config", "smoke", "--learners=ca_full", f"--fit.steps={steps}", "--fit.checkpoint_every=2", "--fit.num_threads=1",
            f"--dataset={tiny_dataset}"]
    ref = _torchrun_train(*args, f"--out_dir={tmp_path / 'ref'}")
    assert ref.wait(timeout=600) == 0, ref.stderr.read()
    p = _torchrun_train(*args, f"--out_dir={tmp_path / 'killed'}")
    last = tmp_path / "killed" / "smoke" / "checkpoints" / "last"
    deadline = time.time() + 300
    while _checkpoint_step(last) < kill_after and p.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    import psutil

    job = [psutil.Process(p.pid), *psutil.Process(p.pid).children(recursive=True)]
    for proc in job:  # the launcher and both of its processes (each in its own session), as a scheduler kills a job
        proc.send_signal(signal.SIGKILL)
    psutil.wait_procs(job, timeout=60)
    assert kill_after <= _checkpoint_step(last) < steps
    again = _torchrun_train(*args, f"--out_dir={tmp_path / 'killed'}")
    assert again.wait(timeout=600) == 0, again.stderr.read()
    a = json.loads((tmp_path / "ref" / "smoke" / "eval.json").read_text())["results"]["ca_full"]
    b = json.loads((tmp_path / "killed" / "smoke" / "eval.json").read_text())["results"]["ca_full"]
    assert a["test"] == b["test"]
    assert [h["val/error/average"] for h in a["history"]] == [h["val/error/average"] for h in b["history"]]
    assert (tmp_path / "killed" / "smoke" / "model" / "model.safetensors").read_bytes() == \
        (tmp_path / "ref" / "smoke" / "model" / "model.safetensors").read_bytes()
    for sub in ("model", "checkpoints/last"):
        assert hidden_siblings(tmp_path / "killed" / "smoke" / sub) == []


@pytest.mark.faults_slow
def test_two_train_runs_with_one_name_at_once(tiny_dataset, tmp_path):
    args = ["--config", "smoke", "--learners=ca_full", f"--dataset={tiny_dataset}", f"--out_dir={tmp_path}"]
    first = _train(*args, "--fit.steps=100000")  # still training while the second one starts
    try:
        deadline = time.time() + 120
        while not lock_path(tmp_path / "smoke").exists() and time.time() < deadline:
            time.sleep(0.05)
        second = _train(*args, "--model.embed_dim=5")
        assert second.wait(timeout=120) == 2
        err = second.stderr.read()
        assert f"in use by process {first.pid}" in err and "Traceback" not in err
        assert first.poll() is None  # the first run was not disturbed
    finally:
        first.kill()
        first.wait()
    assert not (tmp_path / "smoke" / "model").exists() and not (tmp_path / "smoke" / "eval.json").exists()


# ---------------------------------------------------------------------------------------------
# 7. planted links, lying model files, label values, dying workers (second round)


def _plant_link(tmp_path: Path, at: Path) -> Path:
    """A file the user keeps, and a link to it planted at ``at``."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes")
    at.parent.mkdir(parents=True, exist_ok=True)
    at.symlink_to(notes)
    return notes


def test_lock_refuses_a_planted_link_a_fifo_or_a_hard_link(tmp_path):
    folder = tmp_path / "runs" / "x"
    notes = _plant_link(tmp_path, lock_path(folder))
    with pytest.raises(CapError, match=r"\.x\.lock is not a lock file this program made.*rm "):
        with exclusive(folder, "writer"):
            pass
    assert notes.read_text() == "my notes" and lock_path(folder).is_symlink()  # neither written nor removed
    lock_path(folder).unlink()
    os.link(notes, lock_path(folder))  # a second name of the user's file
    with pytest.raises(CapError, match="is not a lock file this program made"):
        with exclusive(folder, "writer"):
            pass
    assert notes.read_text() == "my notes"
    lock_path(folder).unlink()
    os.mkfifo(lock_path(folder))
    with _deadline(10), pytest.raises(CapError, match="is not a lock file this program made"):
        with exclusive(folder, "writer"):
            pass
    lock_path(folder).unlink()
    with exclusive(folder, "writer"):  # the stale lock of a killed writer is still taken over
        pass


def test_train_and_record_refuse_a_planted_lock_link(tiny_dataset, tmp_path, run_train):
    notes = _plant_link(tmp_path, tmp_path / "runs" / ".smoke.lock")
    res = run_train(*TRAIN_FAST, f"--dataset={tiny_dataset}", f"--out_dir={tmp_path / 'runs'}")
    one_error_line(res, ".smoke.lock is not a lock file")
    out = tmp_path / "data" / "ds"
    _plant_link(tmp_path / "data", lock_path(out))
    with pytest.raises(CapError, match=r"\.ds\.lock is not a lock file"):
        rec.record(SIM, out, seed=0, progress=False)
    assert notes.read_text() == "my notes" and (tmp_path / "data" / "notes.txt").read_text() == "my notes"
    assert not out.exists()


def test_atomic_text_write_never_writes_through_a_link(tmp_path):
    from cap_torch.atomic import write_text_atomic

    target = tmp_path / "eval.json"
    notes = _plant_link(tmp_path, target.with_name(f".eval.json.{os.getpid()}.tmp"))  # the temporary file's name
    write_text_atomic(target, "{}")
    assert target.read_text() == "{}" and notes.read_text() == "my notes"
    target.unlink()
    target.symlink_to(notes)  # a link at the destination is replaced, not written through
    write_text_atomic(target, "[]")
    assert not target.is_symlink() and target.read_text() == "[]" and notes.read_text() == "my notes"


@pytest.fixture
def pool(tmp_path):
    from cap_torch.models.ensemble import CAPEnsemble

    torch.manual_seed(0)
    return CAPEnsemble([CAPModel(TINY_MODEL), CAPModel(TINY_MODEL)]).save_pretrained(tmp_path / "pool")


def test_pool_refuses_linked_members_and_weights(pool, tmp_path):
    from cap_torch.models import load_pretrained

    other = tmp_path / "other_run_model"
    shutil.copytree(pool / "member1", other)
    shutil.rmtree(pool / "member1")
    (pool / "member1").symlink_to(other)
    with pytest.raises(CapError, match=r"member1 is a link .*other_run_model.*refused"):
        load_pretrained(pool)
    (pool / "member1").unlink()
    shutil.copytree(other, pool / "member1")
    (pool / "member1" / "model.safetensors").unlink()
    (pool / "member1" / "model.safetensors").symlink_to(other / "model.safetensors")
    with pytest.raises(CapError, match=r"member1/model.safetensors is a link"):
        load_pretrained(pool)
    (pool / "member1" / "model.safetensors").unlink()
    shutil.copy(other / "model.safetensors", pool / "member1" / "model.safetensors")
    assert len(load_pretrained(pool).members) == 2


@pytest.mark.parametrize("edit, needle", [
    (lambda m: m.update(category_temperature=0), "category_temperature is missing or malformed (0)"),
    (lambda m: m.update(category_temperature=-1.5), "category_temperature is missing or malformed (-1.5)"),
    (lambda m: m.update(category_temperature=float("nan")), "category_temperature is missing or malformed (nan)"),
    (lambda m: m.update(category_temperature=float("inf")), "category_temperature is missing or malformed (inf)"),
    (lambda m: m.update(category_temperature=True), "category_temperature is missing or malformed (True)"),
    (lambda m: m["affordance_temperature"].__setitem__(1, 0.0), "affordance_temperature[1] is missing or malformed (0.0)"),
    (lambda m: m.update(affordance_temperature=[1.0, 1.0]), "'affordance_temperature' must list 3 numbers"),
    (lambda m: m.update(track_correlation=1.5), "track_correlation is missing or malformed (1.5)"),
    (lambda m: m.update(members=[f"member{i}" for i in range(3000)]), "lists 3000 folders; a pool has at most 64"),
    (lambda m: m.update(members=["member0", "member0"]), "names 'member0' twice"),
    (lambda m: m.update(members=[".."]), "'members' must list"),
    (lambda m: m["model"].update(affordances=m["model"]["affordances"][::-1]), "'model.affordances' is ['supportive'"),
    (lambda m: m.update(format_version=True), "format_version=True"),
])
def test_pool_numbers_that_lie_end_in_one_line(pool, edit, needle):
    from cap_torch.models import load_pretrained

    meta = json.loads((pool / "ensemble.json").read_text())
    edit(meta)
    (pool / "ensemble.json").write_text(json.dumps(meta))
    t0 = time.perf_counter()
    with pytest.raises(CapError) as err:
        load_pretrained(pool)
    assert needle in str(err.value) and "ensemble.json" in str(err.value) and "\n" not in str(err.value)
    assert time.perf_counter() - t0 < 5


def test_pool_description_that_is_huge_or_not_a_file_is_refused(pool):
    from cap_torch.models import load_pretrained

    (pool / "ensemble.json").write_bytes(b" " * (2 << 20))
    with pytest.raises(CapError, match="past the 1048576"):
        load_pretrained(pool)
    (pool / "ensemble.json").unlink()
    os.mkfifo(pool / "ensemble.json")
    with _deadline(10), pytest.raises(CapError, match="is not a regular file"):
        load_pretrained(pool)


def test_config_with_reordered_names_is_refused(tmp_path):
    folder = CAPModel(TINY_MODEL).save_pretrained(tmp_path / "model")
    meta = json.loads((folder / "config.json").read_text())
    for key in ("affordances", "categories"):
        edited = json.loads(json.dumps(meta))
        edited["model"][key] = edited["model"][key][::-1]
        (folder / "config.json").write_text(json.dumps(edited))
        with pytest.raises(CapError, match=rf"config.json: model.{key}=.* but model.safetensors holds the weights of"):
            CAPModel.from_pretrained(folder)
    (folder / "config.json").write_text(json.dumps(meta))
    assert isinstance(CAPModel.from_pretrained(folder), CAPModel)


def _rewrite_weights(folder: Path, change) -> None:
    from safetensors.torch import load_file, save_file

    file = folder / "model.safetensors"
    state = load_file(str(file))
    change(state)
    save_file(state, str(file), metadata=read_metadata(file))


@pytest.mark.parametrize("change, needle", [
    (lambda s: s.update({k: v.round().long() for k, v in s.items() if v.is_floating_point()}), "is stored as int64"),
    (lambda s: s.update({k: v > 0 for k, v in s.items() if v.is_floating_point()}), "is stored as bool"),
    (lambda s: next(v for v in s.values() if v.is_floating_point() and v.numel() > 1).view(-1).__setitem__(0, math.nan),
     "non-finite value(s) (first nan)"),
    (lambda s: s["affordance_temperature"].fill_(-1.0), "'affordance_temperature' holds -1.0, outside (0, inf]"),
    (lambda s: s["track_correlation"].fill_(3.0), "'track_correlation' holds 3.0, outside [0, 1]"),
])
def test_weights_that_are_not_finite_floats_are_refused(tmp_path, change, needle):
    folder = CAPModel(TINY_MODEL).save_pretrained(tmp_path / "model")
    _rewrite_weights(folder, change)
    with pytest.raises(CapError) as err:
        CAPModel.from_pretrained(folder)
    assert needle in str(err.value) and "model.safetensors: tensor '" in str(err.value)


def test_prediction_from_non_finite_weights_is_an_error_and_json_has_no_nan(tmp_path, capsys):
    from cap_torch.prediction import main as predict_main
    from cap_torch.prediction import predict

    model = CAPModel(TINY_MODEL).eval()
    images = np.zeros((2, 16, 16, 3), np.uint8)
    with torch.no_grad():
        model.affordance_temperature.fill_(math.nan)  # in memory: the loader refuses it on disk
    with pytest.raises(CapError, match=r"gave p\(affordance\) = nan for \[0\].*not finite"):
        predict(model, images)
    folder = CAPModel(TINY_MODEL).save_pretrained(tmp_path / "model")
    import cv2

    cv2.imwrite(str(tmp_path / "x.png"), images[0])
    rc = run_cli(predict_main, [str(folder), str(tmp_path / "x.png"), "--json"])
    out = capsys.readouterr().out
    assert rc == 0 and json.loads(out, parse_constant=lambda c: pytest.fail(f"{c} in --json output"))


def test_process_pool_names_a_dead_job_and_its_signal_at_once():
    from cap_torch.process_pool import WorkerDied, run_jobs

    # builtins as jobs: a spawned worker needs nothing imported to run them
    assert sorted(run_jobs(abs, [("a", -1), ("b", -2), ("c", -3)], 2)) == [("a", 1), ("b", 2), ("c", 3)]
    with pytest.raises(ValueError, match="invalid literal"):  # a job's own error is raised here, as in-process
        list(run_jobs(int, [("bad", "x")], 2))
    for target, jobs, init, needle in [
        (signal.raise_signal, [("killed", signal.SIGKILL)], None, "the job killed died with signal SIGKILL"),
        (abs, [("first", -1), ("second", -2)], signal.raise_signal, "died with signal SIGKILL"),  # in start-up
        (os._exit, [("exits", 3)], None, "the job exits died with exit status 3"),
    ]:
        t0 = time.perf_counter()
        with _deadline(60), pytest.raises(WorkerDied) as err:
            list(run_jobs(target, jobs, 2, initializer=init, initargs=(signal.SIGKILL,) if init else ()))
        assert needle in str(err.value) and "\n" not in str(err.value)
        assert time.perf_counter() - t0 < 30


def _spawned_children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError):
            for child in (task / "children").read_text().split():
                with contextlib.suppress(OSError):
                    if b"spawn_main" in Path(f"/proc/{child}/cmdline").read_bytes():
                        out.append(int(child))
    return out


@contextlib.contextmanager
def _kill_a_worker_when(ready, sig=signal.SIGKILL):
    """Kill one of this process's spawned workers with ``sig`` once ``ready()`` holds."""
    import threading

    killed: list[int] = []
    stop = threading.Event()

    def watch():
        while not stop.is_set() and not killed:
            kids = _spawned_children(os.getpid())
            if kids and ready():
                os.kill(kids[0], sig)
                killed.append(kids[0])
            time.sleep(0.05)

    t = threading.Thread(target=watch, daemon=True)
    t.start()
    try:
        yield killed
    finally:
        stop.set()
        t.join()


@pytest.mark.faults_slow
def test_train_worker_killed_with_9_ends_the_job_in_one_line_and_a_rerun_resumes(tiny_dataset, tmp_path, run_train):
    args = ["--config", "smoke", "--learners=ca_full", "--members.ca_full=3", "--jobs=2", "--fit.steps=40",
            "--fit.checkpoint_every=2", "--fit.eval_every=20", f"--dataset={tiny_dataset}", f"--out_dir={tmp_path}"]
    members = tmp_path / "smoke" / "members"
    t0 = time.perf_counter()
    with _deadline(240), _kill_a_worker_when(lambda: any(members.glob("member*/checkpoints/last"))) as killed:
        res = run_train(*args)
    assert killed, "no worker was seen"
    line = one_error_line(res, "died with signal SIGKILL", f"process {killed[0]}", "--resume=true",
                          "`python train.py --config smoke --learners=ca_full")
    assert re.search(r"the fit ca_full member \d died", line), line
    assert time.perf_counter() - t0 < 240
    again = run_train(*args, "--resume=true")
    assert again.returncode == 0, again.stderr[-2000:]
    assert json.loads((tmp_path / "smoke" / "eval.json").read_text())["results"]["ca_full"]["members"] == 3


@pytest.mark.slow
def test_train_jobs_show_each_fit_s_steps(tiny_dataset, tmp_path, run_train):
    res = run_train("--config", "smoke", "--learners=ca_full,dp", "--jobs=2", "--fit.steps=6", "--fit.eval_every=3",
                    f"--dataset={tiny_dataset}", f"--out_dir={tmp_path}")
    assert res.returncode == 0, res.stderr[-2000:]
    for fit in ("ca_full", "dp"):  # a bar per fit with its steps and validation error, drawn by the parent
        assert re.search(rf"{fit}: .*\| *\d/6 \[.*val=", res.stderr), res.stderr[-3000:]


@pytest.mark.parametrize("kind", ["fifo", "dev_zero"])
def test_special_files_among_the_parquet_files_are_refused_not_read(tiny_dataset, tmp_path, kind, run_train):
    ds = tmp_path / "ds"
    shutil.copytree(tiny_dataset, ds)
    planted = sorted(ds.glob("data/*/*.parquet"))[-1].with_name("file-999.parquet")
    os.mkfifo(planted) if kind == "fifo" else planted.symlink_to("/dev/zero")
    with _deadline(20):
        with pytest.raises(CapError, match=r"file-999.parquet is not a regular file"):
            dataset_identity(ds)
        with pytest.raises(CapError, match=r"file-999.parquet is not a regular file"):
            load_frames(ds)
        res = run_train(*TRAIN_FAST, f"--dataset={ds}", f"--out_dir={tmp_path / 'runs'}")
    one_error_line(res, "file-999.parquet is not a regular file")


def _frames_with(**change) -> Frames:
    frames = synthetic_frames(3, 2, image_size=16, seed=1)
    for name, (index, value) in change.items():
        arr = getattr(frames, name).copy()
        arr[index] = value
        frames = dataclasses.replace(frames, **{name: arr})
    return frames


LABEL_CASES = [
    ({"affordance": ((0, 1), 7.0), "affordance_mask": ((0, 1), True)}, "column 'affordance' ('movable') holds 7.0 at frame 0"),
    ({"affordance": ((2, 0), math.nan), "affordance_mask": ((2, 0), True)}, "'affordance'"),
    ({"category": (1, 99)}, "column 'category' holds 99 at frame 1, outside -1..6"),
    ({"category": (1, -5)}, "column 'category' holds -5 at frame 1"),
    ({"gt_category": (0, 7)}, "column 'gt.category' holds 7 at frame 0"),
    ({"gt_affordance": ((3, 2), math.nan)}, "column 'gt.affordance' ('supportive') holds nan at frame 3"),
]


@pytest.mark.parametrize("change, needle", LABEL_CASES)
def test_label_values_out_of_their_domain_are_one_line(change, needle):
    from cap_torch.models.frames import frame_tensors

    frames = _frames_with(**change)
    with pytest.raises(CapError) as err:
        frame_tensors(frames, ModelConfig(image_size=16))
    assert needle in str(err.value) or (needle == "'affordance'" and "NaN or infinite observed" in str(err.value)), str(err.value)


@pytest.mark.slow
def test_dataset_with_labels_out_of_their_domain_names_dataset_column_and_value(tmp_path, run_train):
    frames = _frames_with(affordance=((0, 1), 7.0), affordance_mask=((0, 1), True))
    root = write_dataset(tmp_path / "ds7", frames)
    with pytest.raises(CapError, match=rf"dataset at {root}: column 'affordance' \('movable'\) holds 7.0 at frame \d+, but a measured outcome is 0 or 1"):
        load_frames(root)
    res = run_train(*TRAIN_FAST, f"--dataset={root}", f"--out_dir={tmp_path / 'runs'}")
    one_error_line(res, "holds 7.0")
    root = write_dataset(tmp_path / "ds99", _frames_with(category=(1, 99)))
    with pytest.raises(CapError, match=r"column 'category' holds 99 at frame \d+, outside -1..6"):
        load_frames(root)


def _nav(*args, capsys):
    from cap_torch.nav.__main__ import main as nav_main

    rc = run_cli(nav_main, list(args))
    out = capsys.readouterr()
    return SimpleNamespace(returncode=rc, stdout=out.out, stderr=out.err)


def test_nav_recording_into_an_existing_or_held_out_fails_before_the_run(tmp_path, capsys, monkeypatch):
    import cap_torch.nav.loop as loop

    monkeypatch.setattr(loop.Navigator, "run", lambda self, *a: pytest.fail("the run started"))
    out = tmp_path / "nav"
    out.mkdir()
    res = _nav("run", "--config", "smoke", f"--out={out}", "--record=true", capsys=capsys)
    one_error_line(res, f"output folder {out} already exists", "--overwrite=true")
    out.rmdir()
    with exclusive(out, "nav recording"):  # another recording holds it
        res = _nav("run", "--config", "smoke", f"--out={out}", "--record=true", capsys=capsys)
    one_error_line(res, f"{out} is in use by process {os.getpid()}", "another --out")
    (tmp_path / "file").write_text("x")
    res = _nav("run", "--config", "smoke", f"--out={tmp_path / 'file' / 'nav'}", "--record=true", capsys=capsys)
    one_error_line(res, "is a file, not a folder")
    assert not out.exists()


def test_nav_recording_work_folder_is_its_own(tmp_path, monkeypatch):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from cap_torch.nav import record as nav_record

    out = tmp_path / "nav"
    other = tmp_path / ".nav.partial"  # the work folder another writer of the same --out had used
    other.mkdir()
    (other / "theirs").write_text("kept")
    roots = []

    def create(*args, root, **kw):  # stop at the writer's first step: only its folder matters here
        roots.append(Path(root))
        raise CapError("stopped")

    monkeypatch.setattr(LeRobotDataset, "create", create)
    frame = {"rgb": np.zeros((8, 8, 3), np.uint8)}
    with pytest.raises(CapError, match="stopped"):
        nav_record.write_dataset(out, [[frame]], fps=10)
    assert (other / "theirs").read_text() == "kept"
    assert roots == [tmp_path / f".nav.partial-{os.getpid()}"]


@pytest.mark.parametrize("override, needle", [
    ("--robot.max_speed=1e-6", "robot.max_speed=1e-06 m/s gives a run"),
    ("--time_factor=1e9", "time_factor=1000000000.0"),
])
def test_nav_options_that_make_a_run_endless_are_refused(override, needle, capsys):
    t0 = time.perf_counter()
    res = _nav("run", "--config", "smoke", override, capsys=capsys)
    one_error_line(res, needle, "past the 1800 s a run may take")
    assert time.perf_counter() - t0 < 20


def test_long_name_and_out_dir_that_is_a_file_are_one_line(tiny_dataset, tmp_path, run_train):
    res = run_train(*TRAIN_FAST, f"--dataset={tiny_dataset}", f"--out_dir={tmp_path}", "--name=" + "n" * 250)
    one_error_line(res, "--name is 250 bytes long; a run name may have at most 200")
    (tmp_path / "afile").write_text("x")
    for out_dir in (tmp_path / "afile", tmp_path / "afile" / "deeper"):
        res = run_train(*TRAIN_FAST, f"--dataset={tiny_dataset}", f"--out_dir={out_dir}")
        one_error_line(res, f"{tmp_path / 'afile'} is a file, not a folder")
    with pytest.raises(CapError, match=r"too long for its lock file"):  # the lock says so too, for any writer
        with exclusive(tmp_path / ("n" * 250), "writer"):
            pass


def test_predict_resize_hint_works_for_datasets(tiny_dataset, tmp_path, capsys):
    from cap_torch.prediction import main as predict_main

    folder = CAPModel(dataclasses.replace(TINY_MODEL, image_size=8)).save_pretrained(tmp_path / "model8")
    rc = run_cli(predict_main, [str(folder), str(tiny_dataset), "--limit", "2"])
    one_error_line(SimpleNamespace(returncode=rc, stdout="", stderr=capsys.readouterr().err),
                   f"{tiny_dataset} holds 16x16 frames but the model takes 8x8; pass --resize")
    for extra in ([], ["--per-episode"]):  # the hint it gives works, frame by frame and per episode
        rc = run_cli(predict_main, [str(folder), str(tiny_dataset), "--limit", "2", "--resize", "--json", *extra])
        records = json.loads(capsys.readouterr().out)
        assert rc == 0 and len(records) == 2 and all(0 <= p <= 1 for r in records for p in r["affordance_probability"].values())


@pytest.mark.faults_slow
@pytest.mark.parametrize("when", ["start-up", "work"])
def test_experiments_worker_killed_with_9_is_one_line_then_a_rerun_completes(tmp_path, capsys, when):
    from cap_torch.experiments.__main__ import main as experiments_main

    frames = synthetic_frames(4, 5, image_size=16, measured=schema.AFFORDANCES, seed=1)
    root = write_dataset(tmp_path / "ds", frames)
    argv = ["run", "--quick", "--config", "smoke", "--dataset", str(root), "--out", str(tmp_path / "out"),
            "--progress=false", "--seeds=0,1", "--protocol", "small", "--jobs=2"]
    cache = tmp_path / "out" / "cache"
    ready = (lambda: True) if when == "start-up" else (lambda: cache.is_dir() and any(cache.glob("*.json")))
    t0 = time.perf_counter()
    with _deadline(300), _kill_a_worker_when(ready) as killed:
        rc = run_cli(experiments_main, argv)
    err = capsys.readouterr().err
    assert killed and time.perf_counter() - t0 < 300
    line = one_error_line(SimpleNamespace(returncode=rc, stdout="", stderr=err), "died with signal SIGKILL",
                          "run the same command again")
    assert "BrokenProcessPool" not in err and re.search(r"experiments (job seed \d, pipeline \w+|worker starting up)", line), line
    assert run_cli(experiments_main, argv) == 0
    assert "units computed" in capsys.readouterr().out


def test_checkpoint_writer_removes_planted_work_links_and_never_puts_one_in_place(tmp_path):
    notes_dir = tmp_path / "theirs"
    notes_dir.mkdir()
    (notes_dir / "keep.txt").write_text("kept")
    folder = tmp_path / "model"
    (tmp_path / f".model.tmp-{os.getpid()}").symlink_to(notes_dir)  # the writer's own work folder name
    dead = 4_000_000  # no such process
    (tmp_path / f".model.old-{dead}").symlink_to(notes_dir)  # "a killed writer's moved-aside folder"
    assert ckpt.recover_folder(folder) and not folder.exists()  # the link is removed, not put in place
    (tmp_path / f".model.old-{dead}").symlink_to(notes_dir)
    CAPModel(TINY_MODEL).save_pretrained(folder)
    assert (notes_dir / "keep.txt").read_text() == "kept" and sorted(p.name for p in notes_dir.iterdir()) == ["keep.txt"]
    assert not folder.is_symlink() and isinstance(CAPModel.from_pretrained(folder), CAPModel)
    assert hidden_siblings(folder) == []


def test_damaged_experiments_cache_entries_are_computed_again(tmp_path):
    from cap_torch.experiments.cache import Cache

    cache = Cache(tmp_path / "cache")
    cache.put("k", {"error": 0.25})
    assert cache.get("k") == {"error": 0.25}
    for data in (b"\xff\xfe\x00garbage", b"[1, 2]", b"{", b"[" * 100_000, b"null"):
        (tmp_path / "cache" / "k.json").write_bytes(data)
        assert cache.get("k") is None
    (tmp_path / "cache" / "k.json").unlink()
    os.mkfifo(tmp_path / "cache" / "k.json")
    with _deadline(10):
        assert cache.get("k") is None
