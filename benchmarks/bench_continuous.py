"""Continuous affordances on new objects (section 8.2.2, eq. 87): the push force and the cup's
rest height predicted by CA-full (``make train``'s model: one fit or a pool) and by DP, both on frozen encoders trained
on sim seed 0's recording, with the censored values handled and ignored.

    .venv/bin/python benchmarks/bench_continuous.py                                   # prints the figures
    .venv/bin/python benchmarks/bench_continuous.py --write docs/results/continuous.md

The regressions are learned and tested on a recording of new objects (sim seed 1, 300 episodes,
recorded on first use into ``--dataset``): its frames that measure a quantity are split by
object into 60/20/20 training / validation / test parts (:func:`cap_torch.data.split_by_object`,
split seeds 0, 1, 2), exactly as ``python -m cap_torch.extend MODEL --continuous NAME`` does;
the L2 weight is chosen on validation. The encoders never saw these objects. Predictors:

- ``CA-full``: eq. 87 per category on each fit's embedding, censored values one-sided,
  the members' predictions averaged;
- ``CA-full, censoring ignored``: the same with each censored bound taken as the value;
- ``CA-full, censored values dropped``: the same on the uncensored training values alone;
- ``DP``: one regression on the DP model's encoder (one category, posterior 1), censored handled;
- ``training mean``: the mean of the uncensored training values, for every frame.

Figures on the test frames: RMSE and the share within the tolerance on uncensored values
(:data:`cap_torch.extend.continuous.TOLERANCE`: 6 N, a tenth of the drive's limit; 2 cm), and
on censored ones the share predicted at least the bound minus the tolerance; mean +- std over
the split seeds.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as train.py: idle threads must not spin

import argparse  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from _timing import machine  # noqa: E402

from cap_torch import schema  # noqa: E402
from cap_torch.extend.continuous import L2_GRID, figures, fit_chosen, predict, tolerance  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SPLIT = (0.6, 0.2, 0.2)
METRICS = (("rmse", "RMSE", "unit"), ("within", "within tolerance", "%"), ("censored_above", "censored: >= bound - tol", "%"))




def record_if_missing(dataset: Path) -> None:
    if (dataset / "meta" / "info.json").is_file():
        return
    cmd = [sys.executable, "-m", "cap_torch.sim", "record", "--config", "default", "--seed", "1", "--episodes", "300",
           "--out", str(dataset)]
    print("recording:", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=REPO)


def slice_feats(feats, idx):
    return [(z[idx], lp[idx]) for z, lp in feats]


def run_quantity(frames, col: int, feats: dict, seeds) -> dict:
    """Figures per predictor and seed for quantity ``col`` of ``frames`` (the measuring frames)."""
    from cap_torch.data import split_by_object

    name = frames.continuous_names[col]
    value = frames.continuous[:, col].astype(np.float64)
    cens = frames.continuous_censored[:, col].astype(bool)
    index = np.arange(len(frames))
    out: dict[str, list[dict]] = {}
    for seed in seeds:
        tagged = frames.subset(index)
        tagged.properties = {**tagged.properties, "_row": index}
        parts = [p.properties["_row"] for p in split_by_object(tagged, SPLIT, seed=seed)]
        tr, va, te = parts
        scale = float(value[tr].max())
        tol = tolerance(name, scale)
        for label, key, censoring in (("CA-full", "ca_full", True), ("CA-full, censoring ignored", "ca_full", False),
                                      ("DP", "dp", True)):
            f = feats[key]
            w, b, _ = fit_chosen(slice_feats(f, tr), value[tr], cens[tr], slice_feats(f, va), value[va], cens[va], scale,
                                 censoring=censoring)
            pred = predict(slice_feats(f, te), w, b, scale)
            out.setdefault(label, []).append(figures(pred, value[te], cens[te], tol))
        keep = tr[~cens[tr]]  # the other way to ignore censoring: leave the bounded values out
        w, b, _ = fit_chosen(slice_feats(feats["ca_full"], keep), value[keep], cens[keep], slice_feats(feats["ca_full"], va),
                             value[va], cens[va], scale, censoring=False)
        pred = predict(slice_feats(feats["ca_full"], te), w, b, scale)
        out.setdefault("CA-full, censored values dropped", []).append(figures(pred, value[te], cens[te], tol))
        mean = float(value[tr][~cens[tr]].mean())
        out.setdefault("training mean", []).append(figures(np.full(len(te), mean), value[te], cens[te], tol))
    return out


def mean_std(rows: list[dict], key: str) -> tuple[float, float]:
    v = np.array([r[key] for r in rows], dtype=float)
    return float(np.mean(v)), float(np.std(v))


def table(name: str, unit: str, tol: float, result: dict) -> list[str]:
    lines = [f"### {name} ({unit}); tolerance {tol:g} {unit}", "",
             f"| predictor | test frames (uncensored / censored) | RMSE ({unit}) | within {tol:g} {unit} | censored: predicted >= bound - {tol:g} {unit} |",
             "|---|---|---|---|---|"]
    for label, rows in result.items():
        n = f"{np.mean([r['frames'] for r in rows]):.0f} / {np.mean([r['censored_frames'] for r in rows]):.0f}"
        cells = []
        for key, _, kind in METRICS:
            m, s = mean_std(rows, key)
            cells.append(f"{m:.3g} ± {s:.2g}" if kind == "unit" else f"{100 * m:.1f}% ± {100 * s:.1f}")
        lines.append(f"| {label} | {n} | " + " | ".join(cells) + " |")
    return lines


def fits(model) -> str:
    """``model`` in words: one fit, or a pool of how many."""
    members = getattr(model, "members", None)
    return f"a pool of {len(members)} fits, their predictions averaged" if members is not None else "one fit"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", type=Path, default=REPO / "datasets" / "new_objects_continuous",
                    help="recording of new objects with the continuous features (recorded when missing)")
    ap.add_argument("--pool", type=Path, default=REPO / "runs" / "default" / "model", help="the CA-full model (make train's: one fit or a pool)")
    ap.add_argument("--dp", type=Path, default=REPO / "runs" / "default" / "dp" / "model", help="the DP model")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="split seeds")
    ap.add_argument("--write", type=Path, help="write the figures as Markdown here")
    args = ap.parse_args(argv)
    from cap_torch.data import load_frames
    from cap_torch.extend.continuous import features
    from cap_torch.models import load_pretrained

    t0 = time.perf_counter()
    record_if_missing(args.dataset)
    frames = load_frames(args.dataset)
    if frames.continuous is None:
        raise SystemExit(f"{args.dataset} has no continuous features; record it again with this version")
    frames = frames.subset(np.flatnonzero(frames.continuous_mask.any(1)))
    models = {"ca_full": load_pretrained(args.pool), "dp": load_pretrained(args.dp)}
    if models["ca_full"].config.learner != "ca_full" or models["dp"].config.learner != "dp":
        raise SystemExit(f"--pool must be a ca_full model and --dp a dp model, got {models['ca_full'].config.learner} and "
                         f"{models['dp'].config.learner}")
    feats = {k: features(m, frames.images) for k, m in models.items()}
    lines = []
    for col, name in enumerate(frames.continuous_names):
        own = np.flatnonzero(frames.continuous_mask[:, col])
        sub = frames.subset(own)
        result = run_quantity(sub, col, {k: slice_feats(f, own) for k, f in feats.items()}, args.seeds)
        unit = schema.CONTINUOUS_UNITS[schema.CONTINUOUS.index(name)]
        scale = float(sub.continuous[:, col].max())
        lines += table(name, unit, tolerance(name, scale), result) + [""]
        print("\n".join(table(name, unit, tolerance(name, scale), result)) + "\n", flush=True)
    took = time.perf_counter() - t0
    print(f"machine: {machine()}; {took:.0f} s")
    if args.write:
        from cap_torch.atomic import write_text_atomic

        objects = len(np.unique(frames.object_id))
        head = [
            "# Continuous affordances on new objects (eq. 87)", "",
            f"Command: `python benchmarks/bench_continuous.py --pool {args.pool} --dp {args.dp} --dataset {args.dataset} "
            f"--write {args.write}` ({machine()}; {took:.0f} s).", "",
            f"Recording: sim seed 1 (objects the encoders never saw; they were trained on seed 0), {len(frames)} frames of "
            f"{objects} objects that measure a quantity. Per split seed ({', '.join(map(str, args.seeds))}) the frames of each "
            "quantity are split by object 60/20/20; the regressions learn on the first part (L2 from "
            f"{', '.join(f'{x:g}' for x in L2_GRID)} on the second) and are scored on the third. Figures: mean ± std over the "
            "split seeds. RMSE and the share within the tolerance are over the uncensored test frames; a censored frame "
            "(its value is only a lower bound: the drive's 60 N limit, the arm band's 1.3 m top) counts as right when the "
            "prediction is at least the bound minus the tolerance.", "",
            f"CA-full is make train's model ({fits(models['ca_full'])}), DP the trained DP model; both encoders frozen. 'Censoring ignored' "
            "takes each bound as the value, 'censored values dropped' trains on the uncensored values alone. 'Training mean' "
            "predicts the uncensored training values' mean everywhere.", "",
        ]
        write_text_atomic(args.write, "\n".join(head + lines))
        print(f"wrote {args.write}")


if __name__ == "__main__":
    main()
