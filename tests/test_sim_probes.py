"""Experiments in MuJoCo physics on hand-built objects: pushes, drive-overs, cup placement."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cap_torch.sim.objects import ROBOT, affordances, sample_instance
from cap_torch.sim.probes import PUSH_MARGIN, World, drive, place_cup, probe
from cap_torch.sim.scene import build_scene


def _world(obj, seed: int = 0) -> World:
    scene = build_scene(obj, np.random.default_rng(seed), clutter=False)
    world = World(scene)
    world.set_pose(*scene.spot, 0.0)
    return world


def _box(**changes):
    box = sample_instance(np.random.default_rng(1), "box", 0)
    return dataclasses.replace(box, **changes)


def test_light_box_moves():
    res = drive(_world(_box(anchoring="free", mass=2.0)), heading=0.0)
    gap = -res.spot[0] - ROBOT.half_length  # free travel before the bumper meets the box
    assert res.displacement > 3 * PUSH_MARGIN
    assert res.displacement == pytest.approx(res.progress - gap, abs=0.05)  # pushed along
    assert res.movable and not res.traversable


def test_bolted_box_does_not_move():
    res = drive(_world(_box(anchoring="bolted")), heading=0.0)
    assert res.displacement == pytest.approx(0.0, abs=1e-6)
    assert res.progress < 0.4  # stuck at the box: the gap to it plus a little
    assert not res.movable and not res.traversable


def test_too_heavy_box_does_not_move_and_a_light_one_does():
    # same geometry, only the mass differs: friction 0.5 * m * g against the 60 N drive
    heavy = drive(_world(_box(anchoring="free", mass=20.0)), heading=0.0)
    light = drive(_world(_box(anchoring="free", mass=8.0)), heading=0.0)
    assert heavy.displacement < PUSH_MARGIN < light.displacement


@pytest.mark.parametrize("seed", [0, 1])
def test_ground_is_traversable(seed):
    ground = sample_instance(np.random.default_rng(seed), "ground", 0)
    res = drive(_world(ground, seed), heading=0.05)
    assert res.traversable and not res.movable
    assert res.progress > 0.55


def test_latched_door_stays_shut():
    door = sample_instance(np.random.default_rng(0), "door", 0)
    res = drive(_world(door), heading=0.0)
    assert not res.movable and not res.traversable


def test_chair_on_casters_rolls_and_heavy_chair_does_not():
    rng = np.random.default_rng(0)
    chairs = [sample_instance(rng, "chair", i) for i in range(40)]
    rolling = next(c for c in chairs if c.casters)
    legs = next(c for c in chairs if not c.casters)
    assert drive(_world(rolling), heading=0.0).movable
    assert not drive(_world(legs), heading=0.0).movable


def test_cup_stays_on_a_table_and_falls_from_a_sloped_one():
    table = sample_instance(np.random.default_rng(1), "table", 0)
    flat = place_cup(_world(table))
    assert flat.released and flat.supportive
    assert flat.final_height == pytest.approx(table.height, abs=0.02)
    sloped = place_cup(_world(dataclasses.replace(table, top_slope_deg=30.0)))
    assert sloped.released and not sloped.supportive
    assert sloped.final_height < 0.1  # it slid off onto the floor


def test_cup_off_the_edge_is_an_outcome_that_differs_from_truth():
    table = sample_instance(np.random.default_rng(1), "table", 0)
    res = place_cup(_world(table), offset=(table.depth / 2 + 0.03, 0.0))
    assert affordances(table)[2] == 1 and not res.supportive


@pytest.mark.parametrize("category", ["box", "chair", "cabinet", "door", "ground"])
def test_low_or_tall_objects_do_not_support_the_cup(category):
    obj = sample_instance(np.random.default_rng(2), category, 0)
    assert not place_cup(_world(obj)).supportive


def test_shelf_supports_the_cup_on_its_top_board():
    shelf = sample_instance(np.random.default_rng(4), "shelf", 0)
    res = place_cup(_world(shelf))
    assert res.supportive and res.surface == pytest.approx(shelf.height, abs=0.01)


def test_probe_error_rate():
    cabinet = sample_instance(np.random.default_rng(0), "cabinet", 0)
    rng = np.random.default_rng(0)
    assert all(probe(cabinet, "magnetic", rng, 0.0) for _ in range(50))
    flips = np.mean([not probe(cabinet, "magnetic", rng, 0.2) for _ in range(4000)])
    assert abs(flips - 0.2) < 0.03
