"""``python -m cap_torch.classic --config NAME --dataset DIR``: fit Table 4's algorithms on a
recorded dataset and print their training and test errors (split by object instance).

Extra flags: ``--out FILE.json`` writes the figures (atomically); any ``--key=value`` overrides a
field of the ``[classic]`` table (e.g. ``--n_restarts=1``).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cap_torch.atomic import write_text_atomic
from cap_torch.classic.algorithms import SPECS
from cap_torch.classic.config import ClassicConfig
from cap_torch.config import load_config, to_dict
from cap_torch.errors import CapError, not_regular, run_cli


def _fmt(x: float) -> str:
    return "    -" if x != x else f"{100 * x:5.1f}"


def format_table(title: str, rows: dict[str, dict], names: Sequence[str]) -> str:
    """A Table 5-style block: per-affordance, average, group and category error in percent."""
    short = [n[:8] for n in names]
    head = f"{'Alg':<4} " + " ".join(f"{s:>8}" for s in short) + f" {'Average':>8} {'Group':>8} {'Category':>8}  Obj  Fix"
    lines = [title, head, "-" * len(head)]
    for alg, r in rows.items():
        spec = SPECS[alg]
        obj = "CLL" if spec.discriminative else "LL "
        fix = "yes" if spec.fix else ("-  " if spec.model == "dp" else "no ")
        cells = " ".join(f"{_fmt(e):>8}" for e in r["affordance_error"])
        lines.append(f"{alg:<4} {cells} {_fmt(r['average']):>8} {_fmt(r['group']):>8} "
                     f"{_fmt(r['category']):>8}  {obj}  {fix}")
    return "\n".join(lines)


def _summary(ev) -> dict:
    return {"affordance_error": [float(e) for e in ev.affordance_error], "average": ev.average_error,
            "group": ev.group_error, "group_independent": ev.independent_group_error,
            "category": ev.category_error}


def write_json_atomic(path: Path, payload: dict) -> None:
    write_text_atomic(path, json.dumps(payload, indent=2))


def run(cfg: ClassicConfig, dataset: Path, progress: bool = True) -> dict:
    """Load, split by object, extract features, fit ``cfg.algorithms``, evaluate; returns the figures."""
    from cap_torch.classic.estimator import fit_all
    from cap_torch.classic.histograms import FeatureExtractor
    from cap_torch.data import load_frames, split_by_object

    frames = load_frames(dataset)
    names = list(cfg.affordances)
    missing = [n for n in names if n not in frames.affordance_names]
    if missing:
        raise CapError(f"classic.affordances {missing} are not in {dataset}, which has {list(frames.affordance_names)}")
    cols = [list(frames.affordance_names).index(n) for n in names]
    train, test = split_by_object(frames, (1.0 - cfg.test_fraction, cfg.test_fraction), seed=cfg.split_seed)
    if len(train) == 0 or len(test) == 0:
        raise CapError(f"the split by object of {dataset} left {len(train)} training and {len(test)} test "
                       "frames; record more objects or change classic.test_fraction")
    fx = FeatureExtractor(cfg, progress=progress)
    X_train = fx.fit_transform(train.images)
    X_test = fx.transform(test.images)
    t0 = time.perf_counter()
    models = fit_all(X_train, train.affordance[:, cols], train.affordance_mask[:, cols], train.category, cfg,
                     algorithms=cfg.algorithms, progress=progress)
    fit_s = time.perf_counter() - t0
    out = {"dataset": str(dataset), "affordances": names, "n_train": len(train), "n_test": len(test),
           "fit_seconds": fit_s, "config": to_dict(cfg), "train": {}, "test": {}, "selected_iteration": {}}
    for alg, model in models.items():
        out["train"][alg] = _summary(model.evaluate(X_train, train.gt_affordance[:, cols], None, train.gt_category))
        out["test"][alg] = _summary(model.evaluate(X_test, test.gt_affordance[:, cols], None, test.gt_category))
        out["selected_iteration"][alg] = model.selected_iteration
    return out


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m cap_torch.classic", description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="default", help="preset name in configs/ or a .toml path")
    parser.add_argument("--dataset", type=Path, default=None, help="a recorded cap_torch LeRobot dataset")
    parser.add_argument("--out", type=Path, default=None, help="also write the figures to this JSON file")
    args, overrides = parser.parse_known_args(argv)
    if args.out is not None and (kind := not_regular(args.out)) is not None:  # before the fits, not after them
        raise CapError(f"--out {args.out} is {kind}, not a regular file; choose a file name for the figures, e.g. classic.json")
    cfg = load_config(ClassicConfig, "classic", args.config, overrides)
    if args.dataset is None:
        raise CapError("no dataset given; pass --dataset DIR (record one with "
                       "`python -m cap_torch.sim record --config smoke --out DIR`)")
    result = run(cfg, args.dataset)
    names = result["affordances"]
    print(f"{args.dataset}: {result['n_train']} training / {result['n_test']} test frames; "
          f"fitted {len(cfg.algorithms)} algorithms in {result['fit_seconds']:.1f} s")
    print(format_table("Training error (%)", result["train"], names))
    print(format_table("Test error (%)", result["test"], names))
    if args.out is not None:
        write_json_atomic(args.out, json.loads(json.dumps(result, default=lambda v: np.asarray(v).tolist())))
        print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    raise SystemExit(run_cli(main))
