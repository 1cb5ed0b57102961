"""Named warnings of the classic pipeline and the validation of its training inputs."""

from __future__ import annotations

import warnings

import numpy as np

from cap_torch.errors import CapError


class ClassicWarning(UserWarning):
    """Base class of every warning the classic pipeline emits."""


class EmptyCategoryWarning(ClassicWarning):
    """A category has no labelled frame; its mixture starts from random frames instead."""


class SmallCategoryWarning(ClassicWarning):
    """A category has fewer labelled frames than mixture components."""


class DegenerateCovarianceWarning(ClassicWarning):
    """A variance fell to the numerical floor (a constant feature or a collapsed component)."""


class OneClassAffordanceWarning(ClassicWarning):
    """An affordance has no positive or no negative training example."""


class ConvergenceWarning(ClassicWarning):
    """An iterative fit stopped at ``max_iter`` before meeting its tolerance."""


def warn(category: type[ClassicWarning], message: str) -> None:
    warnings.warn(message, category, stacklevel=3)


def check_features(X, name: str = "X") -> np.ndarray:
    """``X`` as a float64 (F, D) array; NaN or infinite values raise :class:`CapError`."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[0] == 0 or X.shape[1] == 0:
        raise CapError(f"{name} must be a non-empty (frames, dims) array, got shape {X.shape}")
    bad = ~np.isfinite(X)
    if bad.any():
        rows = np.flatnonzero(bad.any(1))
        raise CapError(
            f"{name} has {rows.size} frame(s) with NaN or infinite features (first: frame {rows[0]}); "
            "drop those frames or impute their features before fitting"
        )
    return X


def check_targets(X: np.ndarray, affordance, mask, category, n_categories: int):
    """Validated ``(y (F, K) float64 in {0, 1}, mask (F, K) bool, category (F,) int64)``.

    Values of ``affordance`` outside ``mask`` are ignored (set to 0); inside it they must be 0/1.
    """
    f = X.shape[0]
    y = np.asarray(affordance, dtype=np.float64)
    if y.ndim == 1:
        y = y[:, None]
    m = np.ones_like(y, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    if m.ndim == 1:
        m = m[:, None]
    if y.shape[0] != f or m.shape != y.shape:
        raise CapError(f"affordance {y.shape} and mask {m.shape} must be ({f}, K) for X of {f} frames")
    known = y[m]
    if not np.isin(known, (0.0, 1.0)).all():
        bad = np.unique(known[~np.isin(known, (0.0, 1.0))])[:5]
        raise CapError(f"known affordance values must be 0 or 1, found {bad.tolist()}; mark unknown "
                       "ones False in the mask")
    y = np.where(m, y, 0.0)
    c = np.full(f, -1, dtype=np.int64) if category is None else np.asarray(category).astype(np.int64)
    if c.shape != (f,):
        raise CapError(f"category must have shape ({f},), got {c.shape}")
    bad_c = (c < -1) | (c >= n_categories)
    if bad_c.any():
        raise CapError(
            f"category labels must lie in 0..{n_categories - 1} or be -1 (unknown); found "
            f"{np.unique(c[bad_c])[:5].tolist()}; raise classic.n_categories or fix the labels"
        )
    if not m.any():
        raise CapError("no affordance value is known (mask is all False); nothing to learn from")
    for k in range(y.shape[1]):
        pos = int((y[:, k] * m[:, k]).sum())
        n = int(m[:, k].sum())
        if pos == 0 or pos == n:
            warn(OneClassAffordanceWarning,
                 f"affordance {k} has {pos} positive and {n - pos} negative training examples; "
                 "its classifiers can only predict one value")
    return y, m, c
