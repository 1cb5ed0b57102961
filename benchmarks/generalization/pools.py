"""Pools of the benchmark's kept models: across seeds, and the main job's kind on one split."""

from __future__ import annotations

import json

import numpy as np

from cap_torch import metrics
from cap_torch.atomic import write_text_atomic
from cap_torch.config import load_config
from cap_torch.data import split_by_object
from cap_torch.models import JobConfig
from cap_torch.models.frames import frame_tensors
from cap_torch.models.training import score as score_model

from .recipes import CACHE, ENSEMBLE, MODELS, labelled, recording


def kept_models(pairs, learner: str) -> list:
    """The kept calibrated models of ``learner`` for ``(variant, seed)`` pairs; a missing one ends
    the run with the command that makes it."""
    from cap_torch.models import CAPModel

    paths = [MODELS / v / f"{learner}-seed{s}" for v, s in pairs]
    if missing := [str(p) for p in paths if not p.is_dir()]:
        variants = " ".join(dict.fromkeys(v for v, _ in pairs))
        seeds = " ".join(map(str, dict.fromkeys(s for _, s in pairs)))
        raise SystemExit(f"no kept model at {', '.join(missing)}: run --variants {variants} --learners {learner} --seeds {seeds} "
                         f"first (a run whose figures are cached keeps its model in {MODELS})")
    return [CAPModel.from_pretrained(p).eval() for p in paths]


def _own(scored: dict, key: str) -> float:
    """Figure ``key`` of :func:`score_model`'s flat dict from a run's cached ``score`` of one set."""
    if key == "ece":
        return float(scored["ece"])
    level, what = ("object", key[len("object/"):]) if key.startswith("object/") else ("frame", key)
    return float(scored[level].get(what, np.nan))


def ensemble(variant: str, learners, seeds, preset: str) -> dict:
    """The kept calibrated models of ``variant``'s ``seeds`` pooled (:class:`CAPEnsemble`, its own
    temperatures left at 1: each model saw other validation objects) and scored on ``new``, beside
    the mean of their own figures. Kept in ``generalization_runs/ensemble.json``."""
    from cap_torch.models.ensemble import CAPEnsemble

    out = json.loads(ENSEMBLE.read_text()) if ENSEMBLE.is_file() else {}
    new = labelled(recording("new", preset, variant))
    for learner in learners:
        models = kept_models([(variant, s) for s in seeds], learner)
        pooled = score_model(CAPEnsemble(models).eval(), frame_tensors(new, models[0].config), batch_size=512)
        # each kept model alone: its run's calibrated figures on new, as cached
        runs = [json.loads((CACHE / variant / f"{learner}-seed{s}.json").read_text())["calibrated"]["new"] for s in seeds]
        keys = ["error/average", "error/group", "error/category", "object/error/group", "ece"]
        out[f"{variant}/{learner}"] = {"seeds": list(seeds), "pooled": {k: pooled[k] for k in keys if k in pooled},
                                       "single": {k: float(np.mean([_own(r, k) for r in runs])) for k in keys if k in pooled}}
    write_text_atomic(ENSEMBLE, json.dumps(out, indent=1, default=float))
    return out


def split_ensemble(variants, learners, seeds, preset: str) -> dict:
    """The shipped kind of ensemble: on each seed's split, the kept calibrated models of
    ``variants`` (``baseline`` and its ``MEMBER_SEED`` members: the same training objects, other
    fit seeds) pooled by :class:`cap_torch.models.ensemble.CAPEnsemble`, the pool's temperatures
    and frame correlation fitted on that split's validation objects (as train.py does), scored
    on ``new``, ``test`` and ``shifted`` (the OOD AUROC of its mean margin). Every prefix of
    ``variants`` of two or more is a row (2 members, 3 members, ...). Kept in
    ``generalization_runs/ensemble.json`` under ``split:<variants>``."""
    from cap_torch.models.ensemble import CAPEnsemble
    from cap_torch.models.ensemble import calibrate as calibrate_pool

    out = json.loads(ENSEMBLE.read_text()) if ENSEMBLE.is_file() else {}
    cfg = load_config(JobConfig, "train", preset)
    default = labelled(recording("default", preset))
    sets = {name: labelled(recording(name, preset)) for name in ("new", "shifted")}
    keys = ["error/average", "error/group", "error/category", "object/error/group", "ece"]
    for learner in learners:
        per_seed: dict[int, dict] = {}
        for s in seeds:
            models = kept_models([(v, s) for v in variants], learner)
            _, val, test = split_by_object(default, cfg.split, seed=s)
            per_seed[s] = {}
            for m in range(2, len(models) + 1):
                pool = CAPEnsemble(models[:m]).eval()
                calibrate_pool(pool, frame_tensors(val, pool.config), batch_size=512)
                new = score_model(pool, frame_tensors(sets["new"], pool.config), batch_size=512)
                row = {k: new[k] for k in keys if k in new}
                row["test/error/group"] = score_model(pool, frame_tensors(test, pool.config), batch_size=512)["error/group"]
                row["shifted/error/group"] = score_model(pool, frame_tensors(sets["shifted"], pool.config), batch_size=512)["error/group"]
                margin = {n: pool.ood_margin(f.images, batch_size=512).numpy() for n, f in sets.items()}
                row["ood"] = metrics.auroc(-margin["shifted"], -margin["new"])
                row["track_correlation"] = float(pool.track_correlation)
                per_seed[s][m] = row
                print(f"{learner} seed {s}, {m} members: new frame avg/group/category {100 * row['error/average']:.2f}/"
                      f"{100 * row['error/group']:.2f}/{100 * row['error/category']:.2f}%, object group "
                      f"{100 * row['object/error/group']:.2f}%, ECE {row['ece']:.3f}, OOD {row['ood']:.3f}", flush=True)
        for m in range(2, len(variants) + 1):
            runs = [json.loads((CACHE / variants[0] / f"{learner}-seed{s}.json").read_text())["calibrated"]["new"] for s in seeds]
            out[f"split:{'+'.join(variants[:m])}/{learner}"] = {
                "seeds": list(seeds), "members": m,
                "per_seed": {str(s): per_seed[s][m] for s in seeds},
                "pooled": {k: float(np.mean([per_seed[s][m][k] for s in seeds])) for k in per_seed[seeds[0]][m]},
                "pooled_std": {k: float(np.std([per_seed[s][m][k] for s in seeds])) for k in per_seed[seeds[0]][m]},
                "single": {k: float(np.mean([_own(r, k) for r in runs])) for k in keys}}
    write_text_atomic(ENSEMBLE, json.dumps(out, indent=1, default=float))
    return out


def ensemble_lines() -> list[str]:
    if not ENSEMBLE.is_file():
        return []
    names = {"error/average": "frame average", "error/group": "frame group", "error/category": "frame category",
             "object/error/group": "object group"}
    kept = json.loads(ENSEMBLE.read_text())
    lines = []
    split = {k: r for k, r in kept.items() if k.startswith("split:")}
    if split:
        lines += ["## Ensembles on one split (the main job's CA-full)", "",
                  "On each seed's split, one fit (`baseline`) and the fits of its members (`member1`, `member2`: the same "
                  "training objects, other seeds) pooled by `cap_torch.models.CAPEnsemble` (the normalised geometric mean "
                  "of the category posteriors, the mean of the affordance logits), the pool's temperatures and frame "
                  "correlation fitted on the split's validation objects, as `train.py --members.ca_full=2` does. "
                  "Mean ± std over the seeds, new objects unless named; \"one fit\" is `baseline`'s mean. "
                  "`--split-ensemble --variants baseline member1 member2` makes it from the kept models.", "",
                  "| learner | fits | " + " | ".join(f"{v} (one fit → pooled)" for v in names.values())
                  + " | test frame group | shifted frame group | ECE | OOD AUROC (per seed) |",
                  "|" + "---|" * (6 + len(names))]
        for key, r in split.items():
            learner = key.split("/")[1]
            cells = [f"{100 * r['single'][k]:.2f} → **{100 * r['pooled'][k]:.2f} ± {100 * r['pooled_std'][k]:.2f}**"
                     if np.isfinite(r["pooled"].get(k, np.nan)) else "-" for k in names]
            per = " / ".join(f"{r['per_seed'][str(s)]['ood']:.3f}" for s in r["seeds"])
            lines.append(f"| {learner} | {r['members']} | " + " | ".join(cells)
                         + f" | {100 * r['pooled']['test/error/group']:.2f} ± {100 * r['pooled_std']['test/error/group']:.2f}"
                         + f" | {100 * r['pooled']['shifted/error/group']:.2f} ± {100 * r['pooled_std']['shifted/error/group']:.2f}"
                         + f" | {r['pooled']['ece']:.3f} | {per} |")
        lines.append("")
    seeds = {k: r for k, r in kept.items() if not k.startswith("split:")}
    if seeds:
        lines += ["## Ensembles across seeds", "",
                  "The kept models of the seeds pooled into one predictor (the same `CAPEnsemble`, its temperatures at 1), on `new`, "
                  "beside the mean of the same models alone; `--ensemble` makes it from the kept models. Each seed's model "
                  "saw its own split of the training objects, so the pool has seen more objects than any one model.", "",
                  "| variant | learner | models | " + " | ".join(f"{v} (alone → pooled)" for v in names.values()) + " |",
                  "|" + "---|" * (3 + len(names))]
        for key, r in seeds.items():
            variant, learner = key.split("/")
            cells = [f"{100 * r['single'][k]:.2f} → {100 * r['pooled'][k]:.2f}" if np.isfinite(r["pooled"].get(k, np.nan)) else "-"
                     for k in names]
            lines.append(f"| {variant} | {learner} | {len(r['seeds'])} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines
