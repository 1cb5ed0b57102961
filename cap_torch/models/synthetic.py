"""Synthetic frames with the dataset contract's shape, for tests and benchmarks.

Each object is a coloured block whose hue and aspect ratio depend on its category; a dark band
at the bottom ("wheels", "a lock") marks the instances whose per-instance affordance differs
within the category (the Yes/No rows of the seed's table 8), so CA-full has something to learn
beyond the category. Affordance values follow table 8. This is not the simulator: it exists so
the models can be tested and timed without MuJoCo.
"""

from __future__ import annotations

import numpy as np

from cap_torch import schema
from cap_torch.data import Frames

# category -> (RGB colour, block width, block height) as fractions of the frame
_LOOK = {
    "box": ((0.75, 0.55, 0.30), 0.45, 0.40),
    "cabinet": ((0.55, 0.60, 0.65), 0.45, 0.80),
    "chair": ((0.70, 0.25, 0.25), 0.35, 0.60),
    "door": ((0.45, 0.30, 0.20), 0.35, 0.90),
    "shelf": ((0.30, 0.40, 0.70), 0.70, 0.75),
    "table": ((0.85, 0.85, 0.80), 0.80, 0.35),
    "ground": ((0.35, 0.55, 0.30), 1.00, 0.30),
}


def object_affordances(category: str, variant: bool) -> np.ndarray:
    """Table 8: the six affordances of an object; ``variant`` picks the Yes/No entries."""
    a = dict.fromkeys(schema.AFFORDANCES, 0.0)
    if category == "ground":
        a["traversable"] = 1.0
        a["flammable"] = float(variant)  # carpet vs marble
    if category in ("box", "chair"):
        a["movable"] = float(not variant)  # the marked ones are fixed
        a["flammable"] = 1.0
    if category in ("shelf", "table"):
        a["supportive"] = 1.0
    if category in ("cabinet", "shelf"):
        a["magnetic"] = 1.0
    if category == "cabinet":
        a["lockable"] = 1.0
    if category == "door":  # office door (variant) vs elevator door
        a["magnetic"] = float(not variant)
        a["lockable"] = float(variant)
        a["flammable"] = float(variant)
    if category == "table":
        a["flammable"] = 1.0
    return np.array([a[k] for k in schema.AFFORDANCES], dtype=np.float32)


def render(category: str, variant: bool, rng: np.random.Generator, size: int, tint: np.ndarray) -> np.ndarray:
    """One ``(size, size, 3)`` uint8 view of an object."""
    colour, w, h = _LOOK[category]
    img = np.empty((size, size, 3), dtype=np.float32)
    img[:] = 0.5 + 0.05 * rng.normal(size=3)
    y = np.arange(size)[:, None] / size
    x = np.arange(size)[None, :] / size
    cx = 0.5 + 0.08 * rng.normal()
    scale = 1.0 + 0.1 * rng.normal()
    wx, hy = min(1.0, w * scale) / 2, min(0.95, h * scale)
    block = (np.abs(x - cx) <= wx) & (y >= 1.0 - hy)
    img[block] = np.clip(np.asarray(colour) + tint, 0, 1)
    if variant:
        band = block & (y >= 1.0 - 0.18 * hy)
        img[band] *= 0.3
    img += 0.04 * rng.normal(size=img.shape)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def synthetic_frames(
    objects_per_category: int = 10,
    frames_per_object: int = 20,
    *,
    image_size: int = 64,
    label_fraction: float = 0.5,
    variant_fraction: float = 0.3,
    measured: tuple[str, ...] = schema.BASE_AFFORDANCES,
    seed: int = 0,
    categories: tuple[str, ...] = schema.CATEGORIES,
) -> Frames:
    """Frames of ``objects_per_category`` objects per category, ``frames_per_object`` views each.

    Affordances in ``measured`` are observed on every frame; a ``label_fraction`` of the frames
    (whole objects) also carry their category. One episode per object.
    """
    rng = np.random.default_rng(seed)
    rows = []
    obj = 0
    for c, name in enumerate(categories):
        for _ in range(objects_per_category):
            variant = bool(rng.uniform() < variant_fraction)
            tint = 0.08 * rng.normal(size=3)
            labelled = bool(rng.uniform() < label_fraction)
            aff = object_affordances(name, variant)
            for _ in range(frames_per_object):
                rows.append((render(name, variant, rng, image_size, tint), c, obj, aff, labelled))
            obj += 1
    f = len(rows)
    mask_row = np.array([a in measured for a in schema.AFFORDANCES])
    gt = np.stack([r[3] for r in rows])
    mask = np.tile(mask_row, (f, 1))
    cat = np.array([r[1] for r in rows], dtype=np.int64)
    return Frames(
        images=np.stack([r[0] for r in rows]),
        state=np.zeros((f, 6), np.float32),
        action=np.zeros((f, 2), np.float32),
        affordance=np.where(mask, gt, schema.UNKNOWN_AFFORDANCE).astype(np.float32),
        affordance_mask=mask,
        category=np.where([r[4] for r in rows], cat, schema.UNKNOWN_CATEGORY).astype(np.int64),
        gt_affordance=gt,
        gt_category=cat,
        object_id=np.array([r[2] for r in rows], dtype=np.int64),
        episode=np.array([r[2] for r in rows], dtype=np.int64),
        affordance_names=schema.AFFORDANCES,
        category_names=tuple(categories),
    )
