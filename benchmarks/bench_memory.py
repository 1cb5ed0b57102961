"""Memory of training as the recording grows: the mapped reader against the in-memory one.

    .venv/bin/python benchmarks/bench_memory.py [--base datasets/default] [--copies 10] [--steps 60]

Builds ``<base>_x<copies>`` once (lerobot's ``aggregate_datasets`` of ``copies`` copies of the base
recording: 300k frames from the 30k-frame default; the same objects repeated, which does not
matter for memory), then trains CA-full for ``--steps`` steps in a fresh process per case (one
evaluation of the validation split at the end) and prints, side by side, the peak memory the
process owns (anonymous pages, ``RssAnon``, sampled every 20 ms), the peak resident set
(``VmHWM``: with mapped frames it counts the page cache pages read, which the kernel reclaims) and
the wall time: the base in memory, the base mapped, and the big one mapped.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _status(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024
    return 0


def measure(root: str, mapped: bool, steps: int) -> dict:
    """One case in this process: load, split, train, evaluate; the peak memory while doing it."""
    from cap_torch.config import load_config
    from cap_torch.data import load_frames, split_by_object
    from cap_torch.models import JobConfig, fit

    peak = {"anon": 0}
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            peak["anon"] = max(peak["anon"], _status("RssAnon"))
            time.sleep(0.02)

    threading.Thread(target=sample, daemon=True).start()
    t0 = time.perf_counter()
    frames = load_frames(root, mapped=mapped)
    frames = frames.subset(frames.labelled)
    cfg = load_config(JobConfig, "train", "default", [f"--fit.steps={steps}", f"--fit.eval_every={steps}",
                                                      "--fit.num_threads=2", "--fit.calibrate=false"])
    train, val, _ = split_by_object(frames, cfg.split, seed=0)
    t_load = time.perf_counter() - t0
    fit(train, val, cfg.model, cfg.fit, progress=False)
    done.set()
    return {"frames": len(frames), "load_s": t_load, "total_s": time.perf_counter() - t0,
            "peak_anon_mib": max(peak["anon"], _status("RssAnon")) / 2**20, "peak_rss_mib": _status("VmHWM") / 2**20}


def build_copies(base: Path, copies: int) -> Path:
    out = base.with_name(f"{base.name}_x{copies}")
    if (out / "meta" / "info.json").is_file():
        return out
    import tempfile

    from cap_torch.sim.merge import aggregate

    print(f"writing {out} ({copies} copies of {base}) ...", file=sys.stderr, flush=True)
    with tempfile.TemporaryDirectory() as cache:
        aggregate([base] * copies, [f"cap_torch/{base.name}_{i}" for i in range(copies)], f"cap_torch/{out.name}", out,
                  Path(cache))
    return out


def cases(base: Path, copies: int, steps: int) -> list[tuple[str, str, dict]]:
    """The base in memory, the base mapped and ``copies`` copies mapped, each in a fresh process,
    printed as they end; ``(recording, reader, figures)`` rows."""
    big = build_copies(base, copies)
    rows = []
    for root, mapped in ((base, False), (base, True), (big, True)):
        out = subprocess.run([sys.executable, __file__, "--steps", str(steps), "--case", str(root), str(int(mapped))],
                             check=True, capture_output=True, text=True).stdout
        r = json.loads(out.strip().splitlines()[-1])
        rows.append((root.name, "mapped" if mapped else "in memory", r))
        print(f"{root.name} ({r['frames']:,} labelled frames, {'mapped' if mapped else 'in memory'}): peak owned "
              f"{r['peak_anon_mib']:.0f} MiB, peak resident {r['peak_rss_mib']:.0f} MiB, load {r['load_s']:.0f} s, "
              f"total {r['total_s']:.0f} s", flush=True)
    small, large = rows[1][2], rows[2][2]
    print(f"mapped, {large['frames'] / small['frames']:.1f}x the frames: peak owned memory x"
          f"{large['peak_anon_mib'] / small['peak_anon_mib']:.2f}")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", default=str(ROOT / "datasets" / "default"))
    ap.add_argument("--copies", type=int, default=10)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--case", nargs=2, metavar=("ROOT", "MAPPED"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.case:
        print(json.dumps(measure(args.case[0], args.case[1] == "1", args.steps)))
        return
    cases(Path(args.base), args.copies, args.steps)


if __name__ == "__main__":
    main()
