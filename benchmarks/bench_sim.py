"""Throughput of the office simulator: labelled frames per second end to end and per stage.

    .venv/bin/python benchmarks/bench_sim.py                 # a 28-episode recording, 3 repeats
    .venv/bin/python benchmarks/bench_sim.py --full          # plus the default recipe, once
    .venv/bin/python benchmarks/bench_sim.py --shards 2      # only: 1 process vs 2 shards at once
    .venv/bin/python benchmarks/bench_sim.py --render-threads 2 0 --write docs/results/recording.md

Stages are timed inside one process on the same episodes, side by side: physics (mj_step
in the experiments), rendering (64x64 frames plus camera noise), scene building (MJCF compile
and render context), writing (``DatasetWriter.add_episode``, i.e. lerobot's ``add_frame`` /
``save_episode``). End to end runs ``record`` with ``--workers`` simulation processes while the
calling process writes, then with one worker (everything in one process), merging included;
chunks are the preset's (``chunk_episodes``). Figures are medians over ``--repeats``.

On a shared machine wall time depends on what else runs, so each end-to-end run also reports
the CPU seconds of the writing process and of the workers, and the rate two idle cores would
allow from those: ``labelled / max(writer CPU, all CPU / 2)`` (startup latency not included).
Targets: >= 300 labelled frames/s with 2 workers at 64x64; the default recipe (about 8,000
labelled frames) in under 120 s.

``--render-threads A B ...`` times the stages and a 2-worker recording once per value of Mesa's
``LP_NUM_THREADS`` (llvmpipe's helper threads; ``cap_torch.sim.gl`` sets 0 unless it is set), each
in a fresh process, the values in turn every repeat, and prints (``--write``: into a page) their
medians side by side with the machine.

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
import json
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


def one_setting(args) -> dict:
    """This process's stages and one ``args.workers``-worker recording (``--json``), as a dict."""
    import cap_torch.data  # noqa: F401  (lerobot's import stays out of the timings)

    cfg = load_config(SimConfig, "sim", "default", [f"--image_size={args.image_size}", f"--episodes={args.episodes}"])
    run = stages(cfg, min(args.episodes, 14), seed=args.seed)
    res = end_to_end(cfg, args.workers, seed=args.seed)
    return {**{f"stage_{k}": v for k, v in run.items()}, **res}


def render_threads_report(args) -> str:
    """The stages and a recording per ``LP_NUM_THREADS`` value, in turn, each a fresh process."""
    import _timing as timing

    runs: dict[str, list[dict]] = {v: [] for v in args.render_threads}
    load0 = os.getloadavg()
    for r in range(args.repeats):
        for value in args.render_threads:
            env = {**os.environ, "LP_NUM_THREADS": value}
            env.pop("CAP_TORCH_GL_OK", None)
            cmd = [sys.executable, __file__, "--json", f"--episodes={args.episodes}", f"--workers={args.workers}",
                   f"--image-size={args.image_size}", f"--seed={r}"]
            out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
            if out.returncode:
                raise SystemExit(f"{' '.join(cmd)} failed:\n{out.stderr[-2000:]}")
            runs[value].append(json.loads(out.stdout.strip().splitlines()[-1]))
            print(f"  repeat {r + 1}, LP_NUM_THREADS={value}: {runs[value][-1]['lfps']:.0f} labelled frames/s", file=sys.stderr, flush=True)
    base = args.render_threads[0]
    head = " | ".join(f"LP_NUM_THREADS={v}" for v in args.render_threads)
    lines = ["# Recording: where a frame's time goes", "",
             f"Written by `.venv/bin/python benchmarks/bench_sim.py {' '.join(sys.argv[1:])}` on {timing.machine()}; load average "
             f"{load0[0]:.2f} before, {os.getloadavg()[0]:.2f} after. The preset's recipe (`configs/default.toml` [sim]: the front and the "
             f"bumper camera, {args.image_size}x{args.image_size}) for {args.episodes} episodes; each setting of Mesa's llvmpipe helper "
             f"threads (`LP_NUM_THREADS`) in a fresh process, in turn, {args.repeats} repeat(s); medians. The pixels are the same under "
             "each (`tests/test_sim_record.py`).", "",
             "Per stage, one process (ms per frame; `rendering` holds the three renders of a frame, front, bumper and the "
             "segmentation that decides which frames a label reaches, and the camera noise; `writing` is lerobot's `add_frame` and "
             "`save_episode`, PNG encoding included):", "",
             f"| stage | {head} |", "|---" * (len(args.render_threads) + 1) + "|"]
    for stage in ("physics", "rendering", "scene", "writing", "finalize"):
        cells = [f"{statistics.median(1e3 * x[f'stage_{stage}'] / x['stage_frames'] for x in runs[v]):.2f}" for v in args.render_threads]
        lines.append(f"| {stage} | {' | '.join(cells)} |")
    for x in (x for v in args.render_threads for x in runs[v]):
        x["writer_ms"], x["worker_ms"] = 1e3 * x["parent_cpu"] / x["labelled"], 1e3 * x["worker_cpu"] / x["labelled"]
    lines += ["", f"End to end, `record` with {args.workers} workers (the calling process writes):", "",
              f"| | {head} |", "|---" * (len(args.render_threads) + 1) + "|"]
    for label, key, fmt in (("wall, s", "wall", ".1f"), ("labelled frames/s", "lfps", ".0f"), ("frames/s", "fps", ".0f"),
                            ("writer's CPU, ms per labelled frame", "writer_ms", ".2f"), ("workers' CPU, ms per labelled frame", "worker_ms", ".2f"),
                            ("labelled frames/s two idle cores would allow", "idle_lfps", ".0f")):
        lines.append(f"| {label} | {' | '.join(format(_median(runs[v], key), fmt) for v in args.render_threads)} |")
    ratio = {v: _median(runs[v], "lfps") / _median(runs[base], "lfps") for v in args.render_threads}
    lines += ["", "Labelled frames/s against LP_NUM_THREADS=" + base + ": " + ", ".join(f"{v}: {ratio[v]:.2f}x" for v in args.render_threads) + "."]
    return "\n".join(lines) + "\n"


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
    p.add_argument("--render-threads", nargs="*", default=None, help="only: the stages and a recording per LP_NUM_THREADS value")
    p.add_argument("--write", type=Path, default=None, help="with --render-threads: write the page here")
    p.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.json:
        print(json.dumps(one_setting(args)))
        return
    if args.render_threads:
        text = render_threads_report(args)
        print(text)
        if args.write:
            from cap_torch.atomic import write_text_atomic

            write_text_atomic(args.write, text)
        return
    if args.shards:
        shard_report(args)
        return
    default_report(args)


def default_report(args) -> None:
    """Print the stages of one process and the end-to-end rates with ``args.workers`` and with one worker."""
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
    print(f"  target >= 300 labelled frames/s: {'met' if _median(multi, 'lfps') >= 300 else 'NOT met'} (wall)")

    if args.full:
        full = load_config(SimConfig, "sim", "default", [f"--image_size={args.image_size}"])
        res = end_to_end(full, args.workers, seed=0)
        print(f"\ndefault recipe: {full.episodes} episodes, {res['frames']} frames, {res['labelled']} labelled, "
              f"{res['wall']:.1f} s with {args.workers} workers ({res['lfps']:.0f} labelled frames/s, merge "
              f"{res['merge']:.1f} s, load average {res['load']:.1f}); target < 120 s: {'met' if res['wall'] < 120 else 'NOT met'}")


if __name__ == "__main__":
    main()
