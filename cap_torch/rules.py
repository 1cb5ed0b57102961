"""Category rules and the objects that break them: errors per rule-breaking variant and by distance.

A category's *rule* is the majority value of each affordance over a reference set of frames of
that category (the training frames): boxes are movable, chairs are movable, tables support a
cup. A frame *breaks* the rule where its true affordance differs from it (a bolted box, a chair
without casters). A prediction made through the true category alone gets exactly those frames
wrong, so the rule-breaking objects are where a CA-full model's per-category appearance
classifiers (eq. 41) have to earn their keep over CA-chain's per-category constants (eq. 18).

A *variant* names what an object breaks: ``"box: not movable"``, or ``RULE`` for objects that
follow their category's rule. :func:`breakdown` scores one model's frame predictions and its
fused per-object predictions on every variant, and on distance bands of the camera to the
object (a cue one pixel wide at 2 m covers several at 0.7 m).

Everything here works on arrays: true categories and affordances per frame, predictions from
:mod:`cap_torch.inference`. Nothing depends on the simulator beyond the dataset contract of
:mod:`cap_torch.schema` (``observation.state`` holds the robot pose ``x, y, theta`` in a frame
whose origin is the target's near face).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: The variant of objects that follow their category's rule.
RULE = "follows the rule"
#: Forward offset of the front camera from the robot's centre (m): the chassis' half length less
#: the camera's 1 cm inset (cap_torch.sim.scene), so distances are the camera's.
CAMERA_OFFSET = 0.24
#: Upper edges of the distance bands (m) of :func:`breakdown`; the last band is open.
DISTANCE_BANDS: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0, 1.5)


def category_rule(gt_category, gt_affordance, gt_mask, n_categories: int | None = None) -> np.ndarray:
    """Each category's majority affordances: ``(N, K)`` bool from frames with true categories
    ``gt_category (F,)`` (``-1``: no category, skipped) and true affordances ``gt_affordance
    (F, K)`` known where ``gt_mask (F, K)``. A category or affordance without frames gets False."""
    cats = np.asarray(gt_category).astype(np.int64).ravel()
    y, known = np.asarray(gt_affordance, dtype=float), np.asarray(gt_mask, dtype=bool)
    n = int(n_categories if n_categories is not None else max(int(cats.max(initial=-1)) + 1, 1))
    rule = np.zeros((n, y.shape[1]), dtype=bool)
    for c in range(n):
        rows = cats == c
        for k in range(y.shape[1]):
            values = y[rows & known[:, k], k]
            rule[c, k] = bool(len(values)) and values.mean() > 0.5
    return rule


def breaks(rule: np.ndarray, gt_category, gt_affordance, gt_mask) -> np.ndarray:
    """``(F, K)`` bool: the known (frame, affordance) pairs whose true value differs from their
    category's ``rule`` (:func:`category_rule`); frames without a category break nothing."""
    cats = np.asarray(gt_category).astype(np.int64).ravel()
    y, known = np.asarray(gt_affordance) > 0.5, np.asarray(gt_mask, dtype=bool)
    has = cats >= 0
    out = np.zeros_like(known)
    out[has] = known[has] & (y[has] != rule[cats[has]])
    return out


def variants(rule: np.ndarray, gt_category, gt_affordance, gt_mask, category_names: Sequence[str],
             affordance_names: Sequence[str]) -> np.ndarray:
    """Each frame's variant name ``(F,)``: ``"<category>: not <affordance>"`` (or without "not"
    for a value above the rule), joined by ``", "`` when an object breaks several, else :data:`RULE`."""
    odd = breaks(rule, gt_category, gt_affordance, gt_mask)
    y = np.asarray(gt_affordance) > 0.5
    cats = np.asarray(gt_category).astype(np.int64).ravel()
    names = np.empty(len(cats), dtype=object)
    for i in range(len(cats)):
        parts = [("" if y[i, k] else "not ") + affordance_names[k] for k in np.flatnonzero(odd[i])]
        names[i] = f"{category_names[cats[i]]}: {', '.join(parts)}" if parts else RULE
    return names


def camera_distance(state) -> np.ndarray:
    """Distance (m) of the front camera to the target's near face, ``(F,)``, from the robot pose
    ``state (F, >=3)`` (``x, y, theta``; the near face at the origin)."""
    s = np.asarray(state, dtype=float)
    x = s[:, 0] + CAMERA_OFFSET * np.cos(s[:, 2])
    y = s[:, 1] + CAMERA_OFFSET * np.sin(s[:, 2])
    return np.hypot(x, y)


def band_names(bands: Sequence[float] = DISTANCE_BANDS) -> list[str]:
    """Labels of the distance bands: ``"< 0.25 m"``, ``"0.25-0.5 m"``, ..., ``">= 1.5 m"``."""
    edges = list(bands)
    return [f"< {edges[0]:g} m", *[f"{a:g}-{b:g} m" for a, b in zip(edges, edges[1:])], f">= {edges[-1]:g} m"]


def _wrong(pred: np.ndarray, truth: np.ndarray, known: np.ndarray) -> np.ndarray:
    """``(R,)`` bool: rows with any known affordance predicted wrong."""
    return ((pred != truth) & known).any(1)


def breakdown(frame_pred, truth, known, track, variant, *, fused_pred=None, fused_tracks=None, distance=None,
              exceptions=None, bands: Sequence[float] = DISTANCE_BANDS) -> dict:
    """Errors per variant and per distance band.

    ``frame_pred (F, K)`` bool: each frame's predicted affordance set (eq. 62's joint prediction);
    ``truth (F, K)``, ``known (F, K)``: its true affordances; ``track (F,)``: the object track of
    each frame; ``variant (F,)``: :func:`variants`. ``fused_pred (G, K)`` with ``fused_tracks (G,)``
    (ascending ids, as :func:`cap_torch.inference.fuse_tracks` returns them): one predicted set per
    object. ``distance (F,)``: :func:`camera_distance`; ``exceptions (F, K)``: :func:`breaks`, for
    the per-band share of rule-breaking pairs predicted wrong.

    Returns ``{"variants": {name: {"frames", "objects", "frame_error", "object_error"}},
    "distance": {band: {"frames", "frame_error", "exception_pairs", "exception_error"}}}``:
    the frame error is the share of the variant's frames whose set is wrong, the object error the
    share of its objects whose fused set is wrong (NaN without ``fused_pred``).
    """
    pred, y, m = np.asarray(frame_pred, dtype=bool), np.asarray(truth) > 0.5, np.asarray(known, dtype=bool)
    track, variant = np.asarray(track).astype(np.int64).ravel(), np.asarray(variant, dtype=object)
    wrong = _wrong(pred, y, m)  # (F,)
    obj_wrong, index = None, None
    if fused_pred is not None:
        ids = np.asarray(fused_tracks).astype(np.int64)
        index = np.searchsorted(ids, track)  # (F,) each frame's row of the fused predictions
        if (index >= len(ids)).any() or (ids[np.minimum(index, len(ids) - 1)] != track).any():
            raise ValueError("fused_tracks must hold every frame's track id, in ascending order")
        obj_wrong = _wrong(np.asarray(fused_pred, dtype=bool)[index], y, m)  # (F,) the frame's object's verdict
    out: dict = {"variants": {}, "distance": {}}
    for name in sorted(set(variant.tolist()), key=lambda v: (v != RULE, v)):
        rows = variant == name
        objects = np.unique(track[rows])
        row = {"frames": int(rows.sum()), "objects": int(len(objects)), "frame_error": float(wrong[rows].mean()),
               "object_error": float("nan")}
        if obj_wrong is not None:
            first = np.unique(index[rows], return_index=True)[1]  # one frame per object
            row["object_error"] = float(obj_wrong[rows][first].mean())
        out["variants"][name] = row
    if distance is not None:
        d = np.asarray(distance, dtype=float)
        band = np.searchsorted(np.asarray(bands, dtype=float), d, side="right")  # (F,) 0..len(bands)
        odd = np.asarray(exceptions, dtype=bool) if exceptions is not None else np.zeros_like(m)
        miss = (pred != y) & odd  # (F, K)
        for b, label in enumerate(band_names(bands)):
            rows = band == b
            pairs = int(odd[rows].sum())
            out["distance"][label] = {"frames": int(rows.sum()), "frame_error": float(wrong[rows].mean()) if rows.any() else float("nan"),
                                      "exception_pairs": pairs,
                                      "exception_error": float(miss[rows].sum() / pairs) if pairs else float("nan")}
    return out
