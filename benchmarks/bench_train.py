"""Training speed of CA-full on the large protocol of section 6.3: 1,400 training frames
(200 per category, from the training objects), half of them with category labels.

    .venv/bin/python benchmarks/bench_train.py [--dataset DIR] [--config default] [--key=value ...]
    .venv/bin/python benchmarks/bench_train.py --processes 1 2 [--timed-steps 30] [--threads 2]

Without ``--dataset`` the frames are synthetic (cap_torch.models.synthetic, 64x64). With it, the
labelled frames of ``DIR`` are split by object as ``train.py`` splits them; the 1,400 training
frames are drawn from the training objects (frames with the most measured affordances first)
and validation uses every labelled frame of the validation objects. Prints the median step time
(one ``update`` with its batch), the training throughput of the whole run, the validation errors
of the selected model and the wall time at which its step was reached.

``--processes 1 2`` instead times the training steps of one fit (batch, augmentation, update,
weight average; no evaluation) trained data-parallel by 1 and by 2 processes under ``torchrun``,
with the same effective batch and ``--threads`` CPU threads in all (1 process x 2 threads
against 2 processes x 1 thread), in turn, twice each, and prints the median frames/s side by side.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as train.py: idle threads must not spin

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import re  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _timing import median_seconds  # noqa: E402

from cap_torch.config import load_config  # noqa: E402
from cap_torch.models import CAPModel, JobConfig, fit, training  # noqa: E402
from cap_torch.models.frames import frame_tensors  # noqa: E402
from cap_torch.models.synthetic import synthetic_frames  # noqa: E402


def large_protocol(frames, affordances, per_category: int, label_fraction: float, seed: int):
    """``per_category`` frames of each true category, those with the most of ``affordances``
    measured first; category labels kept on ``label_fraction`` of each category (the recorded
    label where there is one, else the true category, as an annotator would give it)."""
    rng = np.random.default_rng(seed)
    cols = [list(frames.affordance_names).index(a) for a in affordances]
    known = frames.affordance_mask[:, cols].sum(1)
    take = []
    for c in np.unique(frames.gt_category):
        cand = rng.permutation(np.flatnonzero(frames.gt_category == c))
        take.append(cand[np.argsort(-known[cand], kind="stable")][:per_category])
    part = frames.subset(np.sort(np.concatenate(take)))
    label = np.where(part.category >= 0, part.category, part.gt_category)
    category = np.full(len(part), -1, dtype=np.int64)
    for c in np.unique(part.gt_category):
        idx = rng.permutation(np.flatnonzero(part.gt_category == c))
        keep = idx[: int(round(label_fraction * len(idx)))]
        category[keep] = label[keep]
    return dataclasses.replace(part, category=category)


def median_step_seconds(train, model_cfg, fit_cfg, repeats: int = 20) -> float:
    """Median wall time of one training step (batch assembly, augmentation, update)."""
    torch.manual_seed(fit_cfg.seed)
    model = CAPModel(model_cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=fit_cfg.lr, weight_decay=fit_cfg.weight_decay)
    data = frame_tensors(train, model_cfg)
    times = []
    for step in range(repeats + 3):
        t0 = time.perf_counter()
        idx = training.batch_indices(step, len(data), fit_cfg.batch_size, fit_cfg.seed)
        training.update(model, training.make_batch(data, idx, model_cfg, step, fit_cfg.seed, "cpu"), opt, fit_cfg)
        times.append(time.perf_counter() - t0)
    return statistics.median(times[3:])


def compare_settings(train, model_cfg, fit_cfg) -> None:
    """Step times of a few settings measured in turn, twice each (ABAB), medians and ratios."""
    from cap_torch.models import encoder

    settings = {"as configured": (fit_cfg.batch_size, True), "batch x2": (2 * fit_cfg.batch_size, True),
                "contiguous memory": (fit_cfg.batch_size, False)}
    times: dict[str, list[float]] = {k: [] for k in settings}
    for _ in range(2):
        for name, (bs, channels_last) in settings.items():
            encoder.CHANNELS_LAST = channels_last
            s = median_step_seconds(train, model_cfg, dataclasses.replace(fit_cfg, batch_size=bs), repeats=10)
            times[name].append(bs / s)
    encoder.CHANNELS_LAST = True
    base = statistics.median(times["as configured"])
    for name, fps in times.items():
        print(f"  {name:>18}: {statistics.median(fps):.0f} frames/s ({statistics.median(fps) / base:.2f}x)")


def training_flops(model_cfg, fit_cfg) -> float:
    """Floating-point operations of one training step (forward + backward), counted by
    ``torch.utils.flop_counter`` (convolutions and matrix products)."""
    from torch.utils.flop_counter import FlopCounterMode

    model = CAPModel(model_cfg)
    b = fit_cfg.batch_size
    batch = {"pixels": torch.rand(b, 3, *model_cfg.input_size), "affordance": torch.zeros(b, model_cfg.n_affordances),
             "affordance_mask": torch.ones(b, model_cfg.n_affordances, dtype=torch.bool), "category": torch.zeros(b, dtype=torch.long)}
    with FlopCounterMode(display=False) as counter:
        loss, _ = model(batch)
        loss.backward()
    return float(counter.get_total_flops())


def matmul_bound(threads: int, n: int = 1024) -> float:
    """FLOP/s of a large float32 matrix product on ``threads`` threads: what the cores can do."""
    torch.set_num_threads(threads)
    a, b = torch.randn(n, n), torch.randn(n, n)
    s = median_seconds(lambda: torch.mm(a, b), repeats=15, warmup=3)
    return 2 * n**3 / s


def timed_steps(train, val, model_cfg, fit_cfg, steps: int) -> None:
    """In each process of a launch: ``steps`` training steps of one fit after 3 untimed ones,
    between barriers; rank 0 prints the frames/s of the whole launch."""
    from cap_torch.models.distributed import launched

    with launched("cpu") as world:
        frames = training.training_data(train, val, model_cfg, fit_cfg, "cpu", world)
        t = training.start(model_cfg, fit_cfg, None, resume=False, identity=None, device=torch.device("cpu"), world=world)
        for _ in range(3):
            training.train_step(t, frames, model_cfg, fit_cfg, "cpu")
        world.barrier()
        t0 = time.perf_counter()
        for _ in range(steps):
            training.train_step(t, frames, model_cfg, fit_cfg, "cpu")
        world.barrier()
        if world.is_main:
            print(f"timed: {steps * fit_cfg.batch_size / (time.perf_counter() - t0):.1f} frames/s")


def compare_processes(args, overrides: list[str]) -> dict[int, float]:
    """Frames/s of one fit's training steps in each of ``args.processes`` processes (torchrun),
    ``args.threads`` threads in all, twice each in turn (ABAB), medians side by side (also
    returned, by number of processes)."""
    torchrun = Path(sys.executable).with_name("torchrun")
    fps: dict[int, list[float]] = {p: [] for p in args.processes}
    for _ in range(2):
        for p in args.processes:
            threads = max(1, args.threads // p)
            cmd = [str(torchrun), "--standalone", "--nproc_per_node", str(p), __file__, "--config", args.config,
                   "--timed-steps", str(args.timed_steps), "--threads", str(threads), "--worker", *overrides,
                   *(["--dataset", args.dataset] if args.dataset else [])]
            out = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": str(threads)})
            found = re.search(r"timed: ([0-9.]+) frames/s", out.stdout)
            if out.returncode or not found:
                raise SystemExit(f"{' '.join(cmd)} failed:\n{out.stderr[-2000:]}")
            fps[p].append(float(found.group(1)))
    print(f"{args.timed_steps} training steps of one fit, effective batch as configured, {args.threads} CPU threads in all; "
          f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    base = statistics.median(fps[args.processes[0]])
    for p, runs in fps.items():
        threads = max(1, args.threads // p)
        print(f"  {p} process(es) x {threads} thread(s): {statistics.median(runs):.0f} frames/s "
              f"({statistics.median(runs) / base:.2f}x; runs: {', '.join(f'{x:.0f}' for x in runs)})")
    return {p: statistics.median(runs) for p, runs in fps.items()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", default=None)
    ap.add_argument("--config", default="default")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--compare", action="store_true", help="also time other batch sizes and memory formats side by side")
    ap.add_argument("--processes", type=int, nargs="+", help="time one fit's steps data-parallel over each number of processes")
    ap.add_argument("--timed-steps", type=int, default=30, help="steps timed per run with --processes")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)  # one process of a --processes run
    args, overrides = ap.parse_known_args()
    if args.processes:
        compare_processes(args, overrides)
        return
    cfg = load_config(JobConfig, "train", args.config, overrides)
    torch.set_num_threads(args.threads)
    model_cfg = dataclasses.replace(cfg.model, learner="ca_full")
    if args.dataset:
        from cap_torch.data import load_frames, split_by_object

        frames = load_frames(args.dataset)
        frames = frames.subset(frames.labelled)
        train, val, _ = split_by_object(frames, cfg.split, seed=cfg.split_seed)
        train = large_protocol(train, model_cfg.affordances, per_category=200, label_fraction=0.5, seed=cfg.split_seed)
        source = args.dataset
    else:
        train = synthetic_frames(20, 10, image_size=64, seed=0, label_fraction=0.5)
        val = synthetic_frames(6, 10, image_size=64, seed=1, label_fraction=0.5)
        source = "synthetic 64x64"
    model_cfg = training.resolve_input(model_cfg, train.images)
    fit_cfg = dataclasses.replace(cfg.fit, num_threads=args.threads, device="cpu")
    if args.worker:
        return timed_steps(train, val, model_cfg, fit_cfg, args.timed_steps)
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"data: {source}; {len(train)} training frames ({int((train.category >= 0).sum())} with category labels), "
          f"{len(val)} validation frames; torch threads: {args.threads}; load average before: {load}")
    step_s = median_step_seconds(train, model_cfg, fit_cfg)
    print(f"median training step: {1e3 * step_s:.1f} ms = {fit_cfg.batch_size / step_s:.0f} frames/s (batch {fit_cfg.batch_size})")
    flops, bound = training_flops(model_cfg, fit_cfg), matmul_bound(args.threads)
    print(f"training step: {flops / 1e9:.2f} GFLOP; {flops / step_s / 1e9:.1f} GFLOP/s = {100 * flops / step_s / bound:.0f}% "
          f"of the {bound / 1e9:.1f} GFLOP/s float32 matmul bound on {args.threads} threads")
    if args.compare:
        compare_settings(train, model_cfg, fit_cfg)
    t0 = time.perf_counter()
    model, history = fit(train, val, model_cfg, fit_cfg, progress=False)
    total = time.perf_counter() - t0
    best = [h for h in history if h.get("best")][-1]
    frames_seen = fit_cfg.steps * min(fit_cfg.batch_size, len(train))
    print(f"steps: {fit_cfg.steps} x batch {fit_cfg.batch_size}, evaluation every {fit_cfg.eval_every}; "
          f"wall time {total:.1f} s (evaluations included)")
    print(f"training throughput: {frames_seen / total:.0f} frames/s")
    print(f"best validation average error {100 * best['val/error/average']:.2f}% "
          f"(group {100 * best['val/error/group']:.2f}%, category {100 * best['val/error/category']:.2f}%) "
          f"reached at step {best['step']} after {best['time']:.1f} s")
    print("validation average / category error by step: "
          + ", ".join(f"{h['step']}: {100 * h['val/error/average']:.1f}% / {100 * h['val/error/category']:.1f}%" for h in history))
    print("load average after: " + " ".join(f"{x:.2f}" for x in os.getloadavg()))


if __name__ == "__main__":
    main()
