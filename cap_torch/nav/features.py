"""Patch features for traversability (section 3.3.4): height histogram, Laws' texture, colour.

A frame is cut into ``patch x patch`` pixel patches. Each patch with enough depth returns gives
one observation of the ground cell under the median of its back-projected points: a 5-bin
histogram of point heights, an 8-bin histogram of which of eight Laws' masks responds most at
each pixel, and (optionally) a histogram of pixel chromaticity ``(R, G) / (R + G + B)`` on a
``CHROMA_BINS x CHROMA_BINS`` grid. Chromaticity drops brightness, so shading and texture grain
move a pixel little while a change of material moves it to other bins: two patches of different
colour get a chi-square distance near 2, not the few hundredths two mean colours would give.
Every part sums to one, so the chi-square distance of eq. 2 applies to each part.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import cv2
import numpy as np

from cap_torch.nav.config import LearnerConfig

_L5 = np.array([1, 4, 6, 4, 1], np.float32)
_E5 = np.array([-1, -2, 0, 2, 1], np.float32)
_S5 = np.array([-1, 0, 2, 0, -1], np.float32)
_R5 = np.array([1, -4, 6, -4, 1], np.float32)
# eight zero-mean masks (outer products of Laws' 1D vectors): edges, spots, ripples, both ways
LAWS = tuple(np.outer(a, b) for a, b in ((_L5, _E5), (_E5, _L5), (_L5, _S5), (_S5, _L5), (_E5, _E5),
                                          (_S5, _S5), (_L5, _R5), (_R5, _L5)))
CHROMA_BINS = 12
CHROMA_R, CHROMA_G = (0.15, 0.63), (0.20, 0.68)  # chromaticity ranges binned (outside: edge bins)
N_HEIGHT, N_TEXTURE, N_COLOUR = 5, 8, CHROMA_BINS * CHROMA_BINS


def parts(cfg: LearnerConfig) -> tuple[slice, ...]:
    """Slices of the feature vector: height, texture and (if used) colour."""
    out = [slice(0, N_HEIGHT), slice(N_HEIGHT, N_HEIGHT + N_TEXTURE)]
    if cfg.use_colour:
        out.append(slice(N_HEIGHT + N_TEXTURE, N_HEIGHT + N_TEXTURE + N_COLOUR))
    return tuple(out)


def dim(cfg: LearnerConfig) -> int:
    return N_HEIGHT + N_TEXTURE + (N_COLOUR if cfg.use_colour else 0)


def laws_argmax(gray: np.ndarray) -> np.ndarray:
    """(H, W) index of the Laws mask with the largest absolute response at each pixel."""
    resp = np.stack([np.abs(cv2.filter2D(gray, cv2.CV_32F, k, borderType=cv2.BORDER_REFLECT)) for k in LAWS])
    return resp.argmax(0)


def chroma_histogram(rgb: np.ndarray) -> np.ndarray:
    """(P, CHROMA_BINS**2) normalised histogram of pixel chromaticity of patches ``rgb`` (P, N, 3)."""
    s = np.maximum(rgb.sum(-1), 1.0)
    idx = []
    for ch, (lo, hi) in ((0, CHROMA_R), (1, CHROMA_G)):
        c = rgb[..., ch] / s
        idx.append(np.clip(((c - lo) / (hi - lo) * CHROMA_BINS).astype(np.int64), 0, CHROMA_BINS - 1))
    flat = idx[0] * CHROMA_BINS + idx[1]  # (P, N)
    P, N = flat.shape
    h = np.zeros((P, N_COLOUR), np.float32)
    np.add.at(h, (np.repeat(np.arange(P), N), flat.reshape(-1)), 1.0)
    return h / N


def height_histogram(z: np.ndarray, edges, valid: np.ndarray) -> np.ndarray:
    """(P, 5) normalised histogram of heights ``z`` (P, N) over ``valid`` (P, N) points."""
    b = np.searchsorted(np.asarray(edges), z)  # (P, N) bin 0..4
    onehot = (b[..., None] == np.arange(N_HEIGHT)) & valid[..., None]
    h = onehot.sum(1).astype(np.float32)
    return h / np.maximum(h.sum(1, keepdims=True), 1)


@dataclass
class PatchObservations:
    """Observations of one frame: a feature vector and a ground cell per usable patch."""

    features: np.ndarray  # (P, D) float32
    cells: np.ndarray  # (P,) int64 flat cell index iy * nx + ix
    range: np.ndarray  # (P,) float32 distance from the robot, m
    patch_index: np.ndarray  # (P,) which patch of the frame (row-major)


def patch_features(rgb: np.ndarray, points: np.ndarray, cfg: LearnerConfig, *, cell: float, shape,
                   robot_xy) -> PatchObservations:
    """Observations of the patches of ``rgb`` (H, W, 3) with world ``points`` (H, W, 3)."""
    H, W = rgb.shape[:2]
    p = cfg.patch
    ph, pw = H // p, W // p
    ny, nx = shape

    def tiles(a):  # (H, W, ...) -> (ph * pw, p * p, ...)
        a = a[: ph * p, : pw * p]
        rest = a.shape[2:]
        return a.reshape(ph, p, pw, p, *rest).swapaxes(1, 2).reshape(ph * pw, p * p, *rest)

    pts = tiles(points)  # (P, N, 3)
    valid = ~np.isnan(pts[..., 0])
    frac = valid.mean(1)
    gray = rgb.astype(np.float32).mean(2)
    tex = tiles(laws_argmax(gray))  # (P, N)
    col = tiles(rgb.astype(np.float32))  # (P, N, 3)
    with warnings.catch_warnings(), np.errstate(invalid="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)  # patches without depth: dropped below
        mx = np.nanmedian(np.where(valid, pts[..., 0], np.nan), 1)
        my = np.nanmedian(np.where(valid, pts[..., 1], np.nan), 1)
    ix, iy = np.floor(mx / cell), np.floor(my / cell)
    keep = (frac >= cfg.min_valid) & (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    keep &= np.isfinite(mx)
    k = np.flatnonzero(keep)
    z = np.where(valid[k], pts[k, :, 2], 0.0)
    feats = [height_histogram(z, cfg.height_edges, valid[k])]
    t = np.stack([(tex[k] == j).sum(1) for j in range(N_TEXTURE)], 1).astype(np.float32)
    feats.append(t / t.sum(1, keepdims=True))
    if cfg.use_colour:
        feats.append(chroma_histogram(col[k]))
    cells = (iy[k] * nx + ix[k]).astype(np.int64)
    rng = np.hypot(mx[k] - robot_xy[0], my[k] - robot_xy[1]).astype(np.float32)
    return PatchObservations(np.concatenate(feats, 1).astype(np.float32), cells, rng, k)
