"""Scaling out, every figure side by side in one run.

    .venv/bin/python benchmarks/bench_scale.py [--before REV] [--write docs/results/scale.md]

Four parts, one after another on this machine, then one table:

1. training frames/s of one fit data-parallel over 1 and 2 processes (``bench_train.py
   --processes 1 2``: torchrun, the same effective batch and CPU threads in all);
2. the one-process path before and after: load the default recording in memory, split it and train
   CA-full for ``--fit-steps`` steps with one evaluation, in a fresh process on this tree and on a
   ``git worktree`` of ``--before`` (the commit before the data-parallel fit, the mapped reader and
   the executors), in turn (ABAB), medians;
3. recording time of 1 process against 2 shards plus their merge (``bench_sim.py --shards 2``);
4. peak memory of training on the 30k-frame default and on 10 copies of it (300k frames), in memory
   and mapped (``bench_memory.py``).

The timed parts come first; run it on an otherwise idle machine and say which machine made it.
"""

from __future__ import annotations

import argparse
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


def one_process_case(dataset: str, steps: int) -> dict:
    """In a fresh process whose ``cap_torch`` is the tree under test: load, split, fit."""
    import cap_torch
    from cap_torch.config import load_config
    from cap_torch.data import load_frames, split_by_object
    from cap_torch.models import JobConfig, fit

    t0 = time.perf_counter()
    frames = load_frames(dataset)
    frames = frames.subset(frames.labelled)
    cfg = load_config(JobConfig, "train", "default", [f"--fit.steps={steps}", f"--fit.eval_every={steps}",
                                                      "--fit.num_threads=2", "--fit.calibrate=false"])
    train, val, _ = split_by_object(frames, cfg.split, seed=0)
    t_load = time.perf_counter() - t0
    t1 = time.perf_counter()
    fit(train, val, cfg.model, cfg.fit, progress=False)
    t_fit = time.perf_counter() - t1
    return {"package": str(Path(cap_torch.__file__).parent), "load_s": t_load, "fit_s": t_fit,
            "fps": steps * cfg.fit.batch_size / t_fit}


def before_and_after(rev: str, dataset: str, steps: int, repeats: int = 2) -> dict[str, dict[str, float]]:
    """Part 2: :func:`one_process_case` on ``rev`` and on this tree, in turn, medians."""
    tree = Path(tempfile.mkdtemp(prefix="bench_scale_before_")) / "tree"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "--quiet", str(tree), rev], check=True)
    runs: dict[str, list[dict]] = {"before": [], "after": []}
    try:
        for _ in range(repeats):
            for name, where in (("before", tree), ("after", ROOT)):
                env = {**os.environ, "PYTHONPATH": str(where), "OMP_NUM_THREADS": "2"}
                out = subprocess.run([sys.executable, __file__, "--one-process-case", str(ROOT / dataset), str(steps)],
                                     cwd=where, env=env, check=True, capture_output=True, text=True).stdout
                r = json.loads(out.strip().splitlines()[-1])
                if Path(r["package"]).resolve() != (where / "cap_torch").resolve():
                    raise SystemExit(f"the {name} case imported {r['package']}, not {where / 'cap_torch'}")
                runs[name].append(r)
                print(f"  {name}: load {r['load_s']:.1f} s, fit {r['fit_s']:.1f} s ({r['fps']:.0f} frames/s)", flush=True)
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], check=False)
        shutil.rmtree(tree.parent, ignore_errors=True)
    return {name: {k: statistics.median(r[k] for r in rs) for k in ("load_s", "fit_s", "fps")} for name, rs in runs.items()}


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
        f"| one process, {args.fit_steps}-step fit with one evaluation (frames/s): before vs after "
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
    m["before_after"] = before_and_after(args.before, args.dataset, args.fit_steps)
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
    ap.add_argument("--fit-steps", type=int, default=100, help="steps of part 2's fit")
    ap.add_argument("--episodes", type=int, default=28, help="episodes of part 3's recording")
    ap.add_argument("--repeats", type=int, default=3, help="repeats of part 3")
    ap.add_argument("--copies", type=int, default=10, help="copies of the recording in part 4")
    ap.add_argument("--memory-steps", type=int, default=30, help="training steps of part 4's cases")
    ap.add_argument("--write", metavar="PAGE", help="also write the table to this markdown page")
    ap.add_argument("--one-process-case", nargs=2, metavar=("DATASET", "STEPS"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one_process_case:
        print(json.dumps(one_process_case(args.one_process_case[0], int(args.one_process_case[1]))))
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
