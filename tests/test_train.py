"""train.py end to end on a tiny recorded dataset: smoke preset, resume, bad input."""

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from cap_torch import schema
from cap_torch.data import DatasetWriter
from cap_torch.errors import run_cli
from cap_torch.models.synthetic import synthetic_frames

ROOT = Path(__file__).resolve().parent.parent


def write_dataset(root: Path, frames) -> Path:
    """Record ``frames`` (one episode per object) through the project's LeRobot writer."""
    w = DatasetWriter(root, fps=4, image_size=frames.images.shape[1])
    for obj in np.unique(frames.object_id):
        rows = []
        for i in np.flatnonzero(frames.object_id == obj):
            rows.append({
                schema.IMAGE: frames.images[i],
                schema.STATE: frames.state[i],
                schema.ACTION: frames.action[i],
                schema.AFFORDANCE: frames.affordance[i],
                schema.AFFORDANCE_MASK: frames.affordance_mask[i],
                schema.CATEGORY: frames.category[i],
                schema.GT_AFFORDANCE: frames.gt_affordance[i],
                schema.GT_CATEGORY: frames.gt_category[i],
                schema.GT_OBJECT_ID: frames.object_id[i],
            })
        w.add_episode(rows)
    return w.finalize()


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    frames = synthetic_frames(3, 3, image_size=16, seed=1)  # 63 frames, colour depends on category
    return write_dataset(tmp_path_factory.mktemp("ds") / "tiny", frames)


def run_train(*args, cwd=ROOT):
    return subprocess.run([sys.executable, str(ROOT / "train.py"), *args], capture_output=True, text=True, cwd=cwd, timeout=300)


@pytest.fixture(scope="module")
def train_main():
    spec = importlib.util.spec_from_file_location("train_script", ROOT / "train.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


SERIAL = ("--config", "smoke", "--fit.num_threads=1", "--jobs=1")


@pytest.fixture(scope="session")
def serial_run(tiny_dataset, tmp_path_factory):
    """The smoke preset's three learners trained one after another, with one thread, in this
    process: the reference the worker-process and the pooled runs are compared with (only read)."""
    spec = importlib.util.spec_from_file_location("train_script_serial", ROOT / "train.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path_factory.mktemp("serial")
    threads = torch.get_num_threads()
    try:
        assert run_cli(mod.main, [*SERIAL, f"--dataset={tiny_dataset}", f"--out_dir={out}"]) == 0
    finally:
        torch.set_num_threads(threads)  # fit.num_threads=1 set it for the whole process
    return out / "smoke"


@pytest.fixture
def run_inproc(train_main, capsys):
    """train.py's main through run_cli in this process (no interpreter start-up)."""

    def run(*args):
        rc = run_cli(train_main, list(args))
        captured = capsys.readouterr()
        return SimpleNamespace(returncode=rc, stdout=captured.out, stderr=captured.err)

    return run


@pytest.mark.slow
def test_smoke_preset_trains_all_learners_and_resumes(tiny_dataset, tmp_path):
    out = run_train("--config", "smoke", f"--dataset={tiny_dataset}", f"--out_dir={tmp_path}")
    assert out.returncode == 0, out.stderr
    run = tmp_path / "smoke"
    for sub in ("model", "ca_chain/model", "dp/model"):
        assert (run / sub / "config.json").is_file() and (run / sub / "model.safetensors").is_file()
    assert (run / "checkpoints" / "last" / "training_state.pt").is_file()
    assert list((run / "tb" / "ca_full").glob("events.out.tfevents.*"))
    table = (run / "eval.md").read_text()
    for learner in ("ca_full", "ca_chain", "dp"):
        assert f"| {learner} |" in table and f"| {learner} |" in out.stdout
    first = json.loads((run / "eval.json").read_text())["results"]
    assert first["ca_full"]["test"]["error/average"] >= 0
    assert np.isnan(first["dp"]["test"]["error/category"])
    again = run_train("--config", "smoke", f"--dataset={tiny_dataset}", f"--out_dir={tmp_path}")
    assert again.returncode == 0, again.stderr
    second = json.loads((run / "eval.json").read_text())["results"]
    assert second["ca_full"]["test"] == first["ca_full"]["test"]  # resumed a finished run: same model


def test_missing_dataset_says_how_to_record_one(tmp_path, run_inproc):
    out = run_inproc("--config", "smoke", f"--dataset={tmp_path / 'nope'}", f"--out_dir={tmp_path}")
    assert out.returncode == 2 and out.stderr.startswith("error: no dataset at") and "make dataset" in out.stderr
    assert "Traceback" not in out.stderr and not (tmp_path / "smoke").exists()


def test_dataset_without_expected_features_is_refused(tiny_dataset, tmp_path, run_inproc):
    broken = tmp_path / "broken"
    shutil.copytree(tiny_dataset, broken)
    info = json.loads((broken / "meta" / "info.json").read_text())
    del info["features"][schema.AFFORDANCE]
    (broken / "meta" / "info.json").write_text(json.dumps(info))
    out = run_inproc("--config", "smoke", f"--dataset={broken}", f"--out_dir={tmp_path}")
    assert out.returncode == 2 and "has no feature" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.slow
def test_bad_overrides_and_changed_config_keep_the_run(tiny_dataset, tmp_path, run_inproc):
    out = run_inproc("--config", "smoke", "--model.embed_dimm=3")
    assert out.returncode == 2 and "unknown config key" in out.stderr
    out = run_inproc("--config", "smoke", "--learners=ca_full,cnn")
    assert out.returncode == 2 and "learners" in out.stderr
    ok = run_inproc("--config", "smoke", f"--dataset={tiny_dataset}", f"--out_dir={tmp_path}", "--learners=ca_full")
    assert ok.returncode == 0, ok.stderr
    weights = (tmp_path / "smoke" / "model" / "model.safetensors").read_bytes()
    out = run_inproc("--config", "smoke", f"--dataset={tiny_dataset}", f"--out_dir={tmp_path}", "--learners=ca_full", "--model.embed_dim=5")
    assert out.returncode == 2 and "another config" in out.stderr
    out = run_inproc("--config", "smoke", f"--dataset={tiny_dataset}", f"--out_dir={tmp_path}", "--learners=ca_full", "--resume=false")
    assert out.returncode == 2 and "already holds a run" in out.stderr
    assert (tmp_path / "smoke" / "model" / "model.safetensors").read_bytes() == weights


@pytest.mark.slow
def test_learners_in_worker_processes_give_the_models_of_one_process(tiny_dataset, tmp_path, serial_run, run_inproc):
    # each learner's fit is seeded by fit.seed alone; one thread in either case, so the same sums
    args = ["--config", "smoke", f"--dataset={tiny_dataset}", "--fit.num_threads=1"]
    parallel = run_inproc(*args, f"--out_dir={tmp_path / 'parallel'}", "--jobs=2")  # the fits in spawned workers
    assert parallel.returncode == 0, parallel.stderr
    a = json.loads((serial_run / "eval.json").read_text())["results"]
    b = json.loads((tmp_path / "parallel" / "smoke" / "eval.json").read_text())["results"]
    assert list(b) == ["ca_full", "ca_chain", "dp"]  # the config's order, whichever worker finished first
    for learner in a:
        assert b[learner]["test"] == a[learner]["test"]
        assert [h.get("val/error/average") for h in b[learner]["history"]] == [h.get("val/error/average") for h in a[learner]["history"]]
    for sub in ("model", "ca_chain/model", "dp/model"):
        assert (tmp_path / "parallel" / "smoke" / sub / "model.safetensors").read_bytes() == \
            (serial_run / sub / "model.safetensors").read_bytes()
    assert list((tmp_path / "parallel" / "smoke" / "tb" / "dp").glob("events.out.tfevents.*"))


@pytest.mark.slow
def test_fits_on_a_dask_cluster_give_the_models_of_one_process(tiny_dataset, tmp_path, serial_run, run_inproc):
    pytest.importorskip("distributed")
    args = ["--config", "smoke", f"--dataset={tiny_dataset}", "--fit.num_threads=1", "--jobs=2", "--executor=dask"]
    out = run_inproc(*args, f"--out_dir={tmp_path}")  # a local cluster of 2 one-thread workers
    assert out.returncode == 0, out.stderr
    assert "fits (dask)" in out.stderr
    for sub in ("model", "ca_chain/model", "dp/model"):
        assert (tmp_path / "smoke" / sub / "model.safetensors").read_bytes() == (serial_run / sub / "model.safetensors").read_bytes()
    a = json.loads((serial_run / "eval.json").read_text())["results"]
    b = json.loads((tmp_path / "smoke" / "eval.json").read_text())["results"]
    assert list(b) == list(a) and all(b[k]["test"] == a[k]["test"] for k in a)


def test_an_unknown_executor_is_one_line(run_inproc):
    out = run_inproc("--config", "smoke", "--executor=ray")
    assert out.returncode == 2 and "executor='ray' is not an executor; choose local or dask" in out.stderr
    assert "Traceback" not in out.stderr


def test_jobs_out_of_range_is_refused(run_inproc):
    out = run_inproc("--config", "smoke", "--jobs=0")
    assert out.returncode == 2 and "jobs=0 must lie in 1..64" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.slow
def test_a_learner_failing_in_a_worker_ends_in_one_error_line(tiny_dataset, tmp_path):
    out = run_train("--config", "smoke", f"--dataset={tiny_dataset}", f"--out_dir={tmp_path}", "--jobs=3",
                    "--fit.lr=1e30", "--fit.warmup_steps=0")
    assert out.returncode == 2, out.stderr
    assert "error: training diverged at step" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.slow
def test_members_pool_several_fits_of_a_learner_into_one_model(tiny_dataset, tmp_path, serial_run, run_inproc, capsys):
    from cap_torch.models import CAPEnsemble, load_pretrained
    from cap_torch.models.ensemble import calibrate
    from cap_torch.models.frames import frame_tensors
    from cap_torch.models.training import score

    args = ["--config", "smoke", f"--dataset={tiny_dataset}", "--learners=ca_full,dp", "--fit.num_threads=1"]
    pooled = run_inproc(*args, f"--out_dir={tmp_path / 'pooled'}", "--jobs=2", "--members.ca_full=2")
    assert pooled.returncode == 0, pooled.stderr
    run = tmp_path / "pooled" / "smoke"
    assert (run / "model" / "ensemble.json").is_file() and (run / "model" / "model.onnx").is_file()
    # member 0 is the single fit (seed fit.seed; the same whichever other learners train); member 1
    # is seeded fit.seed + 1000
    assert (run / "members" / "member0" / "model" / "model.safetensors").read_bytes() == \
        (serial_run / "model" / "model.safetensors").read_bytes()
    assert json.loads((run / "members" / "member1" / "model" / "config.json").read_text())["fit"]["seed"] == 1000
    assert list((run / "tb" / "ca_full-member1").glob("events.out.tfevents.*"))
    results = json.loads((run / "eval.json").read_text())["results"]
    assert results["ca_full"]["members"] == 2 and len(results["ca_full"]["member_seconds"]) == 2
    assert results["dp"]["members"] == 1 and (run / "dp" / "model" / "model.safetensors").is_file()
    assert "| ca_full (2 fits pooled) |" in (run / "eval.md").read_text() and "| dp |" in pooled.stdout
    # the run's model is the two members pooled and calibrated on the validation split
    sys.path.insert(0, str(ROOT))
    import train as train_script

    cfg, _ = train_script.parse(args[:2] + args[2:] + ["--members.ca_full=2"])
    _, val, test = train_script.load_splits(cfg)
    ens = CAPEnsemble([load_pretrained(run / "members" / f"member{m}" / "model") for m in range(2)]).eval()
    calibrate(ens, frame_tensors(val, ens.config))
    again = score(ens, frame_tensors(test, ens.config))
    assert again == pytest.approx(results["ca_full"]["test"], nan_ok=True)
    assert isinstance(load_pretrained(run / "model"), CAPEnsemble)
    from cap_torch.prediction import main as predict

    rc = run_cli(predict, [str(run / "model"), str(tiny_dataset), "--per-episode", "--limit", "2"])
    pred = capsys.readouterr()
    assert rc == 0 and pred.out.count("episode") == 2, pred.err


@pytest.mark.parametrize("value, message", [
    ("--members.ca_full=0", "members.ca_full='0' must be a whole number of fits in 1..16"),
    ("--members.ca_full=two", "members.ca_full='two' must be a whole number"),
    ("--members.cnn=2", "members.cnn: 'cnn' is not a learner"),
])
def test_bad_members_are_refused_in_one_line(run_inproc, value, message):
    out = run_inproc("--config", "smoke", value)
    assert out.returncode == 2 and message in out.stderr and "Traceback" not in out.stderr
