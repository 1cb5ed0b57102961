"""A continuous affordance learned on a trained model (section 8.2.2, eq. 87), from the probes'
measurements in a recording, written as a new model folder.

    python -m cap_torch.extend runs/default/model --continuous push_force --dataset datasets/new_objects --out runs/force/model

The frames of ``--dataset`` that measure the quantity are split by object (60/20/20, ``--seed``).
Each member of the model gets, per category, an affine regression on its frozen embedding,
trained on the training frames by eq. 87 with right-censored values one-sided
(:mod:`cap_torch.models.regression`); a DP model has one category, so its regression is the
plain one on its encoder. The values are divided by a scale first: the largest training value
(the probe's limit where some values are censored at it). The L2 weight is chosen on the
validation frames; the test frames give the card's figures: RMSE on uncensored values, the share
within :func:`tolerance`, and for censored ones the share predicted at least the bound minus the
tolerance. The encoder, categories and binary affordances are untouched (the ONNX file, exported
again when the source has one, carries the binary affordances only). Quantities learned before stay; a later
``--new-affordance`` or ``--adapt`` keeps them, a ``--new-category`` (a category without a
regression) is refused on a folder that holds them.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import torch

from cap_torch import schema
from cap_torch.errors import CapError
from cap_torch.extend.card import command_line, percent
from cap_torch.extend.source import Source, Spec, split
from cap_torch.models import conditions
from cap_torch.models.continuous import ContinuousAffordances, members_of
from cap_torch.models.regression import check_targets, fit_regression, mixture_prediction, regression_values

#: L2 weights tried on the validation frames (the first without any).
L2_GRID = (1e-4, 1e-3, 1e-2)
#: Errors that matter to the robot, in the quantity's units: a tenth of the drive's 60 N limit
#: (a push planned with that margin still moves the object), and 2 cm for where a cup comes to
#: rest (half its height: the arm still sets it down without a drop that tips it).
TOLERANCE = {"push_force": 6.0, "rest_height": 0.02}
FLAG = "--continuous"


def tolerance(name: str, scale: float) -> float:
    """The tolerance of quantity ``name``: :data:`TOLERANCE`, else a tenth of its scale."""
    return TOLERANCE.get(name, 0.1 * scale)


def measuring(frames, name: str, dataset):
    """The frames that measure continuous affordance ``name``, and its column."""
    if frames.continuous is None:
        raise CapError(f"the dataset at {dataset} has no continuous affordance features ({', '.join(schema.CONTINUOUS_FEATURES)}): "
                       f"it was recorded by an older version; record it again with this version (`python -m cap_torch.sim record`)")
    names = list(frames.continuous_names)
    if name not in names:
        raise CapError(f"--continuous {name!r}: the dataset measures {names}; pick one of those")
    col = names.index(name)
    sel = frames.continuous_mask[:, col]
    if not sel.any():
        raise CapError(f"no frame of the dataset at {dataset} measures {name!r}; nothing to learn it from")
    return frames.subset(np.flatnonzero(sel)), col


def features(model, images) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per member of ``model``: its embedding ``(B, D)`` and category posterior ``(B, N)``, from one
    encoder pass (:func:`cap_torch.models.conditions.z_and_factors`)."""
    def both(member):
        def fn(pixels):
            z, (log_post, _) = conditions.z_and_factors(member, pixels)
            return z.flatten(1), log_post

        return member.batched(images, fn, 512)

    return [both(m) for m in members_of(model)]


def fit(feats, value: np.ndarray, censored: np.ndarray | None, scale: float, *, l2: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Each member's regression on its ``feats`` for ``value (S,)`` in units: ``weight (M, N, D)``,
    ``bias (M, N)``; ``censored (S,)`` None treats every value as exact (censoring ignored)."""
    # a cup's bottom a few micrometres below the floor is contact penetration, not a depth
    y, m, c = check_targets(np.clip(value / scale, 0.0, 1.0), None, censored)
    parts = [fit_regression(z, lp, y, m, c if censored is not None else None, l2=l2) for z, lp in feats]
    return torch.stack([w[:, 0] for w, _ in parts]), torch.stack([b[:, 0] for _, b in parts])


def fit_chosen(train_feats, y_tr, c_tr, val_feats, y_va, c_va, scale: float, *, censoring: bool = True):
    """:func:`fit` with the L2 weight of :data:`L2_GRID` that gives the lowest validation loss
    (eq. 87, the censored values one-sided unless ``censoring`` is False, then exact); 1e-3
    without validation frames. Returns ``(weight, bias, l2)``."""
    cens_tr = c_tr if censoring else None
    if val_feats is None or not len(y_va):
        return (*fit(train_feats, y_tr, cens_tr, scale, l2=1e-3), 1e-3)
    best = None
    for l2 in L2_GRID:
        w, b = fit(train_feats, y_tr, cens_tr, scale, l2=l2)
        res = y_va - predict(val_feats, w, b, scale)
        if censoring:
            res = np.where(c_va, np.maximum(res, 0.0), res)
        loss = float(np.mean(res ** 2))
        if best is None or loss < best[0]:
            best = (loss, w, b, l2)
    return best[1], best[2], best[3]


def predict(feats, weight: torch.Tensor, bias: torch.Tensor, scale: float) -> np.ndarray:
    """The pooled prediction ``(S,)`` in units from per-member ``feats`` (eq. 87's mixture)."""
    preds = [mixture_prediction(log_post=lp, values=regression_values(z, w[:, None], b[:, None]))[:, 0]
             for (z, lp), w, b in zip(feats, weight, bias)]
    return torch.stack(preds).mean(0).numpy().astype(np.float64) * scale


def figures(pred: np.ndarray, value: np.ndarray, censored: np.ndarray, tol: float) -> dict:
    """RMSE and share within ``tol`` on the uncensored values; on the censored ones the share
    predicted at least the bound minus ``tol`` (a robot told the value is near or past its limit).
    A figure with no frame to compute it on is None (JSON ``null``, ``-`` on the card)."""
    exact = ~censored
    err = pred[exact] - value[exact]
    return {"frames": int(exact.sum()), "censored_frames": int(censored.sum()),
            "rmse": float(np.sqrt(np.mean(err ** 2))) if exact.any() else None,
            "within": float(np.mean(np.abs(err) <= tol)) if exact.any() else None,
            "censored_above": float(np.mean(pred[censored] >= value[censored] - tol)) if censored.any() else None}


def _figure(v: float | None) -> str:
    return "-" if v is None else f"{v:.4g}"


def _part(frames, col: int):
    return frames.continuous[:, col].astype(np.float64), frames.continuous_censored[:, col].astype(bool)


def check(source: Source, spec: Spec) -> None:
    """Nothing to refuse before the frames are read: a continuous affordance fits any learner."""


def grow_continuous(model, frames, name: str, dataset, *, seed: int = 0):
    """``model``'s continuous affordances with ``name`` learned from ``frames``, and a record."""
    own, col = measuring(frames, name, dataset)
    train, val, test = split(own, seed)
    y_tr, c_tr = _part(train, col)
    scale = float(y_tr.max())
    if not scale > 0:
        raise CapError(f"every training value of {name!r} is {scale:g}: there is nothing to regress; record more objects")
    tol = tolerance(name, scale)
    feats = {p: features(model, part.images) for p, part in (("train", train), ("val", val), ("test", test)) if len(part)}
    weight, bias, l2 = fit_chosen(feats["train"], y_tr, c_tr, feats.get("val"), *_part(val, col), scale)
    unit = schema.CONTINUOUS_UNITS[schema.CONTINUOUS.index(name)] if name in schema.CONTINUOUS else ""
    test_fig = {}
    if "test" in feats:
        y_te, c_te = _part(test, col)
        test_fig["regression"] = figures(predict(feats["test"], weight, bias, scale), y_te, c_te, tol)
        mean = float(y_tr[~c_tr].mean()) if (~c_tr).any() else scale
        test_fig["training mean"] = figures(np.full(len(y_te), mean), y_te, c_te, tol)  # no appearance, no category
    record = {"kind": "continuous affordance", "name": name, "unit": unit, "scale": scale, "tolerance": tol, "l2": l2,
              "censored_training_frames": int(c_tr.sum()),
              "frames": {"measuring": len(own), "train": len(train), "val": len(val), "test": len(test),
                         "objects": int(len(np.unique(own.object_id)))}, "test": test_fig}
    heads = getattr(model, "continuous", None) or ContinuousAffordances.empty(model)
    return heads.with_quantity(name, unit, scale, weight, bias, record), record


def grow(source: Source, frames, spec: Spec) -> tuple[torch.nn.Module, dict]:
    """The source model, unchanged but for its continuous affordances: those it had and
    ``spec.name`` learned from ``frames`` (a copy: the source's model stays as it was read)."""
    heads, record = grow_continuous(source.model, frames, spec.name, spec.dataset, seed=spec.seed)
    model = copy.deepcopy(source.model)
    model.continuous = heads
    return model, record


def card_section(record: dict, index: int, source: Path, dataset: Path, seed: int) -> str:
    """The model card's section on a continuous affordance (Markdown)."""
    r, f, u = record, record["frames"], record["unit"]
    lines = [f"## Extension {index}: continuous affordance `{r['name']}` ({u})", "", command_line(FLAG, r["name"], source, dataset, seed),
             f"- Frames that measure it: {f['measuring']} frames of {f['objects']} objects, split by object into {f['train']} "
             f"training ({r['censored_training_frames']} censored) / {f['val']} validation / {f['test']} test frames",
             f"- Eq. 87 per category on the frozen embedding, censored values one-sided; scale {r['scale']:.4g} {u}, "
             f"L2 {r['l2']:g} (chosen on validation); stored in `continuous.json` / `continuous.safetensors`, "
             "not in the ONNX file",
             "", f"Test figures on held-out objects (tolerance {r['tolerance']:g} {u}):", "",
             f"| predictor | uncensored frames | RMSE ({u}) | within tolerance | censored frames | censored: predicted >= bound - tol |",
             "|---|---|---|---|---|---|"]
    for kind, t in r["test"].items():
        lines.append(f"| {kind} | {t['frames']} | {_figure(t['rmse'])} | {percent(t['within'])} | {t['censored_frames']} | "
                     f"{percent(t['censored_above'])} |")
    if not f["test"]:
        lines += ["", "No object was left for a test split: record more objects for test figures."]
    return "\n".join(lines) + "\n"


def summary(record: dict) -> str:
    """The command's one-line summary of a continuous affordance."""
    name, unit, tol, t = record["name"], record["unit"], record["tolerance"], record["test"].get("regression")
    if t and t["rmse"] is not None:
        return (f"continuous affordance {name!r} ({unit}): test RMSE {t['rmse']:.4g} {unit} on {t['frames']} "
                f"held-out frames, {percent(t['within'])} within {tol:g} {unit}")
    if t:
        return (f"continuous affordance {name!r} ({unit}) learned; every one of its {t['censored_frames']} held-out "
                f"frames is censored: {percent(t['censored_above'])} predicted at least the bound - {tol:g} {unit}")
    return f"continuous affordance {name!r} ({unit}) learned; no test objects were left"
