"""Every entry point turns a user mistake into one `error:` line and exit status 2."""

import ctypes.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

ENTRY_POINTS = {
    "train": [sys.executable, "train.py"],
    "sim": [sys.executable, "-m", "cap_torch.sim", "record", "--out", "unused-dataset"],
    "classic": [sys.executable, "-m", "cap_torch.classic", "--dataset", "unused-dataset"],
    "experiments": [sys.executable, "-m", "cap_torch.experiments", "run", "--protocol", "large", "--out", "unused-out"],
}


def run(cmd, tmp_path, env=None):
    return subprocess.run(
        cmd, cwd=ROOT, capture_output=True, text=True, timeout=120, env={**os.environ, **(env or {})}
    )


def assert_one_error_line(res, *needles):
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
    assert "Traceback" not in res.stderr, res.stderr
    lines = [line for line in res.stderr.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


@pytest.mark.parametrize("name", sorted(ENTRY_POINTS))
def test_misspelt_key(name, tmp_path):
    res = run([*ENTRY_POINTS[name], "--config", "smoke", "--no_such_key=3"], tmp_path)
    assert_one_error_line(res, "unknown config key 'no_such_key'")


@pytest.mark.parametrize("name", sorted(ENTRY_POINTS))
def test_missing_preset(name, tmp_path):
    res = run([*ENTRY_POINTS[name], "--config", "no_such_preset"], tmp_path)
    assert_one_error_line(res, "no preset 'no_such_preset'", "smoke")


def test_predict_missing_checkpoint(tmp_path):
    res = run([sys.executable, "-m", "cap_torch.predict", str(tmp_path / "nope"), str(tmp_path / "x.png")], tmp_path)
    assert_one_error_line(res, str(tmp_path / "nope"))


def test_train_missing_dataset(tmp_path):
    res = run([sys.executable, "train.py", "--config", "smoke", f"--dataset={tmp_path / 'absent'}", f"--out_dir={tmp_path}"], tmp_path)
    assert_one_error_line(res, "no dataset at", "cap_torch.sim record")


def test_sim_without_a_working_gl_backend(tmp_path):
    # a backend MuJoCo cannot use must end in one line that says what to install
    res = run([*ENTRY_POINTS["sim"][:-1], str(tmp_path / "ds"), "--config", "smoke"], tmp_path, env={"MUJOCO_GL": "nonexistent"})
    assert_one_error_line(res, "MuJoCo cannot render headless", "apt-get install")
    assert not (tmp_path / "ds").exists()


@pytest.mark.skipif(ctypes.util.find_library("OSMesa") is not None, reason="OSMesa is installed here")
def test_sim_with_missing_osmesa_library(tmp_path):
    res = run([*ENTRY_POINTS["sim"][:-1], str(tmp_path / "ds"), "--config", "smoke"], tmp_path, env={"MUJOCO_GL": "osmesa"})
    assert_one_error_line(res, "osmesa", "apt-get install libosmesa6")
