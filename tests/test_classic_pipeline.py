"""End to end: a LeRobot dataset recorded through DatasetWriter, fitted by `python -m cap_torch.classic`."""

import json

import pytest
from synthetic_dataset import record_synthetic_dataset

from cap_torch.classic import ALGORITHMS, ClassicCA, ClassicConfig
from cap_torch.classic.__main__ import main
from cap_torch.errors import run_cli


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("classic") / "toy"
    return record_synthetic_dataset(root, objects_per_category=3, frames_per_object=5, size=32, seed=0)


@pytest.mark.slow
def test_cli_fits_all_ten_algorithms_on_a_recorded_dataset(dataset, tmp_path, capsys):
    out = tmp_path / "report" / "classic.json"
    result = main(["--config", "smoke", "--dataset", str(dataset), "--out", str(out)])
    printed = capsys.readouterr().out
    for alg in ALGORITHMS:
        assert f"\n{alg} " in printed
        for part in ("train", "test"):
            r = result[part][alg]
            assert len(r["affordance_error"]) == 3
            assert 0 <= r["average"] <= 1 and 0 <= r["group"] <= 1
    assert result["n_train"] + result["n_test"] == 7 * 3 * 5
    saved = json.loads(out.read_text())  # written atomically: no temp file left behind
    assert saved["test"].keys() == result["test"].keys()
    assert [p.name for p in out.parent.iterdir()] == ["classic.json"]
    # the toy images make the task easy: the fitted models must beat always predicting "no"
    assert min(result["train"][a]["average"] for a in ALGORITHMS) < 0.1


def test_fit_frames_uses_dataset_columns(dataset):
    from cap_torch.data import load_frames

    frames = load_frames(dataset)
    model = ClassicCA("C1", ClassicConfig(n_restarts=1, max_iter=3, init_iter=5)).fit_frames(frames)
    X = model.features(frames)
    assert X.shape == (len(frames), 15)
    assert model.predict_proba(X).shape == (len(frames), 3)


def test_cli_user_errors_are_one_line(tmp_path, capsys):
    assert run_cli(main, ["--config", "smoke"]) == 2
    assert "pass --dataset DIR" in capsys.readouterr().err
    assert run_cli(main, ["--config", "smoke", "--dataset", str(tmp_path), "--max_iter=0"]) == 2
    assert "max_iter=0" in capsys.readouterr().err
    assert run_cli(main, ["--config", "smoke", "--dataset", str(tmp_path), "--no_such_key=1"]) == 2
    assert "unknown config key" in capsys.readouterr().err
    assert run_cli(main, ["--config", "smoke", "--dataset", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
