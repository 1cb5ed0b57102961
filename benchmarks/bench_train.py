"""Training speed of CA-full on the large protocol of section 6.3: 1,400 training frames
(200 per category, half with category labels, all three base affordances observed).

    .venv/bin/python benchmarks/bench_train.py [--dataset DIR] [--config default] [--key=value ...]

Without ``--dataset`` the frames are synthetic (cap_torch.models.synthetic, 64x64); with it,
1,400 training frames are drawn from the recorded dataset. Prints frames/s and the wall time
at which the best validation error was reached.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch

from cap_torch.config import load_config
from cap_torch.models import JobConfig, fit
from cap_torch.models.synthetic import synthetic_frames


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", default=None)
    ap.add_argument("--config", default="default")
    ap.add_argument("--threads", type=int, default=2)
    args, overrides = ap.parse_known_args()
    cfg = load_config(JobConfig, "train", args.config, overrides)
    torch.set_num_threads(args.threads)
    if args.dataset:
        from cap_torch.data import load_frames, split_by_object

        train, val, _ = split_by_object(load_frames(args.dataset), cfg.split, seed=cfg.split_seed)
        if len(train) > 1400:
            train = train.subset(np.sort(np.random.default_rng(0).permutation(len(train))[:1400]))
        source = args.dataset
    else:
        train = synthetic_frames(20, 10, image_size=64, seed=0, label_fraction=0.5)
        val = synthetic_frames(6, 10, image_size=64, seed=1, label_fraction=0.5)
        source = "synthetic 64x64"
    model_cfg = dataclasses.replace(cfg.model, learner="ca_full")
    fit_cfg = dataclasses.replace(cfg.fit, eval_every=min(cfg.fit.eval_every, 50), num_threads=args.threads)
    print(f"data: {source}; {len(train)} training frames, {len(val)} validation frames; torch threads: {args.threads}")
    t0 = time.perf_counter()
    model, history = fit(train, val, model_cfg, fit_cfg, progress=False)
    total = time.perf_counter() - t0
    best = [h for h in history if h.get("best")][-1]
    frames = fit_cfg.steps * min(fit_cfg.batch_size, len(train))
    print(f"steps: {fit_cfg.steps} x batch {fit_cfg.batch_size}; wall time {total:.1f} s (evaluations included)")
    print(f"training throughput: {frames / total:.0f} frames/s")
    print(f"best validation average error {100 * best['val/error/average']:.2f}% "
          f"(group {100 * best['val/error/group']:.2f}%, category {100 * best['val/error/category']:.2f}%) "
          f"reached at step {best['step']} after {best['time']:.1f} s")
    print("validation average error by step: " + ", ".join(f"{h['step']}:{100 * h['val/error/average']:.1f}%" for h in history))


if __name__ == "__main__":
    main()
