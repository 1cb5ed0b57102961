"""Synthetic 15-D feature data with Table 3's category-affordance structure, for tests and benchmarks.

Each of the seven categories is a two-component Gaussian mixture; affordances follow Table 3
(traversable, movable, supportive), with boxes and chairs movable or not. Within those two
categories movability moves the features along a category-specific direction, so a
category-specific classifier (CA-full) can learn it while P(A|C) alone (CA-chain) cannot.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cap_torch.schema import CATEGORIES

#: Table 3's affordances per category (traversable, movable, supportive); -1 is "yes or no".
TABLE3 = np.array([
    [0, -1, 0],  # box
    [0, 0, 0],  # cabinet
    [0, -1, 0],  # chair
    [0, 0, 0],  # door
    [0, 0, 1],  # shelf
    [0, 0, 1],  # table
    [1, 0, 0],  # ground
])


@dataclass
class SyntheticData:
    """Features and labels; ``category`` is -1 on weakly labelled frames, ``true_category`` never."""

    X: np.ndarray  # (F, D)
    affordance: np.ndarray  # (F, K) 0/1, -1 where unknown
    mask: np.ndarray  # (F, K) bool
    category: np.ndarray  # (F,) int, -1 where not given
    true_category: np.ndarray  # (F,)
    true_affordance: np.ndarray  # (F, K)

    def subset(self, idx) -> SyntheticData:
        return SyntheticData(*(getattr(self, f)[idx] for f in self.__dataclass_fields__))


def make_category_data(n_per_category: int = 200, *, dim: int = 15, separation: float = 3.0,
                       movable_fraction: float = 0.7, labelled_fraction: float = 0.5,
                       labels_per_frame: int | None = None, seed: int = 0) -> SyntheticData:
    """``7 * n_per_category`` frames; ``labels_per_frame`` affordances known per frame (all by default)."""
    rng = np.random.default_rng(seed)
    n_cat, k = len(CATEGORIES), TABLE3.shape[1]
    centres = rng.normal(scale=separation, size=(n_cat, 2, dim))  # (N, 2, D)
    centres[:, 1] = centres[:, 0] + rng.normal(scale=0.5 * separation, size=(n_cat, dim))
    scales = np.exp(rng.normal(scale=0.2, size=(n_cat, 2, dim)))  # (N, 2, D)
    move_dir = rng.normal(size=(n_cat, dim))
    move_dir *= 1.5 * separation / np.linalg.norm(move_dir, axis=1, keepdims=True)
    cat = np.repeat(np.arange(n_cat), n_per_category)  # (F,)
    comp = rng.integers(0, 2, size=cat.shape[0])
    X = centres[cat, comp] + scales[cat, comp] * rng.normal(size=(cat.shape[0], dim))  # (F, D)
    aff = np.broadcast_to(TABLE3[cat], (cat.shape[0], k)).copy()  # (F, K)
    mixed = aff[:, 1] < 0
    movable = rng.random(cat.shape[0]) < movable_fraction
    aff[mixed, 1] = movable[mixed]
    X[mixed & movable] += move_dir[cat[mixed & movable]]
    mask = np.ones_like(aff, dtype=bool)
    if labels_per_frame is not None:
        mask[:] = False
        for i in range(cat.shape[0]):
            mask[i, rng.choice(k, size=labels_per_frame, replace=False)] = True
    labelled = rng.random(cat.shape[0]) < labelled_fraction
    observed_cat = np.where(labelled, cat, -1)
    perm = rng.permutation(cat.shape[0])
    return SyntheticData(X[perm], np.where(mask, aff, -1).astype(np.float64)[perm], mask[perm],
                         observed_cat[perm], cat[perm], aff[perm].astype(np.float64))

