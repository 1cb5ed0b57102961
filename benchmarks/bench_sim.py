"""Throughput of the office simulator: labelled frames per second end to end and per stage.

    .venv/bin/python benchmarks/bench_sim.py                 # a 28-episode recording, 3 repeats
    .venv/bin/python benchmarks/bench_sim.py --full          # plus the default recipe, once

Stages are timed inside one process on the same episodes, side by side: physics (mj_step
in the experiments), rendering (64x64 frames plus camera noise), scene building (MJCF compile
and render context), writing (``DatasetWriter.add_episode``, i.e. lerobot's ``add_frame`` /
``save_episode``). End to end runs ``record`` with ``--workers`` processes, merging included.
Figures are medians over ``--repeats``. Targets: >= 200 labelled frames/s with 2 workers at
64x64; the default recipe (about 8,000 labelled frames) in under 120 s.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cap_torch.config import load_config  # noqa: E402
from cap_torch.sim.config import SimConfig  # noqa: E402


def stages(cfg: SimConfig, episodes: int, seed: int) -> dict[str, float]:
    """Seconds per stage for ``episodes`` episodes recorded in this process."""
    from cap_torch.data import DatasetWriter
    from cap_torch.sim.episodes import Timing, run_episode
    from cap_torch.sim.gl import OffscreenRenderer
    from cap_torch.sim.objects import PROPERTY_FEATURES

    renderer = OffscreenRenderer(cfg.image_size, cfg.image_size)
    timing, eps = Timing(), []
    for i in range(episodes):
        ep = run_episode(i, seed, cfg, renderer)
        timing.add(ep.timing)
        eps.append(ep)
    renderer.close()
    tmp = Path(tempfile.mkdtemp(prefix="bench_sim_"))
    try:
        writer = DatasetWriter(tmp / "ds", fps=cfg.fps, image_size=cfg.image_size, property_features=PROPERTY_FEATURES)
        t0 = time.perf_counter()
        for ep in eps:
            writer.add_episode(ep.frames)
        t1 = time.perf_counter()
        writer.finalize()
        t2 = time.perf_counter()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    labelled = sum(int(f["affordance_mask"].any()) for ep in eps for f in ep.frames)
    return {
        "frames": timing.frames,
        "labelled": labelled,
        "physics": timing.physics,
        "rendering": timing.rendering,
        "scene": timing.scene,
        "writing": t1 - t0,
        "finalize": t2 - t1,
    }


def end_to_end(cfg: SimConfig, workers: int, seed: int) -> tuple[float, int, int, dict]:
    """Wall seconds, frames and labelled frames of one ``record`` run (imports excluded)."""
    from cap_torch.sim.record import record

    tmp = Path(tempfile.mkdtemp(prefix="bench_sim_"))
    try:
        t0 = time.perf_counter()
        counts = record(cfg, tmp / "ds", seed=seed, workers=workers, progress=False)
        wall = time.perf_counter() - t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return wall, counts.frames, counts.labelled_frames, counts.timing


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=28)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--full", action="store_true", help="also record the default preset's recipe once")
    args = p.parse_args()
    import cap_torch.data  # noqa: F401  (lerobot's import, a few seconds, stays out of the timings)

    cfg = load_config(SimConfig, "sim", "default", [f"--image_size={args.image_size}", f"--episodes={args.episodes}"])
    cfg.chunk_episodes = -(-args.episodes // args.workers)  # one chunk per worker
    print(f"bench_sim: {args.episodes} episodes, {args.image_size}x{args.image_size}, {args.repeats} repeats")

    runs = [stages(cfg, min(args.episodes, 14), seed=r) for r in range(args.repeats)]
    print("\nper stage, one process (median over repeats):")
    print(f"{'stage':<12}{'s/frame (ms)':>14}{'frames/s':>12}{'labelled/s':>12}")
    lab_share = statistics.median(r["labelled"] / r["frames"] for r in runs)
    for stage in ("physics", "rendering", "scene", "writing", "finalize"):
        ms = statistics.median(1e3 * r[stage] / r["frames"] for r in runs)
        print(f"{stage:<12}{ms:>14.2f}{1e3 / ms:>12.0f}{1e3 / ms * lab_share:>12.0f}")
    total = statistics.median(1e3 * sum(r[s] for s in ("physics", "rendering", "scene", "writing", "finalize")) / r["frames"] for r in runs)
    print(f"{'sum':<12}{total:>14.2f}{1e3 / total:>12.0f}{1e3 / total * lab_share:>12.0f}")
    print(f"labelled share of frames: {lab_share:.1%}")

    e2e = [end_to_end(cfg, args.workers, seed=r) for r in range(args.repeats)]
    walls = [w for w, _, _, _ in e2e]
    fps = [f / w for w, f, _, _ in e2e]
    lfps = [lab / w for w, _, lab, _ in e2e]
    merge = statistics.median(t.get("merging", 0.0) for _, _, _, t in e2e)
    one = [end_to_end(cfg, 1, seed=r) for r in range(args.repeats)]
    lfps1 = [lab / w for w, _, lab, _ in one]
    print(f"\nend to end, record() with {args.workers} workers (median over repeats):")
    print(f"  wall {statistics.median(walls):.1f} s, {statistics.median(fps):.0f} frames/s, "
          f"{statistics.median(lfps):.0f} labelled frames/s (merge {merge:.1f} s)")
    print(f"  with 1 worker: {statistics.median(lfps1):.0f} labelled frames/s; "
          f"speed-up {statistics.median(lfps) / statistics.median(lfps1):.2f}x")
    print(f"  target >= 200 labelled frames/s: {'met' if statistics.median(lfps) >= 200 else 'NOT met'}")

    if args.full:
        full = load_config(SimConfig, "sim", "default", [f"--image_size={args.image_size}"])
        wall, frames, lab, _ = end_to_end(full, args.workers, seed=0)
        print(f"\ndefault recipe: {full.episodes} episodes, {frames} frames, {lab} labelled, "
              f"{wall:.1f} s with {args.workers} workers ({lab / wall:.0f} labelled frames/s); "
              f"target < 120 s: {'met' if wall < 120 else 'NOT met'}")


if __name__ == "__main__":
    main()
