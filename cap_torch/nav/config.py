"""Settings of the outdoor navigation room (chapter III), read from the ``[nav]`` table of a preset.

Each stage has its own dataclass (world, robot, camera, learner, preference, planner) and
:class:`NavConfig` holds them with the experiment settings. Every range check names the bad
value; unknown keys are rejected by :func:`cap_torch.config.from_dict`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from cap_torch.config import check_count, check_positive, check_range, load_config
from cap_torch.errors import ConfigError

LAYOUTS = ("grass", "mulch", "mulch_demo", "trail", "trail_demo", "open", "walled")
EXPERIMENTS = ("traverse", "mulch", "trail")


#: The table (under ``[nav]``) of each settings class, the prefix of its messages.
_SECTION = {"WorldConfig": "world", "RobotConfig": "robot", "CameraConfig": "camera", "LearnerConfig": "learner",
            "PreferenceConfig": "preference", "PlannerConfig": "planner", "NavConfig": ""}


def _positive(obj, *names: str) -> None:
    for name in names:
        check_positive(_SECTION[type(obj).__name__], name, getattr(obj, name))


#: The shortest field the grass layout draws (cap_torch.nav.world._grass: obstacles between 3.5 m
#: and 0.5 m before the band, which begins at 0.33-0.38 of the length).
GRASS_MIN_Y = 12.5


@dataclass
class WorldConfig:
    """The terrain field."""

    layout: Literal["grass", "mulch", "mulch_demo", "trail", "trail_demo", "open", "walled"] = "grass"
    """Which world to build (see :mod:`cap_torch.nav.world`)."""
    size_x: float = 16.0
    """Field width along x, metres."""
    size_y: float = 24.0
    """Field length along y, metres (start near y = 2, goal near the far end)."""
    cell: float = 0.1
    """Side of a ground cell, metres (the seed's grid is 0.1 m)."""
    texels: int = 3
    """Ground texture pixels per cell side."""
    block: float = 0.5
    """Side of one vegetation geom (tall grass, dense grass, bush), metres (software GL pays per geom)."""

    def __post_init__(self) -> None:
        _positive(self, "size_x", "size_y", "cell", "block")
        if self.layout not in LAYOUTS:
            raise ConfigError(f"world.layout={self.layout!r} is not one of {list(LAYOUTS)}")
        check_count("world", "texels", self.texels, 1, 8)
        if self.size_x < 6 or self.size_y < 8:
            raise ConfigError(f"world {self.size_x} x {self.size_y} m is too small; use at least 6 x 8 m")
        if self.layout == "grass" and self.size_y < GRASS_MIN_Y:
            raise ConfigError(f"world.size_y={self.size_y} is too short for layout 'grass' (its band of tall grass starts a third of "
                              f"the way along, behind a 3.5 m start area and a row of obstacles); use at least {GRASS_MIN_Y} m")
        if self.size_x * self.size_y / self.cell**2 > 2_000_000:
            raise ConfigError(f"world of {self.size_x} x {self.size_y} m at {self.cell} m cells is over 2M cells")


@dataclass
class RobotConfig:
    """A LAGR-sized differential-drive robot and its motion-failure detectors."""

    length: float = 1.0
    """Chassis length, metres."""
    width: float = 0.6
    """Chassis width (wheel track), metres."""
    height: float = 1.0
    """Overall height, metres."""
    mass: float = 60.0
    """Mass, kg."""
    max_speed: float = 1.0
    """Top forward speed, m/s."""
    max_turn: float = 1.2
    """Top turn rate, rad/s."""
    wheel_force: float = 250.0
    """Stall force of one wheel motor at the rim, N."""
    traction: float = 0.7
    """Tyre-ground friction coefficient (wheel spin above mu * weight / 2 per wheel)."""
    gain: float = 600.0
    """Wheel speed controller gain, N per m/s of speed error."""
    current_spike: float = 0.9
    """Motor current (fraction of stall current) above which the motors are overloaded."""
    slip_limit: float = 0.6
    """Wheel slip (1 - ground speed / commanded wheel speed) above which the wheels spin."""
    stall_time: float = 0.5
    """Seconds of overload with slip before the robot counts as stopped."""
    bumper_force: float = 5.0
    """Contact force on the front bumper that counts as a hit, N."""

    def __post_init__(self) -> None:
        _positive(self, "length", "width", "height", "mass", "max_speed", "max_turn", "wheel_force",
                  "traction", "gain", "stall_time", "bumper_force")
        for name in ("current_spike", "slip_limit"):
            check_range("robot", name, getattr(self, name), 0, 1, open_low=True, open_high=True)


@dataclass
class CameraConfig:
    """The forward colour camera and the depth image standing in for stereo."""

    width: int = 96
    """Image width, pixels (a multiple of the learner's patch size)."""
    height: int = 72
    """Image height, pixels."""
    fovy: float = 55.0
    """Vertical field of view, degrees."""
    pitch: float = 22.0
    """Downward tilt, degrees."""
    mount_height: float = 1.0
    """Camera height above the ground, metres."""
    mount_forward: float = 0.35
    """Camera position ahead of the robot centre, metres."""
    max_range: float = 10.0
    """Depth beyond this is reported as missing, metres (the seed's stereo limit)."""
    noise: float = 0.004
    """Depth noise: standard deviation k * z**2 (stereo error grows with the square of range)."""

    def __post_init__(self) -> None:
        _positive(self, "width", "height", "fovy", "mount_height", "max_range")
        check_range("camera", "pitch", self.pitch, 0, 80, "degrees", open_high=True)
        check_positive("camera", "noise", self.noise, allow_zero=True)


@dataclass
class LearnerConfig:
    """Online traversability learning (sections 3.3.2, 3.3.4)."""

    patch: int = 12
    """Image patch side, pixels."""
    height_edges: tuple[float, ...] = (0.15, 0.4, 0.65, 0.9)
    """Inner edges of the 5-bin height histogram, metres above ground."""
    use_colour: bool = True
    """Append a pixel chromaticity histogram to the height and texture parts."""
    weights: tuple[float, float, float] = (0.5, 0.25, 1.0)
    """Weights of the height, texture and colour parts in the distance of eq. 2 (stereo height
    histograms of one object vary with the view, so height gets less weight than colour)."""
    new_cluster: float = 0.4
    """A labelled sample farther than this from every cluster of its label starts a new one."""
    match_radius: float = 1.0
    """Clusters within this distance vote on an observation; none within it means unknown."""
    max_clusters: int = 120
    """Clusters kept per label (beyond it a sample joins its nearest cluster)."""
    count_cap: int = 50
    """Cluster counts saturate here, so an old cluster keeps following its data."""
    buffer: int = 4096
    """Observations kept for label propagation (a ring buffer)."""
    window: float = 20.0
    """Labels propagate to observations at most this many seconds old."""
    votes: int = 6
    """A cell is classified by majority over its latest this-many observations."""
    min_valid: float = 0.4
    """Fraction of a patch's pixels with depth needed to use the patch."""

    def __post_init__(self) -> None:
        _positive(self, "patch", "new_cluster", "match_radius", "max_clusters", "count_cap", "buffer",
                  "window", "votes")
        if len(self.height_edges) != 4 or list(self.height_edges) != sorted(self.height_edges):
            raise ConfigError(f"learner.height_edges={self.height_edges!r} must be 4 increasing values (5 bins)")
        if any(w < 0 for w in self.weights):
            raise ConfigError(f"learner.weights={self.weights!r} must be >= 0")
        check_range("learner", "min_valid", self.min_valid, 0, 1)


@dataclass
class PreferenceConfig:
    """Preferability learned from a demonstration drive (section 3.4)."""

    bins: int = 16
    """Histogram bins per RGB channel (16 x 16 x 16 in the seed)."""
    d_close: float = 1.2
    """Cells within this distance of the demonstrated trajectory are positive, metres."""
    d_far: float = 4.0
    """Cells beyond this distance are negative, metres; those between are ignored."""
    eta: float = 1.0
    """Prior ratio p(A=0) / p(A=1) of eq. 3."""
    alpha: float = 1.0
    """Additive smoothing of the histogram counts."""
    weight: float = 3.0
    """Planning cost added per cell at preferability 0 (scaled by 1 - p)."""
    unseen: float = 0.5
    """Preferability assumed for cells never seen."""

    def __post_init__(self) -> None:
        _positive(self, "bins", "d_close", "d_far", "eta", "alpha")
        if self.d_far <= self.d_close:
            raise ConfigError(f"preference.d_far={self.d_far!r} must exceed d_close={self.d_close!r}")
        if 256 % self.bins:
            raise ConfigError(f"preference.bins={self.bins!r} must divide 256")
        if self.weight < 0 or not 0 <= self.unseen <= 1:
            raise ConfigError(f"preference.weight={self.weight!r} must be >= 0 and unseen={self.unseen!r} in [0, 1]")


@dataclass
class PlannerConfig:
    """Cost map and replanning."""

    block: int = 5
    """Cells per side of a coarse planning block (the fine search runs in a corridor)."""
    corridor: int = 2
    """Coarse blocks either side of the coarse path searched at full resolution."""
    radius: float = 0.35
    """Obstacles grow by this much so a point path keeps the chassis clear, metres."""
    margin: float = 0.4
    """Extra soft clearance beyond ``radius``, metres."""
    margin_cost: float = 2.0
    """Cost added next to obstacles, falling to 0 at ``radius + margin``."""
    height_threshold: float = 0.3
    """Stereo height above which the baseline calls a cell an obstacle, metres."""
    unknown_tall: float = 4.0
    """Cost of a tall cell the learner cannot classify yet (finite: worth a try when the way
    round is long)."""
    predicted_obstacle: float = 25.0
    """Cost of a cell the learner predicts non-traversable but the robot never hit (finite:
    a prediction can be wrong and is tested when the way round is long; a hit is lethal)."""
    replan_every: int = 6
    """Loop steps between replans (a blocked path replans at once)."""
    lookahead: float = 1.0
    """Pure-pursuit lookahead distance, metres."""
    goal_tolerance: float = 0.6
    """Distance to the goal that counts as arrived, metres."""

    def __post_init__(self) -> None:
        _positive(self, "block", "corridor", "radius", "replan_every", "lookahead", "goal_tolerance")
        if not 1 <= self.unknown_tall <= self.predicted_obstacle:
            raise ConfigError(f"planner.unknown_tall={self.unknown_tall!r} and predicted_obstacle="
                              f"{self.predicted_obstacle!r} must satisfy 1 <= unknown_tall <= predicted_obstacle")
        if self.margin < 0 or self.margin_cost < 0:
            raise ConfigError(f"planner.margin={self.margin!r} and margin_cost={self.margin_cost!r} must be >= 0")


@dataclass
class NavConfig:
    """Everything one nav command needs."""

    world: WorldConfig = field(default_factory=WorldConfig)
    """The terrain field."""
    robot: RobotConfig = field(default_factory=RobotConfig)
    """The robot."""
    camera: CameraConfig = field(default_factory=CameraConfig)
    """Its camera and depth."""
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    """Online traversability learner."""
    preference: PreferenceConfig = field(default_factory=PreferenceConfig)
    """Preferability from examples."""
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    """Cost map, A* and path following."""
    method: Literal["learned", "height", "untrained"] = "learned"
    """Traversability for ``run``: the online learner, the fixed height threshold, or the
    learner's cost rule with learning switched off (every tall cell stays unclassified; an
    ablation showing what the learning adds)."""
    seed: int = 0
    """World seed of ``run``; experiments use seeds ``seed .. seed + worlds - 1``."""
    worlds: int = 10
    """Seeded worlds per experiment in ``report``."""
    experiments: tuple[str, ...] = EXPERIMENTS
    """Which experiments ``report`` runs."""
    fps: float = 20.0
    """Loop rate in simulated time, Hz (physics, labels, steering)."""
    perceive_every: int = 2
    """Loop steps per camera frame (render, project, classify, update; also the recording rate);
    2 gives 10 Hz, above the seed's 4 Hz stereo."""
    physics_dt: float = 0.01
    """Physics step, seconds."""
    time_factor: float = 3.0
    """A run may last this many times the straight-line time to the goal (plus 20 s)."""
    no_path_limit: int = 10
    """Consecutive replans without a path after which a run is reported as failed."""
    out: Path = Path("runs/nav")
    """Output folder of ``run`` and ``learn``."""
    record: bool = False
    """Record ``run`` as a LeRobot dataset under ``out``."""
    overwrite: bool = False
    """Replace an existing output dataset."""

    def __post_init__(self) -> None:
        _positive(self, "worlds", "fps", "perceive_every", "physics_dt", "time_factor", "no_path_limit")
        bad = [e for e in self.experiments if e not in EXPERIMENTS]
        if bad:
            raise ConfigError(f"experiments={list(self.experiments)!r}: unknown {bad}; choose from {list(EXPERIMENTS)}")
        if abs(self.fps / self.perceive_every - round(self.fps / self.perceive_every)) > 1e-9:
            raise ConfigError(f"fps={self.fps!r} / perceive_every={self.perceive_every!r} must be a whole number "
                              "of camera frames per second (a recording's frame rate)")
        if self.physics_dt > 0.5 / self.fps:
            raise ConfigError(f"physics_dt={self.physics_dt!r} must be at most half the loop period 1/fps")
        longest = (self.world.size_x**2 + self.world.size_y**2) ** 0.5
        budget = self.time_factor * longest / self.robot.max_speed + 20.0  # the run's limit on the world's diagonal
        if budget > MAX_RUN_S:
            raise ConfigError(f"time_factor={self.time_factor!r} with robot.max_speed={self.robot.max_speed!r} m/s gives a "
                              f"run across this {self.world.size_x:g} x {self.world.size_y:g} m world up to {budget:.3g} s "
                              f"of simulated time, past the {MAX_RUN_S:g} s a run may take; raise robot.max_speed or lower time_factor")


#: The most simulated seconds a run may be allowed (``time_factor`` times the straight-line
#: time to the goal, plus 20 s): past it a run of a slow robot would go on for hours.
MAX_RUN_S = 1800.0


def load_nav_config(preset: str = "default", overrides=()) -> NavConfig:
    """The ``[nav]`` table of ``preset`` with ``overrides`` applied."""
    return load_config(NavConfig, "nav", preset, overrides)
