"""Training and test errors of the learned learners on section 6.3's large protocol, per setting.

    nice -n 19 .venv/bin/python benchmarks/bench_large_protocol.py [--config default]
        [--learners ca_full[,ca_chain,dp_shared,...]] [--KEY=VALUE ...]

Builds, for every seed of the ``[experiments]`` table, the task that ``python -m
cap_torch.experiments run --protocol large`` builds (object split, balanced test set, large
training set) and trains only the named learned learners (default CNN-ca_full) with the
preset's settings updated by the overrides, written as the experiments command takes them
(``--seeds=0``, ``--model.channels=16,32,64,64``, ``--model.augment.hue=0.05``,
``--fit.steps=2000``). Prints, per learner and seed, the training and test average, group and
category errors (as in Table 5) and the seconds of the fit, then mean ± standard deviation over
the seeds. Nothing is cached or written.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cap_torch.data import load_frames  # noqa: E402
from cap_torch.errors import run_cli  # noqa: E402
from cap_torch.experiments import learners as L  # noqa: E402
from cap_torch.experiments import protocols as P  # noqa: E402
from cap_torch.experiments import units as U  # noqa: E402
from cap_torch.experiments.__main__ import build_config  # noqa: E402
from cap_torch.experiments.claims import pm  # noqa: E402
from cap_torch.experiments.config import LEARNED, ExperimentsConfig  # noqa: E402
from cap_torch.experiments.runner import make_task  # noqa: E402

METRICS = ("average", "group", "category")


def large_task(cfg: ExperimentsConfig, frames, seed: int) -> P.Task:
    """Seed ``seed``'s large task, drawn as :func:`cap_torch.experiments.runner._run_seed` draws it."""
    pool, test_all = P.object_split(frames, cfg.test_fraction, seed)
    test = P.test_set(test_all, cfg.max_test_frames, np.random.default_rng([seed, 7]))
    return make_task(cfg, "large", pool, test, seed)


def run_one(cfg: ExperimentsConfig, name: str, task: P.Task) -> dict:
    """Learner ``name`` fitted on ``task``: its training and test errors and the fit's seconds."""
    t0 = time.perf_counter()
    fitted = L.fit(L.Spec("learned", name), task.train, task.affordances, cfg, seed=task.seed)
    seconds = time.perf_counter() - t0
    n_cat = len(task.train.category_names)
    y, mask = L.targets(task.train, task.affordances)
    gt, tmask = U.truth(task.test, task.affordances)
    return {
        "train": U.eval_dict(*fitted.factors(task.train), y, mask, task.train.gt_category, n_cat),
        "test": U.eval_dict(*fitted.factors(task.test), gt, tmask, task.test.gt_category, n_cat),
        "seconds": seconds,
    }


def header(first: str) -> str:
    cols = [f"{split} {m}" for split in ("train", "test") for m in METRICS]
    return f"| {first} | " + " | ".join(cols) + " | fit s |\n" + "|---" * (len(cols) + 2) + "|"


def row(label: str, runs: list[dict]) -> str:
    cells = [pm([r[split][m] for r in runs]) for split in ("train", "test") for m in METRICS]
    return f"| {label} | " + " | ".join(cells) + f" | {np.mean([r['seconds'] for r in runs]):.0f} |"


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False,
                                 epilog="Any other --KEY=VALUE overrides the preset's [experiments] table.")
    ap.add_argument("--config", default="default", help="preset name in configs/ or a .toml path")
    ap.add_argument("--learners", default="ca_full", help=f"comma-separated, from {', '.join(LEARNED)}")
    args, overrides = ap.parse_known_args(argv)
    cfg = build_config(args.config, overrides, False, None)
    names = [n.strip() for n in args.learners.split(",") if n.strip()]
    bad = [n for n in names if n not in LEARNED]
    if bad or not names:
        ap.error(f"--learners {args.learners!r}: choose from {', '.join(LEARNED)}")
    m = cfg.model
    print(f"preset {args.config!r} overrides {overrides or 'none'}; seeds {list(cfg.seeds)}; "
          f"channels {list(m.channels)} blocks_per_stage {m.blocks_per_stage} embed_dim {m.embed_dim}; "
          f"hue {m.augment.hue} saturation {m.augment.saturation}; steps {cfg.fit.steps} "
          f"batch_size {cfg.fit.batch_size} num_threads {cfg.fit.num_threads}", flush=True)
    frames = load_frames(cfg.dataset)
    runs: dict[str, list[dict]] = {n: [] for n in names}
    print(header("learner, seed"), flush=True)
    # one BLAS thread, as the experiments' runner and its workers use
    with threadpool_limits(limits=1, user_api="blas"):
        for seed in cfg.seeds:
            task = large_task(cfg, frames, seed)
            for name in names:
                runs[name].append(run_one(cfg, name, task))
                print(row(f"CNN-{name}, seed {seed}", runs[name][-1:]), flush=True)
    print("\nmean ± standard deviation over seeds\n\n" + header("learner"))
    for name in names:
        print(row(f"CNN-{name}", runs[name]))


if __name__ == "__main__":
    raise SystemExit(run_cli(main))
