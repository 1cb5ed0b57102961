"""Diagonal Gaussian mixtures: one per category for P(X|C), fitted by (weighted) EM.

A :class:`Mixture` holds N category mixtures of M diagonal components each, plus the category
priors, all in log space (log priors, log weights, log variances). ``log_joint`` gives
log p(c) + log p(x | c) for every frame and category; ``m_step`` is the weighted M-step of
eqs. 36-37. :class:`GaussianMixture` is the single-mixture estimator (N = 1) with
scikit-learn's contract (``_e_step -> (log_prob_norm, log_resp)``, ``tol``, ``max_iter``,
``n_init``), used to start each category from its labelled frames.

``reg_covar`` has one meaning in both pipelines: the variance a component uses is its estimate
plus ``reg_covar``. Here the M-step adds it and ``log_var`` stores the sum; the learned category
head keeps the estimate in ``log_var`` and adds ``reg_covar`` in its density. A test pins this
module's EM to ``cap_torch.models.category_head.fit_diag_gmm`` (tests/test_pinned_equations.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cap_torch.classic.checks import (
    ConvergenceWarning,
    DegenerateCovarianceWarning,
    SmallCategoryWarning,
    check_features,
    warn,
)
from cap_torch.classic.logspace import logsumexp

LOG_2PI = float(np.log(2.0 * np.pi))
#: Smallest variance a component may reach; below it a degenerate-covariance warning is given.
VAR_FLOOR = 1e-12
#: Smallest category prior and component weight kept, so that log values stay finite.
PROB_FLOOR = 1e-300


@dataclass
class Mixture:
    """N category mixtures of M diagonal Gaussians in D dimensions, with category priors."""

    log_prior: np.ndarray  # (N,) log p(c)
    log_weight: np.ndarray  # (N, M) log p(m | c)
    mean: np.ndarray  # (N, M, D)
    log_var: np.ndarray  # (N, M, D)

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.mean.shape  # (N, M, D)

    def copy(self) -> Mixture:
        return Mixture(self.log_prior.copy(), self.log_weight.copy(), self.mean.copy(), self.log_var.copy())


def component_log_density(*, X: np.ndarray, mean: np.ndarray, log_var: np.ndarray) -> np.ndarray:
    """log N(x; mean, diag(exp(log_var))) for every frame and component.

    ``X`` (F, D), ``mean`` and ``log_var`` (..., D) -> (F, ...).
    """
    lead = mean.shape[:-1]
    d = X.shape[1]
    mu = mean.reshape(-1, d)  # (C, D)
    lv = log_var.reshape(-1, d)
    prec = np.exp(-lv)  # (C, D)
    # sum_d (x - mu)^2 / var expanded into matrix products, as scikit-learn does for "diag"
    maha = (X * X) @ prec.T - 2.0 * X @ (mu * prec).T + (mu * mu * prec).sum(1)[None]  # (F, C)
    out = -0.5 * (d * LOG_2PI + lv.sum(1)[None] + np.maximum(maha, 0.0))  # (F, C)
    return out.reshape((X.shape[0],) + lead)


def category_log_density(*, X: np.ndarray, mix: Mixture, categories=None) -> tuple[np.ndarray, np.ndarray]:
    """``(log p(x | c) (F, N'), log p(m | x, c) (F, N', M))`` for the chosen categories (all by default)."""
    sel = slice(None) if categories is None else categories
    comp = component_log_density(X=X, mean=mix.mean[sel], log_var=mix.log_var[sel])  # (F, N', M)
    joint = comp + mix.log_weight[sel][None]  # (F, N', M)
    log_px = logsumexp(joint, axis=-1)  # (F, N')
    return log_px, joint - log_px[..., None]


def log_joint(*, X: np.ndarray, mix: Mixture) -> tuple[np.ndarray, np.ndarray]:
    """``(log p(c, x) (F, N), log p(m | x, c) (F, N, M))``; eq. 49's numerator in log space."""
    log_px, log_resp = category_log_density(X=X, mix=mix)
    return mix.log_prior[None] + log_px, log_resp


def log_posterior(*, X: np.ndarray, mix: Mixture) -> np.ndarray:
    """log p(c | x) (F, N): eq. 49 in log space."""
    L, _ = log_joint(X=X, mix=mix)
    return L - logsumexp(L, axis=1, keepdims=True)  # eq. 49


def m_step(*, X: np.ndarray, weights: np.ndarray, log_resp: np.ndarray, mix: Mixture, reg_covar: float,
           update_prior: bool = True) -> Mixture:
    """The weighted M-step: priors from the posteriors (eq. 36) and each category's mixture
    refitted to its frames weighted by q_{n,c} (eq. 37).

    ``weights`` (F, N) are the posteriors q_{n,c}; ``log_resp`` (F, N, M) the component
    responsibilities within each category under ``mix``. Components (or categories) that keep
    no weight keep their previous parameters, so no NaN can appear.
    """
    tiny = 10 * np.finfo(np.float64).eps
    n, m = log_resp.shape[1:]
    R = (weights[:, :, None] * np.exp(log_resp)).reshape(X.shape[0], n * m)  # (F, N*M)
    nk = R.sum(0) + tiny  # (N*M,)
    mean = (R.T @ X) / nk[:, None]  # (N*M, D)
    var = (R.T @ (X * X)) / nk[:, None] - mean * mean + reg_covar  # (N*M, D)
    nk, mean, var = nk.reshape(n, m), mean.reshape(n, m, -1), var.reshape(n, m, -1)
    alive = nk > 1e-10 * max(float(weights.sum()), 1.0)  # (N, M)
    mean = np.where(alive[..., None], mean, mix.mean)
    if (alive[..., None] & (var < VAR_FLOOR)).any():
        warn(DegenerateCovarianceWarning,
             "a mixture component's variance fell below 1e-12 (a constant feature or a component on "
             "one frame); it is floored there. Raise classic.reg_covar to avoid this")
    log_var = np.where(alive[..., None], np.log(np.maximum(var, VAR_FLOOR)), mix.log_var)
    w = nk / nk.sum(1, keepdims=True)  # (N, M)
    log_weight = np.where(alive.any(1, keepdims=True), np.log(np.maximum(w, PROB_FLOOR)), mix.log_weight)
    log_prior = mix.log_prior
    if update_prior:
        qc = weights.sum(0)  # (N,) |D| q_c, eq. 32
        log_prior = np.log(np.maximum(qc / qc.sum(), PROB_FLOOR))  # eq. 36
    return Mixture(log_prior, log_weight, mean, log_var)


def _kmeans_plus_plus(X: np.ndarray, w: np.ndarray, m: int, rng: np.random.Generator) -> np.ndarray:
    """``m`` seed centres drawn by k-means++ among the frames with positive weight; (m, D)."""
    idx = np.flatnonzero(w > 0)
    centres = [X[rng.choice(idx, p=w[idx] / w[idx].sum())]]
    for _ in range(1, m):
        d2 = ((X[idx, None, :] - np.asarray(centres)[None]) ** 2).sum(-1).min(1) * w[idx]  # (F',)
        p = d2 / d2.sum() if d2.sum() > 0 else w[idx] / w[idx].sum()
        centres.append(X[rng.choice(idx, p=p)])
    return np.asarray(centres)


class GaussianMixture:
    """One diagonal Gaussian mixture fitted by EM to (optionally weighted) frames.

    Follows scikit-learn's ``GaussianMixture(covariance_type="diag")``: ``reg_covar`` is added
    to the variances after each M-step, ``tol`` bounds the change of the mean log-likelihood,
    and the best of ``n_init`` starts is kept. ``weights_init``/``means_init``/``variances_init``
    fix the start, as scikit-learn's ``*_init`` arguments do.
    """

    def __init__(self, n_components: int = 1, *, reg_covar: float = 1e-6, tol: float = 1e-3,
                 max_iter: int = 100, n_init: int = 1, seed=None, weights_init=None, means_init=None,
                 variances_init=None, warn_convergence: bool = True):
        self.n_components = n_components
        self.reg_covar = reg_covar
        self.tol = tol
        self.max_iter = max_iter
        self.n_init = n_init
        self.seed = seed
        self.weights_init = weights_init
        self.means_init = means_init
        self.variances_init = variances_init
        self.warn_convergence = warn_convergence

    # -- scikit-learn's private contract -------------------------------------------------------
    def _e_step(self, X: np.ndarray) -> tuple[float, np.ndarray]:
        """``(mean log p(x), log_resp (F, M))`` under the current parameters."""
        log_px, log_resp = category_log_density(X=X, mix=self.mixture_)
        return float(np.average(log_px[:, 0], weights=self._w)), log_resp[:, 0]

    def _m_step(self, X: np.ndarray, log_resp: np.ndarray) -> None:
        self.mixture_ = m_step(X=X, weights=self._w[:, None], log_resp=log_resp[:, None], mix=self.mixture_,
                               reg_covar=self.reg_covar, update_prior=False)

    # -- public ----------------------------------------------------------------------------------
    def _initial(self, X: np.ndarray, rng: np.random.Generator) -> Mixture:
        m, d = self.n_components, X.shape[1]
        w = self._w
        gvar = np.average((X - np.average(X, axis=0, weights=w)) ** 2, axis=0, weights=w) + self.reg_covar
        gvar = np.maximum(gvar, VAR_FLOOR)
        if self.means_init is not None:
            mean = np.asarray(self.means_init, dtype=np.float64).reshape(m, d)
            var = (np.asarray(self.variances_init, dtype=np.float64).reshape(m, d)
                   if self.variances_init is not None else np.tile(gvar, (m, 1)))
            weight = (np.asarray(self.weights_init, dtype=np.float64)
                      if self.weights_init is not None else np.full(m, 1.0 / m))
            return Mixture(np.zeros(1), np.log(weight)[None], mean[None], np.log(var)[None])
        n_pos = int((w > 0).sum())
        if n_pos < m:
            warn(SmallCategoryWarning,
                 f"{n_pos} weighted frame(s) for a mixture of {m} components; components start on "
                 "repeated frames with the overall variance")
        centres = _kmeans_plus_plus(X, w, m, rng)  # (M, D)
        if n_pos < m:
            centres = centres + rng.normal(scale=0.1 * np.sqrt(gvar), size=centres.shape)
        hard = ((X[:, None, :] - centres[None]) ** 2).sum(-1).argmin(1)  # (F,)
        log_resp = np.where(np.arange(m)[None] == hard[:, None], 0.0, -np.inf)  # (F, M)
        start = Mixture(np.zeros(1), np.full((1, m), -np.log(m)), centres[None], np.log(np.tile(gvar, (1, m, 1))))
        return m_step(X=X, weights=w[:, None], log_resp=log_resp[:, None], mix=start,
                      reg_covar=self.reg_covar, update_prior=False)

    def fit(self, X, sample_weight=None) -> GaussianMixture:
        X = check_features(X)
        w = np.ones(X.shape[0]) if sample_weight is None else np.asarray(sample_weight, dtype=np.float64)
        if w.shape != (X.shape[0],) or (w < 0).any() or w.sum() <= 0:
            from cap_torch.errors import CapError

            raise CapError(f"sample_weight must be ({X.shape[0]},) non-negative with a positive sum")
        self._w = w
        rng = np.random.default_rng(self.seed)
        best, best_lb = None, -np.inf
        n_init = 1 if self.means_init is not None else self.n_init
        for _ in range(n_init):
            self.mixture_ = self._initial(X, rng)
            lb, converged, n_iter = -np.inf, False, 0
            while n_iter < self.max_iter:
                n_iter += 1
                prev = lb
                lb, log_resp = self._e_step(X)
                self._m_step(X, log_resp)
                if abs(lb - prev) < self.tol:
                    converged = True
                    break
            if lb > best_lb or best is None:
                best, best_lb, best_state = self.mixture_, lb, (converged, n_iter)
        self.mixture_ = best
        self.converged_, self.n_iter_ = best_state
        self.lower_bound_ = best_lb
        if not self.converged_ and self.max_iter > 0 and self.warn_convergence and self.tol > 0:
            warn(ConvergenceWarning, f"mixture EM did not converge within max_iter={self.max_iter}; "
                 "raise classic.init_iter or tol")
        return self

    @property
    def weights_(self) -> np.ndarray:
        return np.exp(self.mixture_.log_weight[0])  # (M,)

    @property
    def means_(self) -> np.ndarray:
        return self.mixture_.mean[0]  # (M, D)

    @property
    def variances_(self) -> np.ndarray:
        return np.exp(self.mixture_.log_var[0])  # (M, D)

    def score_samples(self, X) -> np.ndarray:
        """log p(x) per frame; (F,)."""
        return category_log_density(X=check_features(X), mix=self.mixture_)[0][:, 0]
