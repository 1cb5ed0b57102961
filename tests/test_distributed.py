"""Data-parallel training over two gloo processes (:mod:`cap_torch.models.distributed`) against one
process with the same effective batch: weights, BatchNorm statistics, loss terms, resume, files."""

import dataclasses
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch import nn

from cap_torch.data import split_by_object
from cap_torch.errors import CapError, ConfigError
from cap_torch.models import CAPModel, ModelConfig, TrainConfig, fit, training
from cap_torch.models import distributed as dd
from cap_torch.models.checkpoint import STATE_FILE, WEIGHTS_FILE
from cap_torch.models.distributed import GlobalBatchNorm2d, World
from cap_torch.models.frames import frame_tensors
from cap_torch.models.synthetic import synthetic_frames

ROOT = Path(__file__).resolve().parent.parent
# the direct term and the value weights: every loss term divided by a count of labelled frames
MODEL = dict(image_size=16, channels=(8, 16), blocks_per_stage=0, embed_dim=4, direct_weight=1.0)
FIT = dict(steps=6, batch_size=16, warmup_steps=1, eval_every=3, checkpoint_every=2, eval_batch_size=64,
           select_by="last", balance=1.0, ema_decay=0.5, num_threads=1, device="cpu")


def frames():
    """Train / validation frames where shares of a batch hold different numbers of labelled
    frames: some frames have no observed affordance (a category only, or nothing)."""
    f = synthetic_frames(3, 4, image_size=16, seed=0, label_fraction=0.5, measured=("traversable", "movable", "supportive"))
    rng = np.random.default_rng(1)
    mask = f.affordance_mask & (rng.random(f.affordance_mask.shape) < 0.7) & (rng.random((len(f), 1)) < 0.7)
    f = dataclasses.replace(f, affordance_mask=mask, affordance=np.where(mask, f.affordance, -1).astype(np.float32))
    train, val, _ = split_by_object(f, (0.7, 0.3, 0.0), seed=0)
    return train, val


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _entry(rank: int, size: int, port: int, target, args) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=size)
    try:
        target(rank, *args)
    finally:
        dist.destroy_process_group()


def spawn(target, *args, size: int = 2) -> None:
    """``target(rank, *args)`` in ``size`` fresh processes joined in a gloo group."""
    mp.spawn(_entry, args=(size, _free_port(), target, args), nprocs=size, join=True)


def _fit_worker(rank: int, out: Path) -> None:
    train, val = frames()
    model, history = fit(train, val, ModelConfig(**MODEL), TrainConfig(**FIT), progress=False,
                         checkpoint_dir=out / f"rank{rank}" / "checkpoints", log_dir=out / f"rank{rank}" / "tb")
    kinds = sorted({type(m).__name__ for m in model.modules()})
    torch.save({"state": model.state_dict(), "history": history, "kinds": kinds}, out / f"result{rank}.pt")


def _killed_then_resumed_worker(rank: int, out: Path) -> None:
    train, val = frames()
    real, calls = training.update, []

    def dying(*args, **kwargs):  # every rank stops before its 5th update, as a kill of the job would
        calls.append(1)
        if len(calls) == 5:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    training.update = dying
    try:
        fit(train, val, ModelConfig(**MODEL), TrainConfig(**FIT), progress=False, checkpoint_dir=out / "checkpoints")
    except KeyboardInterrupt:
        pass
    training.update = real
    model, history = fit(train, val, ModelConfig(**MODEL), TrainConfig(**FIT), progress=False, checkpoint_dir=out / "checkpoints")
    torch.save({"state": model.state_dict(), "history": history, "calls": len(calls)}, out / f"resumed{rank}.pt")


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    out = tmp_path_factory.mktemp("two")
    spawn(_fit_worker, out)
    return out, [torch.load(out / f"result{r}.pt", weights_only=False) for r in range(2)]


@pytest.fixture(scope="module")
def one():
    train, val = frames()
    model, history = fit(train, val, ModelConfig(**MODEL), TrainConfig(**FIT), progress=False)
    return model.state_dict(), history


def _evaluations(history):
    return [{k: v for k, v in h.items() if "error" in k or k in ("step", "best")} for h in history]


@pytest.mark.slow
def test_two_processes_train_the_weights_of_one_with_the_same_batch(one, two):
    ref, ref_history = one
    out, (r0, r1) = two
    assert r0["state"].keys() == ref.keys()
    for k, v in ref.items():
        torch.testing.assert_close(r0["state"][k], v, rtol=1e-4, atol=1e-5, msg=k)
    # the whole batch's BatchNorm statistics: every running mean and variance, and the step count
    stats = [k for k in ref if "running_" in k or "num_batches_tracked" in k]
    assert len(stats) == 6 and all(torch.equal(r0["state"][k], ref[k]) for k in stats if "num_batches" in k)
    assert all(not torch.allclose(ref[k], torch.ones_like(ref[k])) for k in stats if "running_var" in k)  # they moved
    # every rank holds the same weights: rank 1 returns its last ones, which rank 0 saved at the end
    from safetensors.torch import load_file

    saved = load_file(str(out / "rank0" / "checkpoints" / "last" / WEIGHTS_FILE))
    assert saved.keys() == r1["state"].keys() and all(torch.equal(saved[k], v) for k, v in r1["state"].items())
    # the loss terms of the history are the whole batch's: counts added up exactly, means alike
    assert [h["step"] for h in r0["history"]] == [h["step"] for h in ref_history] == [3, 6]
    assert r1["history"] == []
    for h, g in zip(r0["history"], ref_history):
        assert h["train/n_weak"] == g["train/n_weak"] and h["train/n_strong"] == g["train/n_strong"]
        for k in g:
            if k.startswith("train/") and k != "train/grad_norm":
                assert h[k] == pytest.approx(g[k], rel=1e-4, abs=1e-6, nan_ok=True), k
    # the returned model is plain again: a BatchNorm2d, not the synchronised one
    assert "BatchNorm2d" in r0["kinds"] and "GlobalBatchNorm2d" not in r0["kinds"]


def test_the_shares_hold_different_numbers_of_labelled_frames():
    # what makes a mean over each share's own labelled frames wrong, so the test above can fail
    train, _ = frames()
    data = frame_tensors(train, ModelConfig(**MODEL))
    used = torch.nonzero(data.mask.any(1) | (data.category >= 0)).flatten()
    counts = []
    for step in range(FIT["steps"]):
        idx = used[training.batch_indices(step, len(used), FIT["batch_size"], 0)]
        counts += [int(data.mask[idx[s]].any(1).sum()) for s in (World(0, 2).share(16), World(1, 2).share(16))]
    assert len(set(counts[0::2]) | set(counts[1::2])) > 1 and counts[0::2] != counts[1::2]


@pytest.mark.slow
def test_only_rank_0_writes_files_and_its_checkpoint_loads_into_a_plain_model(two):
    out, (r0, _) = two
    assert not (out / "rank1").exists()
    last = out / "rank0" / "checkpoints" / "last"
    assert (last / STATE_FILE).is_file() and list((out / "rank0" / "tb").glob("events.out.tfevents.*"))
    loaded = CAPModel.from_pretrained(last)
    state = torch.load(last / STATE_FILE, weights_only=True)
    assert state["step"] == FIT["steps"] and "ema" in state
    assert all(type(m) is nn.BatchNorm2d for m in loaded.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm))


@pytest.mark.slow
def test_a_killed_two_process_run_resumes_to_the_uninterrupted_one(two, tmp_path):
    _, (r0, _) = two
    spawn(_killed_then_resumed_worker, tmp_path)
    got = torch.load(tmp_path / "resumed0.pt", weights_only=False)
    assert got["calls"] == 5 and torch.load(tmp_path / "checkpoints" / "last" / STATE_FILE, weights_only=True)["step"] == 6
    for k, v in r0["state"].items():
        assert torch.equal(got["state"][k], v), k
    # the evaluations (the loss terms since the last one are not kept across a resume, as in one process)
    assert _evaluations(got["history"]) == _evaluations(r0["history"])


def _diverging_worker(rank: int, out: Path) -> None:
    train, val = frames()
    real, calls = CAPModel.forward, []

    def poisoned(self, batch, **kw):  # rank 1's loss alone goes NaN at step 3
        calls.append(1)
        loss, info = real(self, batch, **kw)
        return (loss * float("nan") if rank == 1 and len(calls) == 3 else loss), info

    CAPModel.forward = poisoned
    try:
        fit(train, val, ModelConfig(**MODEL), TrainConfig(**FIT), progress=False, checkpoint_dir=out / "checkpoints")
    except CapError as exc:
        (out / f"error{rank}.txt").write_text(str(exc))


@pytest.mark.slow
def test_a_loss_that_goes_nan_on_one_rank_stops_every_rank_at_that_step(tmp_path):
    spawn(_diverging_worker, tmp_path)  # returns: no rank waits for the other in the gradient all-reduce
    for r in range(2):
        assert re.match(r"training diverged at step 3: the loss is nan \(lower --fit\.lr\); the last good checkpoint is kept in ",
                        (tmp_path / f"error{r}.txt").read_text())
    assert torch.load(tmp_path / "checkpoints" / "last" / STATE_FILE, weights_only=True)["step"] == 2


def _batchnorm_worker(rank: int, out: Path) -> None:
    x, up, weight, bias = _bn_inputs()
    bn = GlobalBatchNorm2d(3, momentum=0.3)
    with torch.no_grad():
        bn.weight.copy_(weight)
        bn.bias.copy_(bias)
    share = World(rank, 2).share(len(x))
    xs = x[share].clone().contiguous(memory_format=torch.channels_last).requires_grad_()
    bn(xs * 0.5)  # a first step moves the running statistics
    y = bn(xs)
    (y * up[share]).sum().backward()
    grads = torch.stack([bn.weight.grad, bn.bias.grad])
    dist.all_reduce(grads)  # the gradient of the sum of every rank's loss
    bn.eval()
    torch.save({"y": y.detach(), "grad_x": xs.grad, "grads": grads, "eval": bn(x).detach(),
                "state": bn.state_dict()}, out / f"bn{rank}.pt")


def _bn_inputs():
    g = torch.Generator().manual_seed(0)
    x = 3 * torch.randn(8, 3, 5, 5, generator=g) + torch.tensor([2.0, -1.0, 40.0]).view(1, 3, 1, 1)  # one large mean
    return x, torch.randn(8, 3, 5, 5, generator=g), torch.randn(3, generator=g), torch.randn(3, generator=g)


@pytest.mark.slow
def test_global_batchnorm_is_batchnorm_on_the_whole_batch(tmp_path):
    x, up, weight, bias = _bn_inputs()
    ref = nn.BatchNorm2d(3, momentum=0.3)
    with torch.no_grad():
        ref.weight.copy_(weight)
        ref.bias.copy_(bias)
    xf = x.clone().requires_grad_()
    ref(xf * 0.5)
    y = ref(xf)
    (y * up).sum().backward()
    ref.eval()
    spawn(_batchnorm_worker, tmp_path)
    for r in range(2):
        got = torch.load(tmp_path / f"bn{r}.pt", weights_only=True)
        share = World(r, 2).share(len(x))
        torch.testing.assert_close(got["y"], y[share].detach(), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(got["grad_x"], xf.grad[share], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(got["grads"], torch.stack([ref.weight.grad, ref.bias.grad]), rtol=1e-5, atol=1e-5)
        assert got["state"].keys() == ref.state_dict().keys()
        for k, v in ref.state_dict().items():  # running_var with the unbiased variance, as BatchNorm2d keeps it
            torch.testing.assert_close(got["state"][k], v, rtol=1e-6, atol=1e-6, msg=k)
        torch.testing.assert_close(got["eval"], ref(x).detach(), rtol=1e-5, atol=1e-5)


def test_a_batch_that_does_not_split_over_the_ranks_is_one_clear_error(monkeypatch):
    with pytest.raises(ConfigError, match=r"^fit\.batch_size=15 does not split over the 2 processes of this launch \(WORLD_SIZE=2\); "
                                          r"pass --fit\.batch_size=14 or 16, a multiple of 2"):
        dd.check_batch(15, World(0, 2))
    with pytest.raises(ConfigError, match=r"^the batch of all 7 labelled training frames does not split over the 2 processes.*"
                                          r"--fit\.batch_size=6, a multiple of 2"):
        dd.check_batch(7, World(1, 2), frames=7)
    dd.check_batch(16, World(0, 2))
    dd.check_batch(15, World())
    # fit refuses it before any collective operation
    monkeypatch.setattr(dd, "current", lambda: World(0, 2))
    train, val = frames()
    with pytest.raises(ConfigError, match=r"fit\.batch_size=15 does not split"):
        fit(train, val, ModelConfig(**MODEL), TrainConfig(**{**FIT, "batch_size": 15}), progress=False)


def test_a_launch_without_a_rendezvous_address_is_one_line(monkeypatch):
    for k in ("MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "0")
    with pytest.raises(CapError, match=r"WORLD_SIZE=2 but MASTER_ADDR and MASTER_PORT not set; start the processes with torchrun"):
        with dd.launched("cpu"):
            pass
    monkeypatch.setenv("WORLD_SIZE", "two")
    with pytest.raises(CapError, match=r"WORLD_SIZE='two' is not a whole number"):
        with dd.launched("cpu"):
            pass


@pytest.mark.slow
def test_train_py_under_torchrun_writes_one_run_from_rank_0(tmp_path):
    from synthetic_dataset import record_synthetic_dataset

    from cap_torch.models import load_pretrained

    ds = record_synthetic_dataset(tmp_path / "ds", objects_per_category=2, frames_per_object=4, size=16)
    torchrun = Path(sys.executable).with_name("torchrun")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run([str(torchrun), "--standalone", "--nproc_per_node", "2", str(ROOT / "train.py"), "--config", "smoke",
                          f"--dataset={ds}", f"--out_dir={tmp_path / 'runs'}", "--learners=ca_full,dp", "--fit.steps=4",
                          "--fit.num_threads=1", "--jobs=2"], capture_output=True, text=True, cwd=ROOT, timeout=300, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stderr.count("note: jobs=2, executor=local is set to jobs=1, executor=local") == 1 and out.stdout.count("dataset ") == 1
    run = tmp_path / "runs" / "smoke"
    results = __import__("json").loads((run / "eval.json").read_text())["results"]
    assert list(results) == ["ca_full", "dp"] and results["ca_full"]["history"][-1]["step"] == 4
    assert isinstance(load_pretrained(run / "model"), CAPModel) and (run / "dp" / "model" / "model.onnx").is_file()


def _settings_worker(rank: int, out: Path) -> None:
    import train

    argv = ["--config", "smoke", f"--fit.lr={0.01 if rank == 0 else 0.02}"]
    try:
        World(rank, 2).agree_settings(train.launch_settings(train.parse(argv)[0]))
        (out / f"agreed{rank}.txt").write_text("yes")
    except CapError as exc:
        (out / f"error{rank}.txt").write_text(str(exc))


def test_ranks_started_with_other_settings_are_refused_on_every_rank_before_training(tmp_path):
    spawn(_settings_worker, tmp_path)
    for r in range(2):
        assert not (tmp_path / f"agreed{r}.txt").exists()
        assert (tmp_path / f"error{r}.txt").read_text() == (
            "rank 1 was started with fit.lr=0.02 where rank 0 has 0.01; start every process of the launch with the same command line")
