"""Wall time of ``train.py``'s fits (the three learners, CA-full as ``[train] members`` fits)
one after another against at once in worker processes (``--jobs``), on the same dataset and
split, side by side in one run.

    .venv/bin/python benchmarks/bench_learners.py [--dataset datasets/default] [--steps 400] [--repeats 1]

Each setting runs ``train.py --config default`` with ``--fit.steps`` shortened (the per-step
cost does not depend on the length) into a temporary folder, in a fresh interpreter, one
setting at a time. Prints, per setting, the wall time of the whole job (dataset loading,
training, calibration, scoring, ONNX export), each learner's training seconds and frames/s
as ``fit`` clocks them, and the ratio of each wall time to the one-after-another one
(the median over ``--repeats``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: (jobs, threads per fit): one after another with both cores each, then at once.
SETTINGS = [(1, 2), (4, 1), (3, 1), (2, 1)]


def run(dataset: str, steps: int, jobs: int, threads: int, out: Path) -> tuple[float, dict]:
    cmd = [sys.executable, str(ROOT / "train.py"), "--config", "default", f"--dataset={dataset}", f"--out_dir={out}",
           f"--fit.steps={steps}", f"--jobs={jobs}", f"--fit.num_threads={threads}", "--resume=false"]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"train.py failed ({' '.join(cmd[1:])}):\n{done.stderr[-2000:]}")
    return wall, json.loads((out / "default" / "eval.json").read_text())["results"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="datasets/default")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--settings", nargs="*", default=[f"{j}x{t}" for j, t in SETTINGS],
                    help="JOBSxTHREADS settings to time, the first the reference (default: %(default)s)")
    args = ap.parse_args()
    settings = [tuple(int(v) for v in s.split("x")) for s in args.settings]
    if not (ROOT / args.dataset / "meta" / "info.json").is_file():
        raise SystemExit(f"no dataset at {args.dataset}: record it first (make dataset)")
    walls: dict[tuple[int, int], list[float]] = {s: [] for s in settings}
    fits: dict[tuple[int, int], dict] = {}
    for rep in range(args.repeats):
        for jobs, threads in settings:
            with tempfile.TemporaryDirectory(prefix="bench_learners_") as tmp:
                wall, results = run(args.dataset, args.steps, jobs, threads, Path(tmp))
            walls[(jobs, threads)].append(wall)
            fits[(jobs, threads)] = results
            print(f"[{rep + 1}/{args.repeats}] jobs={jobs} threads={threads}: {wall:.1f} s", file=sys.stderr, flush=True)
    base = statistics.median(walls[settings[0]])
    print(f"train.py --config default --fit.steps={args.steps} on {args.dataset}, median of {args.repeats}; "
          f"the first row is the reference")
    print("| jobs | threads per fit | wall s | vs the first row | training s (frames/s) per learner, its fits summed |")
    print("|---|---|---|---|---|")
    for s in settings:
        wall = statistics.median(walls[s])
        per = ", ".join(f"{lr} {r['seconds']:.0f} ({r['train_frames_per_s']:.0f})" for lr, r in fits[s].items())
        print(f"| {s[0]} | {s[1]} | {wall:.0f} | {base / wall:.2f}x | {per} |")


if __name__ == "__main__":
    main()
