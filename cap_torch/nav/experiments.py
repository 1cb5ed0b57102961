"""The three experiments of chapter III over seeded worlds, and the verdicts the report prints.

* ``traverse`` (figure 4): reach a goal behind tall grass with the online learner and with the
  fixed height-threshold classifier, in the same world; in about half the worlds a gap at one
  side gives the baseline a long way round. The learner's cost rule without learning
  (``untrained``) runs too, to show what the learning itself adds.
* ``mulch`` (figures 7-8): a short rough route against a longer mulch road, planned without and
  with the preferability learned from a demonstration on another mulch road.
* ``trail`` (figures 9-10): a narrow muddy trail followed with the preferability learned from
  two short demonstrated segments.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from cap_torch.nav.config import NavConfig
from cap_torch.nav.loop import RunResult, demonstrate, run_world
from cap_torch.nav.preferability import ColourBayes, learn_from_demo
from cap_torch.nav.terrain import T, World
from cap_torch.nav.world import make_world

DETOUR_LIMIT = 1.3  # a baseline path longer than this times the straight line counts as a detour
TRAVERSE_TARGET = 0.8  # learner success where the baseline fails or detours
GRASS_MIN_M = 1.0  # a run went "through tall grass" when it drove at least this far on it, m
ROAD_SHARE = 0.5  # a run "takes the road" when at least this share of its path is on the road
ROAD_AFTER_TARGET, ROAD_BEFORE_LIMIT = 0.8, 0.2
TRAIL_TARGET = 0.7  # share of the path on the trail

SIZES = {"traverse": (16.0, 24.0), "mulch": (20.0, 26.0), "trail": (16.0, 26.0)}


def share_on(world: World, traj: np.ndarray, terrain: int) -> float:
    """Fraction of the driven path length whose segment midpoints lie on ``terrain``."""
    xy = traj[:, :2]
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    if seg.sum() == 0:
        return 0.0
    mid = (xy[1:] + xy[:-1]) / 2
    return float(seg[world.type_at(mid) == terrain].sum() / seg.sum())


def baseline_blocked(r: RunResult) -> bool:
    """The height baseline failed or detoured by more than ``DETOUR_LIMIT``."""
    return (not r.success) or r.path_length > DETOUR_LIMIT * r.straight


def detoured(r: RunResult) -> bool:
    """Reached the goal, but by a path longer than ``DETOUR_LIMIT`` times the straight line."""
    return r.success and baseline_blocked(r)


def through_grass(success: bool, grass_m: float) -> bool:
    """Reached the goal having driven at least ``GRASS_MIN_M`` on tall grass (figure 4's claim)."""
    return bool(success) and grass_m >= GRASS_MIN_M


def meets(value: float, target: float, *, at_most: bool = False) -> bool:
    return value <= target if at_most else value >= target


def experiment_world(cfg: NavConfig, layout: str, seed: int, exp: str) -> World:
    sx, sy = SIZES[exp]
    return make_world(replace(cfg.world, layout=layout, size_x=sx, size_y=sy), seed)


@dataclass
class ExperimentResult:
    name: str
    rows: list[dict] = field(default_factory=list)
    summary: dict = field(default_factory=dict)
    examples: list[tuple] = field(default_factory=list)  # (world, {label: RunResult}) for figures


def learn_preference(cfg: NavConfig, layout: str, seed: int, exp: str) -> tuple[ColourBayes, World, list[RunResult]]:
    demo_world = experiment_world(cfg, layout, seed + 1000, exp)
    runs = demonstrate(demo_world, cfg)
    episodes = [[(f["rgb"], f["depth"], f["pose"]) for f in r.frames] for r in runs]
    model, _, _ = learn_from_demo(episodes, cfg.preference, demo_world.shape, demo_world.cfg.cell, cfg.camera)
    return model, demo_world, runs


def run_traverse(cfg: NavConfig, seeds, bar=None) -> ExperimentResult:
    out = ExperimentResult("traverse")
    for s in seeds:
        w = experiment_world(cfg, "grass", s, "traverse")
        res = {m: run_world(w, cfg, m) for m in ("learned", "height", "untrained")}
        for m, r in res.items():
            grass = share_on(w, r.trajectory, T["tall_grass"]) * r.path_length
            out.rows.append({"seed": s, "method": m, "success": r.success, "reason": r.reason,
                             "path_m": r.path_length, "detour": r.path_length / r.straight, "grass_m": grass,
                             "through_grass": through_grass(r.success, grass), "time_s": r.time,
                             "collisions": r.collisions, "straight_m": r.straight, "hz": r.steps / max(r.wall, 1e-9)})
        for row in out.rows[-len(res) :]:
            row["baseline_blocked"] = baseline_blocked(res["height"])
        # figures: the first two worlds and the first where the baseline goes the long way round
        if len(out.examples) < 2 or (detoured(res["height"]) and not any(detoured(e[1]["height"]) for e in out.examples)):
            out.examples.append((w, res))
        if bar is not None:
            bar.update(1)
    blocked = [r for r in out.rows if r["method"] == "learned" and r["baseline_blocked"]]
    rate = float(np.mean([r["through_grass"] for r in blocked])) if blocked else float("nan")
    ablated = [r for r in out.rows if r["method"] == "untrained" and r["baseline_blocked"]]
    ablated_rate = float(np.mean([r["through_grass"] for r in ablated])) if ablated else float("nan")
    detours = [r for r in out.rows if r["method"] == "height" and r["success"] and r["baseline_blocked"]]
    out.summary = {"worlds": len(seeds), "baseline_blocked": len(blocked), "baseline_detoured": len(detours),
                   "learned_success_there": rate, "untrained_success_there": ablated_rate, "target": TRAVERSE_TARGET,
                   "met": bool(blocked) and meets(rate, TRAVERSE_TARGET)}
    return out


def run_mulch(cfg: NavConfig, seeds, bar=None) -> ExperimentResult:
    out = ExperimentResult("mulch")
    for s in seeds:
        model, demo_world, demo_runs = learn_preference(cfg, "mulch_demo", s, "mulch")
        w = experiment_world(cfg, "mulch", s, "mulch")
        res = {"before": run_world(w, cfg, "height"), "after": run_world(w, cfg, "height", pref=model)}
        for m, r in res.items():
            share = share_on(w, r.trajectory, T["mulch"])
            out.rows.append({"seed": s, "phase": m, "success": r.success, "road_share": share,
                             "took_road": share >= ROAD_SHARE, "path_m": r.path_length, "time_s": r.time,
                             "collisions": r.collisions})
        if len(out.examples) < 2:
            out.examples.append((w, res, demo_world, demo_runs))
        if bar is not None:
            bar.update(1)
    before = float(np.mean([r["took_road"] for r in out.rows if r["phase"] == "before"]))
    after = float(np.mean([r["took_road"] for r in out.rows if r["phase"] == "after"]))
    out.summary = {"worlds": len(seeds), "road_before": before, "road_after": after,
                   "met": meets(after, ROAD_AFTER_TARGET) and meets(before, ROAD_BEFORE_LIMIT, at_most=True)}
    return out


def run_trail(cfg: NavConfig, seeds, bar=None) -> ExperimentResult:
    out = ExperimentResult("trail")
    for s in seeds:
        model, demo_world, demo_runs = learn_preference(cfg, "trail_demo", s, "trail")
        w = experiment_world(cfg, "trail", s, "trail")
        res = {"before": run_world(w, cfg, "height"), "after": run_world(w, cfg, "height", pref=model)}
        for m, r in res.items():
            out.rows.append({"seed": s, "phase": m, "success": r.success,
                             "trail_share": share_on(w, r.trajectory, T["mud"]), "path_m": r.path_length,
                             "time_s": r.time})
        if len(out.examples) < 2:
            out.examples.append((w, res, demo_world, demo_runs))
        if bar is not None:
            bar.update(1)
    after = [r["trail_share"] for r in out.rows if r["phase"] == "after"]
    before = [r["trail_share"] for r in out.rows if r["phase"] == "before"]
    out.summary = {"worlds": len(seeds), "trail_share_after": float(np.mean(after)),
                   "trail_share_before": float(np.mean(before)),
                   "worlds_over_target": int(sum(a >= TRAIL_TARGET for a in after)),
                   "target": TRAIL_TARGET, "met": meets(float(np.mean(after)), TRAIL_TARGET)}
    return out


RUNNERS = {"traverse": run_traverse, "mulch": run_mulch, "trail": run_trail}
