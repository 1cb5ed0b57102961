"""Subset gradient ascent on the conditional likelihood of the category mixtures (section 5.3.1).

The category model p(c | x) = p(c) p(x | c) / sum_c' p(c') p(x | c') (eq. 49) is trained on

- the GEM M-step objective Q_phi = sum_n sum_c q_nc log p(c | x_n) with fixed posteriors q
  (eq. 47; algorithms C3, C4, F3, F4, and the DP mixtures with one-hot q), or
- the CLL itself, sum_n log sum_c h_nc p(c | x_n) with fixed affordance terms
  h_nc = p(a_n | c) (eq. 52; algorithm C5).

Algorithm 2 updates one category at a time: the parameter subset is that category's mixture
plus all the priors (which must stay normalised). Each update follows the gradient, scaled by
the category's posterior mass so that one unit step is about the size of an EM step, and
halves the step until the objective rises by Armijo's rule; a failed search keeps the old
parameters, so the objective never decreases.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cap_torch.classic.gmm import Mixture, category_log_density
from cap_torch.classic.logspace import logsumexp, softmax

MAX_STEP = 1.0
ARMIJO = 1e-4
MAX_HALVINGS = 20


@dataclass
class Target:
    """What the categorisation is trained towards: fixed posteriors ``q`` (F, N), eq. 47, or fixed
    log affordance terms ``log_h`` (F, N), eq. 52. Exactly one is set."""

    q: np.ndarray | None = None
    log_h: np.ndarray | None = None

    def __post_init__(self) -> None:
        if (self.q is None) == (self.log_h is None):
            raise ValueError("give exactly one of q (eq. 47) and log_h (eq. 52)")


def objective(*, L: np.ndarray, target: Target) -> float:
    """Eq. 47 or eq. 52 from the joint log-densities ``L`` = log p(c, x) (F, N)."""
    lse = logsumexp(L, axis=1)  # (F,)
    if target.q is not None:
        q = target.q
        return float((q * L).sum() - (q.sum(1) * lse).sum())  # eq. 47
    return float((logsumexp(target.log_h + L, axis=1) - lse).sum())  # eq. 52


def _delta(L: np.ndarray, target: Target) -> tuple[np.ndarray, np.ndarray]:
    """d objective / d L (F, N) and the positive mass used to scale steps (F, N)."""
    g = softmax(L, axis=1)  # (F, N) p(c | x), eq. 49
    if target.q is not None:
        q = target.q
        return q - q.sum(1, keepdims=True) * g, 0.5 * (q + q.sum(1, keepdims=True) * g)
    post = softmax(target.log_h + L, axis=1)  # (F, N) p(c | x, a)
    return post - g, 0.5 * (post + g)


def gradient(*, X: np.ndarray, mix: Mixture, c: int, L: np.ndarray, target: Target) -> dict[str, np.ndarray]:
    """Gradient of the objective w.r.t. category ``c``'s subset (its log weights, means and log
    variances, in softmax/log parameters) and the log priors (softmax parameters)."""
    delta, _ = _delta(L, target)
    return _subset_gradient(X, mix, c, delta)[0]


def _subset_gradient(X, mix, c, delta):
    _, log_resp = category_log_density(X=X, mix=mix, categories=[c])
    r = np.exp(log_resp[:, 0])  # (F, M)
    u = delta[:, c, None] * r  # (F, M)
    diff = X[:, None, :] - mix.mean[c][None]  # (F, M, D)
    prec = np.exp(-mix.log_var[c])  # (M, D)
    grads = {
        "log_prior": delta.sum(0),  # (N,)
        "log_weight": u.sum(0) - delta[:, c].sum() * np.exp(mix.log_weight[c]),  # (M,)
        "mean": (u[:, :, None] * diff).sum(0) * prec,  # (M, D)
        "log_var": 0.5 * ((u[:, :, None] * diff * diff).sum(0) * prec - u.sum(0)[:, None]),  # (M, D)
    }
    return grads, r


def _apply(mix: Mixture, c: int, direction: dict, t: float, min_log_var: float) -> Mixture:
    new = mix.copy()
    lp = mix.log_prior + t * direction["log_prior"]
    new.log_prior = lp - logsumexp(lp)
    lw = mix.log_weight[c] + t * direction["log_weight"]
    new.log_weight[c] = lw - logsumexp(lw)
    new.mean[c] = mix.mean[c] + t * direction["mean"]
    new.log_var[c] = np.maximum(mix.log_var[c] + t * direction["log_var"], min_log_var)
    return new


def subset_step(*, X: np.ndarray, mix: Mixture, log_px: np.ndarray, c: int, target: Target, step: float,
                min_log_var: float = -9.0) -> tuple[Mixture, np.ndarray, float, float]:
    """One line-searched ascent step on category ``c``'s subset (Algorithm 2, line 5).

    ``log_px`` (F, N) caches log p(x | c) for ``mix``. Returns ``(mix, log_px, objective,
    next_step)``; the objective is never below its value before the step.
    """
    L = mix.log_prior[None] + log_px  # (F, N)
    f0 = objective(L=L, target=target)
    delta, mass = _delta(L, target)
    grads, r = _subset_gradient(X, mix, c, delta)
    m_cm = (mass[:, c, None] * r).sum(0) + 1e-3  # (M,) posterior mass of each component
    direction = {
        "log_prior": grads["log_prior"] / max(float(mass.sum()), 1e-3),
        "log_weight": grads["log_weight"] / m_cm.sum(),
        "mean": np.exp(mix.log_var[c]) * grads["mean"] / m_cm[:, None],
        "log_var": 2.0 * grads["log_var"] / m_cm[:, None],
    }
    slope = sum(float((grads[k] * direction[k]).sum()) for k in grads)
    if not np.isfinite(slope) or slope <= 0.0:
        return mix, log_px, f0, step
    t = min(step, MAX_STEP)
    for _ in range(MAX_HALVINGS):
        cand = _apply(mix, c, direction, t, min_log_var)
        col, _ = category_log_density(X=X, mix=cand, categories=[c])  # (F, 1)
        cand_px = log_px.copy()
        cand_px[:, c] = col[:, 0]
        f1 = objective(L=cand.log_prior[None] + cand_px, target=target)
        if np.isfinite(f1) and f1 >= f0 + ARMIJO * t * slope:
            return cand, cand_px, f1, min(2.0 * t, MAX_STEP)
        t *= 0.5
    return mix, log_px, f0, t


def subset_sweep(*, X: np.ndarray, mix: Mixture, target: Target, steps: np.ndarray, order=None,
                 n_sweeps: int = 1, min_log_var: float = -9.0) -> tuple[Mixture, float, np.ndarray]:
    """``n_sweeps`` passes of Algorithm 2 over the categories (in ``order``); returns
    ``(mix, objective, steps)`` where ``steps`` (N,) are the per-category step sizes to reuse."""
    log_px, _ = category_log_density(X=X, mix=mix)  # (F, N)
    steps = np.array(steps, dtype=np.float64)
    order = range(mix.shape[0]) if order is None else order
    f = objective(L=mix.log_prior[None] + log_px, target=target)
    for _ in range(n_sweeps):
        for c in order:
            mix, log_px, f, steps[c] = subset_step(X=X, mix=mix, log_px=log_px, c=int(c), target=target,
                                                   step=float(steps[c]), min_log_var=min_log_var)
    return mix, f, steps
