"""Every entry point turns a user mistake into one `error:` line and exit status 2."""

import ctypes.util
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from types import SimpleNamespace

import pytest

ROOT = Path(__file__).resolve().parent.parent

ENTRY_POINTS = {
    "train": [sys.executable, "train.py"],
    "sim": [sys.executable, "-m", "cap_torch.sim", "record", "--out", "unused-dataset"],
    "classic": [sys.executable, "-m", "cap_torch.classic", "--dataset", "unused-dataset"],
    "experiments": [sys.executable, "-m", "cap_torch.experiments", "run", "--protocol", "large", "--out", "unused-out"],
}


HAS_OSMESA = ctypes.util.find_library("OSMesa") is not None


def run(cmd, env=None):
    return subprocess.run(
        cmd, cwd=ROOT, capture_output=True, text=True, timeout=120, env={**os.environ, **(env or {})}
    )


def cases(base: Path) -> dict[str, tuple[list[str], dict | None]]:
    """Each test's command line and environment, by the test's name; ``base`` holds their paths."""
    out = {}
    for name in sorted(ENTRY_POINTS):
        out[f"test_misspelt_key[{name}]"] = ([*ENTRY_POINTS[name], "--config", "smoke", "--no_such_key=3"], None)
        out[f"test_missing_preset[{name}]"] = ([*ENTRY_POINTS[name], "--config", "no_such_preset"], None)
    out["test_predict_missing_checkpoint"] = ([sys.executable, "-m", "cap_torch.predict", str(base / "nope"), str(base / "x.png")], None)
    out["test_train_missing_dataset"] = ([sys.executable, "train.py", "--config", "smoke", f"--dataset={base / 'absent'}",
                                          f"--out_dir={base}"], None)
    # a backend MuJoCo cannot use must end in one line that says what to install
    out["test_sim_without_a_working_gl_backend"] = ([*ENTRY_POINTS["sim"][:-1], str(base / "gl" / "ds"), "--config", "smoke"],
                                                     {"MUJOCO_GL": "nonexistent"})
    if not HAS_OSMESA:
        out["test_sim_with_missing_osmesa_library"] = ([*ENTRY_POINTS["sim"][:-1], str(base / "osmesa" / "ds"), "--config", "smoke"],
                                                        {"MUJOCO_GL": "osmesa"})
    return out


@pytest.fixture(scope="module")
def finished(request, tmp_path_factory):
    """The finished process of a test (by name). The selected tests' processes all start with the
    module's first test, two at a time: each is mostly interpreter start-up, and waiting on them
    one by one would leave a core idle."""
    base = tmp_path_factory.mktemp("cli")
    todo = cases(base)
    here = request.module.__file__
    selected = [item.name for item in request.session.items if str(item.path) == here and item.name in todo]
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = {name: pool.submit(run, *todo[name]) for name in selected}


        def result(name):
            if name not in futures:  # a test the session did not list up front
                futures[name] = pool.submit(run, *todo[name])
            return SimpleNamespace(res=futures[name].result(), base=base)

        yield result


def assert_one_error_line(res, *needles):
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
    assert "Traceback" not in res.stderr, res.stderr
    lines = [line for line in res.stderr.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


@pytest.mark.parametrize("name", sorted(ENTRY_POINTS))
def test_misspelt_key(name, finished, request):
    assert_one_error_line(finished(request.node.name).res, "unknown config key 'no_such_key'")


@pytest.mark.parametrize("name", sorted(ENTRY_POINTS))
def test_missing_preset(name, finished, request):
    assert_one_error_line(finished(request.node.name).res, "no preset 'no_such_preset'", "smoke")


def test_predict_missing_checkpoint(finished, request):
    done = finished(request.node.name)
    assert_one_error_line(done.res, str(done.base / "nope"))


def test_train_missing_dataset(finished, request):
    assert_one_error_line(finished(request.node.name).res, "no dataset at", "cap_torch.sim record")


def test_sim_without_a_working_gl_backend(finished, request):
    done = finished(request.node.name)
    assert_one_error_line(done.res, "MuJoCo cannot render headless", "apt-get install")
    assert not (done.base / "gl" / "ds").exists()


@pytest.mark.skipif(HAS_OSMESA, reason="OSMesa is installed here")
def test_sim_with_missing_osmesa_library(finished, request):
    assert_one_error_line(finished(request.node.name).res, "osmesa", "apt-get install libosmesa6")
