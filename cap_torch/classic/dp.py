"""Direct perception (DP): one classifier per affordance straight from the features.

The default follows section 6.3's note: for each affordance, class-conditional mixtures of
``dp_components`` diagonal Gaussians for a^k = 1 and for a^k = 0, started from their labelled
frames and then trained on the CLL sum_n log p(a_n^k | x_n) (eq. 26). That CLL is eq. 47 with
one-hot posteriors, so the same subset gradient search trains it, the two classes playing the
role of the categories. ``dp_model="logistic"`` uses one IRLS logistic regression per affordance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cap_torch.classic import irls
from cap_torch.classic.config import ClassicConfig
from cap_torch.classic.discriminative import Target, subset_sweep
from cap_torch.classic.gmm import GaussianMixture, Mixture, log_joint
from cap_torch.classic.models import log_bernoulli
from cap_torch.metrics import average_error


@dataclass
class DPState:
    """Per-affordance classifiers: K two-class mixtures, or logistic coefficients (K, D+1)."""

    mixtures: list[Mixture] | None = None
    coef: np.ndarray | None = None

    def copy(self) -> DPState:
        return DPState(None if self.mixtures is None else [m.copy() for m in self.mixtures],
                       None if self.coef is None else self.coef.copy())

    def logits(self, X: np.ndarray) -> np.ndarray:
        """logit p(a^k = 1 | x): (F, K)."""
        if self.coef is not None:
            return irls.decision(X=X, coef=self.coef)  # (F, K)
        cols = []
        for mix in self.mixtures:
            L, _ = log_joint(X=X, mix=mix)  # (F, 2): class 0 is a = 0, class 1 is a = 1
            cols.append(L[:, 1] - L[:, 0])
        return np.stack(cols, axis=1)

    def factors(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(log_post (F, 1) zeros, logits (F, 1, K))``: DP is the one-category CA model."""
        return np.zeros((X.shape[0], 1)), self.logits(X)[:, None, :]


def _init_class_mixture(X, rows, cfg: ClassicConfig, rng) -> Mixture:
    gm = GaussianMixture(cfg.dp_components, reg_covar=cfg.reg_covar, max_iter=cfg.init_iter,
                         seed=int(rng.integers(2**31)), warn_convergence=False)
    return gm.fit(X[rows]).mixture_


def initial_dp(X: np.ndarray, y: np.ndarray, mask: np.ndarray, cfg: ClassicConfig, rng) -> DPState:
    """Each affordance's two class mixtures fitted by EM to their own frames; priors from counts."""
    if cfg.dp_model == "logistic":
        return DPState(coef=np.zeros((y.shape[1], X.shape[1] + 1)))
    mixtures = []
    for k in range(y.shape[1]):
        known = mask[:, k]
        parts, counts = [], []
        for value in (0.0, 1.0):
            rows = known & (y[:, k] == value)
            counts.append(rows.sum())
            # an absent class starts on all known frames with a tiny prior (it then predicts nothing)
            parts.append(_init_class_mixture(X, rows if rows.any() else known, cfg, rng))
        prior = np.maximum(np.asarray(counts, dtype=np.float64), 1e-6)
        mixtures.append(Mixture(np.log(prior / prior.sum()),
                                np.concatenate([p.log_weight for p in parts]),
                                np.concatenate([p.mean for p in parts]),
                                np.concatenate([p.log_var for p in parts])))
    return DPState(mixtures=mixtures)


def dp_stats(X, y, mask, state: DPState) -> dict:
    """LL, CLL (eq. 26, summed over affordances) and the training error (eq. 63) of a DP state."""
    logits = state.logits(X)  # (F, K)
    cll = float((log_bernoulli(logits=logits, y=y) * mask).sum())
    if state.mixtures is not None:
        ll = 0.0
        for k, mix in enumerate(state.mixtures):
            L, _ = log_joint(X=X, mix=mix)  # (F, 2)
            ll += float(L[np.arange(X.shape[0]), y[:, k].astype(int)][mask[:, k]].sum())
    else:
        ll = float("nan")
    err = average_error(logits > 0, y, mask)
    return {"LL": ll, "CLL": cll, "approx_CLL": cll, "train_error": err, "train_category_error": float("nan"),
            "penalty": 0.0, "objective": cll}


def run_dp(X, y, mask, cfg: ClassicConfig, rng) -> tuple[list[dict], list[DPState]]:
    """One DP run: ``dp_iter`` sweeps of gradient ascent on the CLL (or IRLS steps), with the
    statistics and a copy of the state after every iteration (iteration 0 is the start)."""
    state = initial_dp(X, y, mask, cfg, rng)
    history, states = [], []
    steps = [np.ones(2) for _ in range(y.shape[1])]
    Xb = irls.with_intercept(X)
    for t in range(cfg.dp_iter + 1):
        stats = dp_stats(X, y, mask, state)
        stats["iteration"] = t
        history.append(stats)
        states.append(state.copy())
        if t == cfg.dp_iter:
            break
        if t > 0 and cfg.tol > 0 and history[-1]["objective"] - history[-2]["objective"] < cfg.tol * X.shape[0]:
            break
        if state.coef is not None:
            coef, _ = irls.newton_step(Xb=Xb, y=y, w=mask.astype(np.float64), coef=state.coef, l2=cfg.l2,
                                       l2_bias=cfg.l2_bias)
            state = DPState(coef=coef)
            continue
        new = []
        for k, mix in enumerate(state.mixtures):
            q = np.stack([1.0 - y[:, k], y[:, k]], axis=1) * mask[:, k, None]  # (F, 2) one-hot on S_k
            mix, _, steps[k] = subset_sweep(X=X, mix=mix, target=Target(q=q), steps=steps[k],
                                            order=rng.permutation(2), n_sweeps=cfg.subset_steps,
                                            min_log_var=cfg.min_log_var)
            new.append(mix)
        state = DPState(mixtures=new)
    return history, states

