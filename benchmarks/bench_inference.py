"""Inference speed of the exported (ONNX) model with onnxruntime on 2 threads at 64x64.

    .venv/bin/python benchmarks/bench_inference.py [CHECKPOINT] [--threads 2] [--batch 256]

Without a checkpoint a freshly initialised model of the default config is exported (speed
does not depend on the weights). Prints batched frames/s and single-frame latency, medians
over repeats, with the PyTorch eager model measured side by side for comparison.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch
from _timing import median_seconds

from cap_torch.config import load_config
from cap_torch.models import CAPModel, JobConfig, load_pretrained
from cap_torch.models.export import export_onnx, onnx_session


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint", nargs="?", default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--config", default="default")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.checkpoint:
        model = load_pretrained(args.checkpoint)  # one model or an ensemble's folder
    else:
        cfg = load_config(JobConfig, "train", args.config).model
        if cfg.image_size == 0:
            cfg = type(cfg)(**{**cfg.__dict__, "image_size": 64})
        torch.manual_seed(0)
        model = CAPModel(cfg).eval()
    h, w = model.config.input_size
    with tempfile.TemporaryDirectory() as tmp:
        path = export_onnx(model, Path(tmp) / "model.onnx")
        sess = onnx_session(path, threads=args.threads)
        rng = np.random.default_rng(0)
        batch = rng.integers(0, 256, (args.batch, h, w, 3), dtype=np.uint8)
        one = batch[:1]
        t_batch = median_seconds(lambda: sess.run(None, {"images": batch}), args.repeats, warmup=3)
        t_one = median_seconds(lambda: sess.run(None, {"images": one}), args.repeats * 10, warmup=3)
        t_batch_pt = median_seconds(lambda: model.factors(batch), max(5, args.repeats // 3), warmup=3)
        t_one_pt = median_seconds(lambda: model.factors(one), args.repeats * 3, warmup=3)
    c = model.config
    views = " (front and second camera)" if c.second_view else ""
    fits = f" x {len(model.members)} pooled fits" if hasattr(model, "members") else ""
    print(f"model: {c.learner}{fits}, {w}x{h}{views}, channels {list(c.channels)}, blocks/stage {c.blocks_per_stage}, "
          f"D={c.embed_dim}, N={c.n_categories}, K={c.n_affordances}; threads: {args.threads}")
    print(f"onnxruntime batched ({args.batch} frames): {args.batch / t_batch:.0f} frames/s (median of {args.repeats})")
    print(f"onnxruntime single frame: {1000 * t_one:.2f} ms (median of {args.repeats * 10})")
    print(f"pytorch eager batched: {args.batch / t_batch_pt:.0f} frames/s; single frame {1000 * t_one_pt:.2f} ms")
    print(f"onnxruntime / pytorch speed-up: batched {t_batch_pt / t_batch:.2f}x, single {t_one_pt / t_one:.2f}x")


if __name__ == "__main__":
    main()
