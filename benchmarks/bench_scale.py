"""Scaling out, every figure side by side in one run.

    .venv/bin/python benchmarks/bench_scale.py [--before REV] [--write docs/results/scale.md]

Four parts, one after another on this machine, then one table:

1. training frames/s of one fit data-parallel over 1 and 2 processes (``bench_train.py
   --processes 1 2``: torchrun, the same effective batch and CPU threads in all);
2. the one-process path before and after: a worker process on this tree and one on a ``git
   worktree`` of ``--before`` (the commit before the data-parallel fit, the mapped reader and the
   executors) each load the default recording in memory and set up one CA-full fit; then their
   timed segments of ``--segment`` training steps alternate (``--segments`` each), medians;
3. recording time of 1 process against 2 shards plus their merge (``bench_sim.py --shards 2``);
4. peak memory of training on the 30k-frame default and on 10 copies of it (300k frames), in memory
   and mapped (``bench_memory.py``).

The timed parts come first; run it on an otherwise idle machine and say which machine made it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))

#: The last commit before the scale-out work touched the training and reading path.
BEFORE = "216267f1b6e071f065d533dea9cc0eb6db91389a"


def machine() -> str:
    flags = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").is_file() else ""
    model = next((line.split(":", 1)[1].strip() for line in flags.splitlines() if line.startswith("model name")), platform.processor())
    return f"{os.cpu_count()} cores, {model}, {'AVX-512' if 'avx512f' in flags else 'no AVX-512'}"


def _world_kw(fn) -> dict:
    """``world=`` for the training functions that take one (this tree's; the older tree's do not)."""
    import inspect

    if "world" not in inspect.signature(fn).parameters:
        return {}
    from cap_torch.models.distributed import World

    return {"world": World()}


def one_process_worker(dataset: str, segment: int) -> None:
    """In a process whose ``cap_torch`` is the tree under test: load the recording in memory, split
    it, set up one CA-full fit, then for every line on stdin time ``segment`` training steps and
    answer with a JSON line (the first answer also gives the load time and the package used)."""
    import torch

    import cap_torch
    from cap_torch.config import load_config
    from cap_torch.data import load_frames, split_by_object
    from cap_torch.models import JobConfig, training

    t0 = time.perf_counter()
    frames = load_frames(dataset)
    frames = frames.subset(frames.labelled)
    cfg = load_config(JobConfig, "train", "default", ["--fit.num_threads=2", "--fit.calibrate=false"])
    train, val, _ = split_by_object(frames, cfg.split, seed=0)
    load_s = time.perf_counter() - t0
    torch.set_num_threads(2)
    model_cfg = dataclasses.replace(cfg.model, image_size=cfg.model.image_size or int(train.images.shape[1]))
    data = training.training_data(train, val, model_cfg, cfg.fit, "cpu", **_world_kw(training.training_data))
    t = training.start(model_cfg, cfg.fit, None, resume=False, identity=None, device=torch.device("cpu"), **_world_kw(training.start))
    for _ in range(3):
        training.train_step(t, data, model_cfg, cfg.fit, "cpu")
    first = {"package": str(Path(cap_torch.__file__).parent), "load_s": load_s}
    for _ in sys.stdin:
        t1 = time.perf_counter()
        for _ in range(segment):
            training.train_step(t, data, model_cfg, cfg.fit, "cpu")
        print(json.dumps({**first, "fps": segment * cfg.fit.batch_size / (time.perf_counter() - t1)}), flush=True)
        first = {}


def before_and_after(rev: str, dataset: str, segment: int, segments: int) -> dict[str, dict[str, float]]:
    """Part 2: a worker on ``rev`` and one on this tree, each with the recording loaded and a fit
    set up; their timed segments of training steps alternate, so both see the same load."""
    tree = Path(tempfile.mkdtemp(prefix="bench_scale_before_")) / "tree"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "--quiet", str(tree), rev], check=True)
    workers = {}
    try:
        for name, where in (("before", tree), ("after", ROOT)):
            env = {**os.environ, "PYTHONPATH": str(where), "OMP_NUM_THREADS": "2"}
            workers[name] = (where, subprocess.Popen([sys.executable, __file__, "--one-process-worker", str(ROOT / dataset), str(segment)],
                                                     cwd=where, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True))
        runs: dict[str, list[dict]] = {"before": [], "after": []}
        for _ in range(segments):
            for name, (where, proc) in workers.items():
                proc.stdin.write("go\n")
                proc.stdin.flush()
                line = proc.stdout.readline()
                if not line:
                    raise SystemExit(f"the {name} worker ({where}) ended early; run it alone to see why")
                runs[name].append(json.loads(line))
        for name, (where, _) in workers.items():
            if Path(runs[name][0]["package"]).resolve() != (where / "cap_torch").resolve():
                raise SystemExit(f"the {name} worker imported {runs[name][0]['package']}, not {where / 'cap_torch'}")
    finally:
        for _, proc in workers.values():
            proc.kill()
            proc.wait()
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], check=False)
        shutil.rmtree(tree.parent, ignore_errors=True)
    out = {name: {"load_s": rs[0]["load_s"], "fps": statistics.median(r["fps"] for r in rs), "runs": [r["fps"] for r in rs]}
           for name, rs in runs.items()}
    for name, r in out.items():
        print(f"  {name}: load {r['load_s']:.1f} s; {segment}-step segments: median {r['fps']:.0f} frames/s "
              f"(runs: {', '.join(f'{x:.0f}' for x in r['runs'])})", flush=True)
    return out


def table(m: dict, args) -> str:
    """The run's figures as a markdown page."""
    procs, ba, shards, mem = m["processes"], m["before_after"], m["shards"], m["memory"]
    small, large = mem[1][2], mem[2][2]
    lines = [
        "# Scaling out",
        "",
        f"Made by `.venv/bin/python benchmarks/bench_scale.py` in one run on {m['machine']} "
        f"(load average {m['load_before']} before, {m['load_after']} after), {m['date']}. No GPU.",
        "",
        "| figure | A | B | B / A |",
        "|---|---|---|---|",
        f"| training, one fit, {args.timed_steps} steps: 1 process x 2 threads vs 2 processes x 1 thread (frames/s) "
        f"| {procs[1]:.0f} | {procs[2]:.0f} | {procs[2] / procs[1]:.2f} |",
        f"| one process, load of {Path(args.dataset).name} in memory (s): before ({args.before[:7]}) vs after "
        f"| {ba['before']['load_s']:.1f} | {ba['after']['load_s']:.1f} | {ba['after']['load_s'] / ba['before']['load_s']:.2f} |",
        f"| one process, training steps (frames/s, median of {args.segments} alternating {args.segment}-step segments): before vs after "
        f"| {ba['before']['fps']:.0f} | {ba['after']['fps']:.0f} | {ba['after']['fps'] / ba['before']['fps']:.2f} |",
        f"| recording {args.episodes} episodes (wall s): 1 process vs 2 shards at once + merge "
        f"| {shards['one']:.1f} | {shards['sharded']:.1f} | {shards['sharded'] / shards['one']:.2f} |",
        f"| the same, a core each (CPU s of each step's slowest process) "
        f"| {shards['one_own']:.1f} | {shards['sharded_own']:.1f} | {shards['sharded_own'] / shards['one_own']:.2f} |",
        f"| training peak owned memory (RssAnon, MiB): {small['frames']:,} vs {large['frames']:,} labelled frames, mapped "
        f"| {small['peak_anon_mib']:.0f} | {large['peak_anon_mib']:.0f} | {large['peak_anon_mib'] / small['peak_anon_mib']:.2f} |",
        f"| training peak owned memory (MiB): {small['frames']:,} frames in memory vs mapped "
        f"| {mem[0][2]['peak_anon_mib']:.0f} | {small['peak_anon_mib']:.0f} | {small['peak_anon_mib'] / mem[0][2]['peak_anon_mib']:.2f} |",
        "",
        "Memory cases (CA-full, one fit, a fresh process each):",
        "",
        "| recording | labelled frames | reader | peak owned (RssAnon) | peak resident (VmHWM) | load | total |",
        "|---|---|---|---|---|---|---|",
        *(f"| {name} | {r['frames']:,} | {reader} | {r['peak_anon_mib']:.0f} MiB | {r['peak_rss_mib']:.0f} MiB "
          f"| {r['load_s']:.0f} s | {r['total_s']:.0f} s |" for name, reader, r in mem),
        "",
    ]
    return "\n".join(lines)


def run(args) -> dict:
    import bench_memory
    import bench_sim
    import bench_train

    m = {"machine": machine(), "date": time.strftime("%Y-%m-%d"), "load_before": f"{os.getloadavg()[0]:.1f}"}
    print(f"bench_scale on {m['machine']}, load average {m['load_before']}", flush=True)
    print("\n1. training, one fit over 1 and 2 processes", flush=True)
    m["processes"] = bench_train.compare_processes(
        argparse.Namespace(processes=[1, 2], threads=2, timed_steps=args.timed_steps, config="default", dataset=None), [])
    print(f"\n2. the one-process path, {args.before[:7]} against this tree", flush=True)
    m["before_after"] = before_and_after(args.before, args.dataset, args.segment, args.segments)
    print("\n3. recording, 1 process against 2 shards", flush=True)
    m["shards"] = bench_sim.shard_report(argparse.Namespace(episodes=args.episodes, image_size=64, shards=2, repeats=args.repeats))
    print("\n4. peak memory of training", flush=True)
    m["memory"] = bench_memory.cases(ROOT / args.dataset, args.copies, args.memory_steps)
    m["load_after"] = f"{os.getloadavg()[0]:.1f}"
    return m


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--before", default=BEFORE, help="the commit the one-process path is compared with")
    ap.add_argument("--dataset", default="datasets/default", help="the 30k-frame recording (relative to the repository)")
    ap.add_argument("--timed-steps", type=int, default=20, help="steps timed per run of part 1")
    ap.add_argument("--segment", type=int, default=20, help="training steps per timed segment of part 2")
    ap.add_argument("--segments", type=int, default=8, help="timed segments per tree in part 2")
    ap.add_argument("--episodes", type=int, default=28, help="episodes of part 3's recording")
    ap.add_argument("--repeats", type=int, default=3, help="repeats of part 3")
    ap.add_argument("--copies", type=int, default=10, help="copies of the recording in part 4")
    ap.add_argument("--memory-steps", type=int, default=30, help="training steps of part 4's cases")
    ap.add_argument("--write", metavar="PAGE", help="also write the table to this markdown page")
    ap.add_argument("--one-process-worker", nargs=2, metavar=("DATASET", "STEPS"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one_process_worker:
        one_process_worker(args.one_process_worker[0], int(args.one_process_worker[1]))
        return
    if not (ROOT / args.dataset / "meta" / "info.json").is_file():
        raise SystemExit(f"no recording at {ROOT / args.dataset}; record it first with `make dataset`")
    page = table(run(args), args)
    print("\n" + page)
    if args.write:
        from cap_torch.atomic import write_text_atomic

        write_text_atomic(Path(args.write), page)


if __name__ == "__main__":
    main()
