"""Fast log-sum-exp and softmax over one axis (scipy's versions carry a large per-call overhead)."""

from __future__ import annotations

import numpy as np


def logsumexp(a: np.ndarray, axis: int = -1, keepdims: bool = False) -> np.ndarray:
    """log sum exp(a) along ``axis``; rows that are all -inf give -inf (no warning, no NaN)."""
    a = np.asarray(a, dtype=np.float64)
    m = a.max(axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        out = np.log(np.exp(a - m).sum(axis=axis, keepdims=True)) + m
    return out if keepdims else np.squeeze(out, axis=axis)


def softmax(a: np.ndarray, axis: int = -1) -> np.ndarray:
    """exp(a - logsumexp(a)) along ``axis``."""
    return np.exp(a - logsumexp(a, axis=axis, keepdims=True))
