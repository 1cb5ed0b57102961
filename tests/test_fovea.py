"""The fovea camera (``sim.fovea``): rendered beside the front camera, stored as its own LeRobot
image feature, read back beside the front image, and taken by a trunk of its own in the encoder."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from cap_torch import schema
from cap_torch.data import DatasetWriter, image_stats, load_frames, split_by_object
from cap_torch.errors import CapError
from cap_torch.inputs import fit_size
from cap_torch.models import CAPModel, ModelConfig, TrainConfig, fit
from cap_torch.models.config import AugmentConfig
from cap_torch.models.encoder import Encoder, apply_augment
from cap_torch.models.export import export_onnx
from cap_torch.models.frames import frame_tensors, to_pixels
from cap_torch.models.ood import feature_count, stage_features
from cap_torch.models.synthetic import synthetic_frames
from cap_torch.models.training import score

TINY = dict(image_size=16, channels=(8, 16), blocks_per_stage=0, embed_dim=4)


def test_the_fovea_frames_the_objects_foot_and_leaves_the_episode_as_it_was():
    from cap_torch.sim.config import SimConfig
    from cap_torch.sim.episodes import _Camera, episode_rng, run_episode
    from cap_torch.sim.gl import OffscreenRenderer
    from cap_torch.sim.objects import sample_instance
    from cap_torch.sim.probes import World
    from cap_torch.sim.scene import build_scene

    renderer = OffscreenRenderer(64, 64)
    plain = run_episode(0, 3, SimConfig(), renderer)  # episode 0: a box
    with_fovea = run_episode(0, 3, SimConfig(fovea=True), renderer)
    assert len(plain.frames) == len(with_fovea.frames)
    for a, b in zip(plain.frames, with_fovea.frames):
        assert schema.FOVEA not in a and b[schema.FOVEA].shape == (64, 64, 3) and b[schema.FOVEA].dtype == np.uint8
        for key in (schema.IMAGE, schema.STATE, schema.AFFORDANCE, schema.AFFORDANCE_MASK):
            np.testing.assert_array_equal(a[key], b[key])  # its noise has a stream of its own
    assert not np.array_equal(with_fovea.frames[0][schema.FOVEA], with_fovea.frames[0][schema.IMAGE])

    # the first frame (2-3 m away): the object fills far more of the fovea than of the front view,
    # and the fovea's field of view spans the foot's circle as seen from the camera
    cfg = SimConfig(fovea=True)
    rng = episode_rng(3, 0)
    obj = sample_instance(rng, cfg.categories[0], object_id=0, cfg=cfg)
    world = World(build_scene(obj, rng, cfg), fps=cfg.fps)
    radius = 0.5 * math.hypot(obj.width, obj.depth) + 0.1
    cam = _Camera(world, renderer, rng, 0.0, with_fovea.timing, foot_radius=radius)
    world.set_pose(-2.5, 0.0, 0.0)
    cam(world, (0.0, 0.0))
    front = cam.visible[-1]
    renderer.render(world.data, camera=cam.second_id)
    fovea = renderer.visible_fraction(world.object_geoms)
    assert fovea > 4 * front > 0
    dist = np.linalg.norm(world.data.cam_xpos[cam.second_id] - world.data.xpos[world.target_body])
    assert world.model.cam_fovy[cam.second_id] == pytest.approx(2 * math.degrees(math.atan(radius / dist)), rel=1e-6)
    renderer.close()


def _write(root, fovea: bool, rng):
    writer = DatasetWriter(root, fps=4, image_size=8, second_camera=schema.FOVEA if fovea else None, overwrite=True)
    k = len(schema.AFFORDANCES)
    views = []
    for ep in range(2):
        frames = []
        for _ in range(3):
            front, fov = rng.integers(0, 256, (2, 8, 8, 3), dtype=np.uint8)
            views.append((front, fov))
            frames.append({
                schema.IMAGE: front, **({schema.FOVEA: fov} if fovea else {}),
                schema.STATE: np.zeros(6, np.float32), schema.ACTION: np.zeros(2, np.float32),
                schema.AFFORDANCE: np.zeros(k, np.float32), schema.AFFORDANCE_MASK: np.ones(k, bool),
                schema.CATEGORY: np.array([0]), schema.GT_AFFORDANCE: np.zeros(k, np.float32),
                schema.GT_CATEGORY: np.array([0]), schema.GT_OBJECT_ID: np.array([ep]),
            })
        writer.add_episode(frames)
    return writer.finalize(), views


@pytest.mark.parametrize("mapped", [False, True])
def test_a_fovea_dataset_reads_back_as_both_views_side_by_side(tmp_path, monkeypatch, mapped):
    monkeypatch.setenv("CAP_TORCH_CACHE", str(tmp_path / "cache"))
    root, views = _write(tmp_path / "ds", True, np.random.default_rng(0))
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["features"][schema.FOVEA]["shape"] == [8, 8, 3] and info["features"][schema.FOVEA]["dtype"] == "image"
    frames = load_frames(root, mapped=mapped)
    assert frames.images.shape == (6, 8, 16, 3)
    for i, (front, fov) in enumerate(views):
        np.testing.assert_array_equal(np.asarray(frames.images[i]), np.concatenate([front, fov], axis=1))
    stats = json.loads((root / "meta" / "stats.json").read_text())
    for key, j in ((schema.IMAGE, 0), (schema.FOVEA, 1)):  # each camera's own statistics, over every pixel
        want = image_stats(np.stack([v[j] for v in views]))
        np.testing.assert_allclose(np.asarray(stats[key]["mean"]), want["mean"], rtol=1e-6)
    plain, _ = _write(tmp_path / "plain", False, np.random.default_rng(0))
    assert load_frames(plain).images.shape == (6, 8, 8, 3)


def test_the_fovea_trunk_takes_the_right_half_and_z_is_both_trunks_pooled():
    torch.manual_seed(0)
    enc = Encoder((4, 8), 5, 0, second_view=True).eval()
    x = torch.rand(3, 3, 16, 32)
    centred = (x - 0.5) / 0.25
    want = enc.proj(torch.cat([enc.features(centred[..., :16]).mean((2, 3)), enc.second_features(centred[..., 16:]).mean((2, 3))], 1))
    with torch.no_grad():
        torch.testing.assert_close(enc(x), want, atol=1e-5, rtol=1e-5)
        feats, z = stage_features(enc, x, with_z=True)
        torch.testing.assert_close(z, want, atol=1e-5, rtol=1e-5)
        assert feats.shape == (3, feature_count(ModelConfig(channels=(4, 8), second_view=True))) == (3, 2 * (3 + 4 + 8))  # both views' stages
        y = x.clone()
        y[..., 16:] = torch.rand(3, 3, 16, 16)  # another fovea image: only the fovea's half of the pooled output moves
        assert torch.equal(enc.pooled(x)[:, :8], enc.pooled(y)[:, :8]) and not torch.equal(enc.pooled(x)[:, 8:], enc.pooled(y)[:, 8:])
        moved = stage_features(enc, y)
        assert torch.equal(moved[:, :15], feats[:, :15]) and not torch.equal(moved[:, 15:], feats[:, 15:])


def test_augmentation_changes_each_view_within_its_own_frame():
    front, fov = torch.rand(2, 1, 3, 8, 8)
    cfg = AugmentConfig(flip=True, shift=0, hue=0, saturation=0, brightness=0, contrast=0)
    out = apply_augment(torch.cat([front, fov], 3), cfg, {"flip": torch.tensor([True])}, n_views=2)
    torch.testing.assert_close(out, torch.cat([front.flip(-1), fov.flip(-1)], 3))  # not the views swapped
    whole = apply_augment(torch.cat([front, fov], 3), cfg, {"flip": torch.tensor([True])})  # one view: the frame flips
    torch.testing.assert_close(whole, torch.cat([fov.flip(-1), front.flip(-1)], 3))


def test_a_fovea_model_exports_and_refuses_frames_without_the_fovea(tmp_path):
    torch.manual_seed(0)
    model = CAPModel(ModelConfig(**TINY, second_view=True))
    assert model.config.input_size == (16, 32)
    export_onnx(model, tmp_path / "m.onnx")  # checked against PyTorch on random 16x32 frames
    with pytest.raises(CapError, match="side by side"):
        to_pixels(np.zeros((1, 16, 16, 3), np.uint8), model.config.input_size)
    with pytest.raises(CapError, match="side by side"):
        fit_size(np.zeros((2, 24, 24, 3), np.uint8), model.config.input_size, resize=True, source="frames")
    np.testing.assert_array_equal(fit_size(np.ones((2, 8, 16, 3), np.uint8), (16, 32), resize=True, source="x"), np.ones((2, 16, 32, 3)))


def test_a_fovea_that_shows_what_the_front_view_cuts_off_is_used():
    """The lower part of the objects (their shape, the exceptions' dark band) is cut off the
    front view; the fovea shows the whole object. Fitted on the same frames, the fovea model
    gets the category and the set of affordances right far more often than the front-only one."""
    frames = synthetic_frames(12, 4, image_size=16, seed=0, label_fraction=1.0, variant_fraction=0.5)
    front = np.array(frames.images)
    front[:, 11:] = 128  # the bottom of the frame out of view
    cfg = TrainConfig(steps=300, batch_size=32, warmup_steps=1, eval_every=300, checkpoint_every=1000, lr=1e-2, balance=1.0)
    errors = {}
    for name, images in (("front", front), ("fovea", np.concatenate([front, np.asarray(frames.images)], axis=2))):
        train, val, test = split_by_object(dataclasses.replace(frames, images=images), (0.6, 0.2, 0.2), seed=0)
        torch.manual_seed(0)
        model, _ = fit(train, val, ModelConfig(**{**TINY, "image_size": 0, "direct_weight": 1.0}), cfg, progress=False)
        assert model.config.second_view == (name == "fovea")
        errors[name] = score(model, frame_tensors(test, model.config))
    assert errors["fovea"]["error/category"] < 0.5 * errors["front"]["error/category"], errors
    assert errors["fovea"]["error/group"] < 0.6 * errors["front"]["error/group"], errors
