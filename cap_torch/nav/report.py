"""``report``: run the experiments over seeded worlds, write report.md and PNG figures atomically."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from cap_torch.atomic import write_text_atomic
from cap_torch.config import to_dict
from cap_torch.nav import experiments as E
from cap_torch.nav.config import NavConfig
from cap_torch.nav.terrain import TERRAINS, World


def _save(fig, path: Path) -> str:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.png")
    fig.savefig(tmp, dpi=90, bbox_inches="tight")
    os.replace(tmp, path)
    return path.name


def _terrain_rgb(world: World) -> np.ndarray:
    return np.array([t.rgb for t in TERRAINS])[world.terrain]


def _extent(world: World):
    return (0, world.cfg.size_x, 0, world.cfg.size_y)


def figure_traverse(ex: E.ExperimentResult, out: Path) -> list[str]:
    import matplotlib.pyplot as plt

    names = []
    for world, res in ex.examples:
        fig, ax = plt.subplots(1, 3, figsize=(12, 5.5))
        ax[0].imshow(_terrain_rgb(world), origin="lower", extent=_extent(world))
        for m, col in (("learned", "tab:blue"), ("height", "tab:red"), ("untrained", "tab:gray")):
            tr = res[m].trajectory
            ax[0].plot(tr[:, 0], tr[:, 1], color=col, lw=2, label=f"{m}: {res[m].reason}")
        ax[0].plot(*world.goal, "w*", ms=14)
        ax[0].legend(loc="lower left", fontsize=8)
        ax[0].set_title(f"world {world.seed}: terrain and trajectories")
        trav = res["learned"].trav.astype(float)
        trav[trav < 0] = np.nan
        ax[1].imshow(trav, origin="lower", extent=_extent(world), cmap="RdYlGn", vmin=0, vmax=1)
        ax[1].set_title("learner's cell map (green: traversable)")
        c = res["learned"].cost.copy()
        c[~np.isfinite(c)] = np.nan
        ax[2].imshow(np.log(c), origin="lower", extent=_extent(world), cmap="magma")
        ax[2].set_title("final cost map (log; blank: lethal)")
        names.append(_save(fig, out / f"traverse_world{world.seed}.png"))
        plt.close(fig)
    return names


def figure_pref(ex: E.ExperimentResult, out: Path, name: str) -> list[str]:
    import matplotlib.pyplot as plt

    names = []
    for world, res, demo_world, demo_runs in ex.examples:
        fig, ax = plt.subplots(1, 4, figsize=(15, 5.5))
        ax[0].imshow(_terrain_rgb(demo_world), origin="lower", extent=_extent(demo_world))
        for r in demo_runs:
            ax[0].plot(r.trajectory[:, 0], r.trajectory[:, 1], "w-", lw=2)
        ax[0].set_title("demonstration world and drive")
        ax[1].imshow(_terrain_rgb(world), origin="lower", extent=_extent(world))
        for m, col in (("before", "tab:red"), ("after", "tab:blue")):
            tr = res[m].trajectory
            ax[1].plot(tr[:, 0], tr[:, 1], color=col, lw=2, label=m)
        ax[1].legend(loc="lower left", fontsize=8)
        ax[1].set_title(f"test world {world.seed}: before / after learning")
        ax[2].imshow(res["after"].pref, origin="lower", extent=_extent(world), cmap="gray", vmin=0, vmax=1)
        ax[2].set_title("preferability (eq. 3), light = preferred")
        c = res["after"].cost.copy()
        c[~np.isfinite(c)] = np.nan
        ax[3].imshow(-np.log(c), origin="lower", extent=_extent(world), cmap="gray")
        ax[3].plot(res["after"].trajectory[:, 0], res["after"].trajectory[:, 1], "g-", lw=1.5)
        ax[3].set_title("final cost map (light = low cost)")
        names.append(_save(fig, out / f"{name}_world{world.seed}.png"))
        plt.close(fig)
    return names


def _table(rows: list[dict]) -> str:
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for r in rows:
        vals = [f"{v:.2f}" if isinstance(v, float) else str(v) for v in (r.get(k, "") for k in keys)]
        lines.append("| " + " | ".join(vals) + " |")
    return "\n".join(lines)


def _verdict(ok: bool) -> str:
    return "**met**" if ok else "**not met**"


def write_report(cfg: NavConfig, out: Path, progress: bool = True) -> Path:
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = list(range(cfg.seed, cfg.seed + cfg.worlds))
    t0 = time.perf_counter()
    parts = ["# Outdoor navigation: chapter III experiments", "",
             f"{cfg.worlds} seeded worlds per experiment (seeds {seeds[0]}..{seeds[-1]}); loop at {cfg.fps:g} Hz "
             f"simulated time, camera and learner at {cfg.fps / cfg.perceive_every:g} Hz. Regenerate with `python -m cap_torch.nav report --out docs/nav`.", ""]
    for name in cfg.experiments:
        bar = tqdm(total=len(seeds), desc=name, disable=not progress)
        ex = E.RUNNERS[name](cfg, seeds, bar)
        bar.close()
        s = ex.summary
        if name == "traverse":
            figs = figure_traverse(ex, out)
            parts += ["## (a) Figure 4: a goal behind tall grass", "",
                      f"Baseline (height threshold {cfg.planner.height_threshold} m) failed or detoured by more than "
                      f"{E.DETOUR_LIMIT - 1:.0%} in {s['baseline_blocked']} of {s['worlds']} worlds (of them "
                      f"{s['baseline_detoured']} reached the goal by the long way round a gap in the grass); there the "
                      f"online learner reached the goal through tall grass (>= {E.GRASS_MIN_M:g} m driven on it) in "
                      f"{s['learned_success_there']:.0%} (target >= {E.TRAVERSE_TARGET:.0%}): {_verdict(s['met'])}.",
                      "", "The learner starts with no clusters and learns only from its own drives (traversable) and "
                      "bumps or stalls (non-traversable). Only cells it was stopped by are lethal; a cell it predicts "
                      f"non-traversable costs {cfg.planner.predicted_obstacle:g} and an unclassified tall cell "
                      f"{cfg.planner.unknown_tall:g} (open ground 1). The baseline plans with the fixed stereo height "
                      "threshold and its own bumps.", ""]
            parts += [f"Ablation: the same cost rule with learning switched off (`untrained`: every tall cell "
                      "stays unclassified, only bumps and stalls count) reached the goal through grass in "
                      f"{s['untrained_success_there']:.0%} of those worlds.", ""]
            for label, m in (("online learner", "learned"), ("height threshold", "height"),
                             ("untrained (ablation)", "untrained")):
                rr = [r for r in ex.rows if r["method"] == m]
                parts.append(f"- {label}: success {np.mean([r['success'] for r in rr]):.0%} (through grass "
                             f"{np.mean([r['through_grass'] for r in rr]):.0%}), mean path "
                             f"{np.mean([r['path_m'] for r in rr]):.1f} m, mean time {np.mean([r['time_s'] for r in rr]):.1f} s, "
                             f"mean collisions {np.mean([r['collisions'] for r in rr]):.1f}")
        elif name == "mulch":
            figs = figure_pref(ex, out, "mulch")
            parts += ["## (b) Figures 7-8: rough short route vs longer mulch road", "",
                      f"Runs taking the road (>= {E.ROAD_SHARE:.0%} of the path on mulch): before learning "
                      f"{s['road_before']:.0%} (target <= {E.ROAD_BEFORE_LIMIT:.0%}), after learning from a "
                      f"demonstration on another mulch road {s['road_after']:.0%} (target >= {E.ROAD_AFTER_TARGET:.0%}): "
                      f"{_verdict(s['met'])}.", ""]
        else:
            figs = figure_pref(ex, out, "trail")
            parts += ["## (c) Figures 9-10: a narrow muddy trail from two short segments", "",
                      f"Share of the path on the trail after learning: {s['trail_share_after']:.0%} on average "
                      f"({s['worlds_over_target']} of {s['worlds']} worlds at >= {E.TRAIL_TARGET:.0%}); before learning "
                      f"{s['trail_share_before']:.0%}. Target >= {E.TRAIL_TARGET:.0%}: {_verdict(s['met'])}.", ""]
        parts += ["", _table(ex.rows), ""] + [f"![{f}]({f})" for f in figs] + [""]
    parts += [f"Total wall time {time.perf_counter() - t0:.0f} s.", "", "<details><summary>config</summary>", "",
              "```", str(to_dict(cfg)), "```", "</details>", ""]
    return write_text_atomic(out / "report.md", "\n".join(parts))
