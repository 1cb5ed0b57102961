"""New affordances on a frozen categorization (section 6.6), for any fitted learner.

- CA-chain: P(A | C) from the posterior-weighted outcomes (eqs. 67-68), step 1 of 6.6.4 alone;
- CA-full: the two-step method of 6.6.4, by the base pipeline's own library where it has one
  (``ClassicCA.learn_new_affordance``, ``cap_torch.models.learn_new_affordance``);
- probe: one logistic regression on the features of a frozen DP encoder;
- DP from scratch: the pipeline's own DP trained on the new affordance alone.

Each answer is a :class:`NewAffordanceModel`: ``factors(frames) -> (log_post (B, N), logits (B, N, 1))``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from cap_torch.classic.algorithms import new_affordance_classifiers
from cap_torch.classic.config import ClassicConfig
from cap_torch.classic.irls import decision, irls
from cap_torch.data import Frames
from cap_torch.errors import CapError
from cap_torch.experiments.fitted import Fitted, as_numpy, targets
from cap_torch.models.new_affordance import clipped_rate

LEARNERS = ("ca_chain", "ca_full", "probe", "dp")


def chain_probability(*, q: np.ndarray, y: np.ndarray, eps: float) -> np.ndarray:
    """P(A = 1 | c) (N,) from posteriors ``q`` (F, N) and outcomes ``y`` (F,) (eqs. 67-68).

    A category no training frame reaches gets 1/2. Computed by the learned library's
    ``clipped_rate`` (a test pins it to the classic ``chain_probabilities``).
    """
    q_t = torch.as_tensor(np.asarray(q, dtype=np.float64))  # (F, N)
    y_t = torch.as_tensor(np.asarray(y, dtype=np.float64))  # (F,)
    p, _, _ = clipped_rate(y_t, torch.ones(len(y_t), dtype=torch.bool), q_t, eps=eps)  # eqs. 67-68
    return p.double().numpy()  # (N,)


@dataclass
class NewAffordanceModel:
    """A learned new affordance: ``factors(frames) -> (log_post (B, N), logits (B, N, 1))``.

    ``chain`` is P(A = 1 | c) (N,) of eq. 68 and ``coef`` (N, D+1) the per-category (or, for the
    probe, the one) classifiers where they are known.
    """

    kind: str
    factors_fn: Callable[[Frames], tuple]
    chain: np.ndarray | None = None  # (N,)
    coef: np.ndarray | None = None  # (N, D+1) or (1, D+1)

    def factors(self, frames: Frames) -> tuple[np.ndarray, np.ndarray]:
        log_post, logits = self.factors_fn(frames)
        return as_numpy(log_post), as_numpy(logits)


def _logistic(X: np.ndarray, y: np.ndarray, w: np.ndarray, l2: float) -> np.ndarray:
    """Weighted logistic regressions, one per column of ``w`` (F, B): coef (B, D+1)."""
    y2 = np.broadcast_to(y[:, None], w.shape)
    coef, _ = irls(X=X, y=y2, w=w, l2=l2, l2_bias=1e-3, max_iter=50, warn_convergence=False)
    return coef


def _chain(base: Fitted, p: np.ndarray) -> Callable:
    logit = np.log(p) - np.log1p(-p)  # (N,)

    def fn(frames):
        log_post, _ = base.factors(frames)
        return log_post, np.broadcast_to(logit[None, :, None], (*log_post.shape, 1)).copy()

    return fn


def _standardised(base: Fitted, ref: Frames) -> Callable[[Frames], np.ndarray]:
    feats = base.appearance(ref)
    mean, scale = feats.mean(0), feats.std(0) + 1e-6
    return lambda frames: (base.appearance(frames) - mean) / scale


def new_affordance_model(kind: str, base: Fitted | None, train: Frames, name: str, *, eps: float, l2: float,
                         standardise_on: Frames | None = None, dp_fit: Callable[[Frames], Fitted] | None = None
                         ) -> NewAffordanceModel:
    """Learn affordance ``name`` from the measured frames of ``train`` with learner ``kind``.

    CA-chain and CA-full go through the base pipeline's ``new_affordance`` where it answers (with
    the library's own regularisation: ``l2`` and ``standardise_on`` do not apply); otherwise
    CA-chain is :func:`chain_probability` on p(c | x) and CA-full the classic library's
    ``new_affordance_classifiers`` on the base's features standardised on ``standardise_on``, with
    ``l2``. ``probe`` (``l2``, the same standardisation) and ``dp`` (``dp_fit``) are the experiments' own.
    """
    if kind not in LEARNERS:
        raise CapError(f"unknown new-affordance learner {kind!r}; use {', '.join(LEARNERS)}")
    y, mask = targets(train, [name])
    known = mask[:, 0]
    if known.sum() < 1:
        raise CapError(f"no frame of the training set measures {name!r}")
    if kind == "dp":
        return NewAffordanceModel("dp", dp_fit(train).factors)
    sub = train.subset(np.flatnonzero(known))
    yk = y[known, 0]
    answer = base.new_affordance(kind, sub, yk, name, eps) if base.new_affordance and kind != "probe" else None
    if answer is not None:
        lib, chain, coef = answer
        if chain is None:  # for reference only
            chain = chain_probability(q=np.exp(base.factors(sub)[0]), y=yk, eps=eps)
        return NewAffordanceModel(kind, lambda fr: lib.factors(base.inputs(fr)), chain=chain, coef=coef)
    if kind == "ca_chain":
        p = chain_probability(q=np.exp(base.factors(sub)[0]), y=yk, eps=eps)  # p(c | x): nothing else is measured
        return NewAffordanceModel("ca_chain", _chain(base, p), chain=p)
    x_of = _standardised(base, standardise_on if standardise_on is not None else sub)
    x = x_of(sub)
    if kind == "probe":
        coef = _logistic(x, yk, np.ones((len(yk), 1)), l2)

        def probe(fr):
            return np.zeros((len(fr), 1)), decision(X=x_of(fr), coef=coef)[:, :, None]  # (B, 1, 1)

        return NewAffordanceModel("probe", probe, coef=coef)
    q = np.exp(base.factors(sub)[0])  # (F, N), eq. 39's weights
    ccfg = ClassicConfig(n_categories=q.shape[1], l2=l2, l2_bias=1e-3)
    _, _, coef = new_affordance_classifiers(x, q, yk[:, None], np.ones((len(yk), 1), bool), eps, ccfg)

    def full(fr):
        return base.factors(fr)[0], decision(X=x_of(fr), coef=coef[:, 0])[:, :, None]  # (B, N, 1)

    return NewAffordanceModel("ca_full", full, chain=chain_probability(q=q, y=yk, eps=eps), coef=coef[:, 0])
