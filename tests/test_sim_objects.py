"""Affordance functions A(Y), per-category sampling rates, and config validation of cap_torch.sim."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cap_torch import schema
from cap_torch.config import load_config
from cap_torch.errors import ConfigError
from cap_torch.sim.config import SimConfig
from cap_torch.sim.objects import ROBOT, affordances, property_values, sample_instance

# the seed's tables 3 and 8 for the typical member of each category (Yes/No cells excluded)
TYPICAL = {
    "box": {"traversable": 0, "supportive": 0, "magnetic": 0, "lockable": 0, "flammable": 1},
    "cabinet": {"traversable": 0, "movable": 0, "supportive": 0, "magnetic": 1, "lockable": 1, "flammable": 0},
    "chair": {"traversable": 0, "supportive": 0, "magnetic": 0, "lockable": 0, "flammable": 1},
    "door": {"traversable": 0, "movable": 0, "supportive": 0},
    "shelf": {"traversable": 0, "movable": 0, "supportive": 1, "magnetic": 1, "lockable": 0, "flammable": 0},
    "table": {"traversable": 0, "movable": 0, "supportive": 1, "magnetic": 0, "lockable": 0, "flammable": 1},
    "ground": {"traversable": 1, "movable": 0, "supportive": 0, "magnetic": 0, "lockable": 0},
}


@pytest.mark.parametrize("category", schema.CATEGORIES)
def test_sampled_instances_follow_tables_3_and_8(category):
    rng = np.random.default_rng(0)
    for i in range(300):
        a = affordances(sample_instance(rng, category, i))
        for name, want in TYPICAL[category].items():
            assert a[schema.AFFORDANCES.index(name)] == want, (category, name, i)


def _rate(category: str, affordance: str, n: int, cfg: SimConfig, seed: int = 1) -> float:
    rng = np.random.default_rng(seed)
    k = schema.AFFORDANCES.index(affordance)
    return float(np.mean([affordances(sample_instance(rng, category, i, cfg))[k] for i in range(n)]))


@pytest.mark.parametrize(
    "category, affordance, expected",
    [  # table 10 of the seed
        ("box", "movable", 0.717),
        ("chair", "movable", 0.841),
        ("door", "magnetic", 0.126),
        ("door", "lockable", 0.874),
        ("door", "flammable", 0.874),
        ("ground", "flammable", 0.740),
    ],
)
def test_exception_rates_match_table_10(category, affordance, expected):
    n = 4000
    rate = _rate(category, affordance, n, SimConfig())
    assert abs(rate - expected) < 4 * np.sqrt(expected * (1 - expected) / n)


def test_exception_rates_follow_the_config():
    cfg = SimConfig(movable_box_fraction=0.25, elevator_door_fraction=0.6)
    assert abs(_rate("box", "movable", 3000, cfg) - 0.25) < 0.04
    assert abs(_rate("door", "magnetic", 3000, cfg) - 0.6) < 0.04
    assert _rate("chair", "movable", 500, SimConfig(movable_chair_fraction=0.0)) == 0.0


def test_affordance_functions_on_hand_built_instances():
    box = sample_instance(np.random.default_rng(0), "box", 0)
    light = dataclasses.replace(box, anchoring="free", mass=2.0, friction=0.5)
    heavy = dataclasses.replace(light, mass=2.0 * ROBOT.push_force / (0.5 * 9.81))
    bolted = dataclasses.replace(light, anchoring="bolted")
    k = schema.AFFORDANCES.index
    assert affordances(light)[k("movable")] == 1
    assert affordances(heavy)[k("movable")] == 0  # friction beats the robot's push
    assert affordances(bolted)[k("movable")] == 0
    table = sample_instance(np.random.default_rng(0), "table", 0)
    assert affordances(table)[k("supportive")] == 1
    assert affordances(dataclasses.replace(table, top_slope_deg=30.0))[k("supportive")] == 0
    assert affordances(dataclasses.replace(table, top_height=0.4))[k("supportive")] == 0  # below the arm's band
    assert affordances(dataclasses.replace(table, top_height=1.6))[k("supportive")] == 0  # above it


def test_exceptions_are_recorded_as_properties():
    rng = np.random.default_rng(3)
    chairs = [sample_instance(rng, "chair", i) for i in range(200)]
    for c in chairs:  # casters are what makes a chair movable
        assert bool(affordances(c)[1]) == c.casters
        assert property_values(c)["gt.physical"][7] == float(c.casters)
    boxes = [sample_instance(rng, "box", i) for i in range(200)]
    for b in boxes:
        assert bool(affordances(b)[1]) == (b.anchoring != "bolted")


@pytest.mark.parametrize(
    "overrides, fragment",
    [
        (["--categories=box,sofa"], "'sofa'"),
        (["--measured=movable,edible"], "'edible'"),
        (["--ranges={\"box\": {\"mass\": [5, 1]}}"], "impossible"),
        (["--ranges={\"box\": {\"mass\": [-1, 1]}}"], "impossible"),
        (["--ranges={\"sofa\": {\"mass\": [1, 2]}}"], "'sofa'"),
        (["--ranges={\"box\": {\"colour\": [1, 2]}}"], "'colour'"),
        (["--movable_box_fraction=1.5"], "1.5"),
        (["--image_size=256"], "256"),
        (["--camera_pitch_deg=50,10"], "50"),
        (["--episodes=0"], "episodes=0"),
        (["--no_such_key=1"], "no_such_key"),
    ],
)
def test_bad_config_is_one_clear_error(overrides, fragment):
    with pytest.raises(ConfigError, match=None) as info:
        load_config(SimConfig, "sim", "smoke", overrides)
    assert fragment in str(info.value)


def test_presets_load():
    default = load_config(SimConfig, "sim", "default")
    smoke = load_config(SimConfig, "sim", "smoke")
    assert default.categories == schema.CATEGORIES and default.fps == 4 and default.image_size == 64
    assert smoke.episodes < default.episodes
    cfg = load_config(SimConfig, "sim", "smoke", ["--ranges={\"box\": {\"mass\": [1, 2]}}"])
    assert cfg.ranges["box"]["mass"] == (1.0, 2.0)
    rng = np.random.default_rng(0)
    assert all(1.0 <= sample_instance(rng, "box", i, cfg).mass <= 2.0 for i in range(50))
