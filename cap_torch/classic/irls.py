"""Weighted logistic regression by IRLS (section 5.2.3), batched over classifiers.

Each classifier b maximises its weighted, L2-penalised binomial log-likelihood (eq. 43)

    J_b(beta) = sum_n w_nb [y_nb z_nb - log(1 + exp(z_nb))] - l2/2 |w|^2 - l2_bias/2 b^2,
    z = [x, 1] . beta,

by Newton steps solved with Cholesky factors (no inverse), halving a step until J does not
decrease. In the CA-full model one batch holds every (category, affordance) pair: the weights
are the category posteriors q_{n,c} on the frames where affordance k is known (eq. 39).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
from scipy.special import expit

from cap_torch.classic.checks import ConvergenceWarning, warn


def with_intercept(X: np.ndarray) -> np.ndarray:
    """``[X, 1]``: (F, D) -> (F, D + 1)."""
    return np.concatenate([X, np.ones((X.shape[0], 1))], axis=1)


def _penalty(coef: np.ndarray, l2: float, l2_bias: float) -> np.ndarray:
    """Per-coefficient penalty weights; (B, D + 1) like ``coef``."""
    lam = np.full(coef.shape[-1], float(l2))
    lam[-1] = l2_bias
    return np.broadcast_to(lam, coef.shape)


def objective(*, Xb: np.ndarray, y: np.ndarray, w: np.ndarray, coef: np.ndarray, l2: float,
              l2_bias: float) -> np.ndarray:
    """J_b for every classifier: ``Xb`` (F, D+1), ``y``/``w`` (F, B), ``coef`` (B, D+1) -> (B,)."""
    z = Xb @ coef.T  # (F, B)
    ll = (w * (y * z - np.logaddexp(0.0, z))).sum(0)  # (B,) eq. 43
    return ll - 0.5 * (_penalty(coef, l2, l2_bias) * coef * coef).sum(1)


def _cholesky_solve(H: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Solve ``H_b d_b = g_b`` for symmetric positive definite ``H`` (B, P, P) by Cholesky."""
    out = np.empty_like(g)
    for b in range(H.shape[0]):
        h = H[b]
        jitter = 0.0
        for _ in range(8):
            try:
                factor = scipy.linalg.cho_factor(h + jitter * np.eye(h.shape[0]), lower=True, check_finite=False)
                break
            except np.linalg.LinAlgError:
                jitter = max(jitter * 100.0, 1e-10 * max(float(np.trace(h)), 1.0))
        else:  # pragma: no cover - H is PD up to jitter for any finite input
            out[b] = 0.0
            continue
        out[b] = scipy.linalg.cho_solve(factor, g[b], check_finite=False)
    return out


def newton_step(*, Xb: np.ndarray, y: np.ndarray, w: np.ndarray, coef: np.ndarray, l2: float,
                l2_bias: float) -> tuple[np.ndarray, np.ndarray]:
    """One safeguarded IRLS step for every classifier: ``(coef (B, D+1), J (B,))``.

    A classifier whose Newton step would lower J takes half the step, down to 2^-30; if that
    still fails it keeps its coefficients, so J never decreases.
    """
    lam = _penalty(coef, l2, l2_bias)  # (B, P)
    z = Xb @ coef.T  # (F, B)
    p = expit(z)  # (F, B)
    grad = (w * (y - p)).T @ Xb - lam * coef  # (B, P)
    s = w * p * (1.0 - p)  # (F, B) the IRLS weights
    H = np.matmul((Xb[:, None, :] * s[:, :, None]).transpose(1, 2, 0), Xb)  # (B, P, P)
    H[:, np.arange(H.shape[1]), np.arange(H.shape[1])] += lam
    delta = _cholesky_solve(H, grad)  # (B, P)
    j0 = objective(Xb=Xb, y=y, w=w, coef=coef, l2=l2, l2_bias=l2_bias)  # (B,)
    new, j_new = coef.copy(), j0.copy()
    todo = np.abs(delta).max(1) > 1e-13  # converged classifiers keep their coefficients
    t = 1.0
    for _ in range(31):
        if not todo.any():
            break
        cand = coef[todo] + t * delta[todo]
        jc = objective(Xb=Xb, y=y[:, todo], w=w[:, todo], coef=cand, l2=l2, l2_bias=l2_bias)
        ok = jc >= j0[todo]
        idx = np.flatnonzero(todo)[ok]
        new[idx], j_new[idx] = cand[ok], jc[ok]
        todo[idx] = False
        t *= 0.5
    return new, j_new


def irls(*, X: np.ndarray, y: np.ndarray, w: np.ndarray, coef=None, l2: float = 1.0, l2_bias: float = 0.0,
         max_iter: int = 50, tol: float = 1e-8, warn_convergence: bool = True) -> tuple[np.ndarray, int]:
    """Fit B weighted logistic regressions at once; returns ``(coef (B, D+1), n_iter)``.

    ``X`` (F, D); ``y`` and ``w`` (F, B) targets in [0, 1] and non-negative sample weights (a
    1-D ``y``/``w`` fits one classifier). ``coef`` (B, D+1) warm-starts the fit, intercept last.
    Stops when no coefficient moves more than ``tol``.
    """
    y = np.asarray(y, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    if y.ndim == 1:
        y = y[:, None]
    if w.ndim == 1:
        w = np.broadcast_to(w[:, None], y.shape)
    Xb = with_intercept(np.asarray(X, dtype=np.float64))
    coef = np.zeros((y.shape[1], Xb.shape[1])) if coef is None else np.array(coef, dtype=np.float64)
    it = 0
    for it in range(1, max_iter + 1):
        new, _ = newton_step(Xb=Xb, y=y, w=w, coef=coef, l2=l2, l2_bias=l2_bias)
        moved = float(np.abs(new - coef).max()) if new.size else 0.0
        coef = new
        if moved < tol:
            return coef, it
    if warn_convergence and max_iter > 0:
        warn(ConvergenceWarning, f"IRLS did not converge within {max_iter} Newton steps (tol={tol})")
    return coef, it


def decision(*, X: np.ndarray, coef: np.ndarray) -> np.ndarray:
    """Logits ``[x, 1] . coef`` for every classifier: (F, D) and (..., D+1) -> (F, ...)."""
    lead = coef.shape[:-1]
    flat = coef.reshape(-1, coef.shape[-1])
    return (with_intercept(X) @ flat.T).reshape((X.shape[0],) + lead)
