"""Settings of the office simulator, validated on construction.

Read with ``load_config(SimConfig, "sim", preset, overrides)``; every field below can be set in
the ``[sim]`` table of a preset or as ``--key=value`` on the command line.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from cap_torch import schema
from cap_torch.config import check_count, check_range
from cap_torch.errors import ConfigError

#: Physical properties whose per-category range a config may change, with their unit and the
#: smallest value that makes physical sense.
RANGE_KEYS: dict[str, tuple[str, float]] = {
    "width": ("m", 0.05),
    "depth": ("m", 0.02),
    "height": ("m", 0.002),
    "mass": ("kg", 0.05),
}


#: Appearance conditions of the same world (``SimConfig.appearance``).
APPEARANCES = ("default", "winter")


def _check_fraction(name: str, value: float) -> None:
    check_range("sim", name, value, 0, 1)


def _check_names(name: str, values: tuple[str, ...], allowed: tuple[str, ...]) -> None:
    bad = [v for v in values if v not in allowed]
    if bad:
        raise ConfigError(f"sim.{name}: unknown name(s) {bad}; choose from {list(allowed)}")
    if len(set(values)) != len(values):
        raise ConfigError(f"sim.{name}={list(values)} lists a name twice")


@dataclass
class SimConfig:
    """How the office world is sampled, how the robot experiments, and how it is recorded."""

    episodes: int = 287
    """Episodes to record; each is one object instance (the default gives about 8,000 labelled frames)."""

    fps: int = 4
    """Camera frames per second of simulated time."""

    image_size: int = 64
    """Side of the square camera image in pixels (16..128)."""

    categories: tuple[str, ...] = schema.CATEGORIES
    """Categories to record, cycled episode by episode so each gets the same number."""

    measured: tuple[str, ...] = schema.AFFORDANCES
    """Affordances an episode may measure: the first three by physical experiments, the rest by probes."""

    measure_fraction: float = 1.0
    """Chance that an episode measures each affordance in ``measured`` (below 1, frames carry subsets)."""

    strong_fraction: float = 0.5
    """Fraction of episodes whose labelled frames also carry the category label (section 5.5)."""

    association_radius: float = 1.5
    """Frames taken within this distance (m) of an experiment's spot receive its outcome (section 6.1.1)."""

    min_visible_fraction: float = 0.05
    """...and only if at least this fraction of their pixels shows the object (the attribution
    problem of section 8.2.1): right at a low object the camera looks over it."""

    movable_box_fraction: float = 0.717
    """P(movable | box): the rest are bolted to the floor with visible brackets (table 10)."""

    movable_chair_fraction: float = 0.841
    """P(movable | chair): movable chairs roll on casters, the rest stand on legs and are heavy (table 10)."""

    elevator_door_fraction: float = 0.126
    """P(elevator | door): metal, magnetic, no lock, not flammable; other doors are wooden office doors."""

    carpet_fraction: float = 0.740
    """P(carpet | ground): carpet burns, the rest of the floors are marble (table 10)."""

    ranges: dict[str, Any] = field(default_factory=dict)
    """Per-category overrides of property ranges, e.g. ``{"box": {"mass": [1.0, 4.0]}}`` (m, kg)."""

    push_angle_std_deg: float = 6.0
    """Spread of the robot's heading error when it drives into an object (degrees)."""

    cup_offset_std: float = 0.06
    """Spread of where the arm releases the cup around the centre of the top surface (m)."""

    probe_error: float = 0.02
    """Chance that a probe outcome (magnetic, lockable, flammable) is flipped."""

    clutter_max: int = 3
    """Most clutter items (bins, plants, boxes) placed around the path; they are never targets."""

    camera_height: float = 1.2
    """Camera height above the floor (m)."""

    camera_pitch_deg: tuple[float, float] = (32.0, 46.0)
    """Range of the camera's downward pitch per episode (degrees). Pitched 48-58 degrees down, the
    camera keeps the approached object's foot (a bolted box's brackets, a chair's legs) in view
    down to about 0.2 m instead of 0.5 m, but on new objects that gained nothing (one seed:
    `pitch53` in docs/results/generalization.md), so the default keeps the wider view."""

    camera_noise_std: float = 4.0
    """Standard deviation of the Gaussian pixel noise added to every frame (0..255 scale)."""

    fovea: bool = False
    """The oracle's second camera, kept as a reference (no robot has it: it sees with what only the
    simulator knows): at the front one's place, turned to the approached object's foot each
    frame, its field of view fitted to the object's footprint (``observation.images.fovea``, the
    same size as the front image): the foot, where the cues of the exceptions sit (a bolted
    box's brackets, a chair's legs or casters), fills its image at every distance."""

    bumper: bool = False
    """A second camera fixed low on the chassis' front face (0.3 m up, pitched 30 degrees down, a
    70-degree view: ``scene.BUMPER_HEIGHT``; ``observation.images.bumper``, the same size as the
    front image), looking at the floor just ahead, where the foot of what the robot approaches
    (a bolted box's brackets, a chair's legs or casters) stays in view as it closes in. Nothing of
    it depends on the object, so a real robot can carry it; ``fovea`` is the oracle beside it."""

    start_distance: tuple[float, float] = (2.0, 3.0)
    """Range of the robot's starting distance from the experiment spot (m)."""

    speed: float = 0.5
    """Forward/backward speed of the robot while approaching and retreating (m/s)."""

    turn_rate: float = 1.0
    """Angular speed of point turns (rad/s)."""

    chunk_episodes: int = 144
    """Episodes per chunk: a chunk is the unit of resuming; several chunks are merged at the end."""

    appearance: str = "default"
    """How the world looks, not what is in it: "default", or "winter" (faded, cooler colours on the
    objects and the room, a pale snow-like floor, a dimmer cold light from a low sun). A seed
    records the same objects, labels and physics under either; a changed condition to notice and
    adapt to (section 8.2.3, `python -m cap_torch.extend MODEL --adapt`)."""

    def __post_init__(self) -> None:
        self.categories = tuple(self.categories)
        self.measured = tuple(self.measured)
        check_count("sim", "episodes", self.episodes)
        check_count("sim", "fps", self.fps, 1, 60)
        check_count("sim", "image_size", self.image_size, 16, 128, "pixels")
        if not self.categories:
            raise ConfigError("sim.categories is empty; list at least one of " + str(list(schema.CATEGORIES)))
        _check_names("categories", self.categories, schema.CATEGORIES)
        _check_names("measured", self.measured, schema.AFFORDANCES)
        for name in (
            "measure_fraction",
            "strong_fraction",
            "movable_box_fraction",
            "movable_chair_fraction",
            "elevator_door_fraction",
            "carpet_fraction",
            "probe_error",
            "min_visible_fraction",
        ):
            _check_fraction(name, getattr(self, name))
        check_range("sim", "association_radius", self.association_radius, 0.1, 10, "m")
        check_range("sim", "push_angle_std_deg", self.push_angle_std_deg, 0, 45)
        check_range("sim", "cup_offset_std", self.cup_offset_std, 0, 1, "m")
        check_count("sim", "clutter_max", self.clutter_max, 0, 8)
        check_range("sim", "camera_height", self.camera_height, 0.5, 2, "m")
        lo, hi = self.camera_pitch_deg
        if not 0 <= lo <= hi <= 80:
            raise ConfigError(f"sim.camera_pitch_deg={list(self.camera_pitch_deg)} must satisfy 0 <= low <= high <= 80")
        check_range("sim", "camera_noise_std", self.camera_noise_std, 0, 50)
        lo, hi = self.start_distance
        if not self.association_radius * 0.5 <= lo <= hi <= 10:
            raise ConfigError(
                f"sim.start_distance={list(self.start_distance)} must satisfy "
                f"{self.association_radius * 0.5} <= low <= high <= 10 m"
            )
        check_range("sim", "speed", self.speed, 0.05, 2, "m/s")
        check_range("sim", "turn_rate", self.turn_rate, 0.1, 5, "rad/s")
        check_count("sim", "chunk_episodes", self.chunk_episodes)
        self.ranges = check_ranges(self.ranges)
        for name in ("fovea", "bumper"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"sim.{name}={getattr(self, name)!r} must be true or false")
        if self.fovea and self.bumper:
            raise ConfigError("sim.fovea and sim.bumper are both true; a rig has one second camera: set one of them to false")
        if self.appearance not in APPEARANCES:
            raise ConfigError(f"sim.appearance={self.appearance!r} is unknown; choose from {list(APPEARANCES)}")


    @property
    def second_camera(self) -> str | None:
        """The dataset key of the rig's second camera, None for the front camera alone."""
        return schema.BUMPER if self.bumper else schema.FOVEA if self.fovea else None


def check_ranges(ranges: dict[str, Any]) -> dict[str, dict[str, tuple[float, float]]]:
    """Validate ``ranges`` overrides: known categories and properties, 0 < low <= high."""
    out: dict[str, dict[str, tuple[float, float]]] = {}
    for cat, table in ranges.items():
        if cat not in schema.CATEGORIES:
            raise ConfigError(f"sim.ranges: unknown category {cat!r}; choose from {list(schema.CATEGORIES)}")
        if not isinstance(table, dict):
            raise ConfigError(f"sim.ranges.{cat} must be a table like {{mass = [1.0, 4.0]}}, got {table!r}")
        out[cat] = {}
        for key, value in table.items():
            if key not in RANGE_KEYS:
                raise ConfigError(f"sim.ranges.{cat}: unknown property {key!r}; choose from {list(RANGE_KEYS)}")
            unit, floor = RANGE_KEYS[key]
            try:
                lo, hi = (float(v) for v in value)
            except (TypeError, ValueError):
                raise ConfigError(f"sim.ranges.{cat}.{key}={value!r} must be [low, high] in {unit}") from None
            if not floor <= lo <= hi:
                raise ConfigError(
                    f"sim.ranges.{cat}.{key}=[{lo}, {hi}] is impossible: need {floor} <= low <= high ({unit})"
                )
            out[cat][key] = (lo, hi)
    return out
