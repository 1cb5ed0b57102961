"""Episodes: motion, label association within 1.5 m, strong/weak labels, determinism."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from cap_torch import schema
from cap_torch.sim.config import SimConfig
from cap_torch.sim.episodes import Label, associate, run_episode
from cap_torch.sim.gl import OffscreenRenderer
from cap_torch.sim.objects import sample_instance

K = schema.AFFORDANCES.index


@pytest.fixture(scope="module")
def renderer():
    r = OffscreenRenderer(32, 32)
    yield r
    r.close()


def test_association_on_a_scripted_trajectory():
    xs = [-5 + 0.5 * i for i in range(11)] + [0.2, 0.4, 0.4]  # frames 0..13
    positions = np.array([[x, 0.0] for x in xs])
    labels = [
        Label("movable", True, (0.0, 0.0), arrived=12),  # frames 0..11 were taken before it arrived
        Label("supportive", False, (0.4, 0.0), arrived=14),
    ]
    values, mask = associate(positions, labels, radius=1.5)
    assert np.flatnonzero(mask[:, K("movable")]).tolist() == [7, 8, 9, 10, 11]
    assert np.flatnonzero(mask[:, K("supportive")]).tolist() == [8, 9, 10, 11, 12, 13]
    assert mask.sum() == 11  # nothing else
    assert (values[mask[:, K("movable")], K("movable")] == 1).all()
    assert (values[mask[:, K("supportive")], K("supportive")] == 0).all()
    assert (values[~mask] == schema.UNKNOWN_AFFORDANCE).all()


def test_scripted_episode_labels_frames_near_the_spot_before_the_outcome(renderer):
    cfg = SimConfig(image_size=32, strong_fraction=1.0, probe_error=0.0, start_distance=(2.5, 3.0))
    box = sample_instance(np.random.default_rng(0), "box", 77, cfg)
    box = dataclasses.replace(box, anchoring="free", mass=2.0)
    ep = run_episode(0, 5, cfg, renderer, instance=box)
    pos = np.stack([f[schema.STATE][:2] for f in ep.frames])  # (F, 2)
    mask = np.stack([f[schema.AFFORDANCE_MASK] for f in ep.frames])  # (F, K)
    values = np.stack([f[schema.AFFORDANCE] for f in ep.frames])  # (F, K)
    by_name = {lab.affordance: lab for lab in ep.labels}
    assert set(by_name) == set(schema.AFFORDANCES)
    for name, lab in by_name.items():
        dist = np.linalg.norm(pos - np.asarray(lab.spot), axis=1)
        expect = (dist <= 1.5) & (np.arange(len(pos)) < lab.arrived) & (ep.visible >= cfg.min_visible_fraction)
        assert (mask[:, K(name)] == expect).all(), name
    assert by_name["movable"].value and not by_name["traversable"].value and not by_name["supportive"].value
    assert (values[mask[:, K("movable")], K("movable")] == 1).all()
    assert not mask[0].any()  # the robot starts further than 1.5 m away
    assert mask.any(1).sum() >= 15
    cats = np.array([f[schema.CATEGORY][0] for f in ep.frames])
    assert (cats[mask.any(1)] == schema.CATEGORIES.index("box")).all()
    assert (cats[~mask.any(1)] == schema.UNKNOWN_CATEGORY).all()
    for f in ep.frames:
        assert f[schema.GT_OBJECT_ID][0] == 77 and f[schema.GT_CATEGORY][0] == 0
        assert f[schema.IMAGE].shape == (32, 32, 3) and f[schema.IMAGE].dtype == np.uint8


def test_motion_is_straight_lines_and_point_turns(renderer):
    ep = run_episode(3, 0, SimConfig(image_size=32), renderer)
    act = np.stack([f[schema.ACTION] for f in ep.frames])  # (F, 2)
    assert not ((act[:, 0] != 0) & (act[:, 1] != 0)).any()  # never both at once
    st = np.stack([f[schema.STATE] for f in ep.frames])  # (F, 6)
    dt = 1.0 / 4
    turning = act[:, 1] != 0
    # during point turns the robot stays put and turns by omega * dt per frame
    moved = np.linalg.norm(np.diff(st[:, :2], axis=0), axis=1)
    assert (moved[turning[1:] & turning[:-1]] < 1e-9).all()
    dth = np.angle(np.exp(1j * np.diff(st[:, 2])))
    both = turning[1:] & turning[:-1] & (act[1:, 1] == act[:-1, 1])  # within one turn
    assert both.sum() >= 2
    assert np.allclose(np.abs(dth[both]), 1.0 * dt, atol=1e-6)


def test_episode_is_deterministic_and_depends_on_the_seed(renderer):
    cfg = SimConfig(image_size=32)
    a = run_episode(4, 11, cfg, renderer)
    b = run_episode(4, 11, cfg, renderer)
    c = run_episode(4, 12, cfg, renderer)
    assert len(a.frames) == len(b.frames)
    for fa, fb in zip(a.frames, b.frames):
        for key in fa:
            assert np.array_equal(np.asarray(fa[key]), np.asarray(fb[key])), key
    assert a.instance != c.instance


def test_measured_subset_and_weak_episodes(renderer):
    cfg = SimConfig(image_size=32, measured=("movable", "flammable"), strong_fraction=0.0)
    ep = run_episode(0, 0, cfg, renderer)
    mask = np.stack([f[schema.AFFORDANCE_MASK] for f in ep.frames])
    assert mask[:, K("movable")].any() and mask[:, K("flammable")].any()
    others = [K(a) for a in schema.AFFORDANCES if a not in ("movable", "flammable")]
    assert not mask[:, others].any()
    assert all(f[schema.CATEGORY][0] == schema.UNKNOWN_CATEGORY for f in ep.frames)


def test_camera_height_and_noise(renderer):
    quiet = run_episode(1, 0, SimConfig(image_size=32, camera_noise_std=0.0), renderer)
    noisy = run_episode(1, 0, SimConfig(image_size=32, camera_noise_std=8.0), renderer)
    d = noisy.frames[0][schema.IMAGE].astype(float) - quiet.frames[0][schema.IMAGE].astype(float)
    assert 5.0 < d.std() < 11.0  # Gaussian noise of std 8, clipped at 0 and 255
    assert math.isclose(SimConfig().camera_height, 1.2)


def test_missing_gl_backend_is_one_clear_error_and_leaves_no_folder(tmp_path):
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "CAP_TORCH_GL_OK"}
    env["MUJOCO_GL"] = "no_such_backend"
    cmd = [sys.executable, "-m", "cap_torch.sim", "record", "--out", str(tmp_path / "ds"), "--config", "smoke"]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2, res.stderr
    line = res.stderr.strip()
    assert line.startswith("error:") and "\n" not in line
    assert "no_such_backend" in line
    # exactly the packages scripts/setup.sh installs
    assert "apt-get install libegl1 libopengl0 libgl1-mesa-dri or apt-get install libosmesa6;" in line
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("category", ["box", "chair", "door"])
def test_visible_fraction_counts_the_objects_pixels(renderer, category):
    """The segmentation count equals the pixels that change when the object is hidden."""
    from cap_torch.sim.probes import World
    from cap_torch.sim.scene import build_scene

    cfg = SimConfig(image_size=32)
    obj = sample_instance(np.random.default_rng(3), category, 0, cfg)
    scene = build_scene(obj, np.random.default_rng(3), cfg, clutter=False)
    world = World(scene)
    x, y = scene.spot
    world.set_pose(x - 1.2, y, 0.0)
    renderer.set_model(world.model, "front")
    shown = renderer.render(world.data).astype(int)
    frac = renderer.visible_fraction(world.object_geoms)
    world.model.geom_rgba[world.object_geoms, 3] = 0.0  # the object, transparent
    hidden = renderer.render(world.data).astype(int)
    changed = float((np.abs(shown - hidden).max(-1) > 0).mean())
    assert frac > 0.03
    assert frac == pytest.approx(changed, abs=0.03)  # edges and colour coincidences differ slightly
    if category == "door":  # the wall around the door is not the object
        assert frac < 0.9
    world.model.geom_rgba[world.object_geoms, 3] = 1.0
    world.set_pose(x - 1.2, y, np.pi)  # facing away
    renderer.render(world.data)
    assert renderer.visible_fraction(world.object_geoms) == 0.0


def test_frames_that_do_not_show_the_object_get_no_label(renderer):
    cfg = SimConfig(image_size=32, min_visible_fraction=0.12)
    box = sample_instance(np.random.default_rng(0), "box", 77, cfg)
    ep = run_episode(0, 5, cfg, renderer, instance=box)
    mask = np.stack([f[schema.AFFORDANCE_MASK] for f in ep.frames]).any(1)  # (F,)
    assert ep.visible.shape == (len(ep.frames),)
    assert mask.any() and (ep.visible[mask] >= 0.12).all()
    loose = run_episode(0, 5, dataclasses.replace(cfg, min_visible_fraction=0.0), renderer, instance=box)
    loose_mask = np.stack([f[schema.AFFORDANCE_MASK] for f in loose.frames]).any(1)
    np.testing.assert_array_equal(loose.visible, ep.visible)  # the same episode
    assert (mask <= loose_mask).all() and (loose_mask & (ep.visible < 0.12)).any()
    assert (mask == (loose_mask & (ep.visible >= 0.12))).all()
