"""The CA-chain and CA-full affordance parts P(A | C) and P(A | C, X), and a CA model's state.

A :class:`CAState` is one point of the search: the category mixtures (P(X|C) and P(C)) plus
either chain probabilities (N, K) or per-(category, affordance) logistic coefficients
(N, K, D+1). It reduces to the two factors every evaluation uses: ``log_post`` (F, N) and
``logits`` (F, N, K) (see ``cap_torch.inference``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import logit as _logit

from cap_torch.classic import irls
from cap_torch.classic.gmm import Mixture, log_posterior
from cap_torch.classic.logspace import logsumexp


def log_bernoulli(*, logits: np.ndarray, y: np.ndarray) -> np.ndarray:
    """log p(a = y) for Bernoulli logits (eq. 42): same shape as ``logits``; ``y`` broadcasts.

    ``cap_torch.inference.log_affordance_terms`` in NumPy (a test pins the two together).
    """
    return -np.logaddexp(0.0, -(2.0 * y - 1.0) * logits)


def affordance_terms(*, logits: np.ndarray, y: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """log p(a_n^k | c, x_n) on known entries and 0 elsewhere: logits (F, N, K) -> (F, N, K)."""
    return log_bernoulli(logits=logits, y=y[:, None, :]) * mask[:, None, :]


@dataclass
class CAState:
    """Parameters of one CA model: category mixtures plus chain or full affordance parts."""

    mix: Mixture
    chain_logit: np.ndarray | None = None  # (N, K) logit P(a^k = 1 | c), CA-chain
    coef: np.ndarray | None = None  # (N, K, D + 1) logistic coefficients, CA-full

    @property
    def kind(self) -> str:
        return "chain" if self.coef is None else "full"

    def copy(self) -> CAState:
        return CAState(self.mix.copy(),
                       None if self.chain_logit is None else self.chain_logit.copy(),
                       None if self.coef is None else self.coef.copy())

    def logits(self, X: np.ndarray) -> np.ndarray:
        """logit p(a^k = 1 | c, x): (F, N, K)."""
        if self.coef is not None:
            return irls.decision(X=X, coef=self.coef)  # (F, N, K)
        return np.repeat(self.chain_logit[None], X.shape[0], axis=0)  # (F, N, K)

    def factors(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(log p(c | x) (F, N), logits (F, N, K))`` (eq. 49 and eq. 41)."""
        return log_posterior(X=X, mix=self.mix), self.logits(X)

    def penalty(self, l2: float, l2_bias: float) -> float:
        """The IRLS L2 penalty of the CA-full coefficients (0 for CA-chain)."""
        if self.coef is None:
            return 0.0
        return 0.5 * (l2 * (self.coef[..., :-1] ** 2).sum() + l2_bias * (self.coef[..., -1] ** 2).sum())


def log_marginal(*, log_post: np.ndarray, logits: np.ndarray) -> np.ndarray:
    """log p(a^k = 1 | x) = log sum_c p(c | x) p(a^k = 1 | c, x) (eq. 60): (F, N), (F, N, K) -> (F, K).

    ``cap_torch.inference.marginal`` in NumPy (a test pins the two together).
    """
    return logsumexp(log_post[..., None] - np.logaddexp(0.0, -logits), axis=1)  # (F, K) eq. 60


def chain_rate(*, q: np.ndarray, y: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 67 unclipped: ``(p_hat (N, K), weight (N, K))`` from posteriors q (F, N).

    ``weight`` is sum over S_k of q_nc; a (category, affordance) pair with none gets 1/2.
    """
    num = q.T @ (y * mask)  # (N, K) sum over a_n^k = 1 of q_nc
    den = q.T @ mask.astype(np.float64)  # (N, K) sum over S_k of q_nc
    return np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.5), den  # eq. 67


def chain_probabilities(*, q: np.ndarray, y: np.ndarray, mask: np.ndarray, eps: float) -> np.ndarray:
    """P(a^k = 1 | c) from posteriors q (F, N): eq. 67, clipped into [eps, 1 - eps] by eq. 68; (N, K).

    A (category, affordance) pair with no weighted example gets 1/2. The learned pipeline's
    ``cap_torch.models.new_affordance.clipped_rate`` is pinned to this by a test.
    """
    p_hat, _ = chain_rate(q=q, y=y, mask=mask)  # eq. 67
    return np.clip(p_hat, eps, 1.0 - eps)  # eq. 68


def chain_m_step(*, q: np.ndarray, y: np.ndarray, mask: np.ndarray, eps: float) -> np.ndarray:
    """The CA-chain M-step (eqs. 67-68) as logits; (N, K)."""
    return _logit(chain_probabilities(q=q, y=y, mask=mask, eps=eps))


def full_m_step(*, X: np.ndarray, q: np.ndarray, y: np.ndarray, mask: np.ndarray, coef: np.ndarray,
                l2: float, l2_bias: float, steps: int) -> np.ndarray:
    """``steps`` IRLS steps of every category-specific classifier (eqs. 39, 43): each pair (c, k)
    weights frame n by q_nc where affordance k is known. ``coef`` (N, K, D+1) -> (N, K, D+1)."""
    n, k, p = coef.shape
    w = (q[:, :, None] * mask[:, None, :]).reshape(q.shape[0], n * k)  # (F, N*K)
    t = np.broadcast_to(y[:, None, :], (y.shape[0], n, k)).reshape(y.shape[0], n * k)  # (F, N*K)
    Xb = irls.with_intercept(X)
    flat = coef.reshape(n * k, p)
    for _ in range(steps):
        flat, _ = irls.newton_step(Xb=Xb, y=t, w=w, coef=flat, l2=l2, l2_bias=l2_bias)
    return flat.reshape(n, k, p)


def _maximise_concave(A, B, y, p0, lo, hi, iters: int = 40):
    """argmax over p in [lo, hi] of sum_n log(A_n + B_n (y_n p + (1 - y_n)(1 - p))), concave in p."""
    s = 2.0 * y - 1.0

    def d1d2(p):
        den = A + B * np.where(y > 0, p, 1.0 - p)
        r = B * s / den
        return r.sum(), -(r * r).sum()

    g_lo, _ = d1d2(lo)
    if g_lo <= 0:
        return lo
    g_hi, _ = d1d2(hi)
    if g_hi >= 0:
        return hi
    p = min(max(p0, lo), hi)
    for _ in range(iters):
        g, h = d1d2(p)
        if g > 0:
            lo = p
        else:
            hi = p
        nxt = p - g / h if h < 0 else 0.5 * (lo + hi)
        if not lo < nxt < hi:
            nxt = 0.5 * (lo + hi)
        if abs(nxt - p) < 1e-12:
            return nxt
        p = nxt
    return p


def direct_chain_update(*, log_g: np.ndarray, chain_logit: np.ndarray, y: np.ndarray, mask: np.ndarray,
                        eps: float, allowed: np.ndarray | None = None, order=None) -> np.ndarray:
    """Algorithm 4, lines 14-20: maximise the CLL over each P(a^k | c) in turn (eq. 53).

    ``log_g`` (F, N) is log p(c | x) under the new categorisation. For a chain model each
    P(a^k = 1 | c) is one number in [eps, 1 - eps] and the CLL is concave in it, so each
    search is exact; every result is used at once by the next one. Returns logits (N, K).
    """
    logit_ = chain_logit.copy()
    n_cat, k_aff = logit_.shape
    terms = affordance_terms(logits=np.broadcast_to(logit_[None], (log_g.shape[0], n_cat, k_aff)),
                             y=y, mask=mask)  # (F, N, K)
    base = log_g if allowed is None else np.where(allowed, log_g, -np.inf)  # (F, N)
    pairs = [(c, k) for c in range(n_cat) for k in range(k_aff)] if order is None else order
    for c, k in pairs:
        rows = mask[:, k]
        if not rows.any():
            continue
        S = base[rows] + terms[rows].sum(-1)  # (F', N)
        others = np.delete(S, c, axis=1)
        a = logsumexp(others, axis=1) if n_cat > 1 else np.full(S.shape[0], -np.inf)  # (F',)
        b = base[rows, c] + terms[rows, c].sum(-1) - terms[rows, c, k]  # (F',)
        m = np.maximum(a, b)
        m = np.where(np.isfinite(m), m, 0.0)
        A, B = np.exp(a - m), np.exp(b - m)
        p0 = 1.0 / (1.0 + np.exp(-logit_[c, k]))
        p = _maximise_concave(A, B, y[rows, k], p0, eps, 1.0 - eps)
        logit_[c, k] = _logit(p)
        terms[:, c, k] = log_bernoulli(logits=np.full(log_g.shape[0], logit_[c, k]), y=y[:, k]) * mask[:, k]
    return logit_
