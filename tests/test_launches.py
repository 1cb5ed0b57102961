"""Launches that cannot do what was asked end in one ``error:`` line, within seconds, and lose
nothing already written: a Dask scheduler that is wrong, malformed or has no workers; an
accelerate launch that starts fewer processes than asked; a FIFO, a folder, a device or a
dangling link where an entry point takes a regular file; a number out of range on every entry
point. A Dask run is quiet and trains the weights of a local run, bit for bit."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import logging
import os
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from hardening_inputs import Deadline
from test_train import write_dataset

from cap_torch import executors
from cap_torch.config import _field_types, _is_dataclass_type, load_config
from cap_torch.errors import CapError, ConfigError, run_cli
from cap_torch.models import CAPModel, ModelConfig
from cap_torch.models import distributed as dd
from cap_torch.models.synthetic import synthetic_frames

ROOT = Path(__file__).resolve().parent.parent


def _train_main():
    spec = importlib.util.spec_from_file_location("train_script_launches", ROOT / "train.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


def _mains() -> dict:
    from cap_torch.classic.__main__ import main as classic
    from cap_torch.experiments.__main__ import main as experiments
    from cap_torch.extend.__main__ import main as extend
    from cap_torch.nav.__main__ import main as nav
    from cap_torch.prediction import main as predict
    from cap_torch.sim.__main__ import main as sim

    return {"train": _train_main(), "classic": classic, "experiments": experiments, "extend": extend, "nav": nav,
            "predict": predict, "sim": sim}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """What the entry points need to get as far as the option under test: every entry point's
    main, a tiny recorded dataset, a saved model of its image size and one image file."""
    import cv2

    base = tmp_path_factory.mktemp("launches")
    frames = synthetic_frames(3, 3, image_size=16, seed=1)
    dataset = write_dataset(base / "tiny", frames)
    torch.manual_seed(0)
    model = base / "model"
    CAPModel(ModelConfig(image_size=16, channels=(4, 8), blocks_per_stage=0, embed_dim=3)).eval().save_pretrained(model)
    image = base / "frame.png"
    cv2.imwrite(str(image), frames.images[0][..., ::-1])
    return SimpleNamespace(base=base, dataset=dataset, model=model, image=image, main=_mains())


def call(main, argv, seconds: int = 60) -> SimpleNamespace:
    """``run_cli(main, argv)`` in this process under a deadline (a read that blocks on a FIFO
    fails the test instead of hanging it): exit status and stderr. argparse's own exit is
    its status; an exception that escapes is the test's failure."""
    err, out = io.StringIO(), io.StringIO()
    with Deadline(seconds), contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            rc = run_cli(main, argv)
        except SystemExit as exc:
            rc = exc.code
    return SimpleNamespace(returncode=rc, stderr=err.getvalue(), stdout=out.getvalue())


def assert_one_error_line(res, *needles: str) -> str:
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.returncode not in (0, None), (res.returncode, res.stderr)
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def within(seconds: float, fn):
    """``fn()``'s exception (or None) from a thread given ``seconds``; a call still running
    then fails the test (it is left in its daemon thread)."""
    box: list = []

    def go():
        try:
            fn()
            box.append(None)
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            box.append(exc)

    t = threading.Thread(target=go, daemon=True)
    t.start()
    t.join(seconds)
    if t.is_alive():
        pytest.fail(f"still running after {seconds} s")
    return box[0]


# --- 1. Dask ---------------------------------------------------------------------------------

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _threads(_: object) -> int:
    return torch.get_num_threads()


@pytest.fixture(scope="module")
def dask_modules():
    distributed = pytest.importorskip("distributed")
    import cloudpickle
    import dask

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the Dask workers cannot import this module
    return SimpleNamespace(dask=dask, distributed=distributed)


@pytest.mark.parametrize("address", ["nothing listening", "tcp://::::", "nonsense", ""])
def test_a_bad_scheduler_address_is_one_line_within_seconds(address, dask_modules):
    if address == "nothing listening":
        address = f"tcp://127.0.0.1:{_free_port()}"
    t0 = time.monotonic()
    with dask_modules.dask.config.set({"scheduler-address": address}):
        exc = within(60, lambda: list(executors.run_jobs(abs, [("a", -1)], 1, executor="dask")))
    elapsed = time.monotonic() - t0
    assert isinstance(exc, CapError), repr(exc)
    assert "\n" not in str(exc) and "DASK_SCHEDULER_ADDRESS" in str(exc) and repr(address) in str(exc), str(exc)
    assert elapsed < 15, elapsed


def test_a_scheduler_without_workers_is_one_line_after_a_bounded_wait(dask_modules, monkeypatch):
    distributed, dask = dask_modules.distributed, dask_modules.dask
    monkeypatch.setattr(executors, "WORKER_WAIT_S", 2.0, raising=False)
    with distributed.LocalCluster(n_workers=0, processes=False, protocol="tcp://", host="127.0.0.1", dashboard_address=None,
                                  silence_logs=logging.CRITICAL) as cluster, \
            dask.config.set({"scheduler-address": cluster.scheduler_address}):
        t0 = time.monotonic()
        exc = within(40, lambda: list(executors.run_jobs(abs, [("a", -1)], 1, executor="dask")))
        elapsed = time.monotonic() - t0
    assert isinstance(exc, CapError), repr(exc)
    assert "\n" not in str(exc) and "no worker" in str(exc) and cluster.scheduler_address in str(exc), str(exc)
    assert "dask worker" in str(exc) and elapsed < 15, (str(exc), elapsed)


def test_train_with_an_unreachable_scheduler_is_one_line_and_keeps_the_run(world, dask_modules, tmp_path):
    run = tmp_path / "smoke"
    run.mkdir()
    (run / "kept.txt").write_text("an earlier file")
    address = f"tcp://127.0.0.1:{_free_port()}"
    with dask_modules.dask.config.set({"scheduler-address": address}):
        res = call(world.main["train"], ["--config", "smoke", f"--dataset={world.dataset}", f"--out_dir={tmp_path}",
                                         "--jobs=2", "--executor=dask"], seconds=90)
    assert_one_error_line(res, address, "DASK_SCHEDULER_ADDRESS")
    assert (run / "kept.txt").read_text() == "an earlier file"


def test_a_local_dask_cluster_logs_nothing_below_warning(dask_modules, caplog, monkeypatch):
    # as under train.py, where the root logger has a handler when distributed is imported
    monkeypatch.setattr(logging.getLogger("distributed"), "propagate", True)
    caplog.set_level(logging.DEBUG)
    assert dict(executors.run_jobs(abs, [("a", -1)], 1, executor="dask")) == {"a": 1}
    chatty = [f"{r.name}: {r.getMessage()}" for r in caplog.records
              if r.name.startswith("distributed") and r.levelno < logging.WARNING]
    assert not chatty, chatty[:5]
    assert logging.getLogger("distributed").level == logging.INFO  # given back as it was


def test_distributed_logs_stay_as_dasks_logging_setting_asks(dask_modules):
    logger = logging.getLogger("distributed")
    before = logger.level
    with dask_modules.dask.config.set({"logging": {"distributed": "info"}}), executors._quiet_logs(dask_modules.dask):
        assert logger.level == before  # DASK_LOGGING__DISTRIBUTED=info
    with executors._quiet_logs(dask_modules.dask):
        assert logger.getEffectiveLevel() == logging.WARNING
    assert logger.level == before


def test_a_dask_job_runs_with_the_threads_of_a_local_worker(dask_modules):
    """A local worker is a fresh process with this environment: torch's thread count there is
    what a job on Dask gets, though Dask starts its workers with OMP_NUM_THREADS=1."""
    fresh = subprocess.run([sys.executable, "-c", "import torch; print(torch.get_num_threads())"], capture_output=True,
                           text=True, timeout=300, check=True)
    on_dask = dict(executors.run_jobs(_threads, [("a", None)], 1, executor="dask"))
    assert on_dask == {"a": int(fresh.stdout)}, (on_dask, fresh.stdout)


def test_a_job_of_none_is_a_job():
    """None was the local pool's "exit" to a worker: a job of None ended its worker (exit status 0)."""
    from cap_torch import process_pool

    assert dict(process_pool.run_jobs(bool, [("none", None), ("one", 1)], 1)) == {"none": False, "one": True}


@pytest.mark.slow
def test_the_smoke_preset_on_dask_trains_the_weights_of_the_local_run_bit_for_bit(world, dask_modules, tmp_path):
    """``--jobs=2 --executor=dask`` (a local cluster) against ``--jobs=2``, torch's default
    thread count in both, in processes of their own; the Dask run prints no INFO lines."""
    out = {}
    for name, extra in (("local", ["--jobs=2"]), ("dask", ["--jobs=2", "--executor=dask"])):
        out[name] = subprocess.run([sys.executable, "train.py", "--config", "smoke", f"--dataset={world.dataset}",
                                    f"--out_dir={tmp_path / name}", *extra], cwd=ROOT, capture_output=True, text=True,
                                   timeout=600, env={k: v for k, v in os.environ.items() if k != "DASK_SCHEDULER_ADDRESS"})
        assert out[name].returncode == 0, out[name].stderr[-3000:]
    assert "INFO" not in out["dask"].stderr, [line for line in out["dask"].stderr.splitlines() if "INFO" in line][:5]
    for sub in ("model", "ca_chain/model", "dp/model"):
        a = (tmp_path / "local" / "smoke" / sub / "model.safetensors").read_bytes()
        b = (tmp_path / "dask" / "smoke" / sub / "model.safetensors").read_bytes()
        assert a == b, sub


@pytest.mark.slow
def test_dask_scheduler_address_from_the_environment_is_one_line(world, dask_modules, tmp_path):
    address = f"tcp://127.0.0.1:{_free_port()}"
    res = subprocess.run([sys.executable, "train.py", "--config", "smoke", f"--dataset={world.dataset}", f"--out_dir={tmp_path}",
                          "--jobs=2", "--executor=dask"], cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env={**os.environ, "DASK_SCHEDULER_ADDRESS": address})
    lines = [line for line in res.stderr.splitlines() if line.strip() and "it/s" not in line and "|" not in line]
    assert res.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: ") and address in lines[0], res.stderr


# --- 2. launches of fewer processes than asked -------------------------------------------------

#: What ``accelerate launch --cpu --num_processes 2`` exports to the one process it starts
#: (accelerate.utils.launch.prepare_simple_launcher_cmd_env): no WORLD_SIZE, no RANK.
ACCELERATE_ONE_OF_TWO = {"ACCELERATE_USE_CPU": "True", "ACCELERATE_MIXED_PRECISION": "no", "ACCELERATE_DYNAMO_BACKEND": "NO",
                         "ACCELERATE_DYNAMO_MODE": "default", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "29500",
                         "KMP_BLOCKTIME": "1", "OMP_NUM_THREADS": "1"}
LAUNCH_VARS = ("WORLD_SIZE", "RANK", "LOCAL_RANK", "LOCAL_WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT", "OMPI_COMM_WORLD_SIZE",
               "PMI_SIZE", "MV2_COMM_WORLD_SIZE")


@pytest.fixture
def launch_env(monkeypatch):
    """A clean launch environment; returns a function that sets variables in it."""
    for k in list(os.environ):
        if k in LAUNCH_VARS or k.startswith("ACCELERATE_"):
            monkeypatch.delenv(k)

    def set_env(env: dict, parent: list[str] | None = None) -> None:
        for k, v in env.items():
            monkeypatch.setenv(k, v)
        if parent is not None:
            monkeypatch.setattr(dd, "_launcher_argv", lambda: parent, raising=False)

    return set_env


@pytest.mark.parametrize("asked", [["--num_processes", "2"], ["--num_processes=2"], ["--num-processes", "2"]])
def test_accelerate_starting_one_process_of_two_is_refused(launch_env, asked):
    launch_env(ACCELERATE_ONE_OF_TWO, [sys.executable, "/venv/bin/accelerate", "launch", "--cpu", *asked, "train.py"])
    with pytest.raises(CapError) as err:
        dd.launched_world()
    text = str(err.value)
    assert "\n" not in text and "2 processes" in text and "this one alone" in text and "--multi_gpu" in text, text


def test_accelerate_starting_one_process_of_an_unknown_number_is_refused(launch_env):
    launch_env(ACCELERATE_ONE_OF_TWO, [sys.executable, "-m", "pytest"])  # the asked number is not in sight
    with pytest.raises(CapError, match="several processes.*this one alone.*--multi_gpu"):
        dd.launched_world()


def test_mpi_processes_are_refused(launch_env):
    launch_env({"OMPI_COMM_WORLD_SIZE": "2", "OMPI_COMM_WORLD_RANK": "1"})
    with pytest.raises(CapError, match="OMPI_COMM_WORLD_SIZE=2.*torchrun"):
        dd.launched_world()


@pytest.mark.parametrize("env", [
    {},  # python train.py
    {k: v for k, v in ACCELERATE_ONE_OF_TWO.items() if not k.startswith("MASTER_")},  # accelerate launch of 1 process
    {"WORLD_SIZE": "1", "RANK": "0", "LOCAL_RANK": "0", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "29500"},  # torchrun of 1
    {"OMPI_COMM_WORLD_SIZE": "1"},
], ids=["plain", "accelerate-1", "torchrun-1", "mpirun-1"])
def test_launches_of_one_process_are_one_process(launch_env, env):
    launch_env(env, [sys.executable, "train.py"])
    assert dd.launched_world() == dd.World()


def test_train_under_accelerate_with_one_process_of_two_is_one_line_before_anything(world, launch_env, tmp_path):
    launch_env(ACCELERATE_ONE_OF_TWO, ["accelerate", "launch", "--cpu", "--num_processes", "2", "train.py"])
    res = call(world.main["train"], ["--config", "smoke", f"--dataset={world.dataset}", f"--out_dir={tmp_path / 'out'}"])
    assert_one_error_line(res, "2 processes", "--multi_gpu")
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_a_real_accelerate_launch_of_one_process_of_two_is_refused(world, tmp_path):
    accelerate = Path(sys.executable).with_name("accelerate")
    if not accelerate.exists():
        pytest.skip("accelerate is not installed")
    env = {k: v for k, v in os.environ.items() if k not in LAUNCH_VARS and not k.startswith("ACCELERATE_")}
    res = subprocess.run([str(accelerate), "launch", "-q", "--cpu", "--num_processes", "2", "train.py", "--config", "smoke",
                          f"--dataset={world.dataset}", f"--out_dir={tmp_path / 'out'}"], cwd=ROOT, capture_output=True,
                         text=True, timeout=300, env={**env, "HF_HOME": str(tmp_path / "hf")})
    errors = [line for line in res.stderr.splitlines() if line.startswith("error: ")]
    assert res.returncode != 0 and "Traceback" not in res.stderr, res.stderr
    assert len(errors) == 1 and "2 processes" in errors[0] and "--multi_gpu" in errors[0], res.stderr
    assert not (tmp_path / "out").exists()


# --- 3. special files where a regular file belongs ---------------------------------------------

def _special(kind: str, base: Path, suffix: str, output: bool) -> Path:
    """A FIFO, a folder, a device or a dangling link named ``*{suffix}`` in ``base``. The device
    is a node of /dev/zero's (1, 5) made there; /dev/zero itself only for an option that reads
    (where a node cannot be made): a writer that renamed its output over a device replaced the
    machine's /dev/zero with a file before this was fixed."""
    path = base / f"{kind}{suffix}"
    if kind == "device":
        try:
            os.mknod(path, stat.S_IFCHR | 0o666, os.makedev(1, 5))
        except OSError as exc:
            if output:
                pytest.skip(f"cannot make a device node here ({exc}), and /dev/zero is not to be written to")
            return Path("/dev/zero")
    elif kind == "fifo":
        os.mkfifo(path)
    elif kind == "folder":
        path.mkdir()
    else:
        path.symlink_to(base / f"nowhere{suffix}")
    return path


def _kind(path: Path) -> int:
    return stat.S_IFMT(os.lstat(path).st_mode)


#: Every option of an entry point that takes a path to a regular file: (entry point, suffix,
#: the argv with the path).
FILE_OPTIONS = {
    "train --config": ("train", ".toml", lambda w, p: ["--config", str(p), f"--dataset={w.dataset}", f"--out_dir={w.base / 'o'}"]),
    "classic --config": ("classic", ".toml", lambda w, p: ["--config", str(p), "--dataset", str(w.dataset)]),
    "experiments --config": ("experiments", ".toml", lambda w, p: ["run", "--out", str(w.base / "e"), "--config", str(p)]),
    "sim record --config": ("sim", ".toml", lambda w, p: ["record", "--out", str(w.base / "r"), "--config", str(p)]),
    "nav run --config": ("nav", ".toml", lambda w, p: ["run", "--config", str(p)]),
    "predict IMAGE": ("predict", ".png", lambda w, p: [str(w.model), str(p)]),
    "classic --out": ("classic", ".json", lambda w, p: ["--config", "smoke", "--dataset", str(w.dataset), "--out", str(p)]),
    "sim show --out": ("sim", ".png", lambda w, p: ["show", str(w.dataset), "--out", str(p)]),
}
#: The options above that name a file to write.
OUTPUTS = {"classic --out", "sim show --out"}
@pytest.mark.parametrize("kind", ["fifo", "folder", "device", "dangling"])
@pytest.mark.parametrize("option", list(FILE_OPTIONS))
def test_a_special_file_is_refused_in_one_line_without_blocking(option, kind, world, tmp_path):
    entry, suffix, argv = FILE_OPTIONS[option]
    path = _special(kind, tmp_path, suffix, option in OUTPUTS)
    before = _kind(path)
    t0 = time.monotonic()
    here = SimpleNamespace(**{**vars(world), "base": tmp_path})  # what a command writes goes to this test's folder
    res = call(world.main[entry], argv(here, path), seconds=30)  # a FIFO opened for reading blocks: the deadline fails it
    assert_one_error_line(res, str(path))
    assert time.monotonic() - t0 < 30
    assert _kind(path) == before  # neither replaced nor removed


# --- 4. numbers out of range -------------------------------------------------------------------

ALL = ("-1", "0", "nan", "inf", "1e999")
NOT_ZERO = ("-1", "nan", "inf", "1e999")  # 0 is a meaningful value of the option

#: Every numeric command-line option of every entry point: (entry point, the argv that sets
#: it to the value, the values it must refuse, the name its error line gives).
NUMERIC_OPTIONS = {
    "predict --limit": ("predict", lambda w, v: [str(w.model), str(w.image), f"--limit={v}"], NOT_ZERO, "limit"),  # 0: every frame
    "predict --budget": ("predict", lambda w, v: [str(w.model), str(w.image), "--suggest", f"--budget={v}"], ALL, "budget"),
    "predict --cost": ("predict", lambda w, v: [str(w.model), str(w.image), "--suggest", f"--cost=movable={v}"], ALL, "cost"),
    "sim record --episodes": ("sim", lambda w, v: ["record", "--out", str(w.base / "r"), "--config", "smoke", f"--episodes={v}"], ALL, "episodes"),
    "sim record --workers": ("sim", lambda w, v: ["record", "--out", str(w.base / "r"), "--config", "smoke", f"--workers={v}"], ALL, "workers"),
    "sim record --seed": ("sim", lambda w, v: ["record", "--out", str(w.base / "r"), "--config", "smoke", f"--seed={v}"], NOT_ZERO, "seed"),
    "sim record --image-size": ("sim", lambda w, v: ["record", "--out", str(w.base / "r"), "--config", "smoke", f"--image-size={v}"], ALL,
                                "image_size"),
    "sim show --frames": ("sim", lambda w, v: ["show", str(w.dataset), "--out", str(w.base / "sheet.png"), f"--frames={v}"], ALL, "frames"),
    "sim show --seed": ("sim", lambda w, v: ["show", str(w.dataset), "--out", str(w.base / "sheet.png"), f"--seed={v}"], NOT_ZERO, "seed"),
    "extend --seed": ("extend", lambda w, v: [str(w.model), "--new-affordance", "magnetic", "--dataset", str(w.dataset), "--out",
                                              str(w.base / "grown"), f"--seed={v}"], NOT_ZERO, "seed"),
    "extend --train-frames": ("extend", lambda w, v: [str(w.model), "--adapt", "winter", "--dataset", str(w.dataset), "--out",
                                                      str(w.base / "grown"), f"--train-frames={v}"], ALL, "train_frames"),
    "train --jobs": ("train", lambda w, v: ["--config", "smoke", f"--dataset={w.dataset}", f"--out_dir={w.base / 'o'}", f"--jobs={v}"],
                     ALL, "jobs"),
    "train --fit.num_threads": ("train", lambda w, v: ["--config", "smoke", f"--dataset={w.dataset}", f"--out_dir={w.base / 'o'}",
                                                       f"--fit.num_threads={v}"], NOT_ZERO, "num_threads"),  # 0: torch's default
    "experiments --jobs": ("experiments", lambda w, v: ["run", "--out", str(w.base / "e"), "--config", "smoke", "--dataset",
                                                        str(w.dataset), f"--jobs={v}"], ALL, "jobs"),
}
@pytest.mark.parametrize("value", ALL)
@pytest.mark.parametrize("option", list(NUMERIC_OPTIONS))
def test_a_number_out_of_range_is_refused_in_one_line(option, value, world, tmp_path):
    entry, argv, refused, name = NUMERIC_OPTIONS[option]
    if value not in refused:
        pytest.skip(f"{option}={value} is meaningful")
    here = SimpleNamespace(**{**vars(world), "base": tmp_path})
    line = assert_one_error_line(call(world.main[entry], argv(here, value)))
    assert name in line.replace("-", "_"), line
    assert not (tmp_path / "r").exists() and not (tmp_path / "grown").exists()  # nothing recorded or grown


def _numeric_keys(cls, prefix: str = ""):
    for name, tp in _field_types(cls).items():
        if _is_dataclass_type(tp):
            yield from _numeric_keys(tp, f"{prefix}{name}.")
        elif tp in (int, float):
            yield f"{prefix}{name}"


#: Settings whose negative values mean something: a log-variance floor, an offset, a height.
SIGNED = {"classic.min_log_var", "experiments.classic.min_log_var", "nav.camera.mount_forward", "nav.planner.height_threshold"}


@pytest.mark.parametrize("value", NOT_ZERO)
@pytest.mark.parametrize("section", ["train", "classic", "experiments", "sim", "nav"])
def test_every_numeric_setting_refuses_a_number_out_of_range(section, value):
    """``--key=VALUE`` of every int and float setting of an entry point's table: a ConfigError
    naming the key (zero is each setting's own business: 0 = off for many)."""
    from cap_torch.classic.config import ClassicConfig
    from cap_torch.experiments.config import ExperimentsConfig
    from cap_torch.models.config import JobConfig
    from cap_torch.nav.config import NavConfig
    from cap_torch.sim.config import SimConfig

    cls = {"train": JobConfig, "classic": ClassicConfig, "experiments": ExperimentsConfig, "sim": SimConfig, "nav": NavConfig}[section]
    accepted = []
    keys = list(_numeric_keys(cls))
    assert keys
    for key in keys:
        if value == "-1" and f"{section}.{key}" in SIGNED:
            continue
        try:
            load_config(cls, section, "smoke", [f"--{key}={value}"])
            accepted.append(key)
        except ConfigError as exc:
            assert key.rsplit(".", 1)[-1] in str(exc) and "\n" not in str(exc), (key, str(exc))
    assert not accepted, f"{section}: {accepted} accept {value}"

