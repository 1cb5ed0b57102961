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
the previous default, and the rows measured before the change carry its overrides (``PLAIN``);
the default trains 2,400 steps, ``steps1200`` is the previous 1,200, and the rows measured
then carry ``SHORT``. ``--ensemble`` pools the kept models of the seeds into one predictor;
``--split-ensemble`` pools, on each seed's split, ``baseline`` with its members (``member1``,
``member2``: other fit seeds), as the main job's ``members`` does for CA-full.
Each run's figures are kept in ``docs/results/generalization_runs/`` (JSON, under version control
with the page they make; delete a file to recompute it), its calibrated model in
``results/generalization/``; ``--report`` writes ``docs/results/generalization.md`` and its PNGs
from the kept runs.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as train.py: idle threads must not spin

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import functools  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from cap_torch import metrics  # noqa: E402
from cap_torch.atomic import write_text_atomic  # noqa: E402
from cap_torch.config import load_config, to_dict  # noqa: E402
from cap_torch.data import load_frames, split_by_object  # noqa: E402
from cap_torch.models import JobConfig, fit  # noqa: E402
from cap_torch.models.training import calibrate, frame_tensors  # noqa: E402
from cap_torch.models.training import score as score_model  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
#: Recordings: folder, sim seed, episodes (None = the preset's), extra sim overrides.
RECORDINGS = {
    "default": ("datasets/default", 0, None, []),
    "new": ("datasets/new_objects", 1, None, []),
    "shifted": ("datasets/shifted", 3, 140, ["--camera_height=0.7", "--camera_pitch_deg=50,62", "--camera_noise_std=14"]),
    "many": ("datasets/many_objects", 2, 1400, []),
}
#: Variants trained and scored on recordings of another recipe (the same seeds, so the same objects
#: and episodes): folder suffix, sim overrides, and the recordings they apply to (``shifted`` sets
#: its own camera, so a camera variant shares it).
RECIPES: dict[str, tuple[str, list[str], tuple[str, ...]]] = {
    # the camera pitched down to keep the approached object's foot in view to about 0.2 m
    "pitch53": ("pitch53", ["--camera_pitch_deg=48,58"], ("default", "new", "many")),
}
#: The plain CA-full CLL, the default before the auxiliary direct term and the value weights.
PLAIN = ["--model.direct_weight=0", "--fit.balance=0"]
#: The default's length before it became 2,400 steps; the rows measured then carry it.
SHORT = ["--fit.steps=1200"]
#: Variants that are further members of an ensemble of ``baseline``: the same split, the fit seeded
#: ``seed + offset`` (other initial weights, batches and augmentations), as train.py's ``members``.
MEMBER_SEED = {"member1": 1000, "member2": 2000}
#: Named changes to the [train] preset, the ablation's rows (overrides as on train.py's command line).
#: Rows measured before the direct term and the value weights became the default carry PLAIN;
#: rows measured before the default became 2,400 steps carry SHORT.
VARIANTS: dict[str, list[str]] = {
    "baseline": [],
    **{name: [] for name in MEMBER_SEED},
    "steps1200": SHORT,
    "plain": [*SHORT, *PLAIN],
    "no_balance": [*SHORT, "--fit.balance=0"],
    "no_direct": [*SHORT, "--model.direct_weight=0"],
    "direct3": [*SHORT, "--model.direct_weight=3"],
    "saturation15": [*SHORT, "--model.augment.saturation=0.15"],
    "pitch53": [],
    "ema": [*SHORT, *PLAIN, "--fit.ema_decay=0.99"],
    "wd": [*SHORT, *PLAIN, "--fit.weight_decay=0.05"],
    "shallow": [*SHORT, *PLAIN, "--model.blocks_per_stage=0"],
    "long": [*PLAIN, "--fit.steps=2400"],
    "no_ema": [*SHORT, *PLAIN, "--fit.ema_decay=0"],
    "hue_any": [*SHORT, *PLAIN, "--model.augment.hue=0.5"],
    "hue_none": [*SHORT, *PLAIN, "--model.augment.hue=0"],
    "batch128": [*PLAIN, "--fit.batch_size=128", "--fit.steps=600"],
    "split80": [*SHORT, *PLAIN, "--split=0.8,0.1,0.1"],
    "embed32": [*SHORT, *PLAIN, "--model.embed_dim=32"],
    # a track's frames as a bag (cap_torch.models.bags): 8 tracks x 8 of their ~31 labelled frames per batch;
    # seed 0 on new objects: object group 7.9% against baseline's 5.9%, frame group 11.7% against 7.7%
    "mil": ["--fit.bag_frames=8", "--model.bag_weight=1"],
}
#: The learning curve's runs: ``--curve`` trains this variant (``--curve-variant``) on fewer or
#: more objects; its 85-objects point is this variant's row. The curve measured at the previous
#: 1,200 steps (``steps1200``) is drawn beside it.
CURVE_VARIANT = "baseline"
CURVE_VARIANTS = ("baseline", "steps1200")


def curve_tag(variant: str, n: int) -> str:
    """The cache folder of ``variant`` trained on ``n`` objects per category."""
    return f"{variant}-curve{n}"


def curve_of(tag: str) -> tuple[str, int] | None:
    """``(variant, objects per category)`` of a curve run's tag, else None."""
    variant, sep, n = tag.rpartition("-curve")
    return (variant, int(n)) if sep and n.isdigit() else None
#: What a variant's rows mean in the report.
LABELS = {
    "baseline": "one fit of the default preset (1,000-episode recording, hue turns up to 0.05, EMA, calibrated with the affordance evidence fusion, the auxiliary direct term and the value weights, 2,400 steps); the main job pools two such fits of CA-full (`member1`)",
    "pitch53": "as `baseline` on recordings whose camera is pitched 48-58 degrees down instead of 32-46 (same sim seeds: same objects and episodes), which keeps the approached object's foot in view to about 0.2 m instead of 0.5 m",
    "member1": "as `baseline` on the same split, the fit seeded `seed + 1000`: the second member of the main job's CA-full pool",
    "member2": "as `baseline` on the same split, the fit seeded `seed + 2000`: a third member",
    "steps1200": "the previous default: as `baseline` with 1,200 training steps; the rows below it are measured at 1,200 steps too, except `long` and `batch128`",
    "plain": "as `steps1200` without the direct term and the value weights (the plain CA-full CLL, the default before those)",
    "no_balance": "as `steps1200` without the value weights (`fit.balance=0`)",
    "no_direct": "as `steps1200` without the direct term (`model.direct_weight=0`)",
    "direct3": "as `steps1200` with the direct term weighted 3",
    "saturation15": "as `steps1200` with saturation changed by up to 15% instead of 50%",
    "mil": "as `baseline` with each batch made of 8 tracks x 8 of their frames and a bag term (weight 1): a track's log-odds an attention-weighted pool of its frames', scored on the object's outcome; the learned attention weighs the frames when a track is fused",
}
#: Each run's figures (JSON, versioned beside the page) and its calibrated model (not versioned).
CACHE = ROOT / "docs" / "results" / "generalization_runs"
MODELS = ROOT / "results" / "generalization"
ENSEMBLE = CACHE / "ensemble.json"
#: Training frames the exceptions are counted on (a fixed random subset per seed).
EXCEPTION_FRAMES = 4096
#: The frame- and object-level targets the main job aims at (CA-full on new objects).
TARGETS = {"frame-average": 0.03, "frame-group": 0.08, "object-group": 0.03}


def recording(name: str, preset: str = "default", variant: str = "") -> Path:
    """The folder of recording ``name``, recorded first when missing (``variant``: in that
    variant's recipe, :data:`RECIPES`, instead of the preset's)."""
    folder, seed, episodes, extra = RECORDINGS[name]
    if variant in RECIPES and name in RECIPES[variant][2]:
        suffix, sim, _ = RECIPES[variant]
        folder, extra = f"{folder}_{suffix}", [*extra, *sim]
    root = ROOT / folder
    while not (root / "meta" / "info.json").is_file() and (root.parent / f".{root.name}.chunks").is_dir():
        time.sleep(10)  # another benchmark process is recording it
    if not (root / "meta" / "info.json").is_file():
        cmd = [sys.executable, "-m", "cap_torch.sim", "record", "--config", preset, "--out", str(root), "--seed", str(seed),
               "--workers", "2", "--quiet", *(["--episodes", str(episodes)] if episodes else []), *extra]
        print("recording: " + " ".join(cmd[1:]), file=sys.stderr)
        subprocess.run(cmd, check=True)
    return root


@functools.cache
def labelled(root: Path):
    """The labelled frames of a recording (read once per process: runs share them, none edits them)."""
    frames = load_frames(root)
    return frames.subset(frames.labelled)


def objects_per_category(frames, n: int, seed: int):
    """The frames of ``n`` objects of each true category, drawn at random."""
    rng = np.random.default_rng(seed)
    keep = []
    for c in np.unique(frames.gt_category):
        objs = np.unique(frames.object_id[frames.gt_category == c])
        if len(objs) < n:
            raise SystemExit(f"the curve's recording has only {len(objs)} objects of category {c}; record more episodes")
        keep.extend(rng.choice(objs, n, replace=False).tolist())
    return frames.subset(np.isin(frames.object_id, keep))


def score(model, frames, batch_size: int) -> dict:
    """Frame- and object-level errors, ECE (train.py's figures) and the two OOD scores."""
    data = frame_tensors(frames, model.config)
    figures = score_model(model, data, batch_size=batch_size)
    out = {"frame": {k: v for k, v in figures.items() if k.startswith("error/")},
           "object": {k[len("object/"):]: v for k, v in figures.items() if k.startswith("object/")},
           "ece": figures["ece"], "n_frames": len(data), "n_objects": int(len(np.unique(data.track)))}
    if model.has_categories:
        out["log_p_z"] = model.log_p_z(data.images, batch_size=batch_size).numpy().tolist()
    out["feature_score"] = model.feature_score(data.images, batch_size=batch_size).numpy().tolist()
    return out


def exceptions(model, train, frames, batch_size: int) -> dict:
    """How the model does where an object breaks its category's rule: the (frame, affordance)
    pairs whose true value differs from the majority of that category's training frames (a
    bolted box, a chair without casters). ``error``: the share of them predicted wrong (p(a|x)
    on the wrong side of 0.5); ``pairs``: how many there are."""
    from cap_torch import inference
    from cap_torch.models.scoring import training_rule
    from cap_torch.rules import breaks

    rule = training_rule(model.config, frame_tensors(train, model.config))
    data = frame_tensors(frames, model.config)
    truth = data.gt_affordance.numpy()
    odd = breaks(rule, data.gt_category.numpy(), truth, data.gt_mask.numpy())  # (F, K)
    if not odd.any():
        return {"error": float("nan"), "pairs": 0}
    prob = inference.marginal(*model.factors(data.images, batch_size=batch_size)).numpy()
    return {"error": float(((prob > 0.5) != (truth > 0.5))[odd].mean()), "pairs": int(odd.sum())}


def rule_scores(model, train, sets: dict, batch_size: int) -> dict:
    """Per set: the errors per rule-breaking variant and by distance
    (:func:`cap_torch.models.scoring.rule_breakdown`) with the model's fitted affordance evidence
    fusion (``evidence``) and with the frames' logits averaged (``average``, affordance
    correlation 1), the fusion's ablation."""
    from cap_torch.models.scoring import rule_breakdown, training_rule
    from cap_torch.rules import camera_distance

    rule = training_rule(model.config, frame_tensors(train, model.config))
    out = {}
    for name, frames in sets.items():
        data, dist = frame_tensors(frames, model.config), camera_distance(frames.state)
        out[name] = {"evidence": rule_breakdown(model, data, rule, distance=dist, batch_size=batch_size),
                     "average": rule_breakdown(model, data, rule, distance=dist, batch_size=batch_size, affordance_correlation=1.0)}
    return out


def unflagged_error(model, frames, batch_size: int) -> dict:
    """The frame group error (eq. 62) of the frames the out-of-distribution flag passes, and the
    share it passes: a flag worth trusting leaves frames no worse than the familiar ones."""
    from cap_torch import inference

    data = frame_tensors(frames, model.config)
    log_post, logits = model.factors(data.images, batch_size=batch_size)
    pred = inference.joint_map(log_post, logits)[0].numpy() > 0.5
    wrong = ((pred != (data.gt_affordance.numpy() > 0.5)) & data.gt_mask.numpy()).any(1)
    kept = ~model.out_of_distribution(data.images, batch_size=batch_size).numpy()
    return {"group_error": float(wrong[kept].mean()) if kept.any() else float("nan"), "passed": float(kept.mean())}


def oracle(train, frames, model_cfg) -> dict:
    """The floor of any prediction through the category alone: the true category and that
    category's majority affordances on the training frames (:func:`cap_torch.rules.category_rule`).
    Its frame and object group errors (an object is wrong if any frame is) are the share of frames
    and objects that break their category's rule."""
    from cap_torch.models.scoring import training_rule
    from cap_torch.rules import breaks

    rule = training_rule(model_cfg, frame_tensors(train, model_cfg))
    data = frame_tensors(frames, model_cfg)
    wrong = breaks(rule, data.gt_category.numpy(), data.gt_affordance.numpy(), data.gt_mask.numpy()).any(1)
    objects = np.unique(frames.object_id)
    return {"frame": float(wrong.mean()), "object": float(np.mean([wrong[frames.object_id == o].any() for o in objects]))}


def run_one(variant: str, learner: str, seed: int, preset: str, steps: int | None, curve: int | None, threads: int = 2) -> dict:
    """Train one learner and score it (cached)."""
    tag = curve_tag(variant, curve) if curve else variant
    path = CACHE / tag / f"{learner}-seed{seed}.json"
    if path.is_file():
        return json.loads(path.read_text())
    overrides = [*VARIANTS[variant], f"--split_seed={seed}", f"--fit.seed={seed + MEMBER_SEED.get(variant, 0)}", f"--fit.num_threads={threads}"]
    if steps:
        overrides.append(f"--fit.steps={steps}")
    cfg = load_config(JobConfig, "train", preset, overrides)
    model_cfg = dataclasses.replace(cfg.model, learner=learner)
    default = labelled(recording("default", preset, variant))
    train, val, test = split_by_object(default, cfg.split, seed=seed)
    if curve:
        train = objects_per_category(labelled(recording("many", preset, variant)), curve, seed)
    t0 = time.perf_counter()
    model, history = fit(train, val, model_cfg, dataclasses.replace(cfg.fit, calibrate=False), progress=sys.stderr.isatty())
    seconds = time.perf_counter() - t0
    bs = cfg.fit.eval_batch_size
    sets = {"test": test, "new": labelled(recording("new", preset, variant)), "shifted": labelled(recording("shifted", preset, variant))}
    # the model as trained (frame correlation 0.5 for the object level), then calibrated on
    # validation as fit.calibrate does: both are scored, the table shows what the config delivers
    raw = {name: score(model, frames, bs) for name, frames in sets.items()}
    calibrate(model, frame_tensors(train, model.config), frame_tensors(val, model.config), model.config,
              dataclasses.replace(cfg.fit, calibrate=True))
    result = {
        "variant": tag, "learner": learner, "seed": seed, "overrides": overrides, "fit": to_dict(cfg.fit),
        "n_train": len(train), "n_train_objects": int(len(np.unique(train.object_id))),
        "seconds": seconds, "train_frames_per_s": cfg.fit.steps * min(cfg.fit.batch_size, len(train)) / seconds,
        "selected_step": next((h["step"] for h in reversed(history) if h.get("best")), None),
        "train_error": history[-1].get("train/error/average"),
        "track_correlation": float(model.track_correlation),
        "temperature": [float(model.category_temperature), *model.affordance_temperature.tolist()],
        "delivered": "calibrated" if cfg.fit.calibrate else "raw",
        "raw": raw, "calibrated": {name: score(model, frames, bs) for name, frames in sets.items()},
    }
    sets_scores: dict[str, np.ndarray] = {}
    for part in ("raw", "calibrated"):
        for name in sets:
            result[part][name].pop("log_p_z", None)
            feats = np.asarray(result[part][name].pop("feature_score"))
            if part == "calibrated":
                sets_scores[name] = feats
    # model.out_of_distribution's flag is the feature density; log p(z) is reported beside it
    result["ood"] = {"features": metrics.auroc(-sets_scores["shifted"], -sets_scores["new"]),
                     "flagged": {name: float(np.mean(v < float(model.ood_feature_threshold))) for name, v in sets_scores.items()}}
    if model.has_categories:
        lpz = {name: model.log_p_z(sets[name].images, batch_size=bs).numpy() for name in ("new", "shifted")}
        result["ood"]["log_p_z"] = metrics.auroc(-lpz["shifted"], -lpz["new"])
    fit_frames = train.subset(np.random.default_rng(seed).permutation(len(train))[:EXCEPTION_FRAMES])
    result["exceptions"] = {"train": exceptions(model, train, fit_frames, bs), "new": exceptions(model, train, sets["new"], bs)}
    result["ood"]["unflagged"] = {name: unflagged_error(model, sets[name], bs) for name in ("new", "shifted")}
    result["affordance_correlation"] = float(model.affordance_correlation)
    result["rules"] = rule_scores(model, train, {"test": test, "new": sets["new"]}, bs)
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(MODELS / tag / f"{learner}-seed{seed}")  # the calibrated model, for a closer look
    write_text_atomic(path, json.dumps(result, indent=1, default=float))
    return result


def rescore(variants, learners, seeds, preset: str) -> None:
    """Refit the track fusion (the frame correlation and the affordance evidence, on the
    validation objects; the temperatures stay) of cached runs' kept models, then score them
    again: the calibrated figures, the per-variant / per-distance figures and the unflagged-frame
    error (inference only; the raw figures and the training stay as measured)."""
    from cap_torch.models import CAPModel
    from cap_torch.models.calibration import fit_affordance_fusion, fit_track_correlation

    cfg = load_config(JobConfig, "train", preset)
    for variant in variants:
        for learner in learners:
            for seed in seeds:
                path, folder = CACHE / variant / f"{learner}-seed{seed}.json", MODELS / variant / f"{learner}-seed{seed}"
                if not (path.is_file() and folder.is_dir()):
                    continue
                result = json.loads(path.read_text())
                model = CAPModel.from_pretrained(folder).eval()
                train, val, test = split_by_object(labelled(recording("default", preset, variant)), cfg.split, seed=seed)
                sets = {"test": test, "new": labelled(recording("new", preset, variant)), "shifted": labelled(recording("shifted", preset, variant))}
                bs = cfg.fit.eval_batch_size
                vdata = frame_tensors(val, model.config)
                model.affordance_correlation.fill_(1.0)
                fit_track_correlation(model, vdata, batch_size=bs)
                fit_affordance_fusion(model, vdata, batch_size=bs)
                for name, frames in sets.items():
                    scored = score(model, frames, bs)
                    scored.pop("log_p_z", None)
                    scored.pop("feature_score")
                    result["calibrated"][name] = scored
                result["track_correlation"] = float(model.track_correlation)
                model.save_pretrained(folder)
                result["rules"] = rule_scores(model, train, {"test": test, "new": sets["new"]}, bs)
                result["ood"]["unflagged"] = {name: unflagged_error(model, sets[name], bs) for name in ("new", "shifted")}
                result["affordance_correlation"] = float(model.affordance_correlation)
                write_text_atomic(path, json.dumps(result, indent=1, default=float))
                print(f"rescored {variant} {learner} seed {seed}", flush=True)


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
                margin = {n: pool.feature_score(f.images, batch_size=512).numpy() for n, f in sets.items()}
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


# -- the report ---------------------------------------------------------------------------------

def rules_lines(rows: dict[str, dict[str, list[dict]]], names: list[str], figure: Path) -> list[str]:
    """The per-variant and per-distance tables (runs that carry ``rules``) and the distance plot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kept = [(v, lr, runs) for v in names for lr, runs in rows.get(v, {}).items() if all("rules" in r for r in runs)]
    if not kept:
        return []
    order = {"ca_full": 0, "ca_chain": 1, "dp": 2}
    kept.sort(key=lambda t: (names.index(t[0]), order.get(t[1], 3)))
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
        order = {"ca_full": 0, "ca_chain": 1, "dp": 2}
        for learner, runs in sorted(rows.get(variant, {}).items(), key=lambda kv: order.get(kv[0], 3)):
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
                    _cell([_get(r, "new", lv, w) for r in runs]) for lv, w in (("frame", "average"), ("frame", "group"), ("object", "group"), ("frame", "category"))) + " |")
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


def report(out_dir: Path) -> Path:
    rows = load_cache()
    variants = [v for v in [*VARIANTS, *LABELS] if v in rows] + sorted(v for v in rows if v not in VARIANTS and v not in LABELS and curve_of(v) is None)
    out_dir.mkdir(parents=True, exist_ok=True)
    figures = out_dir / "figures"
    figures.mkdir(exist_ok=True)
    cfg = load_config(JobConfig, "train", "default", [])
    default, new = labelled(recording("default")), labelled(recording("new"))
    model_cfg = dataclasses.replace(cfg.model, image_size=default.images.shape[1])  # as fit() resolves image_size = 0
    floor = [oracle(split_by_object(default, cfg.split, seed=s)[0], new, model_cfg) for s in (0, 1, 2)]
    curve_lines = curve_plot(rows, figures / "learning_curve.png", {k: float(np.mean([f[k] for f in floor])) for k in ("frame", "object")})
    text = [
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
        "Every row below is one fit per seed. The main job's CA-full is the pool of two fits on one split",
        "(`[train] members`); its figures are under \"Ensembles on one split\" further down.",
        "",
        "The floor of any prediction through the category alone (`oracle()`: the true category and its majority",
        "affordances on the training split, seeds 0-2) is a frame group error of "
        f"{_cell([f['frame'] for f in floor])}% and an object group error of {_cell([f['object'] for f in floor])}% on `new`:",
        "the frames and objects that break their category's rule.",
        "",
        table(rows, list(dict.fromkeys(variants))),
        "",
        *[f"- `{v}`: {LABELS.get(v, ' '.join(VARIANTS.get(v, [])) or 'the default preset')}" for v in dict.fromkeys(variants)],
        "",
        EARLIER,
        "",
    ]
    text += rules_lines(rows, list(dict.fromkeys(variants)), figures / "distance.png")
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
    ap.add_argument("--report", action="store_true", help="only write the report from the cache")
    ap.add_argument("--no-report", action="store_true", help="train and score only (several benchmark processes at once)")
    ap.add_argument("--rescore", action="store_true", help="add the rule-breaking and unflagged-frame figures to cached runs from their kept models")
    ap.add_argument("--ensemble", action="store_true",
                    help="pool the kept models of --seeds of each --variants and --learners (no training)")
    ap.add_argument("--split-ensemble", action="store_true",
                    help="pool the kept models of --variants (baseline and its members) on each seed's split (no training)")
    ap.add_argument("--out", default=str(ROOT / "docs" / "results"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.rescore:
        rescore(args.variants, args.learners, args.seeds, args.config)
    elif args.split_ensemble:
        split_ensemble(args.variants, args.learners, args.seeds, args.config)
    elif args.ensemble:
        for v in args.variants:
            ensemble(v, args.learners, args.seeds, args.config)
    elif not args.report:
        jobs = [(v, lr, s, None) for v in args.variants for s in args.seeds for lr in args.learners]
        jobs += [(args.curve_variant, lr, s, n) for n in args.curve for s in args.seeds for lr in args.learners]
        for i, (v, lr, s, n) in enumerate(jobs):
            r = run_one(v, lr, s, args.config, args.steps, n, args.threads)
            print(f"[{i + 1}/{len(jobs)}] {r['variant']} {lr} seed {s}: new frame avg/group/category "
                  f"{100 * _get(r, 'new', 'frame', 'average'):.1f}/{100 * _get(r, 'new', 'frame', 'group'):.1f}/"
                  f"{100 * _get(r, 'new', 'frame', 'category'):.1f}%, object group {100 * _get(r, 'new', 'object', 'group'):.1f}%, "
                  f"ECE {r['raw']['new']['ece']:.3f} -> {r['calibrated']['new']['ece']:.3f}, {r['train_frames_per_s']:.0f} frames/s", flush=True)
    if args.no_report:
        return
    print(f"wrote {report(Path(args.out))}")
    rows = load_cache()
    print(table(rows, [v for v in [*VARIANTS, *LABELS] if v in rows]))


if __name__ == "__main__":
    main()
