"""Throughput of the office simulator: labelled frames per second end to end and per stage.

    .venv/bin/python benchmarks/bench_sim.py                 # a 28-episode recording, 3 repeats
    .venv/bin/python benchmarks/bench_sim.py --full          # plus the default recipe, once
    .venv/bin/python benchmarks/bench_sim.py --shards 2      # only: 1 process vs 2 shards at once

Stages are timed inside one process on the same episodes, side by side: physics (mj_step
in the experiments), rendering (64x64 frames plus camera noise), scene building (MJCF compile
and render context), writing (``DatasetWriter.add_episode``, i.e. lerobot's ``add_frame`` /
``save_episode``). End to end runs ``record`` with ``--workers`` simulation processes while the
calling process writes, then with one worker (everything in one process), merging included;
chunks are the preset's (``chunk_episodes``). Figures are medians over ``--repeats``.

On a shared machine wall time depends on what else runs, so each end-to-end run also reports
the CPU seconds of the writing process and of the workers, and the rate two idle cores would
allow from those: ``labelled / max(writer CPU, all CPU / 2)`` (startup latency not included).
Targets: >= 200 labelled frames/s with 2 workers at 64x64; the default recipe (about 8,000
labelled frames) in under 120 s.

``--shards N`` times sharded recording instead, as N machines would run it: one
``python -m cap_torch.sim record --workers 1`` of the recipe, against N ``record --shard I/N
--workers 1`` processes started at once followed by ``merge``, each a fresh process (imports
included), medians over ``--repeats``. On one machine the N shards share its cores (and
whatever else runs there), so wall time shows what N processes gain on this machine; the
"a core each" column, the CPU seconds of each step's slowest process, is what N idle machines
would need (waits on the disk not included).
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import subprocess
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


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def end_to_end(cfg: SimConfig, workers: int, seed: int) -> dict:
    """Wall and CPU seconds, frames and labelled frames of one ``record`` run (imports excluded)."""
    from cap_torch.sim.record import record

    tmp = Path(tempfile.mkdtemp(prefix="bench_sim_"))
    load = os.getloadavg()[0]
    try:
        t0, c0, k0 = time.perf_counter(), time.process_time(), _children_cpu()
        counts = record(cfg, tmp / "ds", seed=seed, workers=workers, progress=False)
        wall = time.perf_counter() - t0
        parent, children = time.process_time() - c0, _children_cpu() - k0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    lab = counts.labelled_frames
    return {
        "wall": wall,
        "fps": counts.frames / wall,
        "lfps": lab / wall,
        "parent_cpu": parent,
        "worker_cpu": children,
        "idle_lfps": lab / max(parent, (parent + children) / 2),
        "merge": counts.timing.get("merging", 0.0),
        "waiting": counts.timing.get("waiting", 0.0),
        "load": load,
        "frames": counts.frames,
        "labelled": lab,
    }


REPO = Path(__file__).resolve().parent.parent


def _sim(*args: str) -> tuple[subprocess.Popen, Path]:
    """``python -m cap_torch.sim ARGS`` as a fresh process of this interpreter, in the repository;
    its stderr goes to a file (returned) so that nothing blocks on a full pipe."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p)}
    fd, err = tempfile.mkstemp(prefix="bench_sim_", suffix=".err")
    with os.fdopen(fd, "w") as f:
        proc = subprocess.Popen([sys.executable, "-m", "cap_torch.sim", *args], cwd=REPO, env=env,
                                stdout=subprocess.DEVNULL, stderr=f)
    return proc, Path(err)


def _run_at_once(*commands: list[str]) -> tuple[float, list[float]]:
    """Start ``commands`` together; wall seconds until all have ended, and each one's CPU seconds."""
    t0 = time.perf_counter()
    started = [_sim(*c) for c in commands]
    cpu = []
    for proc, err in started:
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        text = err.read_text()
        err.unlink()
        if proc.returncode:
            raise SystemExit(f"{' '.join(proc.args)} failed:\n{text[-2000:]}")
        cpu.append(usage.ru_utime + usage.ru_stime)
    return time.perf_counter() - t0, cpu


def sharded(recipe: list[str], shards: int, seed: int) -> dict[str, float]:
    """One ``record`` of ``recipe`` (config arguments) against ``shards`` shard processes at once
    plus their ``merge``, every process fresh with one simulation worker: wall seconds, CPU
    seconds, and ``*_own``: the CPU seconds of the slowest process of each step, what the step
    would take with a core (a machine) per process."""
    tmp = Path(tempfile.mkdtemp(prefix="bench_sim_"))
    common = ["record", *recipe, "--seed", str(seed), "--workers", "1", "--quiet"]
    parts = [tmp / f"part{i}" for i in range(1, shards + 1)]
    try:
        steps = {
            "one": _run_at_once([*common, "--out", str(tmp / "one" / "ds")]),
            "shards": _run_at_once(*[[*common, "--shard", f"{i}/{shards}", "--out", str(parts[i - 1])] for i in range(1, shards + 1)]),
            "merge": _run_at_once(["merge", str(tmp / "ds"), *map(str, parts)]),
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    out = {}
    for name, (wall, cpu) in steps.items():
        out[name], out[f"{name}_cpu"], out[f"{name}_own"] = wall, sum(cpu), max(cpu)
    for suffix in ("", "_cpu", "_own"):
        out[f"sharded{suffix}"] = out[f"shards{suffix}"] + out[f"merge{suffix}"]
    return out


def shard_report(args) -> dict[str, float]:
    """Print the medians of ``args.repeats`` sharded recordings against one process; return them."""
    recipe = ["--config", "default", f"--episodes={args.episodes}", f"--image_size={args.image_size}"]
    print(f"bench_sim --shards {args.shards}: {args.episodes} episodes, {args.image_size}x{args.image_size}, "
          f"{args.repeats} repeats, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    runs = []
    for r in range(args.repeats):
        runs.append(sharded(recipe, args.shards, seed=r))
    print(f"{'recording (fresh processes, imports included)':<46}{'wall s':>8}{'CPU s':>8}{'a core each s':>15}   (medians)")
    for label, key in (
        ("1 process, 1 worker", "one"),
        (f"{args.shards} shards at once, 1 worker each", "shards"),
        ("  then merge", "merge"),
        (f"{args.shards} shards + merge", "sharded"),
    ):
        print(f"{label:<46}{_median(runs, key):>8.1f}{_median(runs, key + '_cpu'):>8.1f}{_median(runs, key + '_own'):>15.1f}")
    ratio = {k: _median(runs, "one" + k) / _median(runs, "sharded" + k) for k in ("", "_own")}
    parts = {k: _median(runs, "one" + k) / _median(runs, "shards" + k) for k in ("", "_own")}
    print(f"ratio 1 process / {args.shards} shards: wall {parts['']:.2f}x recording, {ratio['']:.2f}x with the merge; "
          f"a core each {parts['_own']:.2f}x recording, {ratio['_own']:.2f}x with the merge "
          f"(load average now {os.getloadavg()[0]:.1f})")
    return {k: _median(runs, k) for k in runs[0]}


def _median(runs: list[dict], key: str) -> float:
    return statistics.median(r[key] for r in runs)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=28)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--full", action="store_true", help="also record the default preset's recipe once")
    p.add_argument("--shards", type=int, default=0, help="only time 1 process against this many shards plus merge")
    args = p.parse_args()
    if args.shards:
        shard_report(args)
        return
    import cap_torch.data  # noqa: F401  (lerobot's import, a few seconds, stays out of the timings)

    cfg = load_config(SimConfig, "sim", "default", [f"--image_size={args.image_size}", f"--episodes={args.episodes}"])
    print(f"bench_sim: {args.episodes} episodes, {args.image_size}x{args.image_size}, {args.repeats} repeats, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")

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

    # the two settings alternate, so both see the same background load
    multi, one = [], []
    for r in range(args.repeats):
        multi.append(end_to_end(cfg, args.workers, seed=r))
        one.append(end_to_end(cfg, 1, seed=r))
    for name, res in ((f"{args.workers} workers", multi), ("1 worker", one)):
        print(f"\nend to end, record() with {name} (median over repeats):")
        print(f"  wall {_median(res, 'wall'):.1f} s, {_median(res, 'fps'):.0f} frames/s, "
              f"{_median(res, 'lfps'):.0f} labelled frames/s (merge {_median(res, 'merge'):.1f} s, "
              f"writer waited {_median(res, 'waiting'):.1f} s for workers; load average {_median(res, 'load'):.1f})")
        lab = _median(res, "labelled")
        print(f"  CPU: writer {1e3 * _median(res, 'parent_cpu') / lab:.2f} ms, workers "
              f"{1e3 * _median(res, 'worker_cpu') / lab:.2f} ms per labelled frame; "
              f"two idle cores would allow {_median(res, 'idle_lfps'):.0f} labelled frames/s")
    speedup = _median(multi, "lfps") / _median(one, "lfps")
    print(f"\n  speed-up {args.workers} workers / 1 worker: {speedup:.2f}x")
    print(f"  target >= 200 labelled frames/s: {'met' if _median(multi, 'lfps') >= 200 else 'NOT met'} (wall)")

    if args.full:
        full = load_config(SimConfig, "sim", "default", [f"--image_size={args.image_size}"])
        res = end_to_end(full, args.workers, seed=0)
        print(f"\ndefault recipe: {full.episodes} episodes, {res['frames']} frames, {res['labelled']} labelled, "
              f"{res['wall']:.1f} s with {args.workers} workers ({res['lfps']:.0f} labelled frames/s, merge "
              f"{res['merge']:.1f} s, load average {res['load']:.1f}); target < 120 s: {'met' if res['wall'] < 120 else 'NOT met'}")


if __name__ == "__main__":
    main()
