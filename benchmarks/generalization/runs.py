"""One run of the generalization benchmark (train, calibrate, score, keep) and its scores."""

from __future__ import annotations

import dataclasses
import json
import sys
import time

import numpy as np

from cap_torch import metrics
from cap_torch.atomic import write_text_atomic
from cap_torch.config import load_config, to_dict
from cap_torch.data import split_by_object
from cap_torch.models import JobConfig, fit, ood
from cap_torch.models.frames import frame_tensors
from cap_torch.models.scoring import Encoded
from cap_torch.models.training import calibrate
from cap_torch.models.training import score as score_model

from .recipes import CACHE, EXCEPTION_FRAMES, MEMBER_SEED, MODELS, VARIANTS, curve_tag, labelled, recording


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
    out["feature_score"] = model.feature_log_density(data.images, batch_size=batch_size).numpy().tolist()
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


def scored_sets(test, preset: str, variant: str) -> dict:
    """The frames a run is scored on: the test split ``test``, the new objects and the shifted camera."""
    return {"test": test, "new": labelled(recording("new", preset, variant)), "shifted": labelled(recording("shifted", preset, variant))}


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
    sets = scored_sets(test, preset, variant)
    scored = Encoded(model, batch_size=bs)  # one encoder pass per set for every figure below
    # the model as trained (frame correlation 0.5 for the object level), then calibrated on
    # validation as fit.calibrate does: both are scored, the table shows what the config delivers
    raw = {name: score(scored, frames, bs) for name, frames in sets.items()}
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
        "raw": raw, "calibrated": {name: score(scored, frames, bs) for name, frames in sets.items()},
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
                     "flagged": {name: float(np.mean(v < float(model.ood_feature_threshold))) for name, v in sets_scores.items()},
                     "shrinkage": ood.SHRINKAGE_TARGET}
    if model.has_categories:
        lpz = {name: scored.log_p_z(sets[name].images, batch_size=bs).numpy() for name in ("new", "shifted")}
        result["ood"]["log_p_z"] = metrics.auroc(-lpz["shifted"], -lpz["new"])
    fit_frames = train.subset(np.random.default_rng(seed).permutation(len(train))[:EXCEPTION_FRAMES])
    result["exceptions"] = {"train": exceptions(scored, train, fit_frames, bs), "new": exceptions(scored, train, sets["new"], bs)}
    result["ood"]["unflagged"] = {name: unflagged_error(scored, sets[name], bs) for name in ("new", "shifted")}
    result["affordance_correlation"] = float(model.affordance_correlation)
    result["rules"] = rule_scores(scored, train, {"test": test, "new": sets["new"]}, bs)
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(MODELS / tag / f"{learner}-seed{seed}")  # the calibrated model, for a closer look
    write_text_atomic(path, json.dumps(result, indent=1, default=float))
    return result


def run_job(job: tuple) -> dict:
    """:func:`run_one` of ``(variant, learner, seed, preset, steps, curve, threads)``: one job of an executor."""
    return run_one(*job)


def kept_runs(variants, learners, seeds):
    """``(variant, learner, seed, json path, model folder, cached figures)`` of each cached run
    whose calibrated model was kept."""
    for variant in variants:
        for learner in learners:
            for seed in seeds:
                path, folder = CACHE / variant / f"{learner}-seed{seed}.json", MODELS / variant / f"{learner}-seed{seed}"
                if path.is_file() and folder.is_dir():
                    yield variant, learner, seed, path, folder, json.loads(path.read_text())


def rescore(variants, learners, seeds, preset: str) -> None:
    """Refit the track fusion (the frame correlation and the affordance evidence, on the
    validation objects; the temperatures stay) of cached runs' kept models, then score them
    again: the calibrated figures, the per-variant / per-distance figures and the unflagged-frame
    error (inference only; the raw figures and the training stay as measured)."""
    from cap_torch.models import CAPModel
    from cap_torch.models.calibration import fit_affordance_fusion, fit_track_correlation

    cfg = load_config(JobConfig, "train", preset)
    for variant, learner, seed, path, folder, result in kept_runs(variants, learners, seeds):
        model = CAPModel.from_pretrained(folder).eval()
        train, val, test = split_by_object(labelled(recording("default", preset, variant)), cfg.split, seed=seed)
        sets = scored_sets(test, preset, variant)
        bs = cfg.fit.eval_batch_size
        vdata = frame_tensors(val, model.config)
        model.affordance_correlation.fill_(1.0)
        fit_track_correlation(model, vdata, batch_size=bs)
        fit_affordance_fusion(model, vdata, batch_size=bs)
        encoded = Encoded(model, batch_size=bs)
        for name, frames in sets.items():
            scored = score(encoded, frames, bs)
            scored.pop("log_p_z", None)
            scored.pop("feature_score")
            result["calibrated"][name] = scored
        result["track_correlation"] = float(model.track_correlation)
        model.save_pretrained(folder)
        result["rules"] = rule_scores(encoded, train, {"test": test, "new": sets["new"]}, bs)
        result["ood"]["unflagged"] = {name: unflagged_error(encoded, sets[name], bs) for name in ("new", "shifted")}
        result["affordance_correlation"] = float(model.affordance_correlation)
        write_text_atomic(path, json.dumps(result, indent=1, default=float))
        print(f"rescored {variant} {learner} seed {seed}", flush=True)


def refit_ood(variants, learners, seeds, preset: str) -> None:
    """Refit the feature-density flag of cached runs' kept models on their training frames (the
    stage features changed: a fovea model's now hold both views), then score the flag again: its
    AUROC, the shares flagged and the unflagged-frame error. The rest of each run stays as measured
    (the flag takes no part in training, calibration or prediction)."""
    from cap_torch.models import CAPModel, weights
    from cap_torch.models import checkpoint as ckpt

    cfg = load_config(JobConfig, "train", preset)
    for variant, learner, seed, path, folder, result in kept_runs(variants, learners, seeds):
        model_cfg, _ = ckpt.read_config(folder)
        model = CAPModel(model_cfg)
        kept = weights.load_tensors(folder / ckpt.WEIGHTS_FILE, "cpu")
        model.load_state_dict({k: v for k, v in kept.items() if not k.startswith("ood_feature")}, strict=False)
        model.eval()
        train, _, test = split_by_object(labelled(recording("default", preset, variant)), cfg.split, seed=seed)
        sets = scored_sets(test, preset, variant)
        bs = cfg.fit.eval_batch_size
        ood.fit_feature_density(model, train.images, quantile=model_cfg.ood_quantile, batch_size=bs)
        encoded = Encoded(model, batch_size=bs)
        scores = {name: encoded.feature_log_density(frames.images, batch_size=bs).numpy() for name, frames in sets.items()}
        result["ood"]["features"] = metrics.auroc(-scores["shifted"], -scores["new"])
        result["ood"]["flagged"] = {name: float(np.mean(v < float(model.ood_feature_threshold))) for name, v in scores.items()}
        result["ood"]["unflagged"] = {name: unflagged_error(encoded, sets[name], bs) for name in ("new", "shifted")}
        result["ood"]["shrinkage"] = ood.SHRINKAGE_TARGET
        model.save_pretrained(folder)
        write_text_atomic(path, json.dumps(result, indent=1, default=float))
        print(f"refitted the feature density of {variant} {learner} seed {seed}: AUROC {result['ood']['features']:.3f}", flush=True)
