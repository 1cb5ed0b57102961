"""The dataset layer: LeRobot round trip, atomic writes, image statistics, object splits."""

import json
import subprocess
import sys

import numpy as np
import pytest

from cap_torch import schema
from cap_torch.data import (
    DatasetWriter,
    Frames,
    check_dataset_root,
    datasets_cache,
    load_frames,
    split_by_object,
)
from cap_torch.errors import CapError


def _frame(rng, size, cat, obj, labelled):
    aff = rng.integers(0, 2, 6).astype(np.float32)
    mask = np.zeros(6, bool)
    if labelled:
        mask[:3] = True
    return {
        schema.IMAGE: rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        schema.STATE: rng.normal(size=6),
        schema.ACTION: rng.normal(size=2),
        schema.AFFORDANCE: np.where(mask, aff, schema.UNKNOWN_AFFORDANCE),
        schema.AFFORDANCE_MASK: mask,
        schema.CATEGORY: cat if labelled else schema.UNKNOWN_CATEGORY,
        schema.GT_AFFORDANCE: aff,
        schema.GT_CATEGORY: cat,
        schema.GT_OBJECT_ID: obj,
        "gt.mass": np.float32(obj * 0.5),
    }


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    rng = np.random.default_rng(0)
    root = tmp_path_factory.mktemp("data") / "ds"
    w = DatasetWriter(root, fps=4, image_size=12, property_features={"mass": {"dtype": "float32"}})
    episodes = []
    for e in range(14):
        frames = [_frame(rng, 12, e % 7, 100 + e, labelled=i % 2 == 0) for i in range(3)]
        w.add_episode(frames)
        episodes.append(frames)
    assert not root.exists(), "the dataset must not appear before finalize()"
    w.finalize()
    return root, episodes


def test_round_trip_is_exact(recorded):
    root, episodes = recorded
    frames = load_frames(root)
    flat = [f for ep in episodes for f in ep]
    assert len(frames) == len(flat) == 42
    np.testing.assert_array_equal(frames.images, np.stack([f[schema.IMAGE] for f in flat]))
    np.testing.assert_array_equal(frames.affordance, np.stack([f[schema.AFFORDANCE] for f in flat]))
    np.testing.assert_array_equal(frames.affordance_mask, np.stack([f[schema.AFFORDANCE_MASK] for f in flat]))
    np.testing.assert_array_equal(frames.category, [f[schema.CATEGORY] for f in flat])
    np.testing.assert_array_equal(frames.object_id, [f[schema.GT_OBJECT_ID] for f in flat])
    np.testing.assert_array_equal(frames.episode, np.repeat(np.arange(14), 3))
    np.testing.assert_allclose(frames.properties["mass"].reshape(-1), [f["gt.mass"] for f in flat])
    assert frames.affordance_names == schema.AFFORDANCES and frames.category_names == schema.CATEGORIES


def test_image_stats_are_exact(recorded):
    root, episodes = recorded
    imgs = np.stack([f[schema.IMAGE] for ep in episodes for f in ep]).astype(np.float64) / 255
    stats = json.loads((root / "meta" / "stats.json").read_text())[schema.IMAGE]
    np.testing.assert_allclose(np.ravel(stats["mean"]), imgs.reshape(-1, 3).mean(0), rtol=1e-12)
    np.testing.assert_allclose(np.ravel(stats["std"]), imgs.reshape(-1, 3).std(0), rtol=1e-12)


def test_load_frames_gives_what_lerobot_returns(recorded, tmp_path):
    """Every array of load_frames equals what LeRobotDataset.__getitem__ returns, frame by frame."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root, _ = recorded
    frames = load_frames(root)
    with datasets_cache(tmp_path / "cache"):
        ds = LeRobotDataset("x/y", root=root)
        items = [ds[i] for i in range(len(ds))]
    assert len(frames) == len(items) == 42

    def stacked(key):
        return np.stack([item[key].numpy() for item in items])

    # lerobot returns images as float (3, H, W) in [0, 1], the uint8 pixels divided by 255
    pixels = np.round(stacked(schema.IMAGE).transpose(0, 2, 3, 1) * 255)
    np.testing.assert_array_equal(frames.images, pixels.astype(np.uint8))
    for got, key in [
        (frames.state, schema.STATE), (frames.action, schema.ACTION), (frames.affordance, schema.AFFORDANCE),
        (frames.affordance_mask, schema.AFFORDANCE_MASK), (frames.category, schema.CATEGORY),
        (frames.gt_affordance, schema.GT_AFFORDANCE), (frames.gt_category, schema.GT_CATEGORY),
        (frames.object_id, schema.GT_OBJECT_ID), (frames.episode, "episode_index"),
        (frames.properties["mass"], "gt.mass"),
    ]:
        want = stacked(key)
        assert got.size == want.size and np.array_equal(got.reshape(want.shape), want), key
    assert frames.fps == ds.fps
    assert not any((tmp_path / "cache").glob("*")), "the datasets cache folder is removed afterwards"


@pytest.mark.slow
def test_plain_lerobot_reads_it(recorded, tmp_path):
    root, _ = recorded
    code = (
        "import sys; from lerobot.datasets.lerobot_dataset import LeRobotDataset;"
        f"ds = LeRobotDataset('x/y', root={str(root)!r}); item = ds[4];"
        "assert 'cap_torch' not in sys.modules;"
        "print(len(ds), tuple(item['observation.images.front'].shape), item['affordance'].tolist())"
    )
    env = {"HF_HUB_OFFLINE": "1", "PATH": "", "HF_DATASETS_CACHE": str(tmp_path / "cache")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    n, shape = out.stdout.split(" (")[0], out.stdout.split("(")[1].split(")")[0]
    assert n == "42" and shape == "3, 12, 12"


def test_existing_output_is_refused_and_kept(recorded, tmp_path):
    root, _ = recorded
    before = sorted(p.name for p in root.rglob("*"))
    with pytest.raises(CapError, match="already exists.*--overwrite"):
        DatasetWriter(root, fps=4, image_size=12)
    assert sorted(p.name for p in root.rglob("*")) == before


def test_unfinished_recording_does_not_load(tmp_path):
    rng = np.random.default_rng(1)
    root = tmp_path / "killed"
    w = DatasetWriter(root, fps=4, image_size=8)
    w.add_episode([_frame(rng, 8, 0, 1, True)])
    # no finalize(): as after a kill
    with pytest.raises(CapError, match="unfinished recording"):
        load_frames(root)


def test_missing_files_are_named(recorded, tmp_path):
    import shutil

    root, _ = recorded
    broken = tmp_path / "broken"
    shutil.copytree(root, broken)
    (broken / "meta" / "stats.json").unlink()
    with pytest.raises(CapError, match="incomplete.*meta/stats.json"):
        check_dataset_root(broken)


def test_wrong_image_size_is_an_error(tmp_path):
    rng = np.random.default_rng(2)
    w = DatasetWriter(tmp_path / "ds", fps=4, image_size=8)
    with pytest.raises(CapError, match=r"must be uint8 \(8, 8, 3\)"):
        w.add_episode([_frame(rng, 12, 0, 1, True)])


def test_split_by_object_is_disjoint_and_balanced():
    rng = np.random.default_rng(3)
    n_obj = 70
    obj = np.repeat(np.arange(n_obj), 4)
    cat = obj % 7
    k = 6
    frames = Frames(
        images=np.zeros((len(obj), 2, 2, 3), np.uint8),
        state=np.zeros((len(obj), 6), np.float32),
        action=np.zeros((len(obj), 2), np.float32),
        affordance=np.zeros((len(obj), k), np.float32),
        affordance_mask=np.ones((len(obj), k), bool),
        category=cat,
        gt_affordance=rng.integers(0, 2, (len(obj), k)).astype(np.float32),
        gt_category=cat,
        object_id=obj,
        episode=obj,
    )
    parts = split_by_object(frames, (0.6, 0.2, 0.2), seed=0)
    ids = [set(p.object_id.tolist()) for p in parts]
    assert not (ids[0] & ids[1]) and not (ids[0] & ids[2]) and not (ids[1] & ids[2])
    assert sum(len(p) for p in parts) == len(frames)
    assert [len(i) for i in ids] == [42, 14, 14]  # 6/2/2 objects of each of the 7 categories
    for p in parts:
        assert np.bincount(p.gt_category, minlength=7).min() > 0
    again = split_by_object(frames, (0.6, 0.2, 0.2), seed=0)
    assert all(np.array_equal(a.object_id, b.object_id) for a, b in zip(parts, again))
    with pytest.raises(CapError, match="sum to 1"):
        split_by_object(frames, (0.6, 0.6))


def test_faster_save_episode_writes_the_bytes_lerobot_writes(tmp_path, monkeypatch):
    """The replaced steps of lerobot's save_episode (batched embedding, per-value pixel counts,
    frames from memory) leave every file byte for byte as lerobot's own code writes it."""
    import hashlib
    import shutil

    from cap_torch import lerobot_shim

    assert lerobot_shim.shim_applies(), (
        f"installed lerobot/datasets are not {lerobot_shim.SHIM_VERSIONS}: check faster_save_episode "
        "against the new versions and update SHIM_VERSIONS"
    )
    rng = np.random.default_rng(4)
    # an episode past 100 frames makes lerobot sample a subset of its images for the statistics
    episodes = [[_frame(rng, 12, 1, 7, labelled=i % 3 == 0) for i in range(n)] for n in (3, 120, 2)]
    episodes[1][5][schema.IMAGE][..., 2] = 77  # a constant channel somewhere does not matter
    root = tmp_path / "ds"
    calls = []
    batched = lerobot_shim.embed_images_batched
    monkeypatch.setattr(lerobot_shim, "embed_images_batched", lambda ds: calls.append(len(ds)) or batched(ds))

    def write(shim: bool) -> dict[str, str]:
        monkeypatch.setattr(lerobot_shim, "shim_applies", lambda: shim)
        w = DatasetWriter(root, fps=4, image_size=12, property_features={"mass": {"dtype": "float32"}}, overwrite=True)
        for ep in episodes:
            w.add_episode(ep)
        w.finalize()
        files = {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in root.rglob("*") if p.is_file()}
        shutil.rmtree(root)  # the same path both times: lerobot's parquet metadata depends on it
        return files

    own = write(shim=False)
    assert calls == []
    faster = write(shim=True)
    assert calls == [3, 120, 2]
    assert "data/chunk-000/file-000.parquet" in own and "meta/episodes/chunk-000/file-000.parquet" in own
    assert faster == own


@pytest.mark.parametrize("shape", [(50, 3), (7, 3), (300, 1)])
def test_pixel_counts_give_lerobots_running_statistics(shape):
    from lerobot.datasets.compute_stats import RunningQuantileStats

    from cap_torch.lerobot_shim import uint8_update

    rng = np.random.default_rng(shape[0])
    batch = rng.integers(0, 256, shape).astype(np.uint8)
    batch[:, 0] = np.minimum(batch[:, 0], 9)  # a narrow channel: few, close histogram bins
    ref, fast = RunningQuantileStats(), RunningQuantileStats()
    ref.update(batch)
    uint8_update(RunningQuantileStats.update)(fast, batch)
    want, got = ref.get_statistics(), fast.get_statistics()
    assert want.keys() == got.keys()
    for key in want:
        assert want[key].dtype == got[key].dtype and np.array_equal(want[key], got[key]), key
    # a later batch, or any other dtype, is lerobot's own update
    uint8_update(RunningQuantileStats.update)(fast, batch[:3])
    ref.update(batch[:3])
    assert all(np.array_equal(v, fast.get_statistics()[k]) for k, v in ref.get_statistics().items())
