"""Generalisation to objects never seen in training: the learned CA models and DP on the
object-disjoint test split of the training recording and on recordings of new objects.

    .venv/bin/python benchmarks/bench_generalization.py                       # main table, 3 seeds
    .venv/bin/python benchmarks/bench_generalization.py --variants baseline ema wd
    .venv/bin/python benchmarks/bench_generalization.py --variants --curve 10 50 200 --seeds 0
    .venv/bin/python benchmarks/bench_generalization.py --variants --curve 10 50 200 --seeds 0 --curve-variant steps1200
    .venv/bin/python benchmarks/bench_generalization.py --report          # tables + PNGs from the cache
    .venv/bin/python benchmarks/bench_generalization.py --ensemble        # the kept models of the seeds pooled
    .venv/bin/python benchmarks/bench_generalization.py --variants member1 --learners ca_full
    .venv/bin/python benchmarks/bench_generalization.py --split-ensemble --variants baseline member1 --learners ca_full
    .venv/bin/python benchmarks/bench_generalization.py --jobs 2 --threads 1           # two runs at once
    DASK_SCHEDULER_ADDRESS=tcp://head:8786 .venv/bin/python benchmarks/bench_generalization.py --executor dask

Each run trains one learner of the ``[train]`` preset (plus a variant's overrides) with
``split_seed = fit.seed = seed`` and scores it on:

- ``test``: the test split of the training recording (its objects are not in training);
- ``new``: a recording of new objects (same recipe, sim seed 1), recorded on first use;
- ``shifted``: new objects seen by a camera placed lower and pitched down, with 3x sensor
  noise (sim seed 3), for the out-of-distribution flag (AUROC of -log p(z), shifted frames
  against the ``new`` frames) and the error under that shift.

Frame-level errors are eq. 60 / 62 per frame; object-level errors fuse each episode's frames
(:func:`cap_torch.inference.fuse_tracks`). ECE is the 10-bin calibration error of p(a | x)
on the new objects. Every run is scored as trained and after the calibration of
``fit.calibrate`` (temperatures and the tracks' frame correlation fitted on the validation
objects); the tables show the one the run's config delivers, ECE both. ``exceptions`` scores
the (frame, affordance) pairs that break their category's majority rule (bolted boxes, chairs
without casters) on training and new frames; ``oracle`` is the floor of any prediction made
through the category alone. The learning curve trains the default preset (or ``--curve-variant``)
on ``--curve`` objects per category drawn from a larger recording (sim seed 2) and selects and
calibrates on the validation objects of the default one. ``--threads 1`` lets two benchmark processes share the
2 cores.
The default preset trains CA-full and CA-chain with the auxiliary direct term
(``model.direct_weight``) and the value weights (``fit.balance``); ``plain`` is the CLL alone,
the previous default, and the rows measured before the change carry its overrides (``PLAIN``).
The preset records the bumper camera and trains 2,400 steps (``bumper``); ``fovea`` is the oracle
reference (a second camera turned to the object's true foot, recipe ``FOVEA``) and ``fovea1200``
its 1,200-step row; ``baseline``, the front camera alone, trains 2,400, and the rows measured at 1,200 steps carry
``SHORT``. ``--ensemble`` pools the kept models of the seeds into one predictor;
``--split-ensemble`` pools, on each seed's split, ``baseline`` with its members (``member1``,
``member2``: other fit seeds), as the main job's ``members`` does for CA-full.
Each run's figures are kept in ``docs/results/generalization_runs/`` (JSON, under version control
with the page they make; delete a file to recompute it), its calibrated model in
``results/generalization/``; ``--report`` writes ``docs/results/generalization.md`` and its PNGs
from the kept runs. The parts live in ``benchmarks/generalization/``; ``--jobs N`` trains N runs
at once in worker processes, ``--executor dask`` on a Dask cluster (:mod:`cap_torch.executors`;
the workers must share this folder, since each run writes its own figures and model).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as train.py: idle threads must not spin

import argparse  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402
from generalization.pools import ensemble, split_ensemble  # noqa: E402
from generalization.recipes import CURVE_VARIANT, CURVE_VARIANTS, LABELS, ROOT, VARIANTS  # noqa: E402
from generalization.report import _get, load_cache, report, table  # noqa: E402
from generalization.runs import refit_ood, rescore, run_job  # noqa: E402

from cap_torch import executors  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", nargs="*", default=["baseline"], choices=list(VARIANTS))
    ap.add_argument("--learners", nargs="*", default=["ca_full", "ca_chain", "dp"])
    ap.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2])
    ap.add_argument("--curve", nargs="*", type=int, default=[], help="objects per category for the learning curve")
    ap.add_argument("--curve-variant", default=CURVE_VARIANT, choices=list(CURVE_VARIANTS),
                    help="the variant --curve trains")
    ap.add_argument("--steps", type=int, default=None, help="override fit.steps")
    ap.add_argument("--config", default="default")
    ap.add_argument("--threads", type=int, default=2, help="torch threads per training (1 when two benchmarks share the cores)")
    ap.add_argument("--jobs", type=int, default=1, help="runs at once, each in a worker process (1: one after another here)")
    ap.add_argument("--executor", default="local", choices=list(executors.EXECUTORS),
                    help="where --jobs run: local processes, or dask (DASK_SCHEDULER_ADDRESS's cluster, else a local one)")
    ap.add_argument("--report", action="store_true", help="only write the report from the cache")
    ap.add_argument("--no-report", action="store_true", help="train and score only (several benchmark processes at once)")
    ap.add_argument("--rescore", action="store_true", help="add the rule-breaking and unflagged-frame figures to cached runs from their kept models")
    ap.add_argument("--refit-ood", action="store_true", help="refit the kept models' feature-density flag and score it again")
    ap.add_argument("--ensemble", action="store_true",
                    help="pool the kept models of --seeds of each --variants and --learners (no training)")
    ap.add_argument("--split-ensemble", action="store_true",
                    help="pool the kept models of --variants (baseline and its members) on each seed's split (no training)")
    ap.add_argument("--out", default=str(ROOT / "docs" / "results"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.refit_ood:
        refit_ood(args.variants, args.learners, args.seeds, args.config)
        return
    if args.rescore:
        rescore(args.variants, args.learners, args.seeds, args.config)
    elif args.split_ensemble:
        split_ensemble(args.variants, args.learners, args.seeds, args.config)
    elif args.ensemble:
        for v in args.variants:
            ensemble(v, args.learners, args.seeds, args.config)
    elif not args.report:
        runs(args)
    if args.no_report:
        return
    print(f"wrote {report(Path(args.out))}")
    rows = load_cache()
    print(table(rows, [v for v in [*VARIANTS, *LABELS] if v in rows]))


def runs(args) -> None:
    """Train and score the runs ``args`` asks for, here or on ``--jobs`` workers of ``--executor``
    (each run's figures are cached by the run itself, so where it ran does not change them)."""
    if args.jobs < 1:
        raise SystemExit(f"--jobs={args.jobs} must be at least 1")
    jobs = [(v, lr, s, None) for v in args.variants for s in args.seeds for lr in args.learners]
    jobs += [(args.curve_variant, lr, s, n) for n in args.curve for s in args.seeds for lr in args.learners]
    work = [(f"{v} {lr} seed {s}" + (f" curve {n}" if n else ""), (v, lr, s, args.config, args.steps, n, args.threads))
            for v, lr, s, n in jobs]
    if args.jobs == 1 and args.executor == "local":
        done = ((label, run_job(job)) for label, job in work)
    else:
        done = executors.run_jobs(run_job, work, args.jobs, executor=args.executor)
    for i, (_, r) in enumerate(done):
        lr, s = r["learner"], r["seed"]
        print(f"[{i + 1}/{len(jobs)}] {r['variant']} {lr} seed {s}: new frame avg/group/category "
                  f"{100 * _get(r, 'new', 'frame', 'average'):.1f}/{100 * _get(r, 'new', 'frame', 'group'):.1f}/"
                  f"{100 * _get(r, 'new', 'frame', 'category'):.1f}%, object group {100 * _get(r, 'new', 'object', 'group'):.1f}%, "
                  f"ECE {r['raw']['new']['ece']:.3f} -> {r['calibrated']['new']['ece']:.3f}, {r['train_frames_per_s']:.0f} frames/s", flush=True)


if __name__ == "__main__":
    main()
