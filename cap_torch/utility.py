"""Category utility of a categorization with respect to a set of affordances (chapter VII).

A categorization is described by its category prior ``P`` (N,) (eq. 75) and, for every
attribute (affordance) k, the distribution of its values inside each category. Binary
attributes pass ``s`` = P(A^k = 1 | C) as an ``(N, K)`` matrix (eqs. 76-77); attributes with more
than two values pass ``dist`` = P(A^k = v | C) as ``(N, K, V)`` (unused values have probability 0).
Every function is keyword-only, accepts NumPy arrays or tensors, and is batched over leading
dimensions: ``prior (..., N)`` with ``s (..., N, K)`` gives one utility per batch entry.

The four utilities:

- :func:`base_utility` U_0 (eqs. 72, 79, 83): the predictiveness of the attribute marginals;
- :func:`model_utility` U_M (eqs. 71, 78, 82): predictiveness inside each category;
- :func:`gluck_utility` U_G = U_M - U_0 (eqs. 69-70, 80, 84), optionally divided by N;
- :func:`empirical_utility` U_D (eqs. 85-86): U_M of the categorization a model actually
  induces on data, from estimated parameters, from a confusion matrix, or from the data.

Utilities are sums over attributes; ``per_attribute=True`` returns the ``(..., K)`` terms instead.
"""

from __future__ import annotations

import numpy as np
import torch

from cap_torch.errors import CapError

_TOL = 1e-6


def _np(x, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise CapError(f"{name} must be numeric, got {x!r}") from None


def _check_prior(prior: np.ndarray) -> np.ndarray:
    if prior.ndim < 1:
        raise CapError(f"prior must have shape (..., N), got a scalar {prior!r}")
    total = prior.sum(-1)
    if (prior < -_TOL).any() or not np.allclose(total, 1.0, atol=1e-3):
        raise CapError(
            f"prior must be a probability vector (non-negative, summing to 1), got sums "
            f"{np.round(total, 4).tolist()}; normalise it first"
        )
    return prior


def _value_dist(s, dist, n_categories: int) -> np.ndarray:
    """Per-category value distribution ``(..., N, K, V)`` from ``s`` or ``dist``."""
    if (s is None) == (dist is None):
        raise CapError("pass exactly one of s (binary P(A=1|C), (N, K)) and dist (P(A=v|C), (N, K, V))")
    if s is not None:
        s = _np(s, "s")
        if s.ndim < 2:
            raise CapError(f"s must have shape (..., N, K), got {s.shape}")
        if (s < -_TOL).any() or (s > 1 + _TOL).any():
            raise CapError(f"s holds probabilities P(A=1|C) in [0, 1], got values in [{s.min()}, {s.max()}]")
        d = np.stack([1.0 - s, s], axis=-1)  # (..., N, K, 2)
    else:
        d = _np(dist, "dist")
        if d.ndim < 3:
            raise CapError(f"dist must have shape (..., N, K, V), got {d.shape}")
        if (d < -_TOL).any() or not np.allclose(d.sum(-1), 1.0, atol=1e-3):
            raise CapError("dist must hold one probability distribution over values per (category, attribute)")
    if d.shape[-3] != n_categories:
        raise CapError(f"prior has N={n_categories} categories but the attribute table has {d.shape[-3]}")
    return d


def _reduce(terms: np.ndarray, per_attribute: bool):
    out = terms if per_attribute else terms.sum(-1)
    return float(out) if np.ndim(out) == 0 else out


def _model_terms(p: np.ndarray, d: np.ndarray) -> np.ndarray:
    # eq. 78: S_k^T diag(P) S_k + (1 - S_k)^T diag(P) (1 - S_k), summed over every value (eq. 70)
    return np.einsum("...n,...nkv->...k", p, d**2)  # (..., K)


def _base_terms(p: np.ndarray, d: np.ndarray) -> np.ndarray:
    marg = np.einsum("...n,...nkv->...kv", p, d)  # (..., K, V), eq. 81
    return (marg**2).sum(-1)  # eq. 79: S_k^T P P^T S_k + (1 - S_k)^T P P^T (1 - S_k)


def base_utility(*, prior, s=None, dist=None, per_attribute: bool = False):
    """U_0(A) = sum_k sum_v p(A^k = v)^2 (eqs. 72, 79, 83); independent of the categorization."""
    p = _check_prior(_np(prior, "prior"))
    return _reduce(_base_terms(p, _value_dist(s, dist, p.shape[-1])), per_attribute)


def model_utility(*, prior, s=None, dist=None, per_attribute: bool = False):
    """U_M(C; A) = sum_k sum_n p(C_n) sum_v p(A^k = v | C_n)^2 (eqs. 71, 78, 82)."""
    p = _check_prior(_np(prior, "prior"))
    return _reduce(_model_terms(p, _value_dist(s, dist, p.shape[-1])), per_attribute)


def gluck_utility(*, prior, s=None, dist=None, average: bool = False, per_attribute: bool = False):
    """U_G(C; A) = U_M - U_0 (eqs. 69-70), via diag(P) - P P^T (eqs. 80, 84); never negative.

    ``average=True`` divides by the number of categories N (the averaged form of section 7.1.1).
    """
    p = _check_prior(_np(prior, "prior"))
    d = _value_dist(s, dist, p.shape[-1])
    gram = np.einsum("...n,nm->...nm", p, np.eye(p.shape[-1])) - p[..., :, None] * p[..., None, :]  # (..., N, N)
    terms = np.einsum("...nkv,...nm,...mkv->...k", d, gram, d)  # (..., K), eq. 80
    if average:
        terms = terms / p.shape[-1]
    return _reduce(terms, per_attribute)


def confusion_parameters(*, prior, confusion, s=None, dist=None) -> tuple[np.ndarray, np.ndarray]:
    """(P_hat, dist_hat) of the categorization seen through recognition confusion F (appendix F).

    ``confusion`` F (..., N, M) holds F[i, j] = p(C_hat_j | C_i) (rows are normalised here, so
    counts work too). P_hat = F^T P (eq. 95) and S_hat_k = diag(P_hat)^{-1} F^T diag(P) S_k
    (eq. 102). Returns ``P_hat (..., M)`` and ``dist_hat (..., M, K, V)``; a predicted category
    that no frame reaches gets the attribute marginals (it carries zero weight anyway).
    """
    p = _check_prior(_np(prior, "prior"))
    d = _value_dist(s, dist, p.shape[-1])
    f = _row_normalise(_np(confusion, "confusion"), p.shape[-1])
    p_hat = np.einsum("...n,...nm->...m", p, f)  # (..., M), eq. 95
    joint = np.einsum("...n,...nm,...nkv->...mkv", p, f, d)  # (..., M, K, V): p(C_hat, A^k = v)
    marg = np.einsum("...n,...nkv->...kv", p, d)[..., None, :, :]  # (..., 1, K, V)
    denom = p_hat[..., :, None, None]
    d_hat = np.where(denom > 0, joint / np.where(denom > 0, denom, 1.0), marg)  # eq. 102
    return p_hat, d_hat


def _row_normalise(f: np.ndarray, n: int) -> np.ndarray:
    if f.ndim < 2 or f.shape[-2] != n:
        raise CapError(f"confusion must have shape (..., N={n}, M), got {f.shape}")
    if (f < 0).any():
        raise CapError("confusion holds counts or probabilities p(C_hat | C); it has negative entries")
    rows = f.sum(-1, keepdims=True)
    if (rows <= 0).any():
        raise CapError(
            "every row of the confusion matrix needs some mass; a true category with no frames "
            "should be dropped from prior and confusion together"
        )
    return f / rows


def empirical_utility(
    *,
    prior=None,
    s=None,
    dist=None,
    confusion=None,
    posterior=None,
    labels=None,
    values=None,
    mask=None,
    n_categories: int | None = None,
    n_values: int | None = None,
    per_attribute: bool = False,
):
    """U_D: the model utility of the categorization a model induces on data (eqs. 85-86).

    Three ways to call it:

    - ``prior`` and ``s``/``dist`` estimated from data (P_hat, S_hat): eq. 85, the same matrix
      form as the model utility;
    - ``prior``, ``s``/``dist`` of the true categorization and ``confusion`` F: eq. 86,
      tr(S^T B S + (1-S)^T B (1-S)) with B = diag(P) F diag(F^T P)^{-1} F^T diag(P);
    - from data: ``posterior`` p(c | x_n) (F, N) or hard ``labels`` (F,), with ``values`` (F, K)
      and optionally ``mask`` (F, K); see :func:`estimate_parameters`.
    """
    from_data = posterior is not None or labels is not None
    if from_data:
        if prior is not None or s is not None or dist is not None or confusion is not None:
            raise CapError("pass either data (posterior/labels and values) or parameters (prior, s/dist), not both")
        if values is None:
            raise CapError("empirical utility from data needs the attribute values (values=(F, K))")
        p_k, d = estimate_parameters(
            posterior=posterior, labels=labels, values=values, mask=mask,
            n_categories=n_categories, n_values=n_values,
        )
        # each attribute's prior is estimated on the frames where it is known
        terms = np.einsum("kn,nkv->k", p_k, d**2)  # (K,), eq. 85
        return _reduce(terms, per_attribute)
    if prior is None:
        raise CapError("empirical_utility needs prior and s/dist, or posterior/labels and values")
    p = _check_prior(_np(prior, "prior"))
    d = _value_dist(s, dist, p.shape[-1])
    if confusion is None:
        return _reduce(_model_terms(p, d), per_attribute)  # eq. 85
    f = _row_normalise(_np(confusion, "confusion"), p.shape[-1])
    p_hat = np.einsum("...n,...nm->...m", p, f)  # (..., M), diag(F^T P)
    inv = np.where(p_hat > 0, 1.0 / np.where(p_hat > 0, p_hat, 1.0), 0.0)  # columns no frame reaches add nothing
    pf = p[..., :, None] * f  # (..., N, M): diag(P) F
    b = np.einsum("...nm,...m,...lm->...nl", pf, inv, pf)  # (..., N, N), eq. 86
    terms = np.einsum("...nkv,...nl,...lkv->...k", d, b, d)  # (..., K)
    return _reduce(terms, per_attribute)


def estimate_parameters(
    *,
    posterior=None,
    labels=None,
    values,
    mask=None,
    n_categories: int | None = None,
    n_values: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Category prior and value distributions estimated from data (eq. 67 without eq. 68's clamp).

    ``posterior`` (F, N) holds p(c | x_n) (or ``labels`` (F,) in 0..N-1 for a hard partition);
    ``values`` (F, K) holds attribute values in 0..V-1, with missing entries marked by
    ``mask`` (F, K) False or, without a mask, by a negative value. Returns ``prior_k (K, N)``,
    the category frequencies among the frames where attribute k is known, and ``dist (N, K, V)``
    with P_hat(A^k = v | c) = sum_{n in S_k} q_nc [a_n^k = v] / sum_{n in S_k} q_nc. A category
    with no mass on S_k gets the attribute's marginal.
    """
    if (posterior is None) == (labels is None):
        raise CapError("pass exactly one of posterior (F, N) and labels (F,)")
    vals = _np(values, "values")
    if vals.ndim == 1:
        vals = vals[:, None]
    if vals.ndim != 2:
        raise CapError(f"values must have shape (F, K), got {vals.shape}")
    known = vals >= 0 if mask is None else _np(mask, "mask").astype(bool) & (vals >= 0)
    if known.shape != vals.shape:
        raise CapError(f"mask {known.shape} must match values {vals.shape}")
    if posterior is not None:
        q = _np(posterior, "posterior")
        if q.ndim != 2 or q.shape[0] != vals.shape[0]:
            raise CapError(f"posterior must be (F={vals.shape[0]}, N), got {q.shape}")
        if (q < -_TOL).any() or not np.allclose(q.sum(1), 1.0, atol=1e-3):
            raise CapError("posterior rows must be probability distributions p(c | x_n); exponentiate log_post first")
    else:
        lab = np.asarray(_np(labels, "labels"), dtype=np.int64)
        if lab.shape != (vals.shape[0],):
            raise CapError(f"labels must be (F={vals.shape[0]},), got {lab.shape}")
        n = int(n_categories or (lab.max() + 1 if lab.size else 1))
        if lab.size and (lab.min() < 0 or lab.max() >= n):
            raise CapError(f"labels must lie in 0..{n - 1}, got values in [{lab.min()}, {lab.max()}]")
        q = np.eye(n)[lab]  # (F, N)
    if n_categories is not None and q.shape[1] != n_categories:
        raise CapError(f"n_categories={n_categories} but the posterior has {q.shape[1]} columns")
    iv = np.where(known, vals, 0).round().astype(np.int64)
    if not np.allclose(np.where(known, vals, 0), iv):
        raise CapError("attribute values must be integers 0..V-1 (soft outcomes are not supported here)")
    v = int(n_values or max(2, int(iv.max()) + 1 if iv.size else 2))
    if iv.max(initial=0) >= v:
        raise CapError(f"n_values={v} but values reach {int(iv.max())}")
    onehot = np.eye(v)[iv] * known[..., None]  # (F, K, V)
    joint = np.einsum("fn,fkv->nkv", q, onehot)  # (N, K, V)
    mass = joint.sum(-1, keepdims=True)  # (N, K, 1)
    n_known = known.sum(0)  # (K,)
    marg = onehot.sum(0) / np.maximum(n_known, 1)[:, None]  # (K, V)
    marg = np.where(n_known[:, None] > 0, marg, 1.0 / v)
    dist = np.where(mass > 0, joint / np.where(mass > 0, mass, 1.0), marg[None])
    prior_k = (mass[..., 0] / np.maximum(n_known, 1)).T  # (K, N)
    return prior_k, dist


def chain_error(*, prior, s=None, dist=None, per_attribute: bool = False):
    """E[eps] of predicting each attribute by its most likely value in the true category.

    The error of a CA-chain model with perfect category recognition, eq. 73's left side:
    sum_n p(C_n) (1 - max_v p(A^k = v | C_n)), averaged over attributes (eq. 74) unless
    ``per_attribute``. Claim 2: it never exceeds ``1 - model_utility(...) / K``.
    """
    p = _check_prior(_np(prior, "prior"))
    d = _value_dist(s, dist, p.shape[-1])
    terms = np.einsum("...n,...nk->...k", p, 1.0 - d.max(-1))  # (..., K), eq. 73
    out = terms if per_attribute else terms.mean(-1)
    return float(out) if np.ndim(out) == 0 else out


def chain_error_bound(*, prior, s=None, dist=None, per_attribute: bool = False):
    """1 - U_M(C; A) / K (eq. 74), or 1 - U_M(C; A^k) per attribute (eq. 73)."""
    terms = model_utility(prior=prior, s=s, dist=dist, per_attribute=True)
    out = 1.0 - np.asarray(terms) if per_attribute else 1.0 - np.asarray(terms).mean(-1)
    return float(out) if np.ndim(out) == 0 else out
