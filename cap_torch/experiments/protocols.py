"""The chapter VI protocols, drawn from one recorded dataset.

Every protocol starts from the same split of the recording into disjoint *object instances*
(training objects and test objects, per seed). Training sets are drawn from the training objects
and keep only the labels the protocol allows: experiment outcomes (``affordance``) of the
protocol's affordances and a category label on a fixed fraction of the frames. Everything else
is hidden (outcome -1, mask False), so a learner cannot see a new affordance early. Test sets
keep every frame of the test objects; they are scored against the simulator's truth (``gt_*``).

Where the recording has fewer eligible frames than a protocol asks for, the task takes what there
is and says so in :attr:`Task.notes`; the report prints those notes.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from cap_torch import schema
from cap_torch.data import Frames, split_by_object
from cap_torch.errors import CapError


@dataclass
class Task:
    """One protocol instance: a training set, a test set and what was asked of them."""

    protocol: str
    seed: int
    affordances: tuple[str, ...]  # the columns the learners learn
    train: Frames  # labels as the protocol allows
    test: Frames  # test objects, all frames
    train_index: np.ndarray  # (F_train,) rows of the recording
    test_index: np.ndarray  # (F_test,)
    notes: list[str] = field(default_factory=list)

    @property
    def columns(self) -> np.ndarray:
        return columns(self.train, self.affordances)


def columns(frames: Frames, names) -> np.ndarray:
    """Indices of the named affordance columns of ``frames``."""
    missing = [n for n in names if n not in frames.affordance_names]
    if missing:
        raise CapError(f"the dataset has no affordance {missing}; it has {list(frames.affordance_names)}")
    return np.array([frames.affordance_names.index(n) for n in names], dtype=int)


def _with_index(frames: Frames) -> Frames:
    """Frames with a ``_row`` property recording each frame's row in the recording."""
    props = dict(frames.properties)
    props["_row"] = np.arange(len(frames))
    return replace(frames, properties=props)


def object_split(frames: Frames, test_fraction: float, seed: int) -> tuple[Frames, Frames]:
    """Training objects and test objects (disjoint instances, balanced per category)."""
    train, test = split_by_object(_with_index(frames), [1.0 - test_fraction, test_fraction], seed)
    if len(train) == 0 or len(test) == 0:
        raise CapError(
            f"splitting {len(np.unique(frames.object_id))} objects with test_fraction={test_fraction} "
            "left one side empty; record more objects (more episodes) or change test_fraction"
        )
    return train, test


def rows(frames: Frames) -> np.ndarray:
    return frames.properties["_row"] if "_row" in frames.properties else np.arange(len(frames))


def balanced_sample(
    frames: Frames, per_category: int, rng: np.random.Generator, score: np.ndarray, notes: list[str], what: str
) -> np.ndarray:
    """Up to ``per_category`` frames of each true category, highest ``score`` first (ties random).

    ``score`` ranks eligibility (e.g. how many of the wanted outcomes a frame has); frames with
    score 0 are never taken.
    """
    out = []
    for c in range(len(frames.category_names)):
        cand = np.flatnonzero((frames.gt_category == c) & (score > 0))
        if len(cand) == 0:
            if (frames.gt_category == c).any():
                notes.append(f"{what}: category {frames.category_names[c]} has no eligible frame")
            continue
        cand = cand[rng.permutation(len(cand))]
        cand = cand[np.argsort(-score[cand], kind="stable")]
        take = cand[:per_category]
        if len(take) < per_category:
            notes.append(f"{what}: {frames.category_names[c]} has {len(take)} eligible frames, "
                         f"{per_category} asked")
        out.append(take)
    return np.sort(np.concatenate(out)) if out else np.zeros(0, dtype=int)


def label_categories(frames: Frames, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """(F,) category labels kept on ``fraction`` of each category's frames, -1 elsewhere.

    The label is the recorded one where the recording has it, else the true category (what an
    annotator would give).
    """
    label = np.where(frames.category >= 0, frames.category, frames.gt_category)
    out = np.full(len(frames), schema.UNKNOWN_CATEGORY, dtype=np.int64)
    for c in np.unique(frames.gt_category):
        idx = np.flatnonzero(frames.gt_category == c)
        keep = rng.permutation(idx)[: int(round(fraction * len(idx)))]
        out[keep] = label[keep]
    return out


def relabel(frames: Frames, keep: np.ndarray, category: np.ndarray) -> Frames:
    """Frames whose outcomes survive only where ``keep`` (F, K) and with the given categories."""
    keep = keep & frames.affordance_mask
    return replace(
        frames,
        affordance=np.where(keep, frames.affordance, schema.UNKNOWN_AFFORDANCE).astype(np.float32),
        affordance_mask=keep,
        category=category.astype(np.int64),
    )


def test_set(test: Frames, max_frames: int, rng: np.random.Generator) -> Frames:
    """The test objects' labelled frames, balanced down to ``max_frames`` if that is set.

    Frames recorded far from any experiment carry no outcome and often show the object small
    or not at all; like the seed's test images, the test set holds the frames near the object.
    """
    test = test.subset(test.labelled)
    if max_frames <= 0 or len(test) <= max_frames:
        return test
    n_cat = max(len(np.unique(test.gt_category)), 1)
    idx = balanced_sample(test, int(np.ceil(max_frames / n_cat)), rng, np.ones(len(test)), [], "test")
    return test.subset(idx)


def _make(name, seed, affordances, train, test, notes) -> Task:
    return Task(name, seed, tuple(affordances), train, test, rows(train), rows(test), notes)


def large(pool: Frames, test: Frames, *, affordances, per_category: int, label_fraction: float, seed: int) -> Task:
    """Section 6.3: ``per_category`` frames per category with all ``affordances`` measured.

    Frames with every wanted outcome are taken first; if a category runs short, frames with
    fewer outcomes fill it (noted).
    """
    rng = np.random.default_rng([seed, 63])
    cols = columns(pool, affordances)
    notes: list[str] = []
    n_known = pool.affordance_mask[:, cols].sum(1)
    idx = balanced_sample(pool, per_category, rng, n_known, notes, "large")
    part = pool.subset(idx)
    full = part.affordance_mask[:, cols].all(1).mean() if len(part) else 0.0
    if full < 1.0:
        notes.append(f"large: {100 * full:.0f}% of the training frames have every outcome measured")
    keep = np.zeros_like(part.affordance_mask)
    keep[:, cols] = True
    return _make("large", seed, affordances, relabel(part, keep, label_categories(part, label_fraction, rng)), test, notes)


def small(pool: Frames, test: Frames, *, affordances, per_category: int, label_fraction: float, seed: int) -> Task:
    """Section 6.4: ``per_category`` frames per category, one outcome each, spread evenly."""
    rng = np.random.default_rng([seed, 64])
    cols = columns(pool, affordances)
    notes: list[str] = []
    idx = balanced_sample(pool, per_category, rng, pool.affordance_mask[:, cols].any(1).astype(float), notes, "small")
    part = pool.subset(idx)
    keep = np.zeros_like(part.affordance_mask)
    count = np.zeros(len(cols), dtype=int)
    for i in rng.permutation(len(part)):
        measured = np.flatnonzero(part.affordance_mask[i, cols])
        # the least-used measured affordance, so each gets about a third of the labels
        j = measured[np.argmin(count[measured] + rng.random(len(measured)) * 0.5)]
        keep[i, cols[j]] = True
        count[j] += 1
    task = _make("small", seed, affordances, relabel(part, keep, label_categories(part, label_fraction, rng)), test, notes)
    task.notes.append("small: outcomes per affordance " + ", ".join(f"{a}={n}" for a, n in zip(affordances, count)))
    return task


def unbalanced(
    pool: Frames, test: Frames, *, affordances, rare: str, rare_labels: int, per_category: int,
    label_fraction: float, seed: int,
) -> Task:
    """Section 6.7: as ``large`` but only ``rare_labels`` frames keep an outcome of ``rare``."""
    base = large(pool, test, affordances=affordances, per_category=per_category, label_fraction=label_fraction, seed=seed)
    rng = np.random.default_rng([seed, 67])
    r = columns(base.train, [rare])[0]
    has = np.flatnonzero(base.train.affordance_mask[:, r])
    keep = base.train.affordance_mask.copy()
    drop = rng.permutation(has)[rare_labels:]
    keep[drop, r] = False
    if len(has) < rare_labels:
        base.notes.append(f"unbalanced: only {len(has)} frames measure {rare}, {rare_labels} asked")
    train = relabel(base.train, keep, base.train.category)
    notes = [n.replace("large:", "unbalanced:") for n in base.notes]
    return _make("unbalanced", seed, affordances, train, test, notes)


@dataclass
class NewAffordanceDraws:
    """Section 6.6: for each new affordance, ``draws`` training sets of each size."""

    pool: Frames  # training objects, only the new affordances' outcomes kept
    test: Frames
    sets: dict[tuple[str, int, int], np.ndarray]  # (affordance, size, draw) -> rows of ``pool``
    notes: list[str] = field(default_factory=list)


def new_affordance_draws(pool: Frames, test: Frames, *, affordances, sizes, draws: int, seed: int) -> NewAffordanceDraws:
    """Random training sets among the training objects' frames with the affordance measured.

    Sizes larger than the number of such frames are skipped (noted). The sets are drawn
    independently of the learners, so every learner sees the same frames.
    """
    rng = np.random.default_rng([seed, 66])
    cols = columns(pool, affordances)
    keep = np.zeros_like(pool.affordance_mask)
    keep[:, cols] = True
    only_new = relabel(pool, keep, np.full(len(pool), schema.UNKNOWN_CATEGORY))
    sets: dict[tuple[str, int, int], np.ndarray] = {}
    notes: list[str] = []
    for name, col in zip(affordances, cols):
        avail = np.flatnonzero(only_new.affordance_mask[:, col])
        for size in sizes:
            if size > len(avail):
                notes.append(f"new_affordance: {name} has {len(avail)} measured frames; size {size} skipped")
                continue
            for d in range(draws):
                sets[(name, int(size), d)] = np.sort(rng.choice(avail, size=size, replace=False))
    return NewAffordanceDraws(only_new, test, sets, notes)


def new_set(pool: Frames, *, affordances, per_category: int, seed: int) -> Frames:
    """Section 7.1.4's large set for the new affordances' utility (frames with any of them)."""
    rng = np.random.default_rng([seed, 714])
    cols = columns(pool, affordances)
    idx = balanced_sample(pool, per_category, rng, pool.affordance_mask[:, cols].sum(1), [], "utility")
    part = pool.subset(idx)
    keep = np.zeros_like(part.affordance_mask)
    keep[:, cols] = True
    return relabel(part, keep, np.full(len(part), schema.UNKNOWN_CATEGORY))
