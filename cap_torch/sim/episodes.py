"""One episode: the robot approaches one object, experiments on it, and labels its frames.

The robot moves only straight forward/backward and by point turns (section 6.1.1). Free-space
motion is kinematic; the experiments run in physics. Frames are taken every ``1/fps`` seconds
throughout. An experiment's outcome arrives when it ends and is attached to every frame taken
up to then while the robot was within ``association_radius`` of the experiment's spot and the
object covered at least ``min_visible_fraction`` of the image (MuJoCo's segmentation render);
other frames stay unlabelled. Category labels are attached to labelled frames of strongly labelled
episodes only (section 5.5). Truth (``gt.*``) is stored on every frame. The probes' continuous
measurements (the push force, the cup's rest height; ``schema.CONTINUOUS``) reach frames by the
same rule, each with a flag that says whether it is only a lower bound (right-censored).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from cap_torch import schema
from cap_torch.sim.config import SimConfig
from cap_torch.sim.gl import OffscreenRenderer
from cap_torch.sim.objects import Instance, affordances, property_values, sample_instance
from cap_torch.sim.probes import World, drive, place_cup, probe
from cap_torch.sim.scene import MAX_BEARING, build_scene

PHYSICAL = ("traversable", "movable", "supportive")


def episode_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of episode ``index``: the same whatever worker records it."""
    return np.random.default_rng([int(seed), int(index), 0x0FF1CE])


@dataclass
class Timing:
    """Wall time per stage, summed over episodes (seconds)."""

    physics: float = 0.0
    rendering: float = 0.0
    scene: float = 0.0
    frames: int = 0

    def add(self, other: Timing) -> None:
        self.physics += other.physics
        self.rendering += other.rendering
        self.scene += other.scene
        self.frames += other.frames


@dataclass
class Label:
    """An experiment's outcome, where it was measured and the frame count when it arrived."""

    affordance: str
    value: bool
    spot: tuple[float, float]
    arrived: int  # frames recorded before the outcome was known


@dataclass
class Measurement:
    """A probe's continuous measurement: its value in ``schema.CONTINUOUS_UNITS``, whether it is
    right-censored (the true value lies above ``value``), where and when it arrived."""

    name: str
    value: float
    censored: bool
    spot: tuple[float, float]
    arrived: int


@dataclass
class Episode:
    """A recorded episode: frames as feature dicts plus a summary for reports."""

    index: int
    instance: Instance
    frames: list[dict]
    labels: list[Label]
    strong: bool
    truth: np.ndarray  # (K,) A(Y)
    visible: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (F,) fraction of pixels showing the object
    timing: Timing = field(default_factory=Timing)
    measurements: list[Measurement] = field(default_factory=list)


class _Camera:
    """Takes frames: renders, adds noise, remembers pose and action."""

    def __init__(self, world: World, renderer: OffscreenRenderer, rng: np.random.Generator, noise: float, timing: Timing,
                 foot_radius: float = 0.0):
        self.world, self.renderer, self.rng, self.noise, self.timing = world, renderer, rng, noise, timing
        renderer.set_model(world.model, "front")
        # the rig's second camera, if any (sim.bumper, or the oracle sim.fovea), and its dataset key
        self.second_key, self.second_id = next(
            ((key, renderer.camera_id(name)) for key, name in ((schema.BUMPER, "bumper"), (schema.FOVEA, "fovea"))
             if renderer.camera_id(name) >= 0), (None, -1))
        # the oracle's view must cover the foot's circle of this radius (m) around the target's origin
        self.foot_radius = foot_radius
        # the second camera's pixel noise from a stream of its own: the episode's draws stay those of a recording without it
        self.second_rng = np.random.default_rng(rng.bit_generator.seed_seq.spawn(1)[0]) if self.second_id >= 0 else None
        self.images: list[np.ndarray] = []
        self.second: list[np.ndarray] = []
        self.states: list[np.ndarray] = []
        self.actions: list[tuple[float, float]] = []
        self.visible: list[float] = []
        self.phase = 0.0  # seconds since the last frame

    def __call__(self, world: World, action: tuple[float, float]) -> None:
        t0 = time.perf_counter()
        img = self._noisy(self.renderer.render(world.data))  # (H, W, 3) uint8
        self.visible.append(self.renderer.visible_fraction(world.object_geoms))
        if self.second_key == schema.FOVEA:
            self.second.append(self._noisy(self._render_fovea(world), self.second_rng))
        elif self.second_key is not None:
            self.second.append(self._noisy(self.renderer.render(world.data, camera=self.second_id), self.second_rng))
        self.timing.rendering += time.perf_counter() - t0
        self.images.append(img)
        self.states.append(world.state())
        self.actions.append(action)

    def _noisy(self, img: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        if self.noise <= 0:
            return img
        return np.clip(img + (rng or self.rng).normal(0.0, self.noise, img.shape), 0, 255).astype(np.uint8)

    def _render_fovea(self, world: World) -> np.ndarray:
        """The fovea's frame: its vertical field of view spans the foot's circle of
        ``foot_radius`` around the target's origin as seen from the camera, 5-120 degrees."""
        data, cam = world.data, self.second_id
        dist = float(np.linalg.norm(data.cam_xpos[cam] - data.xpos[world.target_body]))
        world.model.cam_fovy[cam] = float(np.clip(2 * math.degrees(math.atan2(self.foot_radius, dist)), 5.0, 120.0))
        return self.renderer.render(data, camera=cam)

    def _frame_times(self, duration: float, fps: float) -> list[float]:
        """Times within a motion segment of ``duration`` s at which frames fall (clock runs on)."""
        dt = 1.0 / fps
        times, t = [], dt - self.phase
        while t <= duration + 1e-12:
            times.append(t)
            t += dt
        self.phase = duration - times[-1] if times else self.phase + duration
        return times

    def turn_to(self, theta: float, rate: float, fps: float) -> None:
        """Point turn to heading ``theta`` at ``rate`` rad/s, kinematically."""
        x, y, th = self.world.pose()
        delta = (theta - th + math.pi) % (2 * math.pi) - math.pi
        om = math.copysign(rate, delta)
        for t in self._frame_times(abs(delta) / rate, fps):
            self.world.set_pose(x, y, th + om * t, 0.0, om)
            self(self.world, (0.0, om))
        self.world.set_pose(x, y, th + delta)

    def straight(self, distance: float, speed: float, fps: float) -> None:
        """Drive ``distance`` (negative: backward) along the current heading, kinematically."""
        x, y, th = self.world.pose()
        v = math.copysign(speed, distance)
        c, s = math.cos(th), math.sin(th)
        for t in self._frame_times(abs(distance) / speed, fps):
            self.world.set_pose(x + c * v * t, y + s * v * t, th, v, 0.0)
            self(self.world, (v, 0.0))
        self.world.set_pose(x + c * distance, y + s * distance, th)


def choose_measured(rng: np.random.Generator, cfg: SimConfig) -> tuple[str, ...]:
    """Affordances this episode measures: each of ``cfg.measured`` with ``cfg.measure_fraction``."""
    draws = rng.uniform(size=len(schema.AFFORDANCES))
    return tuple(a for a, u in zip(schema.AFFORDANCES, draws) if a in cfg.measured and u < cfg.measure_fraction)


def associate(
    positions: np.ndarray, labels: list[Label], radius: float, visible: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Outcomes per frame: (F, K) values with the unknown sentinel and (F, K) mask.

    A label reaches frame ``i`` if ``i`` was taken before the label arrived, the robot was
    within ``radius`` of the label's spot then (section 6.1.1) and, when ``visible`` (F,) bool is
    given, the object was in view. ``positions`` is (F, 2).
    """
    n = len(positions)
    values = np.full((n, len(schema.AFFORDANCES)), schema.UNKNOWN_AFFORDANCE, dtype=np.float32)  # (F, K)
    mask = np.zeros((n, len(schema.AFFORDANCES)), dtype=bool)  # (F, K)
    for lab in labels:
        k = schema.AFFORDANCES.index(lab.affordance)
        near = _reached(positions, lab.spot, lab.arrived, radius, visible)  # (F,)
        values[near, k] = float(lab.value)
        mask[near, k] = True
    return values, mask


def _reached(positions: np.ndarray, spot, arrived: int, radius: float, visible: np.ndarray | None) -> np.ndarray:
    """(F,) bool: frames an outcome measured at ``spot`` reaches (:func:`associate`'s rule)."""
    near = np.linalg.norm(positions - np.asarray(spot), axis=1) <= radius  # (F,)
    near[arrived:] = False
    if visible is not None:
        near &= visible
    return near


def associate_continuous(
    positions: np.ndarray, measurements: list[Measurement], radius: float, visible: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous measurements per frame by :func:`associate`'s rule: (F, C) values (0 where
    not measured), (F, C) mask and (F, C) censored flags."""
    n, c = len(positions), len(schema.CONTINUOUS)
    values = np.zeros((n, c), dtype=np.float32)  # (F, C)
    mask = np.zeros((n, c), dtype=bool)  # (F, C)
    censored = np.zeros((n, c), dtype=bool)  # (F, C)
    for m in measurements:
        j = schema.CONTINUOUS.index(m.name)
        near = _reached(positions, m.spot, m.arrived, radius, visible)  # (F,)
        values[near, j] = m.value
        mask[near, j] = True
        censored[near, j] = m.censored
    return values, mask, censored


def run_episode(
    index: int,
    seed: int,
    cfg: SimConfig,
    renderer: OffscreenRenderer,
    instance: Instance | None = None,
) -> Episode:
    """Record episode ``index``: sample an instance (unless given), approach, experiment, label."""
    rng = episode_rng(seed, index)
    category = cfg.categories[index % len(cfg.categories)]
    obj = instance or sample_instance(rng, category, object_id=index, cfg=cfg)
    timing = Timing()
    t0 = time.perf_counter()
    scene = build_scene(obj, rng, cfg)
    world = World(scene, fps=cfg.fps)
    # the fovea covers the footprint's circumscribed circle and a 10 cm margin
    cam = _Camera(world, renderer, rng, cfg.camera_noise_std, timing, foot_radius=0.5 * math.hypot(obj.width, obj.depth) + 0.1)
    timing.scene += time.perf_counter() - t0
    measured = choose_measured(rng, cfg)
    strong = bool(rng.uniform() < cfg.strong_fraction)
    heading = float(rng.normal(0.0, math.radians(cfg.push_angle_std_deg)))
    _approach(world, cam, scene.spot, heading, rng, cfg)
    labels, measurements = _experiment(world, cam, obj, scene.spot, heading, measured, rng, cfg)
    cam.phase = 0.0  # the experiments took their own frames
    timing.physics += world.physics_seconds

    visible = np.asarray(cam.visible)  # (F,)
    positions, seen = np.stack(cam.states)[:, :2], visible >= cfg.min_visible_fraction
    values, mask = associate(positions, labels, cfg.association_radius, seen)
    continuous = associate_continuous(positions, measurements, cfg.association_radius, seen)
    truth = affordances(obj)
    frames = _frame_records(cam, obj, values, mask, truth, strong, continuous)
    timing.frames += len(frames)
    return Episode(
        index=index, instance=obj, frames=frames, labels=labels, strong=strong, truth=truth, visible=visible, timing=timing,
        measurements=measurements,
    )


def _approach(world: World, cam: _Camera, spot: tuple[float, float], heading: float, rng: np.random.Generator,
              cfg: SimConfig) -> None:
    """Start behind the spot, turn towards it, drive to it, look around, turn to the push heading."""
    fps = float(cfg.fps)
    sx, sy = spot
    r = float(rng.uniform(*cfg.start_distance))
    bearing = float(rng.uniform(-MAX_BEARING, MAX_BEARING))
    x0, y0 = sx - r * math.cos(bearing), sy + r * math.sin(bearing)
    to_spot = math.atan2(sy - y0, sx - x0)
    world.set_pose(x0, y0, to_spot + float(rng.uniform(-0.8, 0.8)))
    cam(world, (0.0, 0.0))
    cam.turn_to(to_spot, cfg.turn_rate, fps)
    cam.straight(math.hypot(sx - x0, sy - y0), cfg.speed, fps)
    look = float(rng.uniform(0.2, 0.45)) * (1 if rng.uniform() < 0.5 else -1)
    cam.turn_to(heading + look, cfg.turn_rate, fps)  # look around before experimenting
    cam.turn_to(heading, cfg.turn_rate, fps)


def _experiment(world: World, cam: _Camera, obj: Instance, spot: tuple[float, float], heading: float,
                measured: tuple[str, ...], rng: np.random.Generator, cfg: SimConfig) -> tuple[list[Label], list[Measurement]]:
    """The measured affordances' outcomes: the drive, the cup, then the probes, in that order;
    and the drive's and the cup's continuous measurements (read off the same physics, no draw)."""
    labels: list[Label] = []
    found: list[Measurement] = []
    if "traversable" in measured or "movable" in measured:
        res = drive(world, heading=heading, hook=cam)
        for a, v in (("traversable", res.traversable), ("movable", res.movable)):
            if a in measured:
                labels.append(Label(a, v, res.spot, len(cam.images)))
        if res.push_force is not None:
            found.append(Measurement("push_force", *res.push_force, res.spot, len(cam.images)))
    if "supportive" in measured:
        offset = tuple(float(v) for v in rng.normal(0.0, cfg.cup_offset_std, 2))
        cup = place_cup(world, offset=offset, hook=cam)
        labels.append(Label("supportive", cup.supportive, cup.spot, len(cam.images)))
        found.append(Measurement("rest_height", *cup.rest_height, cup.spot, len(cam.images)))
    for a in measured:
        if a not in PHYSICAL:
            labels.append(Label(a, probe(obj, a, rng, cfg.probe_error), spot, len(cam.images)))
    return labels, found


def _frame_records(cam: _Camera, obj: Instance, values: np.ndarray, mask: np.ndarray, truth: np.ndarray,
                   strong: bool, continuous: tuple[np.ndarray, np.ndarray, np.ndarray]) -> list[dict]:
    """One dataset row per frame; the category label only on labelled frames of strong episodes."""
    props = property_values(obj)
    c_value, c_mask, c_censored = continuous
    frames = []
    for i, img in enumerate(cam.images):
        labelled = bool(mask[i].any())
        frames.append(
            {
                schema.IMAGE: img,
                **({cam.second_key: cam.second[i]} if cam.second else {}),
                schema.STATE: cam.states[i],
                schema.ACTION: np.asarray(cam.actions[i], dtype=np.float32),
                schema.AFFORDANCE: values[i],
                schema.AFFORDANCE_MASK: mask[i],
                schema.CATEGORY: np.array([obj.category_index if (strong and labelled) else schema.UNKNOWN_CATEGORY], dtype=np.int64),
                schema.GT_AFFORDANCE: truth,
                schema.GT_CATEGORY: np.array([obj.category_index], dtype=np.int64),
                schema.GT_OBJECT_ID: np.array([obj.object_id], dtype=np.int64),
                schema.CONTINUOUS_VALUE: c_value[i],
                schema.CONTINUOUS_MASK: c_mask[i],
                schema.CONTINUOUS_CENSORED: c_censored[i],
                **props,
            }
        )
    return frames
