"""Outdoor navigation loop: per-stage milliseconds, end-to-end loop rate, and planning on 100 x 100 m.

    nice -n 19 .venv/bin/python benchmarks/bench_nav.py [--steps N] [--repeats R]

The loop (physics and steering every step; render, project, classify and update every
``perceive_every`` steps; plan at its replanning rate) runs in a tall-grass world with the online
learner; the rate is loop steps per wall second over the whole stretch (the loop ticks at 20 Hz
of simulated time, so >= 20 means it keeps up; the median step mixes steps with and without a
camera frame, so the mean is the figure to read). Planning is timed on a
1000 x 1000 cell grid (0.1 m cells) with random obstacles, from one corner to the other.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import median_seconds  # noqa: E402


def bench_loop(steps: int, seed: int) -> dict:
    from cap_torch.nav.config import NavConfig
    from cap_torch.nav.experiments import experiment_world
    from cap_torch.nav.loop import Navigator

    cfg = NavConfig()
    nav = Navigator(experiment_world(cfg, "grass", seed, "traverse"), cfg, "learned")
    walls = []

    def tick(n):
        walls.append(time.perf_counter())
        if len(walls) >= steps:
            raise StopIteration

    try:
        nav.run(progress=tick)
    except StopIteration:
        pass
    dt = np.diff(walls)
    out = {k: statistics.median(v) for k, v in nav.times.items() if v}
    out["perceive_every"], out["replan_every"] = cfg.perceive_every, cfg.planner.replan_every
    out["loop_hz"] = 1.0 / float(np.median(dt)) if len(dt) else float("nan")
    out["loop_hz_mean"] = (len(dt)) / (walls[-1] - walls[0]) if len(dt) else float("nan")
    return out


def bench_plan(repeats: int) -> dict:
    import cv2

    from cap_torch.nav.config import PlannerConfig
    from cap_torch.nav.planner import inflate, plan

    cfg = PlannerConfig()
    rng = np.random.default_rng(0)
    n = 1000
    lethal = np.zeros((n, n), np.uint8)
    for x, y in rng.integers(0, n, (400, 2)):
        cv2.circle(lethal, (int(x), int(y)), int(rng.integers(3, 15)), 1, -1)
    lethal[:20, :20] = 0
    lethal[-20:, -20:] = 0
    cost = inflate(lethal > 0, 1 + rng.random((n, n)), cfg, 0.1)
    t_inflate = median_seconds(lambda: inflate(lethal > 0, np.ones((n, n)), cfg, 0.1), repeats)
    path, c = plan(cost, (5, 5), (n - 6, n - 6), cfg)
    t_plan = median_seconds(lambda: plan(cost, (5, 5), (n - 6, n - 6), cfg), repeats, warmup=1)
    return {"plan_1000x1000_ms": t_plan * 1e3, "inflate_1000x1000_ms": t_inflate * 1e3,
            "path_found": path is not None, "path_cells": len(path) if path else 0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    loop = bench_loop(a.steps, a.seed)
    print(f"loop stages (median ms per call; render and perceive run every {loop['perceive_every']} steps, "
          f"plan every {loop['replan_every']}):")
    for k in ("physics+label", "render", "perceive", "plan", "control", "step"):
        if k in loop:
            print(f"  {k:14s} {loop[k]:7.2f}")
    print(f"  end-to-end      {loop['loop_hz_mean']:7.1f} Hz mean (target >= 20), {loop['loop_hz']:.1f} Hz median step")
    p = bench_plan(a.repeats)
    print(f"planning 100 x 100 m (1000 x 1000 cells): {p['plan_1000x1000_ms']:.1f} ms median "
          f"(target < 50), path found {p['path_found']} ({p['path_cells']} cells); cost-map inflation "
          f"{p['inflate_1000x1000_ms']:.1f} ms")


if __name__ == "__main__":
    main()
