"""Continuous affordances (section 8.2.2, eq. 87): the censored least squares against brute
force, the probes' measurements in a recording, old recordings, and the command-line round trip."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cap_torch import schema
from cap_torch.errors import CapError
from cap_torch.models.regression import censored_squares, fit_regression, ssr

REPO = Path(__file__).resolve().parents[1]


# -- the loss -------------------------------------------------------------------------------------

@pytest.mark.parametrize(("pred", "target", "censored", "expected"), [
    (0.2, 0.5, False, 0.09), (0.8, 0.5, False, 0.09),  # exact: both sides count
    (0.2, 0.5, True, 0.09), (0.8, 0.5, True, 0.0), (0.5, 0.5, True, 0.0),  # a lower bound: only below it
])
def test_censored_squares_by_hand(pred, target, censored, expected):
    got = censored_squares(pred=torch.tensor([[pred]], dtype=torch.float64), targets=torch.tensor([[target]], dtype=torch.float64),
                           censored=torch.tensor([[censored]]))
    assert float(got) == pytest.approx(expected, abs=1e-12)


def test_ssr_mixture_with_censoring_matches_enumeration():
    g = torch.Generator().manual_seed(0)
    log_post = torch.log_softmax(torch.randn(5, 3, generator=g), 1)
    values = torch.rand(5, 3, 2, generator=g)
    targets = torch.rand(5, 2, generator=g)
    mask = torch.rand(5, 2, generator=g) < 0.7
    cens = torch.rand(5, 2, generator=g) < 0.5
    total = 0.0
    for b in range(5):
        for k in range(2):
            if not mask[b, k]:
                continue
            p = sum(float(log_post[b, c].exp() * values[b, c, k]) for c in range(3))  # eq. 87's mixture
            r = float(targets[b, k]) - p
            total += (max(r, 0.0) if cens[b, k] else r) ** 2
    got = ssr(log_post=log_post, values=values, targets=targets, mask=mask, censored=cens)
    assert float(got) == pytest.approx(total, rel=1e-6)


def _censored_line(n=400, bound=0.6, seed=0):
    """y = 0.1 + 0.8 x + noise on x in [0, 1], right-censored at ``bound``: (z, y, censored, truth)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 1, n)
    truth = 0.1 + 0.8 * x
    y = truth + rng.normal(0, 0.03, n)
    cens = y >= bound
    return x, np.where(cens, bound, y), cens, truth


def test_censored_fit_is_the_brute_force_minimiser_and_beats_ignoring_censoring():
    x, y, cens, truth = _censored_line()
    z = torch.tensor(x[:, None], dtype=torch.float32)
    log_post = torch.zeros(len(x), 1)  # one category, posterior 1
    t, m, c = (torch.tensor(y[:, None], dtype=torch.float32), torch.ones(len(x), 1, dtype=torch.bool),
               torch.tensor(cens[:, None]))
    w, b = fit_regression(z, log_post, t, m, c, l2=0.0)
    # brute force: the loss on a grid of (slope, intercept)
    slopes, cuts = np.linspace(0.0, 1.6, 321), np.linspace(-0.3, 0.5, 321)
    pred = slopes[:, None, None] * x[None, None, :] + cuts[None, :, None]  # (S, I, n)
    res = np.where(cens, np.maximum(y - pred, 0.0), y - pred)
    loss = (res ** 2).mean(-1)
    i, j = np.unravel_index(loss.argmin(), loss.shape)
    assert float(w[0, 0, 0]) == pytest.approx(slopes[i], abs=0.01)
    assert float(b[0, 0]) == pytest.approx(cuts[j], abs=0.01)
    assert float(w[0, 0, 0]) == pytest.approx(0.8, abs=0.05)  # and it recovers the line behind the bound
    # the bound taken as the value flattens the slope: a worse fit of the true values, mostly above the bound
    w0, b0 = fit_regression(z, log_post, t, m, None, l2=0.0)
    err_cens = np.sqrt(np.mean((float(w[0, 0, 0]) * x + float(b[0, 0]) - truth) ** 2))
    err_ign = np.sqrt(np.mean((float(w0[0, 0, 0]) * x + float(b0[0, 0]) - truth) ** 2))
    assert float(w0[0, 0, 0]) < 0.7
    assert err_ign > 2 * err_cens


def test_per_category_censored_fit_splits_by_posterior():
    """Two categories with hard posteriors: each gets its own line; an all-censored one sits at the bound."""
    x, y, cens, _ = _censored_line(n=300, bound=0.6)
    z = torch.tensor(np.concatenate([x, x])[:, None], dtype=torch.float32)
    log_post = torch.full((600, 2), -30.0)
    log_post[:300, 0] = 0.0
    log_post[300:, 1] = 0.0
    t = torch.tensor(np.concatenate([y, np.full(300, 0.6)])[:, None], dtype=torch.float32)
    c = torch.tensor(np.concatenate([cens, np.ones(300, bool)])[:, None])
    w, b = fit_regression(z, log_post, t, torch.ones(600, 1, dtype=torch.bool), c, l2=1e-3)
    assert float(w[0, 0, 0]) == pytest.approx(0.8, abs=0.1)
    second = float(w[1, 0, 0]) * x + float(b[1, 0])
    assert (second >= 0.6 - 1e-3).all()  # the all-censored category predicts at least its bound


# -- the probes' measurements ---------------------------------------------------------------------

@pytest.fixture(scope="module")
def renderer():
    from cap_torch.sim.gl import OffscreenRenderer

    r = OffscreenRenderer(32, 32)
    yield r
    r.close()


def _episode(renderer, category, seed=0, **changes):
    from cap_torch.sim.config import SimConfig
    from cap_torch.sim.episodes import run_episode
    from cap_torch.sim.objects import sample_instance

    cfg = SimConfig(image_size=32, start_distance=(2.5, 3.0))
    obj = dataclasses.replace(sample_instance(np.random.default_rng(seed), category, 7, cfg), **changes)
    ep = run_episode(0, 5, cfg, renderer, instance=obj)
    return ep, {m.name: m for m in ep.measurements}


@pytest.mark.slow
def test_push_force_censored_for_a_bolted_box_and_measured_for_a_light_one(renderer):
    from cap_torch.sim.objects import GRAVITY, ROBOT

    light_ep, light = _episode(renderer, "box", anchoring="free", mass=4.0)
    _, bolted = _episode(renderer, "box", anchoring="bolted", mass=4.0)
    _, heavy = _episode(renderer, "box", anchoring="free", mass=30.0)
    f = light["push_force"]
    assert not f.censored and 0.3 * light_ep.instance.friction * 4.0 * GRAVITY < f.value < ROBOT.push_force
    assert bolted["push_force"].censored and bolted["push_force"].value == ROBOT.push_force
    assert heavy["push_force"].censored  # mu m g above the drive's limit: it stays put
    frames = light_ep.frames
    m = np.stack([fr[schema.CONTINUOUS_MASK] for fr in frames])[:, schema.CONTINUOUS.index("push_force")]
    a = np.stack([fr[schema.AFFORDANCE_MASK] for fr in frames])[:, schema.AFFORDANCES.index("movable")]
    assert m.any() and (m == a).all()  # the push's frames are the movable outcome's frames
    vals = np.stack([fr[schema.CONTINUOUS_VALUE] for fr in frames])[:, 0]
    assert np.allclose(vals[m], f.value) and (vals[~m] == 0).all()


@pytest.mark.slow
def test_rest_height_near_a_tables_top_and_censored_above_reach(renderer):
    from cap_torch.sim.objects import ROBOT

    table_ep, table = _episode(renderer, "table", seed=1)
    h = table["rest_height"]
    assert not h.censored and h.value == pytest.approx(table_ep.instance.top_height, abs=0.03)
    _, cab = _episode(renderer, "cabinet", seed=0, height=1.8, top_height=1.8)
    assert cab["rest_height"].censored and cab["rest_height"].value == ROBOT.band[1]
    _, ground = _episode(renderer, "ground", seed=0)
    assert "push_force" not in ground  # driven over: nothing pushed


# -- recordings and the command line ----------------------------------------------------------------

@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A smoke recording with the continuous features (14 episodes, 64x64)."""
    out = tmp_path_factory.mktemp("cont") / "smoke"
    subprocess.run([sys.executable, "-m", "cap_torch.sim", "record", "--config", "smoke", "--out", str(out)],
                   check=True, cwd=REPO, capture_output=True)
    return out


@pytest.mark.slow
def test_recording_has_the_features_and_an_old_one_loads_without(recording, tmp_path):
    from cap_torch.data import load_frames

    f = load_frames(recording)
    assert f.continuous_names == schema.CONTINUOUS and f.continuous.shape == (len(f), 2)
    assert f.continuous_mask.any(0).all() and f.continuous_censored.any(0).all()
    assert not (f.continuous_censored & ~f.continuous_mask).any()
    assert "## Continuous affordances" in (recording / "README.md").read_text()
    old = _without_continuous(recording, tmp_path / "old")
    g = load_frames(old)
    assert g.continuous is None and len(g) == len(f)
    assert (g.affordance == f.affordance).all()


def _cli(*args, check=True):
    """``python ARGS`` in a new process (the ``python -m`` entry points themselves)."""
    r = subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True)
    if check and r.returncode:
        raise AssertionError(r.stderr)
    return r


def _run(capsys, module: str, *args, check=True):
    """``python -m MODULE ARGS`` in this process: the module's main through ``run_cli``, as its
    ``__main__`` runs it (the imports are paid once)."""
    from types import SimpleNamespace

    from cap_torch.errors import run_cli
    from cap_torch.extend.__main__ import main as extend
    from cap_torch.prediction import main as predict

    rc = run_cli({"cap_torch.extend": extend, "cap_torch.predict": predict}[module], [str(a) for a in args])
    out = capsys.readouterr()
    if check and rc:
        raise AssertionError(out.err)
    return SimpleNamespace(returncode=rc, stdout=out.out, stderr=out.err)


@pytest.fixture(scope="module")
def small_model(tmp_path_factory, recording):
    from cap_torch.models import CAPModel, ModelConfig

    path = tmp_path_factory.mktemp("model") / "model"
    torch.manual_seed(0)
    CAPModel(ModelConfig(image_size=64, channels=(8, 16), blocks_per_stage=0, embed_dim=8)).save_pretrained(path)
    return path


@pytest.mark.slow
def test_cli_round_trip(recording, small_model, tmp_path, capsys):
    from cap_torch.data import load_frames
    from cap_torch.models import load_pretrained

    out = tmp_path / "grown"
    r = _cli("-m", "cap_torch.extend", str(small_model), "--continuous", "push_force", "--dataset", str(recording), "--out", str(out))
    assert "push_force" in r.stdout and "RMSE" in r.stdout
    out2 = tmp_path / "grown2"
    _run(capsys, "cap_torch.extend", out, "--continuous", "rest_height", "--dataset", recording, "--out", out2)
    model = load_pretrained(out2)
    assert model.continuous.names == ("push_force", "rest_height") and model.continuous.units == ("N", "m")
    assert load_pretrained(small_model).continuous is None  # a folder without them still loads
    frames = load_frames(recording)
    pred = model.continuous.predict(model, frames.images[:5])
    assert pred.shape == (5, 2) and np.isfinite(pred).all()
    assert "## Extension 2: continuous affordance `rest_height` (m)" in (out2 / "README.md").read_text()
    png = tmp_path / "frame.png"
    import cv2

    cv2.imwrite(str(png), cv2.cvtColor(frames.images[0], cv2.COLOR_RGB2BGR))
    text = _run(capsys, "cap_torch.predict", out2, png).stdout
    assert f"push_force={pred[0, 0]:.3g} N" in text and f"rest_height={pred[0, 1]:.3g} m" in text
    recs = json.loads(_run(capsys, "cap_torch.predict", out2, png, "--json").stdout)
    assert recs[0]["continuous"]["push_force"]["value"] == pytest.approx(pred[0, 0], rel=1e-4)
    per = json.loads(_run(capsys, "cap_torch.predict", out2, recording, "--per-episode", "--limit", "2", "--json").stdout)
    assert len(per) == 2 and per[0]["continuous"]["rest_height"]["unit"] == "m"


@pytest.mark.slow
def test_bad_input_is_one_error_line_and_no_folder(recording, small_model, tmp_path, capsys):
    old = _without_continuous(recording, tmp_path / "old")
    cases = [(old, "push_force", "record it again with this version"), (recording, "weight", "'weight': the dataset measures")]
    for dataset, name, message in cases:
        out = tmp_path / f"out_{name}"
        r = _run(capsys, "cap_torch.extend", small_model, "--continuous", name, "--dataset", dataset, "--out", out, check=False)
        lines = r.stderr.strip().splitlines()
        assert r.returncode != 0 and len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], r.stderr
        assert not out.exists() and not list(tmp_path.glob(f".out_{name}*"))


def test_damaged_continuous_file_is_refused(tmp_path):
    from cap_torch.models import CAPModel, ModelConfig
    from cap_torch.models.continuous import ContinuousAffordances, read_continuous

    model = CAPModel(ModelConfig(image_size=32, channels=(8,), blocks_per_stage=0, embed_dim=4))
    heads = ContinuousAffordances.empty(model).with_quantity("push_force", "N", 60.0, torch.zeros(1, 7, 4), torch.zeros(1, 7), {})
    heads.write(tmp_path)
    assert read_continuous(tmp_path, model).names == ("push_force",)
    meta = json.loads((tmp_path / "continuous.json").read_text())
    (tmp_path / "continuous.json").write_text(json.dumps({**meta, "scale": [-1.0]}))
    with pytest.raises(CapError, match="positive finite"):
        read_continuous(tmp_path, model)
    (tmp_path / "continuous.json").write_text(json.dumps(meta))
    other = CAPModel(ModelConfig(image_size=32, channels=(8,), blocks_per_stage=0, embed_dim=5))
    with pytest.raises(CapError, match="do not fit this model"):
        read_continuous(tmp_path, other)


@pytest.mark.slow
def test_dp_model_gets_the_plain_regression(recording, tmp_path):
    """A DP model has no categories: one regression on its encoder (N = 1, posterior 1)."""
    from cap_torch.data import load_frames
    from cap_torch.extend.__main__ import main
    from cap_torch.models import CAPModel, ModelConfig, load_pretrained
    from cap_torch.models.regression import regression_values

    torch.manual_seed(1)
    src = tmp_path / "dp"
    CAPModel(ModelConfig(image_size=64, channels=(8, 16), blocks_per_stage=0, embed_dim=8, learner="dp")).save_pretrained(src)
    main([str(src), "--continuous", "rest_height", "--dataset", str(recording), "--out", str(tmp_path / "dp2")])
    model = load_pretrained(tmp_path / "dp2")
    heads = model.continuous
    assert tuple(heads.weight.shape) == (1, 1, 1, 8)
    images = load_frames(recording).images[:4]
    z = model.embed(images)
    expect = regression_values(z, heads.weight[0], heads.bias[0])[:, 0, 0] * heads.scale[0]  # (B,) no mixture
    np.testing.assert_allclose(heads.predict(model, images)[:, 0], expect.numpy(), rtol=1e-5, atol=1e-6)


def _without_continuous(recording, old):
    """A copy of ``recording`` as an older version wrote it: the same files without the three
    continuous features."""
    import pyarrow.parquet as pq

    shutil.copytree(recording, old)
    info = json.loads((old / "meta" / "info.json").read_text())
    for k in schema.CONTINUOUS_FEATURES:
        del info["features"][k]
    (old / "meta" / "info.json").write_text(json.dumps(info))
    for p in (old / "data").glob("*/*.parquet"):
        pq.write_table(pq.read_table(p).drop_columns(list(schema.CONTINUOUS_FEATURES)), p)
    return old
