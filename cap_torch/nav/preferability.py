"""Preferability learned from a demonstration drive (section 3.4).

:class:`FeatureMap` is the ground-projected minimum-distance feature map: each cell keeps the
colour it was seen in from the closest range so far, with that range in a distance map.
:func:`demo_labels` marks cells within ``d_close`` of the demonstrated trajectory positive and
beyond ``d_far`` negative (between: ignored). :class:`ColourBayes` is the Bayes classifier on a
``bins**3`` RGB histogram that gives the continuous preferability of eq. 3.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from cap_torch.atomic import write_text_atomic
from cap_torch.errors import CapError
from cap_torch.nav.config import PreferenceConfig


class FeatureMap:
    """Minimum-distance colour map (ny, nx, 3) and its distance map (ny, nx); inf = never seen."""

    def __init__(self, shape, cell: float) -> None:
        self.shape, self.cell = tuple(shape), cell
        self.rgb = np.zeros((*self.shape, 3), np.uint8)
        self.dist = np.full(self.shape, np.inf, np.float32)

    def update(self, rgb: np.ndarray, points: np.ndarray, robot_xy, ground: float = 0.25) -> np.ndarray:
        """Project pixels ``rgb`` (H, W, 3) at world ``points`` (H, W, 3); returns changed flat cells.

        Only points within ``ground`` m of the ground plane are ground colour; a cell takes a
        pixel's colour when it is seen closer than before.
        """
        pts = points.reshape(-1, 3)
        col = rgb.reshape(-1, 3)
        ok = np.isfinite(pts[:, 0]) & (np.abs(pts[:, 2]) < ground)
        pts, col = pts[ok], col[ok]
        ny, nx = self.shape
        ix = np.floor(pts[:, 0] / self.cell).astype(np.int64)
        iy = np.floor(pts[:, 1] / self.cell).astype(np.int64)
        inb = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        ix, iy, pts, col = ix[inb], iy[inb], pts[inb], col[inb]
        d = np.hypot(pts[:, 0] - robot_xy[0], pts[:, 1] - robot_xy[1]).astype(np.float32)
        flat = iy * nx + ix
        if len(flat) == 0:
            return flat
        # nearest pixel per cell in this frame, then keep it only if closer than the map's
        order = np.lexsort((d, flat))
        flat, d, col = flat[order], d[order], col[order]
        first = np.r_[True, np.diff(flat) != 0]
        flat, d, col = flat[first], d[first], col[first]
        dmap = self.dist.reshape(-1)
        closer = d < dmap[flat]
        flat = flat[closer]
        dmap[flat] = d[closer]
        self.rgb.reshape(-1, 3)[flat] = col[closer]
        return flat

    @property
    def seen(self) -> np.ndarray:
        return np.isfinite(self.dist)


def demo_labels(fmap: FeatureMap, trajectories, cfg: PreferenceConfig) -> np.ndarray:
    """(ny, nx) int8: 1 within ``d_close`` of a trajectory, 0 beyond ``d_far``, -1 between or unseen."""
    trajs = [np.asarray(t, dtype=np.float64).reshape(-1, 2) for t in trajectories]
    trajs = [t for t in trajs if len(t)]
    if not trajs:
        raise CapError("the demonstration is empty: it has no trajectory points to label preferable ground from")
    ny, nx = fmap.shape
    on = np.zeros((ny, nx), bool)
    for t in trajs:
        # densify so consecutive poses leave no gap wider than a cell
        seg = np.linalg.norm(np.diff(t, axis=0), axis=1) if len(t) > 1 else np.zeros(0)
        n = np.maximum(1, np.ceil(seg / (fmap.cell / 2))).astype(int)
        pts = [t[:1]] + [np.linspace(a, b, k + 1)[1:] for a, b, k in zip(t[:-1], t[1:], n)]
        p = np.concatenate(pts)
        ij = np.floor(p / fmap.cell).astype(int)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < nx) & (ij[:, 1] >= 0) & (ij[:, 1] < ny)
        on[ij[ok, 1], ij[ok, 0]] = True
    if not on.any():
        raise CapError("the demonstration trajectory lies entirely outside the map")
    dist = ndimage.distance_transform_edt(~on) * fmap.cell
    lab = np.full((ny, nx), -1, np.int8)
    lab[dist <= cfg.d_close] = 1
    lab[dist > cfg.d_far] = 0
    lab[~fmap.seen] = -1
    return lab


def colour_bins(rgb: np.ndarray, bins: int) -> np.ndarray:
    """(...,) flat histogram bin of colours (..., 3) uint8."""
    q = (rgb.astype(np.int64) * bins) // 256
    return (q[..., 0] * bins + q[..., 1]) * bins + q[..., 2]


@dataclass
class ColourBayes:
    """Per-class RGB histogram counts (2, bins**3) and the settings of eq. 3."""

    counts: np.ndarray
    cfg: PreferenceConfig

    @classmethod
    def fit(cls, rgb: np.ndarray, labels: np.ndarray, cfg: PreferenceConfig) -> ColourBayes:
        """Count colours (N, 3) of labelled cells (N,) in {0, 1} (others ignored)."""
        b = colour_bins(rgb, cfg.bins)
        counts = np.zeros((2, cfg.bins**3))
        for a in (0, 1):
            counts[a] = np.bincount(b[labels == a], minlength=cfg.bins**3)
        if counts[1].sum() == 0 or counts[0].sum() == 0:
            raise CapError(
                f"the demonstration gave {int(counts[1].sum())} preferable and {int(counts[0].sum())} "
                "non-preferable cells; it needs both (drive longer, or through a wider field)"
            )
        return cls(counts, cfg)

    def likelihood(self) -> np.ndarray:
        """(2, bins**3) p(x | A) with additive smoothing."""
        a = self.cfg.alpha
        return (self.counts + a) / (self.counts.sum(1, keepdims=True) + a * self.counts.shape[1])

    def table(self) -> np.ndarray:
        """(bins**3,) p(A = 1 | x) of eq. 3 for every bin."""
        p = self.likelihood()
        return p[1] / (p[1] + p[0] * self.cfg.eta)  # eq. 3

    def predict(self, rgb: np.ndarray) -> np.ndarray:
        """Preferability in [0, 1] of colours (..., 3)."""
        return self.table()[colour_bins(rgb, self.cfg.bins)]

    def save(self, path: Path) -> Path:
        body = {"bins": self.cfg.bins, "counts": self.counts.astype(int).tolist()}
        return write_text_atomic(path, json.dumps(body))

    @classmethod
    def load(cls, path: Path, cfg: PreferenceConfig) -> ColourBayes:
        path = Path(path)
        if not path.is_file():
            raise CapError(f"no preferability model at {path}; create one with `python -m cap_torch.nav learn`")
        body = json.loads(path.read_text())
        if body.get("bins") != cfg.bins:
            raise CapError(f"{path} has {body.get('bins')} bins per channel, the config asks for {cfg.bins}")
        return cls(np.asarray(body["counts"], dtype=np.float64), cfg)


def learn_from_demo(frames, cfg: PreferenceConfig, shape, cell: float, cam_cfg) -> tuple[ColourBayes, FeatureMap, np.ndarray]:
    """Fit eq. 3 from demonstration episodes: each a list of (rgb, depth, pose) frames."""
    from cap_torch.nav.camera import backproject, pixel_rays

    episodes = [ep for ep in frames if len(ep)]
    if not episodes:
        raise CapError("the demonstration is empty: no frames to learn preferability from")
    fmap = FeatureMap(shape, cell)
    rays = pixel_rays(cam_cfg)
    trajs = []
    for ep in episodes:
        for rgb, depth, pose in ep:
            fmap.update(rgb, backproject(depth, pose, cam_cfg, rays), pose[:2])
        trajs.append(np.array([pose[:2] for _, _, pose in ep]))
    labels = demo_labels(fmap, trajs, cfg)
    m = labels >= 0
    model = ColourBayes.fit(fmap.rgb[m], labels[m], cfg)
    return model, fmap, labels
