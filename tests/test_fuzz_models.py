"""Fuzz tests of what a model folder and a dataset's labels may claim: pool folders
(``ensemble.json``, a member's ``config.json`` and weights) and label values.

Every mutated input ends in a :class:`CapError` of one line or in a result that holds what the
loader promises (a pool whose predictions are finite; labels in their domains), never in a
traceback or a hang. The loaders run in this process, so 500 inputs take seconds.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
import traceback

import numpy as np
import pytest
import torch
from test_faults import FUZZ_CASES, TINY_MODEL, _deadline, _fuzz, _Overran, one_error_line

from cap_torch import schema
from cap_torch.data import label_problem
from cap_torch.errors import CapError, run_cli
from cap_torch.models import load_pretrained
from cap_torch.models.cap_model import CAPModel
from cap_torch.models.ensemble import CAPEnsemble
from cap_torch.models.frames import frame_tensors
from cap_torch.models.synthetic import synthetic_frames
from cap_torch.prediction import predict

IMAGES = np.random.default_rng(0).integers(0, 256, (3, 16, 16, 3), dtype=np.uint8)


@pytest.fixture
def pool(tmp_path):
    torch.manual_seed(0)
    ens = CAPEnsemble([CAPModel(TINY_MODEL), CAPModel(TINY_MODEL)]).eval()
    with torch.no_grad():
        ens.category_temperature.fill_(1.3)
        ens.affordance_temperature.copy_(torch.tensor([0.8, 1.0, 2.0]))
    return ens.save_pretrained(tmp_path / "pool")


@pytest.mark.slow  # about 30 s: a pool that passes the checks reads two member folders
def test_fuzz_pool_folders(pool):
    good = predict(load_pretrained(pool), IMAGES)

    def check(model):
        assert isinstance(model, CAPEnsemble) and len(model.members) == 2
        t = torch.cat([model.category_temperature.view(1), model.affordance_temperature])
        assert bool(torch.isfinite(t).all()) and bool((t > 0).all())
        assert 0 <= float(model.track_correlation) <= 1
        pred = predict(model, IMAGES)  # a CapError here (non-finite output) is a clear error too
        assert np.isfinite(pred.probability).all() and pred.probability.shape == good.probability.shape
        assert model.affordances == tuple(good.affordances)  # names in the order of the weights

    # ensemble.json mostly as JSON (its numbers and names), a member's config.json and weights
    files = [("ensemble.json", 5, 0.85), ("member0/config.json", 2, 0.7), ("member1/model.safetensors", 1)]
    t0 = time.perf_counter()
    outcome = _fuzz(pool, files, load_pretrained, check, seed=11)
    seconds = time.perf_counter() - t0
    print(f"pool folders: {FUZZ_CASES} mutated inputs in {seconds:.1f} s ({outcome})")
    assert outcome["error"] > FUZZ_CASES // 3 and outcome["loaded"] > 0
    assert seconds < 120


@pytest.mark.parametrize("key, value, needle", [
    ("category_temperature", math.nan, "category_temperature is missing or malformed (nan)"),
    ("affordance_temperature", [1.0, -1.0, 1.0], "affordance_temperature[1] is missing or malformed (-1.0)"),
])
def test_predict_cli_on_a_pool_that_lies_is_one_line(pool, capsys, tmp_path, key, value, needle):
    import cv2

    from cap_torch.prediction import main as predict_main

    meta = json.loads((pool / "ensemble.json").read_text())
    meta[key] = value
    (pool / "ensemble.json").write_text(json.dumps(meta))
    cv2.imwrite(str(tmp_path / "x.png"), IMAGES[0])
    rc = run_cli(predict_main, [str(pool), str(tmp_path / "x.png"), "--json"])
    res = capsys.readouterr()
    one_error_line(type("R", (), {"returncode": rc, "stdout": res.out, "stderr": res.err})(), needle)
    assert res.out == ""


# ---------------------------------------------------------------------------------------------
# label values

#: Values a label column may be given: some in every domain, most in none.
LABEL_JUNK = [0.0, 1.0, -1.0, 7.0, 2.0, 0.5, -0.0, math.nan, math.inf, -math.inf, 1e300, -2.0, 99.0, 6.0, -5.0, 1 + 1e-7]
COLUMNS = ("affordance", "affordance_mask", "category", "gt_affordance", "gt_category")


def _valid(frames, model_cols=None) -> bool:
    """The domain rules, written out here as the oracle: measured outcomes 0/1 (finite), true
    outcomes finite (and, for a dataset file, 0/1), categories -1..N-1 (true ones 0..N-1 in a file)."""
    n = len(frames.category_names)
    cols = slice(None) if model_cols is None else model_cols
    aff, mask, gt = frames.affordance[:, cols], frames.affordance_mask[:, cols], frames.gt_affordance[:, cols]
    ok = bool(np.all(~mask | (aff == 0) | (aff == 1)))
    ok &= bool(np.isfinite(gt).all()) if model_cols is not None else bool(np.isin(gt, (0, 1)).all())
    ok &= bool(np.all((frames.category >= -1) & (frames.category < n)))
    low = -1 if model_cols is not None else 0
    ok &= bool(np.all((frames.gt_category >= low) & (frames.gt_category < n)))
    return ok


def _mutate_labels(frames, rng):
    changes = {}
    for _ in range(int(rng.integers(1, 3))):
        name = COLUMNS[int(rng.integers(len(COLUMNS)))]
        arr = changes.get(name, getattr(frames, name)).copy()
        i = int(rng.integers(len(arr)))
        value = LABEL_JUNK[int(rng.integers(len(LABEL_JUNK)))]
        if arr.ndim == 2:
            j = int(rng.integers(arr.shape[1]))
            if name == "affordance_mask":
                arr[i, j] = bool(rng.integers(2))
            else:
                with np.errstate(over="ignore"):  # 1e300 stored as float32 is inf: one more value to refuse
                    arr[i, j] = value
                if name == "affordance" and rng.random() < 0.7:  # mostly where it counts: a measured outcome
                    changes["affordance_mask"] = changes.get("affordance_mask", frames.affordance_mask).copy()
                    changes["affordance_mask"][i, j] = True
        else:
            arr[i] = int(value) if math.isfinite(value) and abs(value) < 1e9 else int(rng.integers(-3, 12))
        changes[name] = arr
    return dataclasses.replace(frames, **changes)


def test_fuzz_label_values():
    base = synthetic_frames(2, 2, image_size=16, seed=4, measured=schema.AFFORDANCES)
    cfg = dataclasses.replace(TINY_MODEL, affordances=("movable", "supportive", "lockable"))
    model_cols = [list(base.affordance_names).index(a) for a in cfg.affordances]
    rng = np.random.default_rng(5)
    outcome = {"error": 0, "accepted": 0}
    failures = []
    t0 = time.perf_counter()
    for case in range(FUZZ_CASES):
        frames = _mutate_labels(base, rng)
        # 1. what training consumes (only the model's columns)
        try:
            with _deadline(5):
                data = frame_tensors(frames, cfg)
            assert _valid(frames, model_cols), "accepted labels outside their domain"
            m = data.mask
            assert bool(((data.affordance[m] == 0) | (data.affordance[m] == 1)).all())
            assert int(data.category.min()) >= -1 and int(data.category.max()) < cfg.n_categories
            outcome["accepted"] += 1
        except CapError as exc:
            assert "\n" not in str(exc) and not _valid(frames, model_cols), f"refused valid labels: {exc}"
            outcome["error"] += 1
        except (Exception, _Overran):  # noqa: BLE001 - the point of the test
            failures.append(f"case {case} (frame_tensors): {traceback.format_exc(limit=4)}")
        # 2. what the dataset reader checks (every column) names the value it refuses
        cols = {schema.AFFORDANCE: frames.affordance, schema.AFFORDANCE_MASK: frames.affordance_mask, schema.CATEGORY: frames.category,
                schema.GT_AFFORDANCE: frames.gt_affordance, schema.GT_CATEGORY: frames.gt_category}
        try:
            problem = label_problem(cols, frames.affordance_names, frames.category_names)
            assert (problem is None) == _valid(frames), (problem, case)
            assert problem is None or "holds" in problem and "at frame" in problem
        except Exception:  # noqa: BLE001
            failures.append(f"case {case} (label_problem): {traceback.format_exc(limit=4)}")
    seconds = time.perf_counter() - t0
    print(f"label values: {FUZZ_CASES} mutated label sets in {seconds:.1f} s ({outcome})")
    assert not failures, f"{len(failures)} failures; first:\n{failures[0]}"
    assert outcome["error"] > FUZZ_CASES // 4 and outcome["accepted"] > FUZZ_CASES // 20
    assert seconds < 60
