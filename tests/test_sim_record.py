"""Recording: LeRobot round trip, plain-lerobot loading, worker-count determinism, resume,
the dataset card and proportions, and the command line's bad-input errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import cap_torch.sim.record as rec
from cap_torch import schema
from cap_torch.data import load_frames
from cap_torch.errors import CapError
from cap_torch.sim.config import SimConfig
from cap_torch.sim.episodes import run_episode
from cap_torch.sim.gl import OffscreenRenderer
from cap_torch.sim.objects import affordances, sample_instance

REPO = Path(__file__).resolve().parent.parent
CFG = SimConfig(episodes=14, chunk_episodes=5, image_size=32, clutter_max=1, fps=2)
SEED = 3


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "ds"
    counts = rec.record(CFG, out, seed=SEED, workers=2, progress=False)
    return out, counts, load_frames(out)


@pytest.mark.slow
def test_round_trip_through_lerobot_matches_the_episodes(recorded):
    out, counts, frames = recorded
    assert len(frames) == counts.frames and frames.image_size == (32, 32)
    assert sorted(np.unique(frames.episode)) == list(range(CFG.episodes))
    renderer = OffscreenRenderer(32, 32)
    for i in (0, 6, 13):  # recorded in worker processes, regenerated here: same arrays
        ep = run_episode(i, SEED, CFG, renderer)
        sel = frames.episode == i
        assert sel.sum() == len(ep.frames)
        assert np.array_equal(frames.images[sel], np.stack([f[schema.IMAGE] for f in ep.frames]))
        for attr, key in [
            ("affordance", schema.AFFORDANCE),
            ("affordance_mask", schema.AFFORDANCE_MASK),
            ("state", schema.STATE),
            ("gt_affordance", schema.GT_AFFORDANCE),
        ]:
            assert np.array_equal(getattr(frames, attr)[sel], np.stack([f[key] for f in ep.frames])), attr
        assert (frames.object_id[sel] == i).all()
        assert np.array_equal(frames.properties["physical"][sel][0], ep.frames[0]["gt.physical"])
    renderer.close()


@pytest.mark.slow
def test_categories_are_balanced_and_truth_follows_the_sampler(recorded):
    out, counts, frames = recorded
    per_episode = {int(e): int(frames.gt_category[frames.episode == e][0]) for e in np.unique(frames.episode)}
    assert [per_episode[e] for e in range(14)] == [e % 7 for e in range(14)]
    assert counts.episodes_per_category == {c: 2 for c in schema.CATEGORIES}
    # gt.affordance is A(Y) of the instance the episode's generator draws
    from cap_torch.sim.episodes import episode_rng

    for e in range(14):
        obj = sample_instance(episode_rng(SEED, e), CFG.categories[e % 7], e, CFG)
        assert np.array_equal(frames.gt_affordance[frames.episode == e][0], affordances(obj))
    # the card's P(A=1 | C) table: cells the seed's tables 3 and 8 fix are exactly 0 or 1
    tp = counts.true_positive_episodes
    for cat, aff, want in [
        ("cabinet", "magnetic", 1), ("cabinet", "flammable", 0), ("shelf", "supportive", 1),
        ("table", "supportive", 1), ("ground", "traversable", 1), ("door", "movable", 0),
        ("box", "flammable", 1), ("chair", "supportive", 0), ("box", "traversable", 0),
    ]:
        assert tp[cat][aff] == want * counts.episodes_per_category[cat], (cat, aff)
    # each object instance lives in exactly one episode
    assert all(len(np.unique(frames.episode[frames.object_id == o])) == 1 for o in np.unique(frames.object_id))


@pytest.mark.slow
def test_card_and_counts_agree_with_the_arrays(recorded):
    out, counts, frames = recorded
    m = frames.affordance_mask
    wrong = (frames.affordance != frames.gt_affordance) & m
    assert counts.noise_rate == pytest.approx(wrong.sum() / m.sum())
    assert counts.noise_rate < 0.1
    assert counts.labelled_frames == int(m.any(1).sum())
    assert counts.category_labelled_frames == int((frames.category >= 0).sum())
    assert (frames.category[frames.category >= 0] == frames.gt_category[frames.category >= 0]).all()
    card = (out / "README.md").read_text()
    assert "label noise" in card and "| box | 2 |" in card
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["features"][schema.AFFORDANCE]["names"] == list(schema.AFFORDANCES)
    assert info["features"][schema.CATEGORY]["names"] == list(schema.CATEGORIES)
    assert info["cap_torch"]["seed"] == SEED
    stats = json.loads((out / "meta" / "stats.json").read_text())[schema.IMAGE]
    mean = frames.images.reshape(-1, 3).mean(0) / 255.0
    assert np.allclose(np.ravel(stats["mean"]), mean, atol=1e-6)  # not lerobot's uint8 sums
    assert not any(p.name.startswith(".") for p in out.parent.iterdir())  # no work folders left


@pytest.mark.slow
def test_loads_in_plain_lerobot_without_cap_torch(recorded):
    out, counts, _ = recorded
    code = (
        "import sys\n"
        "from lerobot.datasets.lerobot_dataset import LeRobotDataset\n"
        f"ds = LeRobotDataset('cap_torch/ds', root={str(out)!r})\n"
        "item = ds[0]\n"
        "assert not any(m.startswith('cap_torch') for m in sys.modules), 'cap_torch was imported'\n"
        "print(len(ds), tuple(item['observation.images.front'].shape), ds.meta.features['affordance']['names'])\n"
    )
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "PYTHONPATH": ""}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd="/", timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    n, shape, names = res.stdout.strip().splitlines()[-1].split(" ", 2)
    assert int(n) == counts.frames and shape == "(3,"
    assert "traversable" in names


@pytest.mark.slow
def test_killed_run_leaves_nothing_loadable_and_resume_finishes_identically(recorded, tmp_path, monkeypatch):
    out0, _, frames0 = recorded
    out = tmp_path / "ds"
    real = rec.record_chunk

    def dies_on_chunk_2(chunk, *args):
        if chunk == 2:
            raise KeyboardInterrupt
        return real(chunk, *args)

    monkeypatch.setattr(rec, "record_chunk", dies_on_chunk_2)
    with pytest.raises(KeyboardInterrupt):
        rec.record(CFG, out, seed=SEED, workers=1, progress=False)
    assert not out.exists()
    with pytest.raises(CapError, match="no dataset"):
        load_frames(out)
    with pytest.raises(CapError, match="another seed"):
        rec.record(CFG, out, seed=SEED + 1, workers=1, progress=False, resume=True)
    monkeypatch.setattr(rec, "record_chunk", real)
    calls = []
    monkeypatch.setattr(rec, "record_chunk", lambda c, *a: calls.append(c) or real(c, *a))
    rec.record(CFG, out, seed=SEED, workers=2, progress=False, resume=True)
    assert calls == [0, 1, 2]  # 0 and 1 were found complete; the workers simulated chunk 2 only
    a, b = frames0, load_frames(out)  # 2 workers vs 1 worker plus a resume with 2
    for name in ("images", "state", "action", "affordance", "affordance_mask", "category", "gt_affordance"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    with pytest.raises(CapError, match="already exists"):
        rec.record(CFG, out, seed=SEED, workers=1, progress=False)


@pytest.mark.slow
def test_incomplete_dataset_root_is_one_clear_error(recorded, tmp_path):
    import shutil

    out0, _, frames0 = recorded
    broken = tmp_path / "broken"
    shutil.copytree(out0, broken)
    (broken / "meta" / "stats.json").unlink()
    with pytest.raises(CapError, match="incomplete"):
        load_frames(broken)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "cap_torch.sim", *args], capture_output=True, text=True, cwd=REPO, timeout=120
    )


@pytest.mark.slow
def test_cli_bad_input_prints_one_line(recorded, tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    out0, _, frames0 = recorded
    cases = [
        (("record", "--out", str(out0), "--episodes", "1"), "already exists"),
        (("record", "--out", str(tmp_path / "x"), "--categories=box,sofa"), "'sofa'"),
        (("record", "--out", str(tmp_path / "y"), "--ranges={\"box\": {\"mass\": [3, 1]}}"), "impossible"),
        (("show", str(tmp_path / "missing")), "no dataset"),
    ]
    with ThreadPoolExecutor(max_workers=2) as pool:  # mostly interpreter start-up: two at a time
        done = list(pool.map(lambda case: _cli(*case[0]), cases))
    for (args, fragment), res in zip(cases, done):
        assert res.returncode == 2, (args, res.stderr)
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error:") and fragment in lines[0], res.stderr


@pytest.mark.slow
def test_show_writes_a_contact_sheet(recorded, tmp_path):
    from PIL import Image

    out0, _, frames0 = recorded
    png = tmp_path / "docs" / "sheet.png"  # a folder that does not exist yet
    res = _cli("show", str(out0), "--out", str(png), "--frames", "16")
    assert res.returncode == 0, res.stderr
    img = np.asarray(Image.open(png))
    assert img.shape[1] == 8 * 128 and img.shape[0] >= 2 * 128
    assert img.std() > 10


@pytest.mark.parametrize("shape", [(5, 8, 8, 3), (1, 1, 1, 3), (3, 7, 5, 3)])
def test_image_statistics_equal_sorting_every_pixel(shape):
    from cap_torch.data import image_stats

    rng = np.random.default_rng(sum(shape))
    images = (rng.integers(0, 256, shape) * rng.uniform(0, 1, (1, 1, 1, 3))).astype(np.uint8)
    x = images.reshape(-1, 3).astype(np.float64) / 255.0
    ref = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0)}
    ref.update({f"q{round(q * 100):02d}": np.quantile(x, q, axis=0) for q in (0.01, 0.1, 0.5, 0.9, 0.99)})
    stats = image_stats(images)
    for key, want in ref.items():
        np.testing.assert_allclose(stats[key].ravel(), want, rtol=0, atol=1e-12, err_msg=key)


def test_workers_simulate_without_lerobot_or_torch_and_match_this_process():
    from cap_torch.sim.workers import EpisodeStream

    renderer = OffscreenRenderer(CFG.image_size, CFG.image_size)
    with EpisodeStream(CFG, SEED, workers=2, ahead=3) as stream:
        assert stream.worker_modules() == [[], []]  # no lerobot, datasets, torch, pyarrow, pandas
        episodes = list(stream.run([4, 1, 9]))
    assert [ep.index for ep in episodes] == [4, 1, 9]  # in the order asked for
    for ep in episodes:
        here = run_episode(ep.index, SEED, CFG, renderer)
        assert len(ep.frames) == len(here.frames)
        for key in (schema.IMAGE, schema.STATE, schema.AFFORDANCE_MASK, schema.CATEGORY):
            assert all(np.array_equal(a[key], b[key]) for a, b in zip(ep.frames, here.frames)), key
    renderer.close()


def test_a_dead_worker_is_an_error_not_a_hang():
    from cap_torch.sim.workers import EpisodeStream

    with EpisodeStream(CFG, SEED, workers=2) as stream:
        stream._workers[0].proc.kill()
        stream._workers[0].proc.wait()
        with pytest.raises(CapError, match="simulation worker process .* exited"):
            list(stream.run(range(4)))


_FRAMES_DIGEST = (
    "import hashlib, os\n"
    "from cap_torch.sim.config import SimConfig\n"
    "from cap_torch.sim.episodes import run_episode\n"
    "from cap_torch.sim.gl import OffscreenRenderer\n"
    "cfg = SimConfig(episodes=4, bumper=True, image_size=32)\n"
    "ep = run_episode(3, 0, cfg, OffscreenRenderer(32, 32))\n"
    "h = hashlib.sha256()\n"
    "for f in ep.frames:\n"
    "    h.update(f['observation.images.front'].tobytes()); h.update(f['observation.images.bumper'].tobytes())\n"
    "print(os.environ.get('LP_NUM_THREADS'), len(ep.frames), h.hexdigest())\n"
)


def test_frames_are_the_same_whatever_number_of_render_threads():
    # select_backend has llvmpipe render in the calling thread; the pixels must not depend on it
    digests = []
    for threads in (None, "3"):
        env = {k: v for k, v in os.environ.items() if k not in ("LP_NUM_THREADS", "CAP_TORCH_GL_OK")}
        if threads is not None:
            env["LP_NUM_THREADS"] = threads
        out = subprocess.run([sys.executable, "-c", _FRAMES_DIGEST], env=env, capture_output=True, text=True, timeout=120, check=True)
        digests.append(out.stdout.split())
    assert [d[0] for d in digests] == ["0", "3"]  # unset: none; set: as the user set it
    assert digests[0][1] == digests[1][1] and int(digests[0][1]) > 5
    assert digests[0][2] == digests[1][2]
