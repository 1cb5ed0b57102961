"""The quick report end to end (recorded dataset -> report.md), its cache, and the report's rules."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from cap_torch import schema
from cap_torch.data import DatasetWriter
from cap_torch.errors import run_cli
from cap_torch.experiments import report as Rep
from cap_torch.experiments.__main__ import build_config, main, parse_protocols
from cap_torch.models.synthetic import synthetic_frames


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """A small LeRobot dataset written through the project's writer (every affordance measured)."""
    fr = synthetic_frames(objects_per_category=4, frames_per_object=5, image_size=16, measured=schema.AFFORDANCES, seed=1)
    root = tmp_path_factory.mktemp("data") / "ds"
    w = DatasetWriter(root, fps=4, image_size=16)
    for obj in np.unique(fr.object_id):
        idx = np.flatnonzero(fr.object_id == obj)
        w.add_episode([{
            schema.IMAGE: fr.images[i], schema.STATE: fr.state[i], schema.ACTION: fr.action[i],
            schema.AFFORDANCE: fr.affordance[i], schema.AFFORDANCE_MASK: fr.affordance_mask[i],
            schema.CATEGORY: fr.category[i], schema.GT_AFFORDANCE: fr.gt_affordance[i],
            schema.GT_CATEGORY: fr.gt_category[i], schema.GT_OBJECT_ID: fr.object_id[i],
        } for i in idx])
    w.finalize()
    return root


@pytest.fixture(scope="module")
def quick_run(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    argv = ["run", "--quick", "--config", "smoke", "--dataset", str(dataset),
            "--out", str(out), "--progress=false"]
    t0 = time.perf_counter()
    assert run_cli(main, argv) == 0
    first = time.perf_counter() - t0
    return out, argv, first  # no --protocol: all of them


@pytest.mark.slow
def test_quick_report_has_every_section(quick_run):
    out, _, _ = quick_run
    md = (out / "report.md").read_text()
    for heading in ("## References from the simulator's truth", "## Table 5", "## Table 6", "## Table 7",
                    "## Table 9", "## Section 6.7", "## Category utility", "## Table 10", "## Claims"):
        assert heading in md, heading
    # both pipelines, every learner, in the table 5 layout
    for name in ("| DP |", "| C5 |", "| F4 |", "| CNN-dp_separate |", "| CNN-dp_shared |", "| CNN-ca_chain |",
                 "| CNN-ca_full |"):
        assert name in md, name
    assert "| Algorithm | Traverse | Move | Support | Average | Group | Category | LL/CLL | Fix C |" in md
    assert "linear probe" in md and "DP (from scratch)" in md
    for fig in ("figure20_new_affordances.png", "figure21_utility.png", "figure22_bound.png",
                "figure23_new_affordances.png", "confusion_large.png", "history_small.png", "recategorization.png"):
        assert (out / "figures" / fig).stat().st_size > 1000, fig
        assert f"figures/{fig}" in md
    assert not list(out.rglob("*.tmp*"))  # atomic writes leave nothing behind


@pytest.mark.slow
def test_second_run_comes_from_the_cache(quick_run, capsys):
    out, argv, first = quick_run
    t0 = time.perf_counter()
    assert run_cli(main, argv) == 0
    assert "0 units computed" in capsys.readouterr().out
    assert time.perf_counter() - t0 < first
    # a changed setting recomputes only what depends on it (the classic units)
    assert run_cli(main, [*argv, "--protocol", "small", "--classic.l2=2.0"]) == 0
    said = capsys.readouterr().out
    assert "(10 units computed, 4 from cache" in said, said


def _report_lines(out) -> list[str]:
    """``out/report.md`` without its wall time, the one line that may differ between runs."""
    return [x for x in (out / "report.md").read_text().splitlines() if "wall time" not in x]


def _cache_entries(out) -> dict[str, dict]:
    """Every cache entry under ``out/cache`` without its timing."""
    entries = {}
    for f in sorted((out / "cache").glob("*.json")):
        d = json.loads(f.read_text())
        d.pop("seconds", None)
        entries[f.name] = d
    return entries


@pytest.mark.slow
def test_worker_processes_give_the_same_report_and_cache(dataset, tmp_path, capsys, monkeypatch):
    """--jobs=2 splits the work by (seed, pipeline) over spawned processes; the cache entries and
    the report are those of one process."""
    common = ["run", "--quick", "--config", "smoke", "--dataset", str(dataset), "--progress=false",
              "--seeds=0,1", "--protocol", "small,new_affordance"]
    reports, caches = [], []
    for jobs in (1, 2):
        out = tmp_path / f"jobs{jobs}"
        assert run_cli(main, [*common, "--out", str(out), f"--jobs={jobs}"]) == 0
        assert "(32 units computed, 0 from cache" in capsys.readouterr().out  # by the workers when jobs=2
        reports.append(_report_lines(out))
        caches.append(_cache_entries(out))
    assert len(caches[0]) == 2 * (10 + 4) + 2 * 2  # seeds x (small units + new-affordance grids)
    assert caches[0].keys() == caches[1].keys()
    for name in caches[0]:
        assert caches[0][name] == caches[1][name], name
    assert reports[0] == reports[1]
    # everything cached: no worker is started, and a changed classic setting reruns the classic jobs only
    from cap_torch.experiments import parallel

    started = []
    fill = parallel.fill_cache
    monkeypatch.setattr(parallel, "fill_cache", lambda *a, **k: started.append(a[4]) or fill(*a, **k))
    assert run_cli(main, [*common, "--out", str(tmp_path / "jobs2"), "--jobs=2"]) == 0
    assert "(0 units computed, 32 from cache" in capsys.readouterr().out
    assert started == []
    assert run_cli(main, [*common, "--out", str(tmp_path / "jobs2"), "--jobs=2", "--classic.l2=2.0"]) == 0
    assert "(22 units computed, 10 from cache" in capsys.readouterr().out
    assert started == [{(0, "classic"), (1, "classic")}]


@pytest.mark.slow
def test_experiments_on_dask_fill_the_same_cache_and_report(dataset, tmp_path, capsys):
    """The classic units of two seeds computed by a local Dask cluster (two jobs) are those of one process."""
    pytest.importorskip("distributed")
    common = ["run", "--quick", "--config", "smoke", "--dataset", str(dataset), "--progress=false",
              "--seeds=0,1", "--pipelines=classic", "--protocol", "small"]
    reports, caches = [], []
    for extra in (["--jobs=1"], ["--jobs=2", "--executor=dask"]):
        out = tmp_path / extra[-1].strip("-").replace("=", "_")
        assert run_cli(main, [*common, "--out", str(out), *extra]) == 0
        said = capsys.readouterr().out
        assert "(20 units computed, 0 from cache" in said, said
        reports.append(_report_lines(out))
        caches.append(_cache_entries(out))
    assert caches[0] and caches[0] == caches[1]
    assert reports[0] == reports[1]


@pytest.mark.slow
def test_cached_results_are_json_with_the_metrics(quick_run):
    out, _, _ = quick_run
    docs = [json.loads(p.read_text()) for p in (out / "cache").glob("*.json")]
    base = [d for d in docs if "test" in d]
    assert base and all(len(d["test"]["affordance"]) == 3 for d in base)
    for d in base:
        t = d["test"]
        assert t["group"] >= t["average"] - 1e-12  # eq. 65
        if d["family"] != "dp":
            assert np.asarray(t["confusion"]).shape == (7, 7)
            assert d["utility"]["test"]["gluck"] >= -1e-12


def test_user_mistakes_print_one_line(tmp_path, capsys):
    assert run_cli(main, ["run", "--out", str(tmp_path), "--dataset", str(tmp_path / "none"), "--config", "smoke"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: no dataset at")
    assert run_cli(main, ["run", "--out", str(tmp_path), "--protocol", "huge"]) == 2
    assert "unknown protocol" in capsys.readouterr().err
    assert run_cli(main, ["run", "--out", str(tmp_path), "--seedz=1"]) == 2
    assert "unknown config key 'seedz'" in capsys.readouterr().err


def test_config_order_preset_quick_overrides():
    cfg = build_config("smoke", ["--seeds=4,5", "--large.per_category=30"], quick=True, dataset="x")
    assert cfg.seeds == (4, 5) and cfg.large.per_category == 30 and str(cfg.dataset) == "x"
    assert parse_protocols(["all"]) == parse_protocols([]) and parse_protocols(["small,large"]) == ["large", "small"]


@pytest.mark.parametrize(
    "lower,higher,expected",
    [
        ([0.10, 0.11, 0.12], [0.20, 0.21, 0.22], "supported"),
        ([0.20, 0.21], [0.10, 0.11], "not supported"),
        ([0.10, 0.30], [0.15, 0.35], "inconclusive (within noise)"),
        ([0.1], [0.2], "supported (one seed: no spread)"),
        ([], [0.2], "not measured"),
    ],
)
def test_verdict_rule(lower, higher, expected):
    assert Rep.verdict(lower, higher) == expected


def test_error_table_formats_mean_and_std():
    units = [{"learner": "C3", "objective": "CLL", "fixed": True,
              "test": {"affordance": [a, 0.0, 0.5], "average": a, "group": float("nan"), "category": 0.2}}
             for a in (0.1, 0.3)]
    table = Rep.error_table(units, "test", schema.BASE_AFFORDANCES).splitlines()
    assert table[2] == "| C3 | 20.0 ± 14.1% | 0.0 ± 0.0% | 50.0 ± 0.0% | 20.0 ± 14.1% | _ | 20.0 ± 0.0% | CLL | Yes |"


def test_code_version_covers_the_unit_code_but_not_the_rendering(tmp_path, monkeypatch):
    """Editing a learner invalidates the cache; editing the report or its figures does not."""
    import shutil

    from cap_torch.experiments import cache

    pkg = tmp_path / "cap_torch"
    shutil.copytree(cache._PKG, pkg, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(cache, "_PKG", pkg)

    def version() -> str:
        cache.code_version.cache_clear()
        return cache.code_version()

    before = version()
    for rel in cache.RENDERING:
        (pkg / rel).write_text((pkg / rel).read_text() + "\n# a comment\n")
    assert version() == before
    learners = pkg / "experiments" / "learners.py"
    learners.write_text(learners.read_text() + "\n# a comment\n")
    assert version() != before
    cache.code_version.cache_clear()
