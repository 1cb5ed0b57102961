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
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from cap_torch import inference
from cap_torch.errors import CapError
from cap_torch.extend.card import percent
from cap_torch.extend.folder import write

#: Train / validation / test fractions of the dataset's objects.
SPLIT = (0.6, 0.2, 0.2)
#: Eq. 68's clip; a category whose estimate is within it of 0 or 1 gets no classifier (6.6.4).
EPS = 0.05
KINDS = ("ca_chain", "ca_full")
ROW = "_row"  # a split's rows in the frames it was split from (split_rows)


@dataclass
class Source:
    """A model folder as read: the model, its members (itself for one fit) and metadata."""

    path: Path
    model: torch.nn.Module
    members: list
    meta: dict

    @property
    def pooled(self) -> bool:
        return self.model is not self.members[0]


def read_source(path: str | Path) -> Source:
    """The model in folder ``path`` (one fit or a pool), refusing what is not a model folder."""
    from cap_torch.models import load_pretrained
    from cap_torch.models.checkpoint import read_config
    from cap_torch.models.ensemble import ENSEMBLE_FILE

    path = Path(path)
    model = load_pretrained(path)  # a CapError naming the folder when it is not one
    if (path / ENSEMBLE_FILE).is_file():
        meta = json.loads((path / ENSEMBLE_FILE).read_text())
        members = list(model.members)
    else:
        meta = read_config(path)[1]
        members = [model]
    if not model.has_categories and model.config.dp_mode != "shared":
        raise CapError(f"{path} holds a DP model with one encoder per affordance; a new affordance needs one shared encoder "
                       f"(train it with dp_mode=shared)")
    return Source(path, model.eval(), members, meta)


def read_frames(dataset: str | Path, model):
    """The dataset's frames, refusing another image size than the model's."""
    from cap_torch.data import load_frames

    frames = load_frames(dataset)
    size = model.config.image_size
    if frames.image_size != (size, size):
        h, w = frames.image_size
        raise CapError(f"the frames of {dataset} are {w}x{h} but the model takes {size}x{size}; record the dataset at "
                       f"image_size={size}")
    return frames


def split(frames, seed: int):
    from cap_torch.data import split_by_object

    train, val, test = split_by_object(frames, SPLIT, seed=seed)
    if len(train) == 0:
        raise CapError(f"the {len(np.unique(frames.object_id))} object(s) left no training frames; record more objects")
    return train, val, test


def pooled_like(source: Source, members: list):
    """``members`` as the source was: the one model, or a pool with the source pool's
    temperatures and frame correlation (a new affordance's temperature is 1)."""
    if not source.pooled:
        return members[0]
    from cap_torch.models import CAPEnsemble

    old = source.model
    ens = CAPEnsemble(members)
    with torch.no_grad():
        ens.category_temperature.copy_(old.category_temperature)
        ens.affordance_temperature[: len(old.affordance_temperature)] = old.affordance_temperature
        ens.track_correlation.copy_(old.track_correlation)
        n, k = old.affordance_prior.shape  # new rows or columns keep the first member's own rates
        ens.affordance_prior.copy_(members[0].affordance_prior)
        ens.affordance_prior[:n, :k] = old.affordance_prior
        ens.affordance_correlation.copy_(old.affordance_correlation)
    return ens.eval()


def _figures(prob: np.ndarray, y: np.ndarray) -> dict:
    """Error of the likelier value and log loss of p(a = 1) ``(F,)`` against outcomes ``y``."""
    if len(y) == 0:
        return {"frames": 0, "error": math.nan, "nll": math.nan}
    p = np.clip(prob, 1e-6, 1 - 1e-6)
    return {"frames": int(len(y)), "error": float(((p > 0.5) != (y > 0.5)).mean()),
            "nll": float(-(y * np.log(p) + (1 - y) * np.log(1 - p)).mean())}


def _choose(val: dict[str, dict]) -> str:
    """The kind with the lower validation error, then log loss; CA-chain on a tie or no frames."""
    if len(val) == 1:
        return next(iter(val))
    kinds = [k for k in KINDS if k in val]
    if val["ca_chain"]["frames"] == 0:
        return kinds[0]
    return min(kinds, key=lambda k: (val[k]["error"], val[k]["nll"]))


# -- a new affordance ---------------------------------------------------------------------------

def _measuring(frames, name: str):
    names = list(frames.affordance_names)
    if name not in names:
        raise CapError(f"the dataset has no affordance {name!r} (it has {names}); record one that measures it")
    col = names.index(name)
    sel = frames.affordance_mask[:, col].astype(bool)
    if not sel.any():
        raise CapError(f"no frame of the dataset measures {name!r}; nothing to learn it from")
    return frames.subset(np.flatnonzero(sel)), col, sel


def embed_members(source: Source, frames) -> list[torch.Tensor]:
    """Each member's embeddings z ``(F, D)`` of every frame of ``frames``: the one encoder pass
    that every later step of :func:`grow_affordance` reuses (the encoder is frozen)."""
    return [m.embed(frames.images) for m in source.members]


def _factors_from_z(model, zs: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """``(log_post, logits)`` of ``model`` (one fit, or a pool with a z per member) from embeddings."""
    with torch.no_grad():
        if hasattr(model, "members"):
            parts = [m.factors_from_z(z) for m, z in zip(model.members, zs)]
            return model.pool(torch.stack([p[0] for p in parts]), torch.stack([p[1] for p in parts]))
        return model.factors_from_z(zs[0])


def _training_draw(train, n: int, seed: int, name: str):
    """``n`` frames of the training objects drawn at random (all of them for 0)."""
    if n == 0:
        return train
    if n > len(train):
        raise CapError(f"--train-frames {n}: the training objects have only {len(train)} frames that measure {name!r}; "
                       f"ask for at most {len(train)} or record more objects")
    return train.subset(np.sort(np.random.default_rng(seed).permutation(len(train))[:n]))


def grow_affordance(source: Source, frames, name: str, *, seed: int = 0, train_frames: int = 0,
                    embeddings: list[torch.Tensor] | None = None) -> tuple[torch.nn.Module, dict]:
    """The source model with affordance ``name`` learned from ``frames`` (the frames that measure
    it; of the training objects ``train_frames`` drawn at random, 0 = all), and a record of what
    was done for the model card. ``embeddings`` are :func:`embed_members` of ``frames`` when the
    caller has them (a learning curve reuses one pass for every draw).

    A DP model (one shared encoder, no category) learns it as one logistic classifier on z
    (eq. 43 with a single category: the frozen-encoder probe), the baseline the categorisation's
    answer is measured against.
    """
    from cap_torch.models.new_affordance import fit_logistic, learn_new_affordance

    if name in source.model.config.affordances:
        raise CapError(f"the model already predicts {name!r} ({list(source.model.config.affordances)})")
    if train_frames < 0:
        raise CapError(f"--train-frames {train_frames} must be >= 0 (0: every training frame)")
    measuring, col, rows = _measuring(frames, name)
    if embeddings is None:
        zs_all = embed_members(source, measuring)
    else:
        zs_all = [z[torch.from_numpy(np.flatnonzero(rows))] for z in embeddings]
    frames = measuring
    train, val, test = split_rows(frames, seed)
    train = _training_draw(train, train_frames, seed, name)

    def zs(part):
        return [z[torch.from_numpy(part.rows)] for z in zs_all]

    def y(part):
        return part.frames.affordance[:, col].astype(np.float64)

    kinds = KINDS if source.model.config.learner == "ca_full" else ("ca_chain",) if source.model.has_categories else ("probe",)
    k = source.model.config.n_affordances
    candidates, heads = {}, {}
    for kind in kinds:
        grown = []
        if kind == "probe":
            heads[kind] = []
            for member, z in zip(source.members, zs(train)):
                # eq. 43 with one category, on z standardised over the training frames (so that the
                # L2 penalty weighs every dimension alike), folded back into weights on z
                mu = z.mean(0)
                sd = z.std(0).clamp_min(1e-6) if len(z) > 1 else torch.ones(z.shape[1])
                w, b = fit_logistic((z - mu) / sd, torch.from_numpy(y(train)).float(), torch.ones(len(train)))
                w, b = w / sd, b - (w / sd) @ mu
                member = copy.deepcopy(member)
                member.add_affordance(name, bias=b.reshape(1), weight=w[None])
                grown.append(member.eval())
        else:
            heads[kind] = [learn_new_affordance(m, train.frames, name, eps=EPS, classifiers=kind == "ca_full", z=z)
                           for m, z in zip(source.members, zs(train))]
            for member, head in zip(source.members, heads[kind]):
                member = copy.deepcopy(member)
                head.merge_into(member)
                grown.append(member.eval())
        candidates[kind] = pooled_like(source, grown)

    def prob(model, part):
        return inference.marginal(*_factors_from_z(model, zs(part)))[:, k].numpy() if len(part) else np.zeros(0)  # eq. 60

    val_fig = {kind: _figures(prob(m, val), y(val)) for kind, m in candidates.items()}
    chosen = _choose(val_fig)
    test_fig = {kind: _figures(prob(m, test), y(test)) for kind, m in candidates.items()}
    rate = float(y(train).mean())
    test_fig["training rate"] = _figures(np.full(len(test), rate), y(test))  # no appearance, no category
    if chosen == "probe":
        p_c, with_classifier = {}, []
    else:
        head0 = heads[chosen][0]
        p_c = dict(zip(source.model.config.categories, np.mean([h.p.numpy() for h in heads[chosen]], 0).round(4).tolist()))
        with_classifier = [c for c, u in zip(source.model.config.categories, head0.classifier.tolist()) if u]
    record = {
        "kind": "new affordance", "name": name, "learner": chosen, "candidates": list(kinds),
        "frames": {"measuring": len(frames), "train": len(train), "val": len(val), "test": len(test),
                   "objects": int(len(np.unique(frames.object_id))), "train_draw": int(train_frames)},
        "p_given_category": p_c, "classifier_categories": with_classifier,
        "validation": val_fig, "test": test_fig,
    }
    return candidates[chosen], record


@dataclass
class Part:
    """Frames of a split and their rows in the frames they were split from."""

    frames: object
    rows: np.ndarray

    def __len__(self) -> int:
        return len(self.frames)

    def subset(self, idx) -> Part:
        return Part(self.frames.subset(idx), self.rows[idx])


def split_rows(frames, seed: int) -> tuple[Part, Part, Part]:
    """:func:`split` of ``frames``, each part with its rows in ``frames``."""
    from dataclasses import replace

    tagged = replace(frames, properties={**frames.properties, ROW: np.arange(len(frames))})
    parts = []
    for part in split(tagged, seed):
        props = dict(part.properties)
        rows = props.pop(ROW)
        parts.append(Part(replace(part, properties=props), rows))
    return tuple(parts)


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
    ap.add_argument("--frames", type=int, default=None, help="--adapt: category-labelled frames of the new condition to use (default 50)")
    ap.add_argument("--dataset", required=True, help="LeRobot dataset folder with frames that measure NAME (or are labelled NAME)")
    ap.add_argument("--out", required=True, help="the new model folder (must not exist)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the split of the dataset's objects (default 0)")
    ap.add_argument("--train-frames", type=int, default=0, metavar="N",
                    help="with --new-affordance: learn from N frames of the training objects drawn at random by --seed "
                         "(default 0: all of them), e.g. for a learning curve")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if out.exists() or out.is_symlink():
        raise CapError(f"--out {out} already exists; choose a new folder (the source model is never overwritten)")
    if args.train_frames and not args.new_affordance:
        raise CapError("--train-frames draws the frames of a new affordance; --new-category and --continuous learn from all "
                       "their frames")
    if args.frames is not None and not args.adapt:
        raise CapError("--frames goes with --adapt; drop it")
    if args.continuous:
        from cap_torch.extend.continuous import run

        return run(args.model, args.continuous, Path(args.dataset), out, args.seed)
    source = read_source(args.model)
    frames = read_frames(args.dataset, source.model)
    if args.adapt:
        from cap_torch.extend.adapt import DEFAULT_FRAMES, adapt_condition, report_line

        model, record = adapt_condition(source, frames, args.adapt, n_frames=DEFAULT_FRAMES if args.frames is None else args.frames, seed=args.seed)
    elif args.new_affordance:
        model, record = grow_affordance(source, frames, args.new_affordance, seed=args.seed, train_frames=args.train_frames)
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
