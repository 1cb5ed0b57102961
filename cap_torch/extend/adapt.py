"""Adapt a model's category appearance models to a changed appearance condition (section 8.2.3:
the same categories seen under other light, with faded colours, "in winter") from a few frames of
it that carry the category label, without forgetting the old condition.

    python -m cap_torch.extend runs/default/model --adapt winter --dataset datasets/winter --train-frames 50 --out runs/winter/model

The encoder stays frozen, so the new condition's frames land elsewhere in z, and possibly next
to the old condition's frames of another category; what changes is where each category's density
(eq. 49's p(z | c)) puts its mass and which of its parts a frame is scored by. Every category
gets one more mixture component for the condition,

    p'(z | c) = (1 - lam) p(z | c) + lam N(z; m_c, s_c^2),        lam = NEW_WEIGHT,

the old components keeping their means, variances and relative weights. A category with n_c of
the frames gets m_c = their mean embedding and s_c^2 their variance shrunk towards the old
components' mean variance as if seen on :data:`PRIOR_FRAMES` frames (a few frames cannot
estimate a D-dimensional variance); a category without frames gets its old mean moved by the
shift the other categories showed (their frames' mean minus their old mixture mean, weighted by
n_c) and its old variance. The feature-density out-of-distribution flag gets one Gaussian per
category with frames (their mean stage features; the shared covariance kept), which can only
raise a frame's score (the closest Gaussian counts), and the same Gaussians tell a frame's
condition, g_k(x): the category posterior becomes sum_k g_k(x) p_k(c | z), eq. 49 on each
condition's components alone (:mod:`cap_torch.models.conditions`), so lam only sets log p(z),
whose threshold moves down by log(1 - lam) (old frames' log p(z) falls by at most that).

What the old condition keeps: with g_new(x) the new condition's weight of a frame,
p'(c | x) = (1 - g_new) p(c | x) + g_new p_new(c | z), so the posterior moves by at most g_new(x)
in total variation and log p'(c | x) >= log p(c | x) + log(1 - g_new(x)): not at all where the
stage features are sure of the old condition, however likely the new components make its z. The
affordance heads are unchanged. On a pool every member is adapted the same way, each in its own z.

The command refuses, in one line and before any frame is read, a DP model (no mixtures), a model
already adapted to the condition (a second component for it would only halve the first one's
weight; adapt the folder it was adapted from instead), and a recording whose ``meta/info.json``
says it was recorded under another condition (``sim.appearance``); frames that another writer
recorded name no condition and are taken at the command's word.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from pathlib import Path

import numpy as np
import torch
from torch import nn

from cap_torch import metrics
from cap_torch.data import check_dataset_root, read_json
from cap_torch.errors import CapError
from cap_torch.extend.card import command_line, dataset_line, percent
from cap_torch.extend.source import Source, Spec, pooled_like, split
from cap_torch.models import ood
from cap_torch.models.calibration import fusion
from cap_torch.models.frames import frame_tensors

#: lam, the new condition's share of every category's mixture: the old condition's log p(z | c)
#: falls by at most log 2.
NEW_WEIGHT = 0.5
#: Frames' worth of weight given to the old components' variance when a category's new one is
#: estimated from its few frames (conjugate-style shrinkage).
PRIOR_FRAMES = 5.0
#: Frames of the new condition used by default.
DEFAULT_FRAMES = 50
FLAG = "--adapt"


def _old_moments(head) -> tuple[torch.Tensor, torch.Tensor]:
    """Per category the mixture's mean ``(N, D)`` and its components' weighted mean variance ``(N, D)``."""
    w = head.log_weight().exp()  # (N, M)
    mean = (w[..., None] * head.mean).sum(1)  # (N, D)
    var = (w[..., None] * (head.log_var.exp() + head.reg_covar)).sum(1)  # (N, D)
    return mean, var


@torch.no_grad()
def condition_components(head, z: torch.Tensor, labels: torch.Tensor, *, prior_frames: float = PRIOR_FRAMES) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The new condition's component of every category, from embeddings ``z (S, D)`` of its
    frames with categories ``labels (S,)``: ``(mean (N, D), log_var (N, D), counts (N,))``,
    ``log_var`` such that ``exp(log_var) + reg_covar`` is the variance (as the head stores it)."""
    n, d = head.n_categories, head.mean.shape[-1]
    old_mean, old_var = _old_moments(head)
    z = z.to(old_mean)
    counts = torch.bincount(labels, minlength=n).to(old_mean)  # (N,)
    sums = torch.zeros(n, d).to(old_mean).index_add_(0, labels, z)  # (N, D)
    squares = torch.zeros(n, d).to(old_mean).index_add_(0, labels, z.square())
    seen = counts > 0
    mean_c = sums / counts.clamp_min(1)[:, None]  # (N, D)
    var_c = (squares / counts.clamp_min(1)[:, None] - mean_c.square()).clamp_min(0)  # (N, D), biased
    shift = ((mean_c - old_mean) * counts[:, None]).sum(0) / counts.sum()  # (D,)
    mean = torch.where(seen[:, None], mean_c, old_mean + shift)
    k = counts[:, None]
    var = torch.where(seen[:, None], (k * var_c + prior_frames * old_var) / (k + prior_frames), old_var)
    log_var = (var - head.reg_covar).clamp_min(1e-12).log()
    return mean, log_var, counts


@torch.no_grad()
def add_condition(head, mean: torch.Tensor, log_var: torch.Tensor, *, weight: float = NEW_WEIGHT) -> None:
    """Append one component per category (``mean``, ``log_var`` ``(N, D)``) holding ``weight`` of
    its mixture; the old components share the rest in their old ratios."""
    if not 0.0 < weight < 1.0:
        raise CapError(f"weight={weight!r} must be in (0, 1)")
    old = head.log_weight() + math.log(1 - weight)  # (N, M)
    new = torch.full((head.n_categories, 1), math.log(weight)).to(old)
    head.mean = nn.Parameter(torch.cat([head.mean, mean[:, None].to(head.mean)], dim=1))  # (N, M + 1, D)
    head.log_var = nn.Parameter(torch.cat([head.log_var, log_var[:, None].to(head.log_var)], dim=1))
    head.weight_logit = nn.Parameter(torch.cat([old, new], dim=1))  # log-weights: log_softmax keeps them


@torch.no_grad()
def adapt_member(member, images, labels: torch.Tensor, *, weight: float = NEW_WEIGHT, prior_frames: float = PRIOR_FRAMES):
    """A copy of one model with its category mixtures, its condition gate and its
    out-of-distribution flag adapted to the frames ``images`` (uint8 ``(S, H, W, 3)``) of the new
    condition, categories ``labels (S,)``."""
    member = copy.deepcopy(member).eval()
    head, cfg = member.category_head, member.config
    z = member.embed(images)  # (S, D)
    mean, log_var, counts = condition_components(head, z, labels, prior_frames=prior_frames)
    m_old, r_old, k = head.mean.shape[1], member.ood_feature_mean.shape[0], cfg.conditions + 1
    add_condition(head, mean, log_var, weight=weight)
    member.ood_threshold.add_(math.log(1 - weight))  # old frames' log p(z) falls by at most this
    feats = member.batched(images, lambda px: ood.stage_features(member.encoder, px), 512)  # (S, F)
    seen = torch.nonzero(counts > 0).flatten()
    f_mean = torch.stack([feats[labels == c].mean(0) for c in seen.tolist()])  # (N', F)
    member.ood_feature_mean = torch.cat([member.ood_feature_mean, f_mean.to(member.ood_feature_mean)])
    if cfg.conditions == 1:
        comp, gauss = torch.ones(m_old, 1), torch.ones(r_old, 1)
    else:
        comp, gauss = member.component_condition.cpu(), member.gaussian_condition.cpu()
    new = torch.eye(k)[-1:]  # (1, K)
    comp = torch.cat([torch.nn.functional.pad(comp, (0, 1)), new])  # (M + 1, K)
    gauss = torch.cat([torch.nn.functional.pad(gauss, (0, 1)), new.expand(len(seen), k)])  # (R + N', K)
    chol = member.ood_feature_chol.double().cpu()
    whiten = torch.linalg.solve_triangular(chol, torch.eye(len(chol), dtype=chol.dtype), upper=False).float()  # (F, F)
    dev = member.ood_feature_mean.device
    for name, t in (("component_condition", comp), ("gaussian_condition", gauss), ("condition_whiten", whiten)):
        if name in member._buffers:
            setattr(member, name, t.to(dev))
        else:
            member.register_buffer(name, t.to(dev))
    member.config = dataclasses.replace(cfg, n_components=head.mean.shape[1], conditions=k,
                                        condition_gaussians=cfg.condition_gaussians + len(seen))
    return member.eval()


# -- the command's work: frames, the adapted model, figures for the card ---------------------------

def labelled_frames(frames, model, n: int, seed: int):
    """Up to ``n`` frames of ``frames`` labelled with one of the model's categories, drawn with
    ``seed``, and their model category indices ``(S,)``."""
    cat = frame_tensors(frames, model.config).category.numpy()  # (F,) model slot or -1
    idx = np.flatnonzero(cat >= 0)
    if not len(idx):
        raise CapError(f"none of the {len(frames)} frames carries a label of the model's categories "
                       f"({', '.join(model.config.categories)}); record with strong_fraction > 0")
    pick = np.sort(np.random.default_rng(seed).permutation(idx)[:n])
    return frames.subset(pick), torch.from_numpy(cat[pick]).long()


def adapt(source, frames, labels: torch.Tensor, *, weight: float = NEW_WEIGHT):
    """``source`` (:class:`~cap_torch.extend.source.Source`) adapted member by member; a pool stays a pool."""
    return pooled_like(source, [adapt_member(m, frames.images, labels, weight=weight) for m in source.members])


def condition_figures(model, frames, *, batch_size: int = 512) -> dict:
    """Frame group error (eq. 64 of the joint prediction, eq. 62), frame category error (the
    posterior's argmax against the true category), object group error (each episode fused,
    :func:`cap_torch.metrics.evaluate_tracks`) and the out-of-distribution flag rate of ``model``
    on ``frames`` (their truth), with the flag's margins for an AUROC."""
    if not len(frames):
        return {"frames": 0}
    data = frame_tensors(frames, model.config)
    log_post, logits = model.factors(data.images, batch_size=batch_size)
    ev = metrics.evaluate(log_post, logits, data.gt_affordance, data.gt_mask, true_category=data.gt_category,
                          n_categories=model.n_categories)
    objects = metrics.evaluate_tracks(log_post, logits, data.track.numpy(), data.gt_affordance, data.gt_mask, **fusion(model))
    margin = model.ood_margin(data.images, batch_size=batch_size).numpy()
    out = {"frames": len(frames), "group_error": ev.group_error, "object_group_error": objects.group_error,
           "flagged": float((margin < 0).mean()), "margin": margin}
    if model.has_categories:
        out["category_error"] = float((log_post.argmax(1) != data.gt_category).float().mean())
        out["log_p_z"] = float(model.log_p_z(data.images, batch_size=batch_size).mean())
    return out


def mean_log_likelihood(model, frames, labels: torch.Tensor) -> float:
    """Mean log p(z | c) of ``frames`` under their categories ``labels`` (mean over members)."""
    members = getattr(model, "members", [model])
    with torch.no_grad():
        vals = [m.category_head.log_p_z_given_c(m.embed(frames.images)).gather(1, labels[:, None]).mean() for m in members]
    return float(torch.stack(vals).mean())


def adapt_condition(source, frames, name: str, *, n_frames: int = DEFAULT_FRAMES, seed: int = 0):
    """The command's work: the source adapted to condition ``name`` from ``n_frames`` category-
    labelled frames of the training objects of ``frames`` (split by object with ``seed``), and a
    record for the model card with before/after figures on the held-out objects."""
    if n_frames < 1:
        raise CapError(f"--train-frames {n_frames} must be at least 1")
    train, _, test = split(frames, seed)
    test = test.subset(np.flatnonzero(test.labelled))  # the object in view: an outcome reached the frame
    used, labels = labelled_frames(train, source.model, n_frames, seed)
    adapted = adapt(source, used, labels)
    before, after = condition_figures(source.model, test), condition_figures(adapted, test)
    for f in (before, after):
        f.pop("margin", None)
    names = source.model.config.categories
    record = {
        "kind": "adaptation", "name": name, "learner": source.model.config.learner,
        "frames": {"used": len(used), "asked": n_frames, "train": len(train), "test": len(test),
                   "objects": int(len(np.unique(frames.object_id))),
                   "per_category": {names[c]: int((labels == c).sum()) for c in range(len(names))}},
        "weight": NEW_WEIGHT, "prior_frames": PRIOR_FRAMES,
        "likelihood": {"before": mean_log_likelihood(source.model, used, labels), "after": mean_log_likelihood(adapted, used, labels)},
        "test": {"before": before, "after": after},
    }
    return adapted, record


def check(source: Source, spec: Spec) -> None:
    """Refuse, before any frame is read, what cannot be adapted to condition ``spec.name``: a DP
    model, a model already adapted to it (a second component for one condition would only
    halve the first's weight), a recording that says it shows another condition."""
    if not source.model.has_categories:
        raise CapError("a DP model has no category mixtures to adapt; adapt a ca_full or ca_chain model")
    done = [(i, e) for i, e in enumerate(source.extensions, 1) if e.get("kind") == "adaptation" and e.get("name") == spec.name]
    if done:
        i, e = done[-1]
        raise CapError(f"{source.path} is already adapted to {spec.name!r} (extension {i}); to adapt it from other frames, run "
                       f"{FLAG} on {e.get('source', 'the folder it was adapted from')}, the folder it was adapted from, or name another condition")
    seen = recorded_appearance(spec.dataset)
    if seen is not None and seen != spec.name:
        raise CapError(f"{FLAG} {spec.name}: {spec.dataset} was recorded under the appearance condition {seen!r} (its meta/info.json), "
                       f"not {spec.name!r}; adapt from a recording of {spec.name!r} (`python -m cap_torch.sim record --appearance {spec.name} ...`)")


def recorded_appearance(dataset: str | Path) -> str | None:
    """The appearance condition ``dataset`` was recorded under, as the simulator wrote it into
    ``meta/info.json`` (``sim.appearance``; "default" for a recording made before the option);
    None for frames that another writer recorded, whose condition is the command's word."""
    root = check_dataset_root(dataset)
    info = read_json(root / "meta" / "info.json", "record the dataset again")
    own = info.get("cap_torch")
    config = own.get("config") if isinstance(own, dict) else None
    if not isinstance(config, dict):
        return None
    seen = config.get("appearance", "default")
    if not isinstance(seen, str) or not seen:
        raise CapError(f"{root / 'meta' / 'info.json'} names the appearance condition {seen!r}, not a condition's name; "
                       "the file is damaged, record the dataset again")
    return seen


def grow(source: Source, frames, spec: Spec) -> tuple[torch.nn.Module, dict]:
    """:func:`adapt_condition` as the command asks (after :func:`check`); the continuous
    affordances come along (the same categories on the same embedding)."""
    n = DEFAULT_FRAMES if spec.train_frames is None else spec.train_frames
    model, record = adapt_condition(source, frames, spec.name, n_frames=n, seed=spec.seed)
    record["appearance"] = recorded_appearance(spec.dataset)
    model.continuous = source.continuous
    return model, record


def card_section(record: dict, index: int, source: Path, dataset: Path, seed: int) -> str:
    """The model card's section on an adaptation (Markdown)."""
    r, f = record, record["frames"]
    per = ", ".join(f"{c} {k}" for c, k in f["per_category"].items())
    seen = r.get("appearance")
    told = (f"recorded under `{seen}` (its meta/info.json)" if seen else "the recording names no condition (not recorded by cap_torch.sim)")
    lines = [f"## Extension {index}: adaptation to the appearance condition `{r['name']}`", "",
             command_line(FLAG, r["name"], source, dataset, seed, f" --train-frames {f['asked']}"), dataset_line(dataset),
             f"- Frames: {f['used']} category-labelled frames of the training objects ({per}); the dataset's "
             f"{f['objects']} objects were split by object, {f['test']} test frames held out; {told}",
             f"- What changed: every category's mixture got one component for `{r['name']}` holding "
             f"{r['weight']:.0%} of its weight in log p(z) (the old components keep theirs in their old ratios); the feature-density "
             "out-of-distribution flag got one Gaussian per category with frames, and these Gaussians tell a frame's condition, "
             "whose own components categorise it; the encoder, the affordance heads and the continuous affordances are unchanged",
             f"- Mean log p(z | c) of those frames under their category: {r['likelihood']['before']:.1f} before, "
             f"{r['likelihood']['after']:.1f} after",
             "", f"Figures on the held-out objects of `{r['name']}`:", "",
             "| | frame group error | frame category error | object group error | flagged out of distribution |",
             "|---|---|---|---|---|"]
    for when, t in r["test"].items():
        if t.get("frames"):
            lines.append(f"| {when} | {percent(t['group_error'])} | {percent(t.get('category_error', math.nan))} | "
                         f"{percent(t['object_group_error'])} | {percent(t['flagged'])} |")
    if not f["test"]:
        lines += ["", "No object was left for a test split: record more objects for test figures."]
    return "\n".join(lines) + "\n"


def summary(record: dict) -> str:
    """The command's one-line summary of an adaptation."""
    b, a = record["test"]["before"], record["test"]["after"]
    if not b.get("frames"):
        return f"adapted to {record['name']!r} from {record['frames']['used']} frames (no held-out objects to score)"
    return (f"adapted to {record['name']!r} from {record['frames']['used']} frames; on {b['frames']} held-out frames: group error "
            f"{percent(b['group_error'])} -> {percent(a['group_error'])}, category error {percent(b['category_error'])} -> "
            f"{percent(a['category_error'])}, flagged {percent(b['flagged'])} -> {percent(a['flagged'])}")
