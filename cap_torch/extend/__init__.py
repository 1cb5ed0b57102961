"""Grow a trained model from the command line: a new affordance on its frozen categorisation
(section 6.6) or a new category (section 8.2.3), written as a new model folder.

    python -m cap_torch.extend runs/default/model --new-affordance magnetic --dataset datasets/magnetic --out runs/magnetic/model
    python -m cap_torch.extend runs/default/model --new-category robot --dataset datasets/robots --out runs/robot/model
    python -m cap_torch.extend runs/default/model --continuous push_force --dataset datasets/new_objects --out runs/force/model

The frames of ``--dataset`` are split by object into training, validation and test parts
(60/20/20, ``--seed``). A new affordance is learned from the frames that measure it by the two
steps of section 6.6.4, on each member of a pool: P(A | c) from posterior-weighted outcomes
(eqs. 67-68; the CA-chain answer), then a per-category logistic classifier on z where that
estimate is not near 0 or 1 (eqs. 39, 43; CA-full). Which of the two is kept is decided on the
validation frames (lower error, then lower log loss; CA-chain without validation frames, as
6.6.4 advises for scarce data); a ca_chain model takes the first step alone. The new
affordance gets a head of its own, so every old output is computed exactly as before.
A new category is learned from the frames labelled with it (its mixture, its prior 1/(N+1),
P(a^k | c) for every affordance and, on a CA-full model, classifiers where its labels vary,
chosen on validation the same way), leaving every other category's parameters as they were.

The new folder holds the model (a pool stays a pool), its ONNX export when the source had one,
the source's model card ``README.md`` with a section appended (what was learned, from which
dataset and how many frames, and the test figures on held-out objects) and the card's picture
``predictions.png`` when the source has one. It is written next to ``--out`` and renamed into
place, so a failure leaves nothing; ``--out`` must not exist.
"""

from __future__ import annotations

import argparse
import copy
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from cap_torch import inference
from cap_torch.errors import CapError
from cap_torch.extend.affordance import embed_members, factors_from_z, grow_affordance
from cap_torch.extend.card import percent
from cap_torch.extend.folder import write
from cap_torch.extend.source import (
    EPS,
    KINDS,
    SPLIT,
    Part,
    Source,
    _choose,
    pooled_like,
    read_frames,
    read_source,
    split,
    split_rows,
)

__all__ = ["EPS", "KINDS", "SPLIT", "Part", "Source", "embed_members", "factors_from_z", "grow_affordance", "grow_category",
           "main", "pooled_like", "read_frames", "read_source", "split", "split_rows"]

# -- a new category -----------------------------------------------------------------------------

def _category_frames(frames, name: str):
    names = list(frames.category_names)
    if name not in names:
        raise CapError(f"the dataset has no category {name!r} (it has {names}); record frames of it")
    sel = frames.category == names.index(name)
    if not sel.any():
        raise CapError(f"no frame of the dataset is labelled {name!r}; nothing to learn the category from")
    return frames.subset(np.flatnonzero(sel))


def _model_affordances(frames, model) -> tuple[np.ndarray, np.ndarray]:
    """The frames' outcomes ``(F, K)`` and mask of the model's affordances, matched by name."""
    names = list(frames.affordance_names)
    k = model.config.n_affordances
    y = np.zeros((len(frames), k), np.float32)
    m = np.zeros((len(frames), k), bool)
    for j, a in enumerate(model.config.affordances):
        if a in names:
            m[:, j] = frames.affordance_mask[:, names.index(a)]
            y[:, j] = np.where(m[:, j], frames.affordance[:, names.index(a)], 0.0)
    return y, m


def grow_category(source: Source, frames, name: str, *, seed: int = 0) -> tuple[torch.nn.Module, dict]:
    """The source model with category ``name`` learned from its labelled frames in ``frames``,
    and a record for the model card."""
    model = source.model
    if name in model.config.categories:
        raise CapError(f"the model already has a category {name!r} ({list(model.config.categories)})")
    own = _category_frames(frames, name)
    train, val, test = split(own, seed)
    need = model.config.n_components
    if len(train) < need:
        raise CapError(f"{len(train)} training frame(s) of {name!r} are too few for its {need} mixture components; record more")
    y, m = _model_affordances(train, model)
    kinds = KINDS if model.config.learner == "ca_full" and m.any() else ("ca_chain",)
    candidates = {}
    for kind in kinds:
        grown = []
        for member in source.members:
            member = copy.deepcopy(member)
            member.add_category(train.images, name=name, affordance=y, affordance_mask=m, eps=EPS, classifiers=kind == "ca_full")
            grown.append(member.eval())
        candidates[kind] = pooled_like(source, grown)

    val_fig = {kind: _category_figures(c, val) for kind, c in candidates.items()}
    for f in val_fig.values():
        if not math.isfinite(f["error"]):
            f["frames"] = 0  # no outcome to choose on
    chosen = _choose(val_fig)
    test_fig = {kind: _category_figures(c, test) for kind, c in candidates.items()}
    kept = _old_categories_kept(model, candidates[chosen], frames, name)
    ood = {}
    if len(test):
        ood = {"before": float(model.out_of_distribution(test.images).float().mean()),
               "after": float(candidates[chosen].out_of_distribution(test.images).float().mean())}
    record = {
        "kind": "new category", "name": name, "learner": chosen, "candidates": list(kinds),
        "frames": {"labelled": len(own), "train": len(train), "val": len(val), "test": len(test),
                   "objects": int(len(np.unique(own.object_id)))},
        "p_given_category": p_of_new(candidates[chosen]),
        "validation": val_fig, "test": test_fig, "old_categories_recognised": kept, "out_of_distribution_rate": ood,
    }
    return candidates[chosen], record


def _category_figures(model, part) -> dict:
    """Error and log loss of p(a | x) (eq. 60) on the frames ``part`` of the new category, and the
    share of them whose most likely category is the new one (the last)."""
    if not len(part):
        return {"frames": 0, "error": math.nan, "nll": math.nan, "recognised": math.nan}
    lp, lg = model.factors(part.images)
    py, pm = _model_affordances(part, model)
    p = np.clip(inference.marginal(lp, lg).numpy(), 1e-6, 1 - 1e-6)  # eq. 60
    err = ((p > 0.5) != (py > 0.5))[pm]
    nll = -(py * np.log(p) + (1 - py) * np.log(1 - p))[pm]
    return {"frames": int(len(part)), "error": float(err.mean()) if err.size else math.nan,
            "nll": float(nll.mean()) if nll.size else math.nan,
            "recognised": float((lp.argmax(1).numpy() == model.config.n_categories - 1).mean())}


def _old_categories_kept(before_model, after_model, frames, name: str) -> dict:
    """Of the labelled frames of the model's old categories, the share recognised before and after
    category ``name`` was added (empty when ``frames`` has none)."""
    others = frames.subset(np.flatnonzero((frames.category >= 0) & (frames.category != list(frames.category_names).index(name))))
    if not len(others):
        return {}
    old = list(before_model.config.categories)
    known = np.asarray([old.index(frames.category_names[c]) if frames.category_names[c] in old else -1 for c in others.category])
    if not (known >= 0).any():
        return {}
    before = before_model.factors(others.images)[0].argmax(1).numpy()
    after = after_model.factors(others.images)[0].argmax(1).numpy()
    return {"frames": int((known >= 0).sum()), "before": float((before == known)[known >= 0].mean()),
            "after": float((after == known)[known >= 0].mean())}


def p_of_new(model) -> dict[str, float]:
    """P(a^k = 1 | c) of the last category for the affordances whose head there is a constant
    (the same logit at two different z; the members' mean for a pool)."""
    members = getattr(model, "members", [model])
    d = model.config.embed_dim
    with torch.no_grad():
        at = [[m.factors_from_z(z)[1][0, -1] for z in (torch.zeros(1, d), torch.ones(1, d))] for m in members]  # (K,) each
    const = torch.stack([a == b for a, b in at]).all(0)
    p = torch.stack([torch.sigmoid(a) for a, _ in at]).mean(0)
    return {a: round(float(p[j]), 4) for j, a in enumerate(model.config.affordances) if const[j]}


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m cap_torch.extend", description=__doc__.split("\n\n")[0])
    ap.add_argument("model", help="model folder (one fit, or a pool's ensemble.json + members), e.g. runs/default/model")
    what = ap.add_mutually_exclusive_group(required=True)
    what.add_argument("--new-affordance", metavar="NAME", help="learn this affordance of the dataset on the frozen categorisation")
    what.add_argument("--new-category", metavar="NAME", help="add this category of the dataset, leaving the others untouched")
    what.add_argument("--continuous", metavar="NAME", help="learn this continuous affordance of the dataset (eq. 87; any learner)")
    what.add_argument("--adapt", metavar="NAME", help="adapt the categories' appearance to the dataset's condition NAME (e.g. winter)")
    ap.add_argument("--dataset", required=True, help="LeRobot dataset folder with frames that measure NAME (or are labelled NAME)")
    ap.add_argument("--out", required=True, help="the new model folder (must not exist)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the split of the dataset's objects (default 0)")
    ap.add_argument("--train-frames", type=int, default=None, metavar="N",
                    help="learn from N frames of the training objects drawn at random by --seed: with --new-affordance "
                         "(default: all of them; e.g. for a learning curve) or --adapt (category-labelled frames of the new "
                         "condition, default 50)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if out.exists() or out.is_symlink():
        raise CapError(f"--out {out} already exists; choose a new folder (the source model is never overwritten)")
    if args.train_frames is not None and not (args.new_affordance or args.adapt):
        raise CapError("--train-frames draws the frames of a new affordance or an adaptation; --new-category and --continuous "
                       "learn from all their frames")
    if args.continuous:
        from cap_torch.extend.continuous import run

        return run(args.model, args.continuous, Path(args.dataset), out, args.seed)
    source = read_source(args.model)
    frames = read_frames(args.dataset, source.model)
    if args.adapt:
        from cap_torch.extend.adapt import DEFAULT_FRAMES, adapt_condition, report_line

        model, record = adapt_condition(source, frames, args.adapt, n_frames=DEFAULT_FRAMES if args.train_frames is None else args.train_frames,
                                        seed=args.seed)
    elif args.new_affordance:
        model, record = grow_affordance(source, frames, args.new_affordance, seed=args.seed, train_frames=args.train_frames or 0)
    else:
        model, record = grow_category(source, frames, args.new_category, seed=args.seed)
    rng = np.random.default_rng(args.seed)
    write(source, model, record, out, Path(args.dataset), args.seed, frames.images[np.sort(rng.permutation(len(frames))[:32])])
    if args.adapt:
        print(report_line(record))
    else:
        kept = record["test"][record["learner"]]
        print(f"{record['kind']} {record['name']!r}: {record['learner']} kept; test error {percent(kept['error'])} on "
              f"{kept['frames']} held-out frames")
    print(f"model:      {out} (card: {out / 'README.md'})")
