"""Hand-crafted image features of section 6.1.2: colour and edge-pattern histograms, PCA-reduced.

- Hue-saturation histogram: ``hs_bins`` = 18 x 16 bins of OpenCV's HSV (hue 0-179, saturation
  0-255), normalised to sum 1, reduced by PCA to 10 dimensions.
- Edge-code histogram: Canny edges; each edge pixel codes its 4 neighbours as a 4-bit number
  (up = 1, right = 2, down = 4, left = 8; a neighbour outside the image is not an edge);
  code 0 (an isolated edge pixel) is discarded, leaving 15 bins (codes 1-15), normalised to
  sum 1 and reduced by PCA to 5 dimensions.

The two parts are concatenated to a 15-D vector. Both PCAs are fitted on training images only
(``fit``), then applied to any image (``transform``).
"""

from __future__ import annotations

import cv2
import numpy as np
from tqdm.auto import tqdm

from cap_torch.classic.config import ClassicConfig
from cap_torch.errors import CapError

N_EDGE_CODES = 15


def _check_images(images) -> np.ndarray:
    images = np.asarray(images)
    if images.ndim == 3 and images.shape[-1] == 3:
        images = images[None]
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise CapError(
            f"images must be uint8 RGB of shape (F, H, W, 3), got {images.dtype} {images.shape}; "
            "convert float images with (255 * img).round().astype(np.uint8)"
        )
    return images


def hs_histogram(images, bins: tuple[int, int] = (18, 16)) -> np.ndarray:
    """Normalised hue-saturation histograms of uint8 RGB images (F, H, W, 3) -> (F, bins[0] * bins[1]).

    Bin (i, j) covers hue [10 i, 10 (i + 1)) in OpenCV's 0-179 scale (for 18 bins) and
    saturation [16 j, 16 (j + 1)) (for 16 bins); the row-major flat index is ``i * bins[1] + j``.
    """
    images = _check_images(images)
    out = np.empty((images.shape[0], bins[0] * bins[1]))
    for i, img in enumerate(images):
        hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
        h = cv2.calcHist([hsv], [0, 1], None, list(bins), [0, 180, 0, 256]).ravel()
        out[i] = h / max(h.sum(), 1.0)
    return out


def edge_codes(edges: np.ndarray) -> np.ndarray:
    """4-neighbour codes of an edge map (H, W) bool: up=1, right=2, down=4, left=8; -1 off edges."""
    e = np.pad(np.asarray(edges, dtype=bool), 1)
    core = e[1:-1, 1:-1]
    code = (e[:-2, 1:-1] * 1 + e[1:-1, 2:] * 2 + e[2:, 1:-1] * 4 + e[1:-1, :-2] * 8).astype(np.int64)
    return np.where(core, code, -1)


def edge_code_histogram(images, low: float = 50.0, high: float = 150.0) -> np.ndarray:
    """Normalised histograms of the Canny edge codes 1-15 (code 0 dropped): (F, H, W, 3) -> (F, 15).

    An image without coded edge pixels gets an all-zero row.
    """
    images = _check_images(images)
    out = np.zeros((images.shape[0], N_EDGE_CODES))
    for i, img in enumerate(images):
        edges = cv2.Canny(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), low, high) > 0
        codes = edge_codes(edges)
        counts = np.bincount(codes[codes > 0], minlength=N_EDGE_CODES + 1)[1:]
        total = counts.sum()
        if total:
            out[i] = counts / total
    return out


class PCA:
    """Principal components by SVD of the centred training rows, with optional whitening."""

    def __init__(self, n_components: int, whiten: bool = True):
        self.n_components = n_components
        self.whiten = whiten

    def fit(self, Z: np.ndarray) -> PCA:
        Z = np.asarray(Z, dtype=np.float64)
        if Z.shape[0] < 2:
            raise CapError(f"PCA needs at least 2 training images, got {Z.shape[0]}")
        self.mean_ = Z.mean(0)
        _, s, vt = np.linalg.svd(Z - self.mean_, full_matrices=False)
        k = self.n_components
        # deterministic signs: the largest loading of each component is positive
        signs = np.sign(vt[np.arange(vt.shape[0]), np.abs(vt).argmax(1)])
        vt = vt * np.where(signs == 0, 1.0, signs)[:, None]
        comps = np.zeros((k, Z.shape[1]))
        kk = min(k, vt.shape[0])
        comps[:kk] = vt[:kk]
        var = np.zeros(k)
        var[:kk] = s[:kk] ** 2 / (Z.shape[0] - 1)
        self.components_ = comps  # (k, P)
        self.explained_variance_ = var  # (k,)
        return self

    def transform(self, Z: np.ndarray) -> np.ndarray:
        out = (np.asarray(Z, dtype=np.float64) - self.mean_) @ self.components_.T  # (F, k)
        if self.whiten:
            scale = np.sqrt(self.explained_variance_)
            out = np.where(scale > 1e-12, out / np.where(scale > 1e-12, scale, 1.0), 0.0)
        return out


class FeatureExtractor:
    """Images (F, H, W, 3) uint8 RGB -> 15-D features (F, hs_components + edge_components)."""

    def __init__(self, cfg: ClassicConfig | None = None, progress: bool = False):
        self.cfg = cfg or ClassicConfig()
        self.progress = progress

    def histograms(self, images) -> tuple[np.ndarray, np.ndarray]:
        """``(hs (F, 288), edge (F, 15))`` raw histograms, computed in chunks with progress."""
        images = _check_images(images)
        hs, edge = [], []
        chunk = 256
        starts = range(0, images.shape[0], chunk)
        for s in tqdm(starts, desc="features", unit="chunk", disable=not self.progress or len(starts) < 2):
            block = images[s:s + chunk]
            hs.append(hs_histogram(block, tuple(self.cfg.hs_bins)))
            edge.append(edge_code_histogram(block, self.cfg.canny_low, self.cfg.canny_high))
        return np.concatenate(hs), np.concatenate(edge)

    def fit(self, images) -> FeatureExtractor:
        hs, edge = self.histograms(images)
        self.hs_pca_ = PCA(self.cfg.hs_components, self.cfg.whiten).fit(hs)
        self.edge_pca_ = PCA(self.cfg.edge_components, self.cfg.whiten).fit(edge)
        return self

    def transform(self, images) -> np.ndarray:
        if not hasattr(self, "hs_pca_"):
            raise CapError("FeatureExtractor.transform called before fit; fit it on the training images first")
        hs, edge = self.histograms(images)
        return np.concatenate([self.hs_pca_.transform(hs), self.edge_pca_.transform(edge)], axis=1)

    def fit_transform(self, images) -> np.ndarray:
        hs, edge = self.histograms(images)
        self.hs_pca_ = PCA(self.cfg.hs_components, self.cfg.whiten).fit(hs)
        self.edge_pca_ = PCA(self.cfg.edge_components, self.cfg.whiten).fit(edge)
        return np.concatenate([self.hs_pca_.transform(hs), self.edge_pca_.transform(edge)], axis=1)
