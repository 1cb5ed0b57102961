"""cap_torch.datasets.record_if_missing: when it records, the exact command, and its one-line failure."""

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from cap_torch import datasets
from cap_torch.errors import CapError


@pytest.fixture
def calls(monkeypatch):
    """Every command ``subprocess.run`` is given; the fake recorder makes the folder (exit 0)."""
    seen: list[list[str]] = []

    def fake_run(cmd, **_):
        seen.append(list(cmd))
        out = cmd[cmd.index("--out") + 1]
        (Path(out) / "meta").mkdir(parents=True)
        return SimpleNamespace(returncode=0)

    monkeypatch.setattr(subprocess, "run", fake_run)
    return seen


def test_a_missing_dataset_is_recorded_by_the_simulators_command_line(tmp_path, calls, capsys):
    root = tmp_path / "ds"
    assert datasets.record_if_missing(str(root), "smoke", 14) == root
    assert calls == [[sys.executable, "-m", "cap_torch.sim", "record", "--config", "smoke", "--out", str(root),
                      "--episodes", "14", "--seed", "0"]]
    assert "no dataset at" in capsys.readouterr().err and (root / "meta").is_dir()


@pytest.mark.parametrize("exists, episodes", [(True, 14), (False, 0)])
def test_nothing_is_recorded_for_an_existing_dataset_or_zero_episodes(tmp_path, calls, exists, episodes):
    root = tmp_path / "ds"
    if exists:
        root.mkdir()
    assert datasets.record_if_missing(root, "default", episodes) == root
    assert calls == []
    assert root.exists() == exists


@pytest.mark.parametrize("returncode, makes_folder", [(3, True), (0, False)])
def test_a_failed_recording_is_one_error_line(tmp_path, monkeypatch, returncode, makes_folder):
    root = tmp_path / "ds"

    def fake_run(cmd, **_):
        if makes_folder:
            root.mkdir()
        return SimpleNamespace(returncode=returncode)

    monkeypatch.setattr(subprocess, "run", fake_run)
    with pytest.raises(CapError, match=rf"recording the dataset at .*ds failed \(exit {returncode}\); run the command above by hand"):
        datasets.record_if_missing(root, "default", 5)
