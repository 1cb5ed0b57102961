"""Affordance prediction from a trained checkpoint: ``predict``, ``predict_tracks`` and the command
line of ``python -m cap_torch.predict`` (:func:`main`).

    python -m cap_torch.predict runs/default/model frame.png other.png
    python -m cap_torch.predict runs/default/model datasets/default --limit 5 --measured movable=1
    python -m cap_torch.predict runs/default/model datasets/new_objects --per-episode --limit 10
    python -m cap_torch.predict runs/default/model frame.png --suggest --cost supportive=5 --budget 4

Prints, per frame, p(a^k = 1 | x) for each affordance (eq. 60; with ``--measured`` the
prediction given those outcomes, eq. 61), the jointly most likely affordance set (eq. 62) and
the category posterior, and the model's continuous affordances (eq. 87, with their units) when
it has some; with ``--suggest``, which unmeasured affordance to measure next. Inputs may be image files, LeRobot dataset folders, or (from Python)
uint8 arrays and :class:`cap_torch.data.Frames`.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from cap_torch import inference
from cap_torch.errors import CapError
from cap_torch.inputs import fit_size, load_inputs


@dataclass
class Prediction:
    """Predictions for B frames (NumPy arrays)."""

    names: list[str]  # (B,) where each frame came from
    affordances: tuple[str, ...]
    categories: tuple[str, ...]
    probability: np.ndarray  # (B, K) p(a^k = 1 | x) (eq. 60) or given the measured ones (eq. 61)
    joint: np.ndarray  # (B, K) bool, the most likely set (eq. 62)
    joint_probability: np.ndarray  # (B,)
    category_posterior: np.ndarray  # (B, N); (B, 1) ones for DP
    out_of_distribution: np.ndarray | None  # (B,) bool, None for DP
    factors: tuple | None = None  # (log_post (B, N), logits (B, N, K)) the prediction came from (--suggest)
    continuous: np.ndarray | None = None  # (B, C) the model's continuous affordances (eq. 87), None without
    continuous_names: tuple[str, ...] = ()
    continuous_units: tuple[str, ...] = ()

    def records(self) -> list[dict]:
        out = []
        for i, name in enumerate(self.names):
            rec = {
                "input": name,
                "affordance_probability": {a: round(float(p), 6) for a, p in zip(self.affordances, self.probability[i])},
                "joint": {a: bool(v) for a, v in zip(self.affordances, self.joint[i])},
                "joint_probability": round(float(self.joint_probability[i]), 6),
            }
            if len(self.categories) > 1:
                rec["category_posterior"] = {c: round(float(p), 6) for c, p in zip(self.categories, self.category_posterior[i])}
            if self.continuous is not None:
                rec["continuous"] = {q: {"value": round(float(v), 6), "unit": u}
                                     for q, u, v in zip(self.continuous_names, self.continuous_units, self.continuous[i])}
            if self.out_of_distribution is not None:
                rec["out_of_distribution"] = bool(self.out_of_distribution[i])
            out.append(rec)
        return out


def predict(model, inputs, *, measured: dict[str, float] | None = None, resize: bool = False, limit: int = 0) -> Prediction:
    """Run ``model`` (a :class:`CAPModel` or anything with ``factors`` and ``config``) on ``inputs``."""
    cfg = model.config
    images, names = load_inputs(inputs, cfg.input_size, resize=resize, limit=limit)
    log_post, logits = model.factors(images)
    k = logits.shape[-1]
    if measured:
        unknown = [a for a in measured if a not in cfg.affordances]
        if unknown:
            raise CapError(f"--measured names {unknown} are not affordances of this model ({list(cfg.affordances)})")
        obs = torch.zeros(len(images), k, dtype=torch.float64)
        mask = torch.zeros(len(images), k, dtype=torch.bool)
        for a, v in measured.items():
            j = cfg.affordances.index(a)
            obs[:, j], mask[:, j] = float(v), True
        prob = inference.conditional(log_post, logits, obs, mask)  # eq. 61
        post = inference.category_posterior(log_post, logits, obs, mask)
    else:
        prob = inference.marginal(log_post, logits)  # eq. 60
        post = log_post.exp()
    joint, lp = inference.joint_map(log_post, logits)  # eq. 62, raises past MAX_JOINT_K
    ood = model.out_of_distribution(images).numpy() if getattr(model, "has_categories", False) else None
    cats = tuple(cfg.categories) if getattr(model, "has_categories", False) else ("-",)
    return _finite(Prediction(names, tuple(cfg.affordances), cats, prob.numpy(), joint.numpy() > 0.5, lp.exp().numpy(), post.numpy(), ood,
                              factors=(log_post, logits), **_continuous(model, images)))


def _continuous(model, images, tracks: torch.Tensor | None = None) -> dict:
    """The :class:`Prediction` fields of the model's continuous affordances on ``images`` (none
    without them); with ``tracks (B,)`` the mean over each track's frames, in sorted track order."""
    heads = getattr(model, "continuous", None)
    if heads is None or not heads.names:
        return {}
    values = heads.predict(model, images)  # (B, C)
    if tracks is not None:
        _, inverse = torch.unique(tracks, return_inverse=True)
        inv = inverse.numpy()
        sums = np.zeros((int(inv.max()) + 1, values.shape[1]))
        np.add.at(sums, inv, values)
        values = sums / np.bincount(inv)[:, None]
    if not np.isfinite(values).all():
        raise CapError("the model gave a continuous affordance that is not finite: its weights are damaged; restore the "
                       "model folder or learn the continuous affordances again")
    return {"continuous": values, "continuous_names": tuple(heads.names), "continuous_units": tuple(heads.units)}


def _finite(pred: Prediction) -> Prediction:
    """``pred``, unless a probability is NaN or infinite (non-finite weights or temperatures):
    then an error, since such a prediction says nothing and its ``out_of_distribution`` is false."""
    n = len(pred.names)
    for what, arr in (("p(affordance)", pred.probability), ("the joint set's probability", pred.joint_probability),
                      ("the category posterior", pred.category_posterior)):
        a = np.asarray(arr, dtype=np.float64).reshape(n, -1)
        rows = np.flatnonzero(~np.isfinite(a).all(1))
        if len(rows):
            i = int(rows[0])
            raise CapError(f"the model gave {what} = {a[i][~np.isfinite(a[i])][0]} for {pred.names[i]}: its weights or "
                           "temperatures are not finite; restore the model folder or train again")
    return pred


def predict_tracks(model, inputs, *, limit: int = 0, resize: bool = False) -> Prediction:
    """One prediction per object track: the frames of each episode of the dataset folders (or
    :class:`cap_torch.data.Frames`) in ``inputs`` fused by :func:`cap_torch.inference.fuse_tracks`
    with the model's calibrated frame correlation and affordance evidence, then eqs. 60 and 62. ``limit`` keeps at most
    that many episodes per folder. Only frames that carry a label are used, as in training's
    splits, when the folder has any: those are the frames that show the episode's object.
    ``resize`` rescales frames of another size to the model's."""
    from cap_torch.data import Frames, load_frames

    cfg = model.config
    parts = []
    for item in [inputs] if isinstance(inputs, (str, Path, Frames)) else inputs:
        frames = item if isinstance(item, Frames) else load_frames(Path(item))
        if frames.labelled.any():
            frames = frames.subset(frames.labelled)
        episodes = np.unique(frames.episode)[: limit or None]
        frames = frames.subset(np.isin(frames.episode, episodes))
        parts.append((str(item) if not isinstance(item, Frames) else "frames", frames))
    if not parts or not any(len(f) for _, f in parts):
        raise CapError("no frames to predict per episode; pass LeRobot dataset folders")
    log_posts, logits_all, tracks, names, images = [], [], [], [], []
    for i, (source, frames) in enumerate(parts):
        images.append(fit_size(frames.images, cfg.input_size, resize=resize, source=source))
        lp, lg = model.factors(images[-1])
        log_posts.append(lp)
        logits_all.append(lg)
        tracks.append(torch.as_tensor(frames.episode, dtype=torch.long) + i * (1 << 32))
    from cap_torch.models.calibration import fusion

    has_cats = getattr(model, "has_categories", False)
    ids, log_post, logits = inference.fuse_tracks(torch.cat(log_posts), torch.cat(logits_all), torch.cat(tracks), **fusion(model))
    counts = torch.unique(torch.cat(tracks), return_counts=True)[1]
    for tid, n in zip(ids.tolist(), counts.tolist()):
        names.append(f"{parts[tid >> 32][0]} episode {tid & 0xFFFFFFFF} ({n} frames)")
    prob = inference.marginal(log_post, logits)  # eq. 60 on the fused factors
    joint, lpj = inference.joint_map(log_post, logits)  # eq. 62
    cats = tuple(cfg.categories) if has_cats else ("-",)
    cont = _continuous(model, np.concatenate([np.asarray(x) for x in images]), torch.cat(tracks)) if getattr(model, "continuous", None) else {}
    return _finite(Prediction(names, tuple(cfg.affordances), cats, prob.numpy(), joint.numpy() > 0.5, lpj.exp().numpy(),
                              log_post.exp().numpy(), None, factors=(log_post, logits), **cont))


def format_table(pred: Prediction, top: int = 3) -> str:
    """A readable block per frame."""
    lines = []
    for rec in pred.records():
        lines.append(rec["input"])
        probs = "  ".join(f"{a}={p:.3f}" for a, p in rec["affordance_probability"].items())
        lines.append(f"  p(affordance): {probs}")
        chosen = [a for a, v in rec["joint"].items() if v]
        lines.append(f"  joint set:     {{{', '.join(chosen)}}}  (p={rec['joint_probability']:.3f})")
        if "category_posterior" in rec:
            best = sorted(rec["category_posterior"].items(), key=lambda kv: -kv[1])[:top]
            lines.append("  category:      " + "  ".join(f"{c}={p:.3f}" for c, p in best))
        if "continuous" in rec:
            lines.append("  continuous:    " + "  ".join(f"{q}={v['value']:.3g} {v['unit']}" for q, v in rec["continuous"].items()))
        if rec.get("out_of_distribution"):
            lines.append("  warning:       unlike the training frames (low log p(z)); treat with care")
    return "\n".join(lines)


def suggest(pred: Prediction, *, measured: dict[str, float] | None = None, cost: dict[str, float] | None = None,
            budget: float = math.inf, objective: str = "error") -> list[list[dict]]:
    """The next experiments for each frame (or track) of ``pred``, best first
    (:func:`cap_torch.inference.rank_experiments` on the factors the prediction came from, given
    ``measured``): affordance, expected reduction of the summed error (or entropy) over the
    unmeasured affordances and the part of it on the others (eq. 61), cost (default 1; ``cost``
    maps names to others) and gain per cost."""
    if pred.factors is None:
        raise CapError("this prediction carries no factors to rank experiments with; run predict() or predict_tracks()")
    names = list(pred.affordances)
    unknown = [a for a in {**(measured or {}), **(cost or {})} if a not in names]
    if unknown:
        raise CapError(f"{unknown} are not affordances of this model ({names})")
    c = torch.tensor([float((cost or {}).get(a, 1.0)) for a in names], dtype=torch.float64)
    obs = torch.tensor([float((measured or {}).get(a, 0.0)) for a in names], dtype=torch.float64)
    mask = torch.tensor([a in (measured or {}) for a in names])
    log_post, logits = pred.factors
    out = []
    for i in range(len(pred.names)):
        ranked = inference.rank_experiments(log_post[i], logits[i], obs, mask, cost=c, budget=budget, objective=objective)
        out.append([{"affordance": names[e.affordance], "expected_gain": round(e.gain, 6), "informs": round(e.informs, 6), "cost": e.cost,
                     "gain_per_cost": round(e.gain_per_cost, 6)} for e in ranked])
    return out


def format_suggestions(pred: Prediction, ranked: list[list[dict]], objective: str) -> str:
    """One line per frame: the ranked next experiments."""
    lines = [f"next experiment (expected reduction of {objective} over the unmeasured affordances, one step ahead; gain/cost):"]
    for name, exps in zip(pred.names, ranked):
        body = "  >  ".join(f"{e['affordance']} ({e['expected_gain']:.3g}/{e['cost']:g})" for e in exps) or "none within the budget"
        lines.append(f"  {name}: {body}")
    return "\n".join(lines)


def _parse_cost(items: Sequence[str]) -> dict[str, float]:
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            v = float(value) if sep else math.nan
        except ValueError:
            v = math.nan
        if not (math.isfinite(v) and v > 0):
            raise CapError(f"--cost {item!r}: write NAME=COST with a positive number")
        out[name] = v
    return out


def _parse_measured(items: Sequence[str]) -> dict[str, float]:
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or value not in ("0", "1"):
            raise CapError(f"--measured {item!r}: write NAME=0 or NAME=1")
        out[name] = float(value)
    return out


def main(argv: Sequence[str] | None = None) -> None:
    from cap_torch.models import load_pretrained

    ap = argparse.ArgumentParser(prog="python -m cap_torch.predict", description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", help="model folder (config.json + model.safetensors, or an ensemble's ensemble.json + members), e.g. runs/default/model")
    ap.add_argument("inputs", nargs="+", help="image files (a larger photo is cropped to the centre square and scaled down; "
                    "FRONT.png,SECOND.png for a two-camera model) or LeRobot dataset folders")
    ap.add_argument("--measured", action="append", default=[], metavar="NAME=0|1", help="an affordance already measured (repeatable)")
    ap.add_argument("--resize", action="store_true", help="rescale images (files or dataset frames) of another size to the model's")
    ap.add_argument("--limit", type=int, default=0, help="at most this many frames per dataset folder")
    ap.add_argument("--json", action="store_true", help="print JSON records instead of a table")
    ap.add_argument("--per-episode", action="store_true",
                    help="dataset folders: one prediction per episode, its frames fused (--limit counts episodes)")
    ap.add_argument("--suggest", action="store_true",
                    help="rank the unmeasured affordances by the expected reduction of error over them (eq. 61)")
    ap.add_argument("--cost", action="append", default=[], metavar="NAME=COST", help="with --suggest: an experiment's cost (default 1; repeatable)")
    ap.add_argument("--budget", type=float, default=None, help="with --suggest: leave out experiments that cost more (default: no budget)")
    ap.add_argument("--objective", choices=inference.OBJECTIVES, default="error", help="with --suggest: what the experiment should reduce")
    args = ap.parse_args(argv)
    if (args.cost or args.budget is not None or args.objective != "error") and not args.suggest:
        raise CapError("--cost, --budget and --objective only apply with --suggest")
    if args.limit < 0:
        raise CapError(f"--limit={args.limit} must be 0 (every frame) or a positive count")
    if args.budget is not None and not (math.isfinite(args.budget) and args.budget > 0):
        raise CapError(f"--budget={args.budget!r} must be a positive finite cost (every experiment costs more than 0); "
                       "leave it out for no budget")
    measured, cost = _parse_measured(args.measured), _parse_cost(args.cost)  # before the model loads
    model = load_pretrained(args.checkpoint)  # one model or an ensemble folder
    if args.per_episode:
        if args.measured:
            raise CapError("--measured is not supported with --per-episode; predict the frames one by one to condition on it")
        pred = predict_tracks(model, args.inputs, limit=args.limit, resize=args.resize)
    else:
        pred = predict(model, args.inputs, measured=measured, resize=args.resize, limit=args.limit)
    budget = math.inf if args.budget is None else args.budget
    ranked = suggest(pred, measured=measured, cost=cost, budget=budget, objective=args.objective) if args.suggest else None
    recs = pred.records()
    if ranked is not None:
        for rec, exps in zip(recs, ranked):
            rec["suggest"] = exps
    if args.json:
        print(json.dumps(recs, indent=2, allow_nan=False))  # JSON has no NaN
    else:
        print(format_table(pred) + ("\n" + format_suggestions(pred, ranked, args.objective) if ranked is not None else ""))

