"""Images larger than memory (cap_torch.data.mapped): the mapped reader gives exactly the frames of
the in-memory one, training on them gives the same model, and the decoded file is written atomically."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from synthetic_dataset import record_synthetic_dataset

from cap_torch.data import Frames, MappedImages, load_frames, reader, split_by_object
from cap_torch.data import mapped as M
from cap_torch.errors import CapError
from cap_torch.models import ModelConfig, TrainConfig, fit


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return record_synthetic_dataset(tmp_path_factory.mktemp("mapped") / "ds", objects_per_category=2, frames_per_object=5,
                                    size=16, seed=3)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CAP_TORCH_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def _same_frames(a: Frames, b: Frames) -> None:
    np.testing.assert_array_equal(np.asarray(a.images), np.asarray(b.images))
    for f in dataclasses.fields(Frames):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "images":
            continue
        if isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y, err_msg=f.name)
        elif f.name == "properties":
            assert x.keys() == y.keys()
            for k in x:
                np.testing.assert_array_equal(x[k], y[k], err_msg=k)
        else:
            assert x == y, f.name


def test_mapped_frames_are_the_in_memory_frames(dataset, cache, monkeypatch):
    memory = load_frames(dataset, mapped=False)
    mapped = load_frames(dataset, mapped=True)
    assert isinstance(mapped.images, MappedImages) and isinstance(mapped.images.base, np.memmap)
    assert mapped.images.shape == memory.images.shape and mapped.images.dtype == np.uint8
    _same_frames(memory, mapped)
    files = sorted(cache.iterdir())  # the frames and their record (shape, size, checksum)
    assert [f.name for f in files[1:]] == [files[0].name + ".json"] and files[0].stat().st_size == memory.images.nbytes
    # a second load reads the file it wrote: no image is decoded again
    stamp = files[0].stat().st_mtime_ns
    decoded = []
    real = reader._decode_pngs
    monkeypatch.setattr(reader, "_decode_pngs", lambda *a, **k: decoded.append(1) or real(*a, **k))
    _same_frames(memory, load_frames(dataset, mapped=True))
    assert files[0].stat().st_mtime_ns == stamp
    assert decoded == []
    # small sets stay in memory by default
    assert isinstance(load_frames(dataset).images, np.ndarray)


def test_indexing_and_subsets_read_the_same_frames(dataset, cache):
    memory, mapped = load_frames(dataset, mapped=False), load_frames(dataset, mapped=True)
    idx = np.array([7, 0, 3, 3, 11])
    np.testing.assert_array_equal(mapped.images[idx], memory.images[idx])
    np.testing.assert_array_equal(mapped.images[torch.tensor(idx)], memory.images[idx])
    np.testing.assert_array_equal(mapped.images[2:9], memory.images[2:9])
    np.testing.assert_array_equal(mapped.images[5], memory.images[5])
    mask = memory.gt_category == memory.gt_category[0]
    np.testing.assert_array_equal(mapped.images[mask], memory.images[mask])
    for a, b in zip(split_by_object(memory, [0.5, 0.5], seed=1), split_by_object(mapped, [0.5, 0.5], seed=1)):
        assert isinstance(b.images, MappedImages)
        _same_frames(a, b)
        sub = np.array([len(a) - 1, 0])
        _same_frames(a.subset(sub), b.subset(sub))  # a subset of a subset


def test_training_on_mapped_frames_gives_the_same_model(dataset, cache):
    mcfg = ModelConfig(image_size=16, channels=(4, 8), blocks_per_stage=0, embed_dim=3)
    tcfg = TrainConfig(steps=4, batch_size=8, warmup_steps=1, eval_every=2, checkpoint_every=2, eval_batch_size=16)
    models = []
    for mapped in (False, True):
        train, val = split_by_object(load_frames(dataset, mapped=mapped), [0.7, 0.3], seed=0)
        models.append(fit(train, val, mcfg, tcfg, progress=False)[0].state_dict())
    assert models[0].keys() == models[1].keys()
    for k in models[0]:
        torch.testing.assert_close(models[0][k], models[1][k], rtol=0, atol=0, msg=k)


def test_an_interrupted_decode_leaves_no_file(tmp_path):
    def blocks():
        yield 0, np.zeros((2, 4, 4, 3), np.uint8)
        raise CapError("the image of frame 2 is damaged")

    target = tmp_path / "x.u8"
    with pytest.raises(CapError, match="frame 2"):
        M.decode_into_file(target, 4, (4, 4, 3), blocks())
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(CapError, match="decoded 2 frames"):
        M.decode_into_file(target, 4, (4, 4, 3), iter([(0, np.zeros((2, 4, 4, 3), np.uint8))]))
    assert list(tmp_path.iterdir()) == []


def test_an_unwritable_cache_is_one_line_naming_the_setting(dataset, tmp_path, monkeypatch):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("x")
    monkeypatch.setenv("CAP_TORCH_CACHE", str(blocker))
    with pytest.raises(CapError, match="CAP_TORCH_CACHE") as err:
        load_frames(dataset, mapped=True)
    assert "\n" not in str(err.value)
