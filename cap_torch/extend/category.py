"""A new category (section 8.2.3): ``python -m cap_torch.extend MODEL --new-category NAME``.

The category is learned from the dataset's frames labelled with it (split by object, 60/20/20,
``--seed``): its mixture, its prior 1/(N+1), P(a^k | c) for every affordance and, on a CA-full
model, classifiers where its labels vary, chosen on validation as a new affordance's are, leaving
every other category's parameters as they were. A model adapted to appearance conditions keeps
them. Continuous affordances cannot come along: their regressions are per category, and the new
one has none, so a folder that holds them is refused.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import torch

from cap_torch import inference
from cap_torch.errors import CapError
from cap_torch.extend.card import (
    command_line,
    dataset_line,
    learner_summary,
    learner_table,
    no_test_line,
    percent,
)
from cap_torch.extend.source import CANDIDATES, EPS, Source, Spec, choose_learner, pooled_like, split

FLAG = "--new-category"


def check(source: Source, spec: Spec) -> None:
    """Refuse, before any frame is read, a model that cannot take category ``spec.name``."""
    refuse(source, spec.name)


def refuse(source: Source, name: str) -> None:
    model = source.model
    if not model.has_categories:
        raise CapError("a DP model has no categories to add to; use a ca_full or ca_chain model")
    if name in model.config.categories:
        raise CapError(f"the model already has a category {name!r} ({list(model.config.categories)})")
    heads = source.continuous
    if heads is not None:
        first = next((e["source"] for e in source.extensions if e.get("kind") == "continuous affordance" and "source" in e), None)
        where = f"add the category to {first}, the folder they were learned on, then" if first else "add the category to a folder without them, then"
        raise CapError(f"{FLAG} {name}: {source.path} holds continuous affordances ({', '.join(heads.names)}) whose regressions "
                       f"are per category, and {name!r} has none; {where} learn them again on the new folder with "
                       f"--continuous NAME (and repeat the extensions made since)")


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


def _candidates(source: Source, train, name: str) -> dict:
    """The grown model of each candidate learner (CA-chain and, on a CA-full model with outcomes
    of the model's affordances, CA-full) from the training frames ``train`` of the category."""
    model = source.model
    y, m = _model_affordances(train, model)
    kinds = CANDIDATES if model.config.learner == "ca_full" and m.any() else ("ca_chain",)
    candidates = {}
    for kind in kinds:
        grown = []
        for member in source.members:
            member = copy.deepcopy(member)
            member.add_category(train.images, name=name, affordance=y, affordance_mask=m, eps=EPS, classifiers=kind == "ca_full")
            grown.append(member.eval())
        candidates[kind] = pooled_like(source, grown)
    return candidates


def grow(source: Source, frames, spec: Spec) -> tuple[torch.nn.Module, dict]:
    """:func:`grow_category` as the command asks (after :func:`check`)."""
    return grow_category(source, frames, spec.name, seed=spec.seed)


def grow_category(source: Source, frames, name: str, *, seed: int = 0) -> tuple[torch.nn.Module, dict]:
    """The source model with category ``name`` learned from its labelled frames in ``frames``,
    and a record for the model card."""
    refuse(source, name)
    model = source.model
    own = _category_frames(frames, name)
    train, val, test = split(own, seed)
    need = model.config.n_components
    if len(train) < need:
        raise CapError(f"{len(train)} training frame(s) of {name!r} are too few for its {need} mixture components; record more")
    candidates = _candidates(source, train, name)
    val_fig = {kind: _category_figures(c, val) for kind, c in candidates.items()}
    for f in val_fig.values():
        if not math.isfinite(f["error"]):
            f["frames"] = 0  # no outcome to choose on
    chosen = choose_learner(val_fig)
    grown = candidates[chosen]
    grown.continuous = None  # refused by check when the source has any
    ood = {}
    if len(test):
        ood = {"before": float(model.out_of_distribution(test.images).float().mean()),
               "after": float(grown.out_of_distribution(test.images).float().mean())}
    record = {
        "kind": "new category", "name": name, "learner": chosen, "candidates": list(candidates),
        "frames": {"labelled": len(own), "train": len(train), "val": len(val), "test": len(test),
                   "objects": int(len(np.unique(own.object_id)))},
        "p_given_category": p_of_new(grown), "validation": val_fig,
        "test": {kind: _category_figures(c, test) for kind, c in candidates.items()},
        "old_categories_recognised": _old_categories_kept(model, grown, frames, name), "out_of_distribution_rate": ood,
    }
    return grown, record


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


def card_section(record: dict, index: int, source: Path, dataset: Path, seed: int) -> str:
    """The model card's section on a new category (Markdown)."""
    r, f = record, record["frames"]
    lines = [f"## Extension {index}: new category `{r['name']}`", "", command_line(FLAG, r["name"], source, dataset, seed),
             dataset_line(dataset),
             f"- Frames labelled `{r['name']}`: {f['labelled']} frames of {f['objects']} objects, split by object into "
             f"{f['train']} training / {f['val']} validation / {f['test']} test frames",
             "- The other categories' mixtures, priors (up to the renormalisation) and affordance heads are unchanged",
             f"- Kept: {r['learner']} heads (chosen on validation among {', '.join(r['candidates'])})",
             f"- P(a = 1 | {r['name']}) where constant: " + ", ".join(f"{a} {p:.2f}" for a, p in r["p_given_category"].items())]
    lines += learner_table(r, recognised=True)
    k, o = r["old_categories_recognised"], r["out_of_distribution_rate"]
    if k:
        lines += ["", f"Frames of the old categories in the dataset ({k['frames']}) recognised as their category: "
                  f"{percent(k['before'])} before, {percent(k['after'])} after."]
    if o:
        lines += [f"Test frames of `{r['name']}` flagged out of distribution: {percent(o['before'])} before, {percent(o['after'])} after."]
    return "\n".join(lines + no_test_line(r)) + "\n"


summary = learner_summary
