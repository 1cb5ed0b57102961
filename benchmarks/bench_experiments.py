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
from cap_torch.experiments.runner import run  # noqa: E402
from cap_torch.models.synthetic import synthetic_frames  # noqa: E402

#: Steps of each learned model's timed fit; the projection scales it to ``fit.steps``.
STEPS = 100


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
    t_feat = median_seconds(lambda: L.ClassicFeatures(large.train.images, cfg.classic)(large.train), args.repeats)
    print(f"  classic features (fit + transform)   {t_feat:7.2f} s")
    c1 = L.fit(L.Spec("classic", "C1"), large.train, cfg.base_affordances, cfg, seed=0, feature_cache=cache)
    classic = time_classic(cfg, large, c1, cache, args.repeats)
    learned = time_learned(cfg, large, args.repeats)
    per_draw, t_dp = time_new_affordances(cfg, pool, test, large, c1, cache)

    scale_small = len(P.small(pool, test, affordances=cfg.base_affordances, per_category=cfg.small.per_category,
                              label_fraction=0.5, seed=0).train) / max(len(large.train), 1)
    per_seed = {
        "classic large+unbalanced+small": (t_feat + sum(classic.values())) * (2 + scale_small)
        + classic.get(cfg.new_affordance_base, 0),
        "learned large+unbalanced+small": sum(learned.values()) * cfg.fit.steps / STEPS * 3
        + learned.get("ca_full", 0) * cfg.fit.steps / STEPS,
        "classic new affordances": cfg.new_affordance.draws * sum(per_draw.values()),
        "learned new affordances": len(cfg.new_affordance.affordances) * len(cfg.new_affordance.sizes)
        * cfg.new_affordance.learned_dp_draws * t_dp,
    }
    print_projection(cfg, per_seed)
    time_quick(cfg)


def time_classic(cfg, large: P.Task, c1, cache: dict, repeats: int) -> dict[str, float]:
    """Median seconds of each classic algorithm on the large training set (features cached)."""
    classic = {}
    for a in cfg.algorithms:
        init = c1 if L.needs_c1(L.Spec("classic", a)) else None
        classic[a] = median_seconds(lambda a=a, init=init: L.fit(L.Spec("classic", a), large.train, cfg.base_affordances,
                                                               cfg, seed=0, feature_cache=cache, init=init), repeats)
        print(f"  classic {a:3s} on the large set          {classic[a]:7.2f} s")
    return classic


def time_learned(cfg, large: P.Task, repeats: int) -> dict[str, float]:
    """Median seconds of each learned model per :data:`STEPS` steps."""
    learned = {}
    short = dataclasses.replace(cfg, fit=dataclasses.replace(cfg.fit, steps=STEPS, eval_every=STEPS))
    for m in cfg.learned:
        learned[m] = median_seconds(lambda m=m: L.fit(L.Spec("learned", m), large.train, cfg.base_affordances, short,
                                                   seed=0), max(1, repeats // 2))
        print(f"  learned {m:12s} per {STEPS} steps      {learned[m]:7.2f} s")
    return learned


def time_new_affordances(cfg, pool, test, large: P.Task, c1, cache: dict) -> tuple[dict[str, float], float]:
    """Seconds of one draw of every size per classic new-affordance kind, and of a learned DP."""
    na = cfg.new_affordance
    draws = P.new_affordance_draws(pool, test, affordances=na.affordances, sizes=na.sizes, draws=1, seed=0)
    base = L.fit(L.Spec("classic", cfg.new_affordance_base), large.train, cfg.base_affordances, cfg, seed=0,
                 feature_cache=cache, init=c1)
    per_draw = {}
    for kind in ("ca_chain", "ca_full", "dp"):
        def grid(kind=kind):
            for (name, _, _), idx in draws.sets.items():
                L.new_affordance_model(kind, base, draws.pool.subset(idx), name, eps=na.eps, l2=na.l2,
                                       dp_fit=lambda fr, nm=name: L.fit(L.Spec("classic", "DP"), fr, (nm,), cfg, seed=0,
                                                                        features=base.appearance_fn))
        per_draw[kind] = median_seconds(grid, 1)
        print(f"  classic new-affordance {kind:8s} one draw of every size  {per_draw[kind]:7.2f} s")
    name, size, _ = max(draws.sets, key=lambda k: k[1])
    t_dp = median_seconds(lambda: L.fit(L.Spec("learned", "dp_shared"), draws.pool.subset(draws.sets[(name, size, 0)]),
                                     (name,), cfg, seed=0, steps=na.learned_dp_steps), 1)
    print(f"  learned DP from scratch, {size} frames, {na.learned_dp_steps or cfg.fit.steps} steps  {t_dp:7.2f} s")
    return per_draw, t_dp


def print_projection(cfg, per_seed: dict[str, float]) -> None:
    """Every protocol of the preset, every seed: in one process and in ``cfg.jobs`` processes."""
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


def time_quick(cfg) -> None:
    """A ``--quick`` run of every protocol, cold and then from its cache."""
    with tempfile.TemporaryDirectory() as tmp:
        qcfg = dataclasses.replace(cfg.quickened(), progress=False)
        qframes = synthetic_frames(objects_per_category=4, frames_per_object=10, image_size=64,
                                   measured=schema.AFFORDANCES, seed=1)
        t0 = time.perf_counter()
        res = run(qcfg, qframes, Path(tmp), PROTOCOLS)
        cold = time.perf_counter() - t0
        t0 = time.perf_counter()
        run(qcfg, qframes, Path(tmp), PROTOCOLS)
        warm = time.perf_counter() - t0
        print(f"--quick, every protocol, {len(qframes)} frames: cold {cold:.1f} s ({res.computed} units), "
              f"from cache {warm:.2f} s; ratio {cold / max(warm, 1e-9):.0f}x (target: cold < 180 s)")


if __name__ == "__main__":
    main()
