"""Recorded frames in memory: :class:`Frames`, one row per frame as NumPy arrays, and
:func:`split_by_object`, which splits them into parts that share no object instance."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace

import numpy as np

from cap_torch import schema
from cap_torch.data.mapped import MappedImages
from cap_torch.errors import CapError


@dataclass
class Frames:
    """A set of recorded frames as NumPy arrays (F frames, K affordances).

    Experiment outcomes (``affordance``, ``affordance_mask``, ``category``) are what learners
    train on; ``gt_*`` fields are the simulator's truth and are for evaluation only.
    """

    images: np.ndarray | MappedImages  # (F, H, W, 3) uint8, in memory or read from a file on indexing
    state: np.ndarray  # (F, 6) float32
    action: np.ndarray  # (F, 2) float32
    affordance: np.ndarray  # (F, K) float32, UNKNOWN_AFFORDANCE where not measured
    affordance_mask: np.ndarray  # (F, K) bool
    category: np.ndarray  # (F,) int64, UNKNOWN_CATEGORY where not given
    gt_affordance: np.ndarray  # (F, K) float32 in {0, 1}
    gt_category: np.ndarray  # (F,) int64
    object_id: np.ndarray  # (F,) int64
    episode: np.ndarray  # (F,) int64
    properties: dict[str, np.ndarray] = field(default_factory=dict)  # gt.<name> -> (F, ...)
    # the optional continuous affordances (schema.CONTINUOUS_FEATURES); None in older recordings
    continuous: np.ndarray | None = None  # (F, C) float32 in continuous_units, 0 where not measured
    continuous_mask: np.ndarray | None = None  # (F, C) bool
    continuous_censored: np.ndarray | None = None  # (F, C) bool, the value is a lower bound
    continuous_names: tuple[str, ...] = ()
    affordance_names: tuple[str, ...] = schema.AFFORDANCES
    category_names: tuple[str, ...] = schema.CATEGORIES
    fps: float = 4.0

    def __post_init__(self) -> None:
        n = len(self.images)
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray) and len(v) != n:
                raise CapError(f"Frames.{f.name} has {len(v)} rows, images has {n}")
        for name, v in self.properties.items():
            if len(v) != n:
                raise CapError(f"Frames.properties[{name!r}] has {len(v)} rows, images has {n}")

    def __len__(self) -> int:
        return len(self.images)

    @property
    def image_size(self) -> tuple[int, int]:
        return tuple(self.images.shape[1:3])

    @property
    def labelled(self) -> np.ndarray:
        """(F,) bool: frames with at least one affordance outcome or a category label."""
        return self.affordance_mask.any(1) | (self.category >= 0)

    def subset(self, idx) -> Frames:
        """The frames selected by an index array or boolean mask (copies; mapped images stay
        on disk, :meth:`MappedImages.take`)."""
        idx = np.asarray(idx)
        arrays = {
            f.name: getattr(self, f.name)[idx]
            for f in fields(self)
            if isinstance(getattr(self, f.name), np.ndarray)
        }
        if isinstance(self.images, MappedImages):
            arrays["images"] = self.images.take(idx)
        props = {k: v[idx] for k, v in self.properties.items()}
        return replace(self, **arrays, properties=props)


def split_by_object(frames: Frames, fractions: Sequence[float], seed: int = 0) -> list[Frames]:
    """Split frames into parts of disjoint object instances, sized roughly by ``fractions``.

    Objects are shuffled within each true category and dealt out category by category, so each
    part keeps the category balance; the split depends only on ``seed`` and the object ids.
    """
    return [frames.subset(rows) for rows in object_split_rows(frames, fractions, seed)]


def object_split_rows(frames: Frames, fractions: Sequence[float], seed: int = 0) -> list[np.ndarray]:
    """The rows of ``frames`` in each part of :func:`split_by_object` (ascending index arrays)."""
    fr = np.asarray(fractions, dtype=float)
    if fr.ndim != 1 or len(fr) < 1 or (fr < 0).any() or not np.isclose(fr.sum(), 1.0):
        raise CapError(f"split fractions must be non-negative and sum to 1, got {list(fractions)}")
    rng = np.random.default_rng(seed)
    edges = np.cumsum(fr)[:-1]
    part_of_object: dict[int, int] = {}
    objects = np.unique(frames.object_id)
    obj_cat = {int(o): int(frames.gt_category[frames.object_id == o][0]) for o in objects}
    for c in sorted(set(obj_cat.values())):
        objs = np.array(sorted(o for o, oc in obj_cat.items() if oc == c))
        objs = objs[rng.permutation(len(objs))]
        # systematic sampling: one random offset per category keeps every part's share exact
        # in expectation, even for categories with a single object
        u = (np.arange(len(objs)) + rng.uniform()) / len(objs)
        for o, p in zip(objs, np.searchsorted(edges, u, side="right")):
            part_of_object[int(o)] = int(p)
    part = np.array([part_of_object[int(o)] for o in frames.object_id], dtype=int)
    return [np.flatnonzero(part == p) for p in range(len(fr))]
