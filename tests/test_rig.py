"""The rig's rule: no sensor is placed, aimed, zoomed or cropped with what only the simulator knows
of the object (its pose, size, category or variant).

For one robot trajectory, scenes with other targets (other categories, sizes and so positions)
must give every camera the same parameters, frame for frame: its position, its orientation and
its field of view when it renders. The preset's rig obeys it; the oracle fovea (``sim.fovea``,
kept as a reference row) breaks it, which shows the test can fail.
"""

import numpy as np
import pytest

from cap_torch.config import load_config
from cap_torch.sim.config import SimConfig

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

#: One robot trajectory (x, y, heading): a drive towards the spot with a turn on the way.
TRAJECTORY = [(-3.0 + 0.25 * i, 0.3 - 0.02 * i, 0.2 - 0.04 * i) for i in range(10)]


def _camera_parameters(cfg: SimConfig, category: str, seed: int) -> list[list[tuple]]:
    """Per frame of :data:`TRAJECTORY`: (camera name, position, orientation, fovy) of every render."""
    from cap_torch.sim import scene as scene_mod
    from cap_torch.sim.episodes import Timing, _Camera, episode_rng
    from cap_torch.sim.gl import OffscreenRenderer
    from cap_torch.sim.objects import sample_instance
    from cap_torch.sim.probes import World

    class Recording(OffscreenRenderer):
        def render(self, data, camera=None):
            if camera is None:
                cam = self._camera.fixedcamid
                name = self._mj.mj_id2name(self._model, self._mj.mjtObj.mjOBJ_CAMERA.value, cam)
                self.seen.append((name, data.cam_xpos[cam].copy(), data.cam_xmat[cam].copy(), float(self._model.cam_fovy[cam])))
            return super().render(data, camera)

    rng = episode_rng(seed, 0)
    obj = sample_instance(rng, category, object_id=0, cfg=cfg)
    view = scene_mod._View.draw(np.random.default_rng(0), cfg)  # the episode's mount draws, the same for every target
    original = scene_mod._View.draw
    scene_mod._View.draw = classmethod(lambda cls, rng, cfg: view)
    try:
        world = World(scene_mod.build_scene(obj, rng, cfg), fps=cfg.fps)
    finally:
        scene_mod._View.draw = original
    renderer = Recording(32, 32)
    renderer.seen = []
    try:
        cam = _Camera(world, renderer, rng, 0.0, Timing(), foot_radius=0.5 * np.hypot(obj.width, obj.depth) + 0.1)
        frames = []
        for pose in TRAJECTORY:
            world.set_pose(*pose)
            renderer.seen = []
            cam(world, (0.0, 0.0))
            frames.append(renderer.seen)
    finally:
        renderer.close()
    return frames


def _same(a: list[list[tuple]], b: list[list[tuple]]) -> bool:
    return len(a) == len(b) and all(
        len(fa) == len(fb) and all(na == nb and np.allclose(pa, pb) and np.allclose(ma, mb) and ya == yb
                                   for (na, pa, ma, ya), (nb, pb, mb, yb) in zip(fa, fb))
        for fa, fb in zip(a, b)
    )


TARGETS = [("box", 1), ("box", 7), ("chair", 2), ("table", 3), ("door", 4)]  # other sizes, and so other positions


def _rig_obeys(cfg: SimConfig) -> bool:
    reference = _camera_parameters(cfg, *TARGETS[0])
    return all(_same(reference, _camera_parameters(cfg, *t)) for t in TARGETS[1:])


def test_the_presets_rig_gives_every_camera_the_same_parameters_whatever_the_target():
    cfg = load_config(SimConfig, "sim", "default")
    frames = _camera_parameters(cfg, *TARGETS[0])
    names = {name for frame in frames for name, *_ in frame}
    assert names == {"front", "bumper"}, names  # both cameras render on every frame
    assert all(len(frame) == 2 for frame in frames)
    assert _rig_obeys(cfg)


@pytest.mark.parametrize("cfg", [SimConfig(), SimConfig(bumper=True)], ids=["front", "bumper"])
def test_a_rig_of_fixed_cameras_obeys_the_rule(cfg):
    assert _rig_obeys(cfg)


def test_the_oracle_fovea_breaks_the_rule_so_it_is_a_reference_only():
    cfg = SimConfig(fovea=True)
    a, b = _camera_parameters(cfg, *TARGETS[0]), _camera_parameters(cfg, *TARGETS[2])
    assert not _same(a, b)
    fovea = [(x, y) for fa, fb in zip(a, b) for x, y in zip(fa, fb) if x[0] == "fovea"]
    assert fovea and any(x[3] != y[3] for x, y in fovea)  # zoomed by the target's true size
    assert any(not np.allclose(x[2], y[2]) for x, y in fovea)  # turned to the target's true position
    assert _rig_obeys(load_config(SimConfig, "sim", "default", ["--fovea=true", "--bumper=false"])) is False


def test_a_rig_has_one_second_camera():
    from cap_torch.errors import ConfigError

    with pytest.raises(ConfigError, match="sim.fovea and sim.bumper are both true"):
        SimConfig(fovea=True, bumper=True)
