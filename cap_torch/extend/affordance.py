"""A new affordance on the frozen categorisation (section 6.6): ``python -m cap_torch.extend MODEL
--new-affordance NAME``.

The frames that measure it are split by object (60/20/20, ``--seed``), and it is learned on each
member of a pool by the two steps of section 6.6.4: P(A | c) from posterior-weighted outcomes
(eqs. 67-68; the CA-chain answer), then a per-category logistic classifier on z where that
estimate is not near 0 or 1 (eqs. 39, 43; CA-full). Which of the two is kept is decided on the
validation frames (lower error, then lower log loss; CA-chain without validation frames, as 6.6.4
advises for scarce data); a ca_chain model takes the first step alone, a DP model (one shared
encoder) one logistic classifier on its embedding. The new affordance gets a head of its own, so
every old output, the continuous affordances' included, is computed exactly as before.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from cap_torch import inference
from cap_torch.errors import CapError
from cap_torch.extend.card import command_line, dataset_line, learner_summary, learner_table, no_test_line
from cap_torch.extend.source import (
    CANDIDATES,
    EPS,
    Source,
    Spec,
    choose_learner,
    outcome_figures,
    pooled_like,
    split_rows,
)
from cap_torch.models import conditions
from cap_torch.models.new_affordance import fit_logistic, learn_new_affordance

FLAG = "--new-affordance"


def check(source: Source, spec: Spec) -> None:
    """Refuse, before any frame is read, a model that cannot take affordance ``spec.name``."""
    refuse(source, spec.name)


def refuse(source: Source, name: str) -> None:
    if getattr(source.model, "separate", False):
        raise CapError(f"{source.path} holds a DP model with one encoder per affordance; a new affordance needs one shared "
                       f"encoder (train it with dp_mode=shared)")
    if name in source.model.config.affordances:
        raise CapError(f"the model already predicts {name!r} ({list(source.model.config.affordances)})")


def grow(source: Source, frames, spec: Spec) -> tuple[torch.nn.Module, dict]:
    """:func:`grow_affordance` as the command asks; the grown folder keeps the continuous affordances."""
    model, record = grow_affordance(source, frames, spec.name, seed=spec.seed, train_frames=spec.train_frames or 0)
    model.continuous = source.continuous  # the same embedding and categories: still valid
    return model, record


def _measuring(frames, name: str):
    names = list(frames.affordance_names)
    if name not in names:
        raise CapError(f"the dataset has no affordance {name!r} (it has {names}); record one that measures it")
    col = names.index(name)
    sel = frames.affordance_mask[:, col].astype(bool)
    if not sel.any():
        raise CapError(f"no frame of the dataset measures {name!r}; nothing to learn it from")
    return frames.subset(np.flatnonzero(sel)), col, sel


@dataclass
class Embedded:
    """One member's embeddings z ``(F, D)`` of some frames and, for a model adapted to appearance
    conditions, their log condition weights ``(F, K)`` (:mod:`cap_torch.models.conditions`)."""

    z: torch.Tensor
    log_condition: torch.Tensor | None = None

    def __getitem__(self, rows) -> Embedded:
        return Embedded(self.z[rows], None if self.log_condition is None else self.log_condition[rows])

    def __len__(self) -> int:
        return len(self.z)


def embed_members(source: Source, frames) -> list[Embedded]:
    """Each member's embeddings of every frame of ``frames``: the one encoder pass that every
    later step of :func:`grow_affordance` reuses (the encoder is frozen)."""
    return [Embedded(*conditions.embed(m, frames.images)) for m in source.members]


def factors_from_z(model, zs: list[Embedded]) -> tuple[torch.Tensor, torch.Tensor]:
    """``(log_post, logits)`` of ``model`` (one fit, or a pool with embeddings per member), as
    ``model.factors`` gives them for the frames embedded."""
    with torch.no_grad():
        parts = [m.factors_from_z(e.z, log_condition=e.log_condition) for m, e in zip(getattr(model, "members", [model]), zs)]
        if hasattr(model, "members"):
            return model.pool(torch.stack([p[0] for p in parts]), torch.stack([p[1] for p in parts]))
        return parts[0]


def _training_draw(train, n: int, seed: int, name: str):
    """``n`` frames of the training objects drawn at random (all of them for 0)."""
    if n == 0:
        return train
    if n > len(train):
        raise CapError(f"--train-frames {n}: the training objects have only {len(train)} frames that measure {name!r}; "
                       f"ask for at most {len(train)} or record more objects")
    return train.subset(np.sort(np.random.default_rng(seed).permutation(len(train))[:n]))


def probe_member(member, z: torch.Tensor, y: torch.Tensor, name: str):
    """A copy of DP ``member`` with ``name`` as one logistic classifier on its embedding: eq. 43
    with one category, fitted on z standardised over the training frames (so that the L2 penalty
    weighs every dimension alike) and folded back into weights on z."""
    mu = z.mean(0)
    sd = z.std(0).clamp_min(1e-6) if len(z) > 1 else torch.ones(z.shape[1])
    w, b = fit_logistic((z - mu) / sd, y.float(), torch.ones(len(y)))
    w, b = w / sd, b - (w / sd) @ mu
    member = copy.deepcopy(member)
    member.add_affordance(name, bias=b.reshape(1), weight=w[None])
    return member.eval()


def _candidates(source: Source, train, name: str, zs: list[Embedded], y: torch.Tensor) -> tuple[dict, dict]:
    """The grown model of each candidate learner (CA-chain and CA-full, CA-chain alone, or the DP
    probe) and the CA learners' heads, from training frames ``train`` and their embeddings."""
    model = source.model
    kinds = CANDIDATES if model.config.learner == "ca_full" else ("ca_chain",) if model.has_categories else ("probe",)
    candidates, heads = {}, {}
    for kind in kinds:
        if kind == "probe":
            grown = [probe_member(m, e.z, y, name) for m, e in zip(source.members, zs)]
        else:
            heads[kind] = [learn_new_affordance(m, train.frames, name, eps=EPS, classifiers=kind == "ca_full", z=e.z,
                                                log_condition=e.log_condition) for m, e in zip(source.members, zs)]
            grown = []
            for member, head in zip(source.members, heads[kind]):
                member = copy.deepcopy(member)
                head.merge_into(member)
                grown.append(member.eval())
        candidates[kind] = pooled_like(source, grown)
    return candidates, heads


def grow_affordance(source: Source, frames, name: str, *, seed: int = 0, train_frames: int = 0,
                    embeddings: list[Embedded] | None = None) -> tuple[torch.nn.Module, dict]:
    """The source model with affordance ``name`` learned from ``frames`` (the frames that measure
    it; of the training objects ``train_frames`` drawn at random, 0 = all), and a record of what
    was done for the model card. ``embeddings`` are :func:`embed_members` of ``frames`` when the
    caller has them (a learning curve reuses one pass for every draw).

    A DP model (one shared encoder, no category) learns it as one logistic classifier on z
    (:func:`probe_member`), the baseline the categorisation's answer is measured against.
    """
    refuse(source, name)
    if train_frames < 0:
        raise CapError(f"--train-frames {train_frames} must be >= 0 (0: every training frame)")
    frames, col, rows = _measuring(frames, name)
    if embeddings is None:
        zs_all = embed_members(source, frames)
    else:
        zs_all = [z[torch.from_numpy(np.flatnonzero(rows))] for z in embeddings]
    train, val, test = split_rows(frames, seed)
    train = _training_draw(train, train_frames, seed, name)

    def zs(part):
        return [z[torch.from_numpy(part.rows)] for z in zs_all]

    def y(part):
        return part.frames.affordance[:, col].astype(np.float64)

    candidates, heads = _candidates(source, train, name, zs(train), torch.from_numpy(y(train)))
    k = source.model.config.n_affordances

    def prob(model, part):
        return inference.marginal(*factors_from_z(model, zs(part)))[:, k].numpy() if len(part) else np.zeros(0)  # eq. 60

    val_fig = {kind: outcome_figures(prob(m, val), y(val)) for kind, m in candidates.items()}
    chosen = choose_learner(val_fig)
    test_fig = {kind: outcome_figures(prob(m, test), y(test)) for kind, m in candidates.items()}
    test_fig["training rate"] = outcome_figures(np.full(len(test), float(y(train).mean())), y(test))  # no appearance, no category
    p_c, with_classifier = {}, []
    if chosen in heads:
        cats = source.model.config.categories
        p_c = dict(zip(cats, np.mean([h.p.numpy() for h in heads[chosen]], 0).round(4).tolist()))
        with_classifier = [c for c, u in zip(cats, heads[chosen][0].classifier.tolist()) if u]
    record = {
        "kind": "new affordance", "name": name, "learner": chosen, "candidates": list(candidates),
        "frames": {"measuring": len(frames), "train": len(train), "val": len(val), "test": len(test),
                   "objects": int(len(np.unique(frames.object_id))), "train_draw": int(train_frames)},
        "p_given_category": p_c, "classifier_categories": with_classifier,
        "validation": val_fig, "test": test_fig,
    }
    return candidates[chosen], record


def card_section(record: dict, index: int, source: Path, dataset: Path, seed: int) -> str:
    """The model card's section on a new affordance (Markdown)."""
    r, f = record, record["frames"]
    draw = f" --train-frames {f['train_draw']}" if f.get("train_draw") else ""
    lines = [f"## Extension {index}: new affordance `{r['name']}`", "", command_line(FLAG, r["name"], source, dataset, seed, draw),
             dataset_line(dataset),
             f"- Frames that measure `{r['name']}`: {f['measuring']} frames of {f['objects']} objects, split by object into "
             f"{f['train']} training / {f['val']} validation / {f['test']} test frames",
             "- Learned on the frozen categorisation (section 6.6): the encoder, the category mixtures and the "
             "other affordances are unchanged and predict exactly as before"]
    if f.get("train_draw"):
        lines += [f"- Learned from {f['train']} frames drawn at random from the training objects' frames"]
    if r["learner"] == "probe":
        lines += ["- Learned as one logistic classifier on the frozen encoder's embedding (a DP model has no categories)"]
    else:
        cls = ", ".join(r["classifier_categories"]) or "none"
        lines += [f"- Kept: {r['learner']} (chosen on validation among {', '.join(r['candidates'])}); categories with a classifier: {cls}",
                  "- P(" + r["name"] + " = 1 | c): " + ", ".join(f"{c} {p:.2f}" for c, p in r["p_given_category"].items())]
    return "\n".join(lines + learner_table(r) + no_test_line(r)) + "\n"


summary = learner_summary
