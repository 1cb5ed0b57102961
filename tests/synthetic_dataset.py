"""A toy cap_torch dataset for the tests: coloured blocks with Table 8's affordances, written
through :class:`cap_torch.data.DatasetWriter` as a real LeRobot dataset.

Each category has its own colour and stripe pattern and movable objects show two dark wheels:
cues that histograms of hue, saturation and edges can pick up.
"""

from __future__ import annotations

import numpy as np

from cap_torch import schema
from cap_torch.data import DatasetWriter
from cap_torch.schema import CATEGORIES

#: Table 8's six affordances per category; -1 is "yes or no" (drawn per object).
TABLE8 = np.array([
    [0, -1, 0, 0, 0, 1],  # box
    [0, 0, 0, 1, 1, 0],  # cabinet
    [0, -1, 0, 0, 0, 1],  # chair
    [0, 0, 0, -1, -1, -1],  # door
    [0, 0, 1, 1, 0, 0],  # shelf
    [0, 0, 1, 0, 0, 1],  # table
    [1, 0, 0, 0, 0, -1],  # ground
])
#: An RGB colour per category, and whether its pattern has horizontal/vertical stripes.
_COLOURS = np.array([[150, 100, 50], [90, 100, 140], [200, 40, 40], [230, 230, 210], [40, 160, 60],
                     [220, 200, 60], [110, 110, 110]])
_STRIPES = [(0, 0), (1, 0), (0, 1), (0, 1), (1, 0), (0, 0), (1, 1)]


def render_object(category: int, movable: bool, rng: np.random.Generator, size: int = 32) -> np.ndarray:
    """A toy camera image of one object: a coloured block with the category's stripe pattern on a
    noisy floor; movable objects show two dark wheels. (size, size, 3) uint8 RGB."""
    img = rng.normal(60.0, 8.0, size=(size, size, 3))
    h, w = rng.integers(size // 2, size - 4, size=2)
    top, left = rng.integers(0, size - h), rng.integers(0, size - w)
    colour = _COLOURS[category] + rng.normal(0.0, 12.0, size=3)
    img[top:top + h, left:left + w] = colour
    horizontal, vertical = _STRIPES[category]
    if horizontal:
        img[top:top + h:4, left:left + w] *= 0.5
    if vertical:
        img[top:top + h, left:left + w:4] *= 0.5
    if movable:
        r = max(size // 16, 1)
        for cx in (left + r, left + w - 2 * r):
            img[top + h - 2 * r:top + h, cx:cx + r + 1] = 15.0
    return np.clip(img, 0, 255).astype(np.uint8)


def record_synthetic_dataset(root, *, objects_per_category: int = 4, frames_per_object: int = 6, size: int = 32,
                             labelled_fraction: float = 0.5, seed: int = 0):
    """Write a small cap_torch dataset of :func:`render_object` images through
    ``cap_torch.data.DatasetWriter``: one episode per object, every affordance measured, the
    category given on a ``labelled_fraction`` of the episodes. Returns the dataset folder."""
    rng = np.random.default_rng(seed)
    writer = DatasetWriter(root, fps=4, image_size=size, overwrite=True)
    obj = 0
    for c in range(len(CATEGORIES)):
        for _ in range(objects_per_category):
            aff = TABLE8[c].astype(np.float32)
            mixed = aff < 0
            aff[mixed] = rng.random(mixed.sum()) < 0.6
            label = c if rng.random() < labelled_fraction else schema.UNKNOWN_CATEGORY
            frames = []
            for _ in range(frames_per_object):
                frames.append({
                    schema.IMAGE: render_object(c, bool(aff[1]), rng, size),
                    schema.STATE: np.zeros(6, np.float32), schema.ACTION: np.zeros(2, np.float32),
                    schema.AFFORDANCE: aff, schema.AFFORDANCE_MASK: np.ones(len(aff), bool),
                    schema.CATEGORY: np.array([label]), schema.GT_AFFORDANCE: aff, schema.GT_CATEGORY: np.array([c]),
                    schema.GT_OBJECT_ID: np.array([obj]),
                })
            writer.add_episode(frames)
            obj += 1
    return writer.finalize()
