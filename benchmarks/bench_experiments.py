"""Cost of the experiments: per-unit timings, the projected ``--protocol all`` time, the quick run.

    .venv/bin/python benchmarks/bench_experiments.py [--config default] [--repeats 3]

Uses synthetic frames at the recording's scale (64x64, 7 categories) so it runs without the
simulator. Prints medians over ``--repeats`` of: the classic feature extraction and each
algorithm on a section 6.3 training set; each learned model per 100 steps; the classic and
learned new-affordance work of one seed; then the projection for every protocol and seed of the
preset, and a ``--quick`` run of every protocol measured twice (cold, then from the cache).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from _timing import median_seconds  # noqa: E402

from cap_torch import schema  # noqa: E402
from cap_torch.experiments import learners as L  # noqa: E402
from cap_torch.experiments import protocols as P  # noqa: E402
from cap_torch.experiments.__main__ import build_config  # noqa: E402
from cap_torch.experiments.config import PROTOCOLS  # noqa: E402
from cap_torch.experiments.runner import Runner  # noqa: E402
from cap_torch.models.synthetic import synthetic_frames  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="default")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--objects", type=int, default=10, help="objects per category of the synthetic recording")
    args = ap.parse_args()
    warnings.filterwarnings("ignore")
    cfg = dataclasses.replace(build_config(args.config, [], False, None), progress=False)
    frames = synthetic_frames(objects_per_category=args.objects, frames_per_object=30, image_size=64,
                              measured=schema.AFFORDANCES, seed=0)
    pool, test = P.object_split(frames, cfg.test_fraction, 0)
    large = P.large(pool, test, affordances=cfg.base_affordances, per_category=cfg.large.per_category,
                    label_fraction=cfg.large.label_fraction, seed=0)
    print(f"synthetic recording: {len(frames)} frames; large training set {len(large.train)} frames; "
          f"preset {args.config!r}; medians over {args.repeats} repeats")

    cache: dict = {}
    t_feat = median_seconds(lambda: L._Features(large.train.images, cfg.classic)(large.train), args.repeats)
    print(f"  classic features (fit + transform)   {t_feat:7.2f} s")
    classic = {}
    c1 = L.fit(L.Spec("classic", "C1"), large.train, cfg.base_affordances, cfg, seed=0, feature_cache=cache)
    for a in cfg.algorithms:
        init = c1 if L.needs_c1(L.Spec("classic", a)) else None
        classic[a] = median_seconds(lambda a=a, init=init: L.fit(L.Spec("classic", a), large.train, cfg.base_affordances,
                                                               cfg, seed=0, feature_cache=cache, init=init), args.repeats)
        print(f"  classic {a:3s} on the large set          {classic[a]:7.2f} s")
    learned = {}
    steps = 100
    short = dataclasses.replace(cfg, fit=dataclasses.replace(cfg.fit, steps=steps, eval_every=steps))
    for m in cfg.learned:
        learned[m] = median_seconds(lambda m=m: L.fit(L.Spec("learned", m), large.train, cfg.base_affordances, short,
                                                   seed=0), max(1, args.repeats // 2))
        print(f"  learned {m:12s} per {steps} steps      {learned[m]:7.2f} s")
    na = cfg.new_affordance
    draws = P.new_affordance_draws(pool, test, affordances=na.affordances, sizes=na.sizes, draws=1, seed=0)
    base = L.fit(L.Spec("classic", cfg.new_affordance_base), large.train, cfg.base_affordances, cfg, seed=0,
                 feature_cache=cache, init=c1)
    per_draw = {}
    for kind in ("ca_chain", "ca_full", "dp"):
        def grid(kind=kind):
            for (name, _, _), idx in draws.sets.items():
                L.learn_new_affordance(kind, base, draws.pool.subset(idx), name, eps=na.eps, l2=na.l2,
                                       dp_fit=lambda fr, nm=name: L.fit(L.Spec("classic", "DP"), fr, (nm,), cfg, seed=0,
                                                                        features=base.features_fn))
        per_draw[kind] = median_seconds(grid, 1)
        print(f"  classic new-affordance {kind:8s} one draw of every size  {per_draw[kind]:7.2f} s")
    name, size, _ = max(draws.sets, key=lambda k: k[1])
    t_dp = median_seconds(lambda: L.fit(L.Spec("learned", "dp_shared"), draws.pool.subset(draws.sets[(name, size, 0)]),
                                     (name,), cfg, seed=0, steps=na.learned_dp_steps), 1)
    print(f"  learned DP from scratch, {size} frames, {na.learned_dp_steps or cfg.fit.steps} steps  {t_dp:7.2f} s")

    # projection: every protocol of the preset, every seed
    scale_small = len(P.small(pool, test, affordances=cfg.base_affordances, per_category=cfg.small.per_category,
                              label_fraction=0.5, seed=0).train) / max(len(large.train), 1)
    classic_task = t_feat + sum(classic.values())
    learned_task = sum(learned.values()) * cfg.fit.steps / steps
    per_seed = {
        "classic large+unbalanced+small": classic_task * (2 + scale_small) + classic.get(cfg.new_affordance_base, 0),
        "learned large+unbalanced+small": learned_task * 3 + learned.get("ca_full", 0) * cfg.fit.steps / steps,
        "classic new affordances": na.draws * sum(per_draw.values()),
        "learned new affordances": len(na.affordances) * len(na.sizes) * na.learned_dp_draws * t_dp,
    }
    total = len(cfg.seeds) * sum(per_seed.values())
    for k, v in per_seed.items():
        print(f"  projected per seed: {k:32s} {v:8.0f} s")
    print(f"projected --protocol all ({len(cfg.seeds)} seeds), one process: {total / 60:.1f} min")
    # experiments.jobs processes take (pipeline, seed) jobs, the learned ones first
    jobs = sorted([per_seed["learned large+unbalanced+small"] + per_seed["learned new affordances"]] * len(cfg.seeds)
                  + [per_seed["classic large+unbalanced+small"] + per_seed["classic new affordances"]] * len(cfg.seeds),
                  reverse=True)
    loads = [0.0] * cfg.jobs
    for j in jobs:
        loads[loads.index(min(loads))] += j
    print(f"projected --protocol all ({len(cfg.seeds)} seeds), {cfg.jobs} processes: {max(loads) / 60:.1f} min "
          "(target 45 min)")

    with tempfile.TemporaryDirectory() as tmp:
        qcfg = dataclasses.replace(cfg.quickened(), progress=False)
        qframes = synthetic_frames(objects_per_category=4, frames_per_object=10, image_size=64,
                                   measured=schema.AFFORDANCES, seed=1)
        t0 = time.perf_counter()
        res = Runner(qcfg, qframes, Path(tmp)).run(PROTOCOLS)
        cold = time.perf_counter() - t0
        t0 = time.perf_counter()
        Runner(qcfg, qframes, Path(tmp)).run(PROTOCOLS)
        warm = time.perf_counter() - t0
        print(f"--quick, every protocol, {len(qframes)} frames: cold {cold:.1f} s ({res.computed} units), "
              f"from cache {warm:.2f} s; ratio {cold / max(warm, 1e-9):.0f}x (target: cold < 180 s)")


if __name__ == "__main__":
    main()
