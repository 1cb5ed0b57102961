"""Object instances of the office world: physical properties Y and the affordance functions A(Y).

Each category has a distribution of properties P(Y | C) (eq. 4); an instance is one draw from
it. Affordances are deterministic functions of Y and of the fixed robot (eq. 6); the category
is a function of Y too (eq. 7), stored with the instance. Appearance is rendered from Y by
:mod:`cap_torch.sim.scene` with random viewing conditions, so it is only noisily related to Y
(eq. 5).

The affordance functions (index order of :data:`cap_torch.schema.AFFORDANCES`):

- traversable: the object's height is below the robot's ground clearance, so the robot's
  chassis passes over it (only floor patches are that flat).
- movable: the object is neither bolted to the floor nor latched (doors) and the robot's push
  force exceeds its static friction, ``friction * mass * g``. Casters make friction small.
- supportive: the top surface lies within the arm's reach band, is flatter than
  ``max_slope_deg`` and wide enough for the cup. Boxes on the floor and chair seats lie below
  the band; cabinets and doors rise above it.
- magnetic: the material is metal.
- lockable: the object has a lock.
- flammable: the material is one of :data:`FLAMMABLE`.

These reproduce the seed's tables 3 and 8, with the exceptions of table 10 as sampling rates.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass

import numpy as np

from cap_torch import schema
from cap_torch.sim.config import SimConfig

GRAVITY = 9.81
MATERIALS: tuple[str, ...] = ("cardboard", "wood", "metal", "fabric", "plastic", "marble", "carpet")
ANCHORINGS: tuple[str, ...] = ("free", "heavy", "bolted", "latched")
FLAMMABLE: frozenset[str] = frozenset({"cardboard", "wood", "fabric", "plastic", "carpet"})


@dataclass(frozen=True)
class Robot:
    """The fixed robot: its size, strength and arm reach enter every affordance function."""

    half_length: float = 0.25  # m, chassis half extent along its heading
    half_width: float = 0.22  # m
    clearance: float = 0.02  # m, chassis bottom above the floor
    push_force: float = 60.0  # N, force limit of the drive
    mass: float = 40.0  # kg
    band: tuple[float, float] = (0.6, 1.3)  # m, heights at which the arm can set a cup down
    max_slope_deg: float = 15.0  # steeper surfaces let the cup slide (friction angle ~16.7 deg)
    min_surface: float = 0.2  # m, smallest top-surface side the cup fits on with its margin


ROBOT = Robot()


@dataclass(frozen=True)
class Instance:
    """One object: its category and physical properties (sizes in metres, mass in kg)."""

    object_id: int
    category: str
    width: float  # extent across the robot's approach (y)
    depth: float  # extent along the approach (x)
    height: float
    mass: float
    anchoring: str
    material: str
    friction: float  # floor contact friction coefficient
    top_height: float  # height of the highest surface the cup could be set on
    top_slope_deg: float
    casters: bool
    lock: bool
    color: tuple[float, float, float]
    variant: int  # shape variant within the category (drawers, board count, ...)

    @property
    def category_index(self) -> int:
        return schema.CATEGORIES.index(self.category)


def affordances(obj: Instance, robot: Robot = ROBOT) -> np.ndarray:
    """A(Y) for one instance: (K,) float32 in {0, 1}, order of ``features.AFFORDANCES``."""  # eq. 6
    fixed = obj.anchoring in ("bolted", "latched")
    lo, hi = robot.band
    values = {
        "traversable": obj.height < robot.clearance,
        "movable": (not fixed) and obj.friction * obj.mass * GRAVITY < robot.push_force,
        "supportive": lo <= obj.top_height <= hi
        and obj.top_slope_deg <= robot.max_slope_deg
        and min(obj.width, obj.depth) >= robot.min_surface,
        "magnetic": obj.material == "metal",
        "lockable": obj.lock,
        "flammable": obj.material in FLAMMABLE,
    }
    return np.array([float(values[a]) for a in schema.AFFORDANCES], dtype=np.float32)


#: Default ranges of the sampled sizes and masses, per category: (low, high).
DEFAULT_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "box": {"width": (0.3, 0.6), "depth": (0.3, 0.55), "height": (0.2, 0.5), "mass": (1.0, 5.0)},
    "cabinet": {"width": (0.45, 0.9), "depth": (0.4, 0.6), "height": (1.4, 1.9), "mass": (60.0, 140.0)},
    "chair": {"width": (0.45, 0.6), "depth": (0.45, 0.6), "height": (0.8, 1.1), "mass": (7.0, 14.0)},
    "door": {"width": (0.8, 1.1), "depth": (0.04, 0.05), "height": (2.0, 2.2), "mass": (20.0, 40.0)},
    "shelf": {"width": (0.6, 1.1), "depth": (0.3, 0.45), "height": (0.8, 1.25), "mass": (40.0, 90.0)},
    "table": {"width": (0.7, 1.4), "depth": (0.6, 0.9), "height": (0.68, 0.8), "mass": (30.0, 60.0)},
    "ground": {"width": (1.6, 2.6), "depth": (1.8, 2.8), "height": (0.004, 0.012), "mass": (5.0, 30.0)},
}

#: Named colours (RGB in [0, 1]). The room (walls, floor) uses the unsaturated white, beige,
#: grey and steel, so an object in those colours only stands out by its edges.
PALETTE: dict[str, tuple[float, float, float]] = {
    "cardboard": (0.62, 0.47, 0.30),
    "oak": (0.58, 0.41, 0.24),
    "walnut": (0.36, 0.23, 0.13),
    "mahogany": (0.46, 0.20, 0.12),
    "white": (0.88, 0.88, 0.86),
    "beige": (0.80, 0.74, 0.62),
    "grey": (0.52, 0.53, 0.55),
    "steel": (0.66, 0.68, 0.71),
    "black": (0.13, 0.13, 0.14),
    "anthracite": (0.22, 0.24, 0.30),
    "blue": (0.22, 0.32, 0.58),
    "red": (0.62, 0.18, 0.16),
    "green": (0.25, 0.45, 0.30),
    "sage": (0.44, 0.52, 0.40),
    "petrol": (0.18, 0.36, 0.42),
    "olive": (0.50, 0.48, 0.26),
    "maple": (0.80, 0.66, 0.45),
    "plum": (0.40, 0.24, 0.40),
    "rosa": (0.82, 0.66, 0.64),
    "verde": (0.36, 0.50, 0.44),
}

#: Colour families and their weights. Each category has a characteristic hue and saturation
#: profile (cardboard boxes; sage or olive metal cabinets; saturated blue or red chairs;
#: mahogany doors; dark shelves; white or light wooden tables; green, petrol or plum carpets;
#: tinted marble) with some overlap between categories, so colour is informative about the
#: category without deciding it.
_COLOURS: dict[str, dict[str, float]] = {
    "box": {"cardboard": 6, "oak": 1, "white": 1, "blue": 1},
    "cabinet": {"sage": 2, "olive": 2, "grey": 1},
    "chair": {"blue": 3, "red": 2, "black": 1},
    "door_office": {"mahogany": 3, "walnut": 1, "oak": 1},
    "door_elevator": {"steel": 3, "grey": 1},
    "shelf": {"anthracite": 3, "black": 2, "steel": 1},
    "table": {"white": 3, "maple": 2, "walnut": 1},
    "ground_carpet": {"green": 2, "petrol": 2, "plum": 1},
    "ground_marble": {"rosa": 2, "verde": 1, "white": 1},
}


def _uniform(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    lo, hi = lo_hi
    return float(rng.uniform(lo, hi))


def pick_colour(rng: np.random.Generator, family: str) -> tuple[float, float, float]:
    """A colour of ``family`` with jitter in hue, saturation and value."""
    names = list(_COLOURS[family])
    w = np.array([_COLOURS[family][n] for n in names], dtype=float)
    base = PALETTE[names[int(rng.choice(len(names), p=w / w.sum()))]]
    h, s, v = colorsys.rgb_to_hsv(*base)
    h = (h + rng.normal(0, 0.02)) % 1.0
    s = float(np.clip(s * rng.uniform(0.8, 1.2), 0, 1))
    v = float(np.clip(v * rng.uniform(0.85, 1.12), 0, 1))
    return tuple(round(c, 4) for c in colorsys.hsv_to_rgb(h, s, v))


def sample_instance(
    rng: np.random.Generator, category: str, object_id: int, cfg: SimConfig | None = None
) -> Instance:
    """Draw one instance of ``category`` from P(Y | C) (eq. 4)."""
    cfg = cfg or SimConfig()
    r = {**DEFAULT_RANGES[category], **cfg.ranges.get(category, {})}
    width, depth, height, mass = (_uniform(rng, r[k]) for k in ("width", "depth", "height", "mass"))
    variant = int(rng.integers(0, 3))
    draw = _CATEGORY_PROPERTIES.get(category)
    if draw is None:
        raise ValueError(f"unknown category {category!r}")
    p = _Properties(mass=mass, top=height, family=category)
    draw(rng, cfg, p)
    return Instance(
        object_id=object_id,
        category=category,
        width=width,
        depth=depth,
        height=height,
        mass=p.mass,
        anchoring=p.anchoring,
        material=p.material,
        friction=p.friction,
        top_height=float(p.top),
        top_slope_deg=p.slope,
        casters=p.casters,
        lock=p.lock,
        color=pick_colour(rng, p.family),
        variant=variant,
    )


@dataclass
class _Properties:
    """An instance's properties past its size, as its category's draw sets them."""

    mass: float
    top: float  # height of the surface a cup stands on
    family: str  # the colour family (:func:`pick_colour`)
    anchoring: str = "free"
    material: str = "wood"
    friction: float = 0.6
    casters: bool = False
    lock: bool = False
    slope: float = 0.0  # deg, tilt of the top


def _box(rng: np.random.Generator, cfg: SimConfig, p: _Properties) -> None:
    p.material = str(rng.choice(["cardboard", "cardboard", "wood", "plastic"]))
    p.friction = 0.5
    if rng.uniform() >= cfg.movable_box_fraction:
        p.anchoring = "bolted"


def _cabinet(rng: np.random.Generator, cfg: SimConfig, p: _Properties) -> None:
    p.material, p.anchoring, p.lock, p.friction = "metal", "heavy", True, 0.6


def _chair(rng: np.random.Generator, cfg: SimConfig, p: _Properties) -> None:
    p.material = str(rng.choice(["fabric", "plastic", "wood"]))
    p.top = 0.42 + 0.06 * rng.uniform()  # the seat; the backrest is no surface
    p.slope = float(rng.uniform(2.0, 8.0))  # seats tilt back
    if rng.uniform() < cfg.movable_chair_fraction:
        p.casters, p.friction = True, 0.03
    else:
        p.anchoring, p.friction = "heavy", 0.7
        p.mass = float(rng.uniform(35.0, 60.0))


def _door(rng: np.random.Generator, cfg: SimConfig, p: _Properties) -> None:
    p.anchoring, p.friction = "latched", 0.6
    if rng.uniform() < cfg.elevator_door_fraction:
        p.material, p.family = "metal", "door_elevator"
    else:
        p.material, p.lock, p.family = "wood", True, "door_office"


def _shelf(rng: np.random.Generator, cfg: SimConfig, p: _Properties) -> None:
    p.material, p.anchoring = "metal", "heavy"  # the top board is the top; the lower boards sit under it


def _table(rng: np.random.Generator, cfg: SimConfig, p: _Properties) -> None:
    p.material, p.anchoring = "wood", "heavy"


def _ground(rng: np.random.Generator, cfg: SimConfig, p: _Properties) -> None:
    p.anchoring = "bolted"  # part of the floor
    if rng.uniform() < cfg.carpet_fraction:
        p.material, p.family = "carpet", "ground_carpet"
    else:
        p.material, p.family = "marble", "ground_marble"


#: category -> the draw of its anchoring, material, friction, top and exceptions (eq. 4), in order.
_CATEGORY_PROPERTIES = {"box": _box, "cabinet": _cabinet, "chair": _chair, "door": _door, "shelf": _shelf,
                        "table": _table, "ground": _ground}


#: Names of the entries of ``gt.physical`` (metres, kg, degrees; casters and lock as 0/1).
PHYSICAL_NAMES: tuple[str, ...] = (
    "width", "depth", "height", "mass", "top_height", "top_slope_deg", "friction", "casters", "lock", "r", "g", "b",
)

#: Property features stored as ``gt.<name>`` in datasets (evaluation only). Few, wide features
#: keep lerobot's per-feature bookkeeping (statistics, schema) cheap.
PROPERTY_FEATURES: dict[str, dict] = {
    "physical": {"dtype": "float32", "shape": (len(PHYSICAL_NAMES),), "names": list(PHYSICAL_NAMES)},
    "anchoring": {"dtype": "int64", "shape": (1,), "names": list(ANCHORINGS)},
    "material": {"dtype": "int64", "shape": (1,), "names": list(MATERIALS)},
}


def property_values(obj: Instance) -> dict[str, np.ndarray]:
    """The ``gt.<name>`` values of :data:`PROPERTY_FEATURES` for ``obj``."""
    physical = (
        obj.width, obj.depth, obj.height, obj.mass, obj.top_height, obj.top_slope_deg, obj.friction,
        float(obj.casters), float(obj.lock), *obj.color,
    )
    return {
        "gt.physical": np.array(physical, dtype=np.float32),
        "gt.anchoring": np.array([ANCHORINGS.index(obj.anchoring)], dtype=np.int64),
        "gt.material": np.array([MATERIALS.index(obj.material)], dtype=np.int64),
    }
