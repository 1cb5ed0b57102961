"""The generalization page (``docs/results/generalization.md``) and its figures, from the kept runs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cap_torch.atomic import write_text_atomic
from cap_torch.config import load_config
from cap_torch.data import split_by_object
from cap_torch.models import JobConfig
from cap_torch.models.training import resolve_input

from .pools import ensemble_lines
from .recipes import (
    CACHE,
    CURVE_VARIANT,
    CURVE_VARIANTS,
    LABELS,
    TARGETS,
    VARIANTS,
    curve_of,
    labelled,
    recording,
)
from .runs import oracle

#: The learners' order in every table: the main job's model first.
LEARNER_ORDER = {"ca_full": 0, "ca_chain": 1, "dp": 2}


def learner_runs(rows: dict[str, dict[str, list[dict]]], variant: str) -> list[tuple[str, list[dict]]]:
    """``(learner, runs)`` of ``variant`` in :data:`LEARNER_ORDER` (others last)."""
    return sorted(rows.get(variant, {}).items(), key=lambda kv: LEARNER_ORDER.get(kv[0], len(LEARNER_ORDER)))


def rules_lines(rows: dict[str, dict[str, list[dict]]], names: list[str], figure: Path) -> list[str]:
    """The per-variant and per-distance tables (runs that carry ``rules``) and the distance plot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kept = [(v, lr, runs) for v in names for lr, runs in learner_runs(rows, v) if all("rules" in r for r in runs)]
    if not kept:
        return []
    variants = list(kept[0][2][0]["rules"]["new"]["evidence"]["variants"])
    head = ["variant", "learner", "seeds", "fusion", *[f"{v} frame / object" for v in variants], "object group",
            "rule-breaking pairs wrong (frame)"]
    lines = ["## Objects that break their category's rule", "",
             "On `new`, per variant (`cap_torch.rules`: what an object breaks of its category's rule, the majority",
             "affordances of the training frames): the share of the variant's frames whose affordance set is wrong",
             "(eq. 62) and of its objects whose fused set is wrong. `fusion`: `evidence` adds each frame's log-odds",
             "beside its category's prior (`cap_torch.inference.fuse_tracks` with the affordance correlation fitted",
             "on validation tracks, the default); `average` averages the frames' logits (the previous fusion,",
             "affordance correlation 1), on the same models.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for variant, learner, runs in kept:
        for fusion in ("evidence", "average"):
            parts = [r["rules"]["new"][fusion] for r in runs]
            cells = [f"{_cell([p['variants'][v]['frame_error'] for p in parts if v in p['variants']])} / "
                     f"{_cell([p['variants'][v]['object_error'] for p in parts if v in p['variants']])}" for v in variants]
            lines.append(f"| {variant} | {learner} | {len(runs)} | {fusion} | " + " | ".join(cells)
                         + f" | {_cell([p['object_group'] for p in parts])} | {_cell([p['exception_error'] for p in parts])} |")
    bands = list(kept[0][2][0]["rules"]["new"]["evidence"]["distance"])
    lines += ["", "By distance of the camera to the object's near face, on `new` (frames in the band: share of",
              "frames whose set is wrong, and of the rule-breaking (frame, affordance) pairs predicted wrong):", "",
              "| variant | learner | " + " | ".join(f"{b} frame / rule-breaking" for b in bands) + " |",
              "|" + "---|" * (2 + len(bands))]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), layout="constrained")
    for variant, learner, runs in kept:
        parts = [r["rules"]["new"]["evidence"]["distance"] for r in runs]
        lines.append(f"| {variant} | {learner} | " + " | ".join(
            f"{_cell([p[b]['frame_error'] for p in parts])} / {_cell([p[b]['exception_error'] for p in parts])}" for b in bands) + " |")
        style = "-" if variant == names[0] else "--"
        for ax, key in zip(axes, ("frame_error", "exception_error")):
            ax.plot(range(len(bands)), [100 * np.nanmean([p[b][key] for p in parts]) for b in bands], marker="o", linestyle=style,
                    label=f"{learner} ({variant})")
    n = [kept[0][2][0]["rules"]["new"]["evidence"]["distance"][b]["frames"] for b in bands]
    for ax, title in zip(axes, ("frame set error (%)", "rule-breaking pairs wrong (%)")):
        ax.set_xticks(range(len(bands)), [f"{b}\n{k} frames" for b, k in zip(bands, n)], fontsize=7)
        ax.set_title(f"new objects: {title}")
        ax.set_xlabel("camera distance to the object")
        ax.set_ylim(bottom=0)
    axes[1].legend(fontsize=7)
    fig.savefig(figure, dpi=110)
    plt.close(fig)
    lines += ["", f"![error by distance](figures/{figure.name})", ""]
    return lines


def ood_lines(rows: dict[str, dict[str, list[dict]]], names: list[str]) -> list[str]:
    """The out-of-distribution flag of the runs that carry its unflagged-frame figures: AUROC per
    seed, the share of frames flagged and the frame group error of the frames it passes."""
    kept = [(v, lr, runs) for v in names for lr, runs in learner_runs(rows, v) if all("unflagged" in r.get("ood", {}) for r in runs)]
    if not kept:
        return []
    lines = ["## The out-of-distribution flag", "",
             "The feature-density flag (`CAPModel.out_of_distribution`, its threshold at the 1% quantile of the",
             "training frames' scores): AUROC of `shifted` against `new` per seed, the share of frames flagged, and",
             "the frame group error (eq. 62) of the frames it passes, with the share passed. A flag worth trusting",
             "passes shifted frames no worse than new ones; `-` where it passes none. `shrunk towards`: the",
             "target of the covariance's shrinkage the flag was fitted with (`cap_torch.models.ood`): its own",
             "`diagonal` (the default since commit c466ef1; `--refit-ood` refits a kept model), or the `mean` variance.", "",
             "| variant | learner | seeds | shrunk towards | AUROC per seed | flagged new / shifted | passed shifted | unflagged group error new / shifted |",
             "|---|---|---|---|---|---|---|---|"]
    for variant, learner, runs in kept:
        o = [r["ood"] for r in runs]
        shrunk = " / ".join(sorted({x.get("shrinkage", "mean") for x in o}))
        lines.append(f"| {variant} | {learner} | {len(runs)} | {shrunk} | {' / '.join(_auc(x['features']) for x in o)} | "
                     f"{_cell([x['flagged']['new'] for x in o])} / {_cell([x['flagged']['shifted'] for x in o])} | "
                     f"{_cell([x['unflagged']['shifted']['passed'] for x in o])} | "
                     f"{_cell([x['unflagged']['new']['group_error'] for x in o])} / {_cell([x['unflagged']['shifted']['group_error'] for x in o])} |")
    return [*lines, ""]


COLUMNS = [("new", "frame", "average"), ("new", "frame", "group"), ("new", "frame", "category"), ("new", "object", "group"),
           ("new", "object", "category"), ("test", "frame", "group"), ("shifted", "frame", "group")]


def _get(r: dict, where: str, level: str, what: str) -> float:
    return float(r[r["delivered"]][where][level].get(f"error/{what}", float("nan")))


def _cell(values) -> str:
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=float)
    if not len(v):
        return "-"
    return f"{100 * v.mean():.1f} ± {100 * v.std():.1f}" if len(v) > 1 else f"{100 * v[0]:.1f}"


def _auc(v: float) -> str:
    return "-" if not np.isfinite(v) else f"{v:.3f}"


def load_cache() -> dict[str, dict[str, list[dict]]]:
    out: dict[str, dict[str, list[dict]]] = {}
    for f in sorted(CACHE.glob("*/*.json")):
        r = json.loads(f.read_text())
        out.setdefault(r["variant"], {}).setdefault(r["learner"], []).append(r)
    return out


def table(rows: dict[str, dict[str, list[dict]]], names: list[str]) -> str:
    head = ["variant", "learner", "seeds", *[f"{w} {lv} {m}" for w, lv, m in COLUMNS], "exceptions wrong (train / new)",
            "ECE new (raw → calibrated)", "OOD AUROC features", "OOD AUROC log p(z)", "frames/s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for variant in names:
        for learner, runs in learner_runs(rows, variant):
            cells = [_cell([_get(r, *c) for r in runs]) for c in COLUMNS]
            exc = [r["exceptions"] for r in runs if "exceptions" in r]
            cells.append(f"{_cell([e['train']['error'] for e in exc])} / {_cell([e['new']['error'] for e in exc])}" if exc else "-")
            ece = f"{np.mean([r['raw']['new']['ece'] for r in runs]):.3f} → {np.mean([r['calibrated']['new']['ece'] for r in runs]):.3f}"
            auroc = np.mean([r["ood"]["features"] if "ood" in r else np.nan for r in runs])
            lpz = np.mean([r["ood"].get("log_p_z", np.nan) if "ood" in r else r.get("ood_auroc", np.nan) for r in runs])
            fps = np.median([r["train_frames_per_s"] for r in runs])
            lines.append(f"| {variant} | {learner} | {len(runs)} | " + " | ".join(cells)
                         + f" | {ece} | {_auc(auroc)} | {_auc(lpz)} | {fps:.0f} |")
    return "\n".join(lines)


def curve_sources(rows, variant: str) -> dict[int, str]:
    """Objects per category -> the rows' tag of ``variant``'s learning curve; the point of the
    default recording's training split is ``variant``'s own row of the main table."""
    sources = {c[1]: tag for tag in rows if (c := curve_of(tag)) is not None and c[0] == variant}
    if sources and variant in rows:
        first = next(iter(rows[variant].values()))[0]
        sources.setdefault(round(first["n_train_objects"] / 7), variant)
    return dict(sorted(sources.items()))


def curve_plot(rows, out: Path, floor: dict[str, float] | None = None) -> list[str]:
    """The learning curves of :data:`CURVE_VARIANTS` (the first solid, the others dashed) and their table."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = {v: src for v in CURVE_VARIANTS if (src := curve_sources(rows, v))}
    if not curves:
        return []
    points = sorted({n for src in curves.values() for n in src})
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), layout="constrained")
    lines = ["| objects per category | learner | steps | seeds | new frame average | new frame group | new object group | new frame category |",
             "|---|---|---|---|---|---|---|---|"]
    colours = {"ca_full": "C0", "ca_chain": "C1", "dp": "C2"}
    for k, (variant, sources) in enumerate(curves.items()):
        for learner in ("ca_full", "ca_chain", "dp"):
            xs, ys = [], {m: [] for m in ("frame-average", "frame-group", "object-group")}
            for n, tag in sources.items():
                runs = rows[tag].get(learner)
                if not runs:
                    continue
                xs.append(n)
                for m in ys:
                    level, what = m.split("-")
                    ys[m].append(100 * np.mean([_get(r, "new", level, what) for r in runs]))
                steps = runs[0]["fit"]["steps"]
                lines.append(f"| {n} | {learner} | {steps:,} | {len(runs)} | " + " | ".join(
                    _cell([_get(r, "new", lv, w) for r in runs])
                    for lv, w in (("frame", "average"), ("frame", "group"), ("object", "group"), ("frame", "category"))) + " |")
            for ax, (m, y) in zip(axes, ys.items()):
                ax.plot(xs, y, marker="o", color=colours[learner], linestyle="-" if k == 0 else "--", alpha=1.0 if k == 0 else 0.45,
                        label=learner if k == 0 else f"{learner} ({variant})")
                ax.set_xscale("log")
                ax.set_title(f"new objects: {m.replace('-', ' ')} error (%)")
                ax.set_xlabel("training objects per category")
    for ax, target in zip(axes, TARGETS.values()):
        ax.axhline(100 * target, color="grey", linestyle="--", linewidth=1, label="target")
        ax.set_xticks(points, [str(p) for p in points])
        ax.minorticks_off()
        ax.set_ylim(bottom=0)
    for ax, level in ((axes[1], "frame"), (axes[2], "object")):
        if floor:
            ax.axhline(100 * floor[level], color="black", linestyle=":", linewidth=1, label="category-only floor")
    axes[0].legend(fontsize=7)
    axes[2].legend(fontsize=7)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return lines


#: Where the rows of the earlier ablations stand (their runs are no longer on this page).
EARLIER = (
    "The rows measured with the previous camera (pitched 32-46 degrees down) on another machine's recordings, "
    "with the averaged track fusion: the ablation of the direct term and the value weights, 1,200 against 2,400 "
    "steps, the ensembles, 128-pixel frames, mirrored test frames, the learning curve, are on this page as of "
    "commit 5420410 (`git show 5420410:docs/results/generalization.md`; their runs under "
    "`docs/results/generalization_runs/` at that commit). The rows of the defaults before those (weight EMA, "
    "weight decay, zoom, depth, residual blocks, dropout, the hue range, batch 128, an 80% split, avg+max "
    "pooling, affordance-only dimensions) are there as of commit 25e2635. `VARIANTS` keeps their overrides, "
    "so `--variants plain steps1200 ...` measures them again. The rows of options the models no longer have "
    "(`head_lr10`, `res128`, `mirror`, `dims`, `shared_heads`, `zoom`, `residual`, `dropout`, `avgmax`, "
    "`affordance_dims`: none measured a gain) are measured again by `--variants` at commit 5420410."
)


def _intro(floor: list[dict]) -> list[str]:
    """The page's opening: what each column and row means, and the floor of the category alone."""
    return [
        "# Generalisation to new objects",
        "",
        "Made by `.venv/bin/python benchmarks/bench_generalization.py` (each run's figures in `generalization_runs/`;",
        "`--report` rewrites this page). Errors in %, mean ± std over seeds (each seed its own object split and",
        "initialisation). `new`: a recording of objects never seen (sim seed 1); `test`: the test split of the",
        "training recording; `shifted`: new objects under a lower, steeper, noisier camera (sim seed 3).",
        "`frame`: one prediction per frame (eqs. 60, 62); `object`: the frames of each object's track fused",
        "(`cap_torch.inference.fuse_tracks`). ECE: 10-bin calibration error of p(a|x) on `new`. OOD AUROC:",
        "the feature-density flag (`CAPModel.out_of_distribution`) and -log p(z), each separating `shifted`",
        "from `new` frames. frames/s: each run's training throughput (median over seeds), measured while",
        "other jobs shared the 2 cores, so not comparable across rows (`benchmarks/bench_train.py` measures speed).",
        "Exceptions wrong: the share of (frame, affordance) pairs whose truth differs from the majority of that",
        "category's training frames (bolted boxes, chairs without casters) that the model gets wrong, on 4,096",
        "training frames and on `new`; 100% is what a model that predicts each category's rule would score.",
        "Every row below is one fit per seed. The default preset is `bumper` (a second camera fixed low on the",
        "bumper, 2,400 steps): a rig a robot can carry, every camera's pose and view fixed on the chassis",
        "(`tests/test_rig.py`). `baseline` is the front camera alone; `fovea` and the rows measured with it",
        "(`fovea1200`, `lean`, `fovea3600`, `balance2`, `offset`) use the oracle, a second camera turned to the",
        "approached object's foot and zoomed to its true footprint, which no robot has: they show how far the",
        "rig is from a perfect glimpse.",
        "The main job's CA-full is one fit; the",
        "pool of two fits on one split (`[train] members`), its previous default, is measured under",
        "\"Ensembles on one split\" further down with the front camera alone.",
        "",
        "The floor of any prediction through the category alone (`oracle()`: the true category and its majority",
        "affordances on the training split, seeds 0-2) is a frame group error of "
        f"{_cell([f['frame'] for f in floor])}% and an object group error of {_cell([f['object'] for f in floor])}% on `new`:",
        "the frames and objects that break their category's rule.",
        "",
    ]


def report(out_dir: Path) -> Path:
    rows = load_cache()
    variants = [v for v in [*VARIANTS, *LABELS] if v in rows] + sorted(v for v in rows if v not in VARIANTS and v not in LABELS and curve_of(v) is None)
    out_dir.mkdir(parents=True, exist_ok=True)
    figures = out_dir / "figures"
    figures.mkdir(exist_ok=True)
    cfg = load_config(JobConfig, "train", "default", [])
    default, new = labelled(recording("default", variant="bumper")), labelled(recording("new", variant="bumper"))  # the floor: labels only
    model_cfg = resolve_input(cfg.model, default.images)  # as fit() resolves image_size = 0 and the second view
    floor = [oracle(split_by_object(default, cfg.split, seed=s)[0], new, model_cfg) for s in (0, 1, 2)]
    curve_lines = curve_plot(rows, figures / "learning_curve.png", {k: float(np.mean([f[k] for f in floor])) for k in ("frame", "object")})
    text = [
        *_intro(floor),
        table(rows, list(dict.fromkeys(variants))),
        "",
        *[f"- `{v}`: {LABELS.get(v, ' '.join(VARIANTS.get(v, [])) or 'the default preset')}" for v in dict.fromkeys(variants)],
        "",
        EARLIER,
        "",
    ]
    text += rules_lines(rows, list(dict.fromkeys(variants)), figures / "distance.png")
    text += ood_lines(rows, list(dict.fromkeys(variants)))
    text += ensemble_lines()
    if curve_lines:
        text += ["## Learning curve", "", "Training objects per category drawn from a larger recording (sim seed 2);",
                 "the default preset's settings, selection and calibration on the default recording's validation objects;",
                 f"scored on `new`; `--variants --curve 10 50 200 --seeds 0` makes it with the `{CURVE_VARIANT}` settings",
                 "(solid lines), `--curve-variant steps1200` with the previous 1,200 steps (dashed). The 85-objects",
                 "points are the main table's rows of those variants (the default recording's training split, 3 seeds).", "",
                 *curve_lines, "", "![learning curve](figures/learning_curve.png)", ""]
    path = out_dir / "generalization.md"
    write_text_atomic(path, "\n".join(text))
    return path
