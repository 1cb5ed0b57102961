"""``ClassicCA``: a scikit-learn-like estimator over the ten algorithms, plus new affordances.

Predictions go through ``cap_torch.inference`` (eqs. 60-62) and evaluation through
``cap_torch.metrics.evaluate``, the same code the PyTorch models use.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cap_torch import inference, metrics
from cap_torch.classic.algorithms import SPECS, Run, fit_restarts, new_affordance_classifiers
from cap_torch.classic.checks import check_features, check_targets
from cap_torch.classic.config import ALGORITHMS, ClassicConfig
from cap_torch.classic.dp import DPState, run_dp
from cap_torch.classic.gmm import Mixture, log_posterior
from cap_torch.errors import CapError


@dataclass
class NewAffordance:
    """New affordances on a frozen categorisation (section 6.6): chain P(a|c) where it is within
    eps of 0 or 1, a category-specific logistic classifier elsewhere. ``mix`` is None for DP."""

    mix: Mixture | None
    p_hat: np.ndarray  # (N, K') eq. 67 before clipping
    classifier: np.ndarray  # (N, K') bool: pairs with their own classifier
    coef: np.ndarray | None  # (N, K', D+1)
    dp: DPState | None = None

    def factors(self, X) -> tuple[np.ndarray, np.ndarray]:
        """``(log_post (F, N), logits (F, N, K'))``."""
        X = check_features(X)
        if self.dp is not None:
            return self.dp.factors(X)
        return log_posterior(X=X, mix=self.mix), np.einsum("fd,nkd->fnk", np.c_[X, np.ones(len(X))], self.coef)

    def predict_proba(self, X) -> np.ndarray:
        """p(a^k = 1 | x), eq. 60: (F, K')."""
        return inference.marginal(*self.factors(X)).numpy()


class ClassicCA:
    """One of Table 4's algorithms: ``ClassicCA("F3", cfg).fit(X, affordance, mask, category)``.

    ``X`` (F, D) features; ``affordance`` (F, K) 0/1 (ignored outside ``mask``); ``mask`` (F, K)
    bool; ``category`` (F,) int, -1 where unknown. After ``fit``: ``history`` (one dict per
    iteration of the kept run: LL, CLL, approx_CLL, train_error, ...), ``selected_iteration``,
    ``runs_`` (every restart, best first) and ``state_``.
    """

    def __init__(self, algorithm: str = "F3", cfg: ClassicConfig | None = None):
        if algorithm not in ALGORITHMS:
            raise CapError(f"unknown algorithm {algorithm!r}; choose one of {list(ALGORITHMS)}")
        self.algorithm = algorithm
        self.cfg = cfg or ClassicConfig()
        self.spec = SPECS[algorithm]
        self.extractor = None

    # -- fitting -----------------------------------------------------------------------------------
    def fit(self, X, affordance, mask=None, category=None, *, init: ClassicCA | None = None) -> ClassicCA:
        """Fit on features. Discriminative algorithms start from a C1 fit: ``init`` (a fitted C1
        ``ClassicCA`` on the same frames) or one fitted here."""
        X = check_features(X)
        y, m, c = check_targets(X, affordance, mask, category, self.cfg.n_categories)
        init_runs = None
        if self.spec.model != "dp" and self.spec.discriminative:
            if init is None:
                init = ClassicCA("C1", self.cfg).fit(X, y, m, c)
            if init.algorithm != "C1" or init.n_frames_ != X.shape[0]:
                raise CapError(f"init must be a C1 model fitted on the same {X.shape[0]} frames, got "
                               f"{init.algorithm} on {getattr(init, 'n_frames_', '?')} frames")
            init_runs = sorted(init.runs_, key=lambda r: r.extra["restart"])
        self.runs_: list[Run] = fit_restarts(X, y, m, c, self.algorithm, self.cfg, init_runs)
        self.n_frames_, self.n_affordances_ = X.shape[0], y.shape[1]
        return self

    def fit_frames(self, frames, affordances=None, *, init: ClassicCA | None = None) -> ClassicCA:
        """Fit on a ``cap_torch.data.Frames``: features from its images (PCA fitted here), the named
        ``affordances`` columns (default ``cfg.affordances``) and its category labels."""
        from cap_torch.classic.histograms import FeatureExtractor

        cols = self._columns(frames, affordances)
        if init is not None and init.extractor is not None:
            self.extractor = init.extractor  # same features as the C1 model it starts from
            X = self.extractor.transform(frames.images)
        else:
            self.extractor = FeatureExtractor(self.cfg, progress=True)
            X = self.extractor.fit_transform(frames.images)
        return self.fit(X, frames.affordance[:, cols], frames.affordance_mask[:, cols], frames.category, init=init)

    def _columns(self, frames, affordances) -> list[int]:
        names = list(affordances or self.cfg.affordances)
        have = list(frames.affordance_names)
        missing = [n for n in names if n not in have]
        if missing:
            raise CapError(f"affordances {missing} are not in this dataset, which has {have}")
        self.affordance_names = names
        return [have.index(n) for n in names]

    def features(self, frames) -> np.ndarray:
        """Features of ``frames`` with the extractor fitted by ``fit_frames``."""
        if self.extractor is None:
            raise CapError("this model was fitted on features, not frames; call fit_frames first")
        return self.extractor.transform(frames.images)

    # -- results -------------------------------------------------------------------------------------
    def _check_fitted(self) -> None:
        if not hasattr(self, "runs_"):
            raise CapError(f"{self.algorithm} model is not fitted; call fit(X, affordance, mask, category)")

    @property
    def state_(self):
        self._check_fitted()
        return self.runs_[0].state

    @property
    def history(self) -> list[dict]:
        self._check_fitted()
        return self.runs_[0].history

    @property
    def selected_iteration(self) -> int:
        self._check_fitted()
        return self.runs_[0].selected

    # -- the fitted-model interface (cap_torch.interface.FittedModel) ----------------------------------
    @property
    def affordances(self) -> tuple[str, ...]:
        """The K affordances: the columns ``fit_frames`` chose, else ``cfg.affordances``."""
        return tuple(getattr(self, "affordance_names", None) or self.cfg.affordances)

    @property
    def n_categories(self) -> int:
        """N, the width of ``log_post`` (1 for DP)."""
        return 1 if self.spec.model == "dp" else self.cfg.n_categories

    @property
    def prior(self) -> np.ndarray | None:
        """P(C) ``(N,)`` of the kept model; None for DP."""
        if self.spec.model == "dp":
            return None
        return np.exp(np.asarray(self.state_.mix.log_prior, dtype=np.float64)).reshape(-1)

    @property
    def chain_probability(self) -> np.ndarray | None:
        """P(a^k = 1 | c) ``(N, K)`` of a kept CA-chain model; None for CA-full and DP."""
        if self.spec.model != "chain":
            return None
        return 1.0 / (1.0 + np.exp(-np.asarray(self.state_.chain_logit, dtype=np.float64)))

    def factors(self, X) -> tuple[np.ndarray, np.ndarray]:
        """``(log_post (F, N), logits (F, N, K))`` for ``cap_torch.inference``/``metrics.evaluate``;
        DP gives ``log_post`` (F, 1) zeros."""
        X = check_features(X)
        self._check_fitted()
        return self.state_.factors(X)

    def predict_proba(self, X) -> np.ndarray:
        """p(a^k = 1 | x), eq. 60: (F, K)."""
        return inference.marginal(*self.factors(X)).numpy()

    def predict_joint(self, X) -> np.ndarray:
        """The most likely affordance set, eq. 62: (F, K) in {0, 1}."""
        return inference.joint_map(*self.factors(X))[0].numpy()

    def category_posterior(self, X) -> np.ndarray:
        """p(c | x), eq. 49: (F, N) ((F, 1) ones for DP)."""
        return np.exp(self.factors(X)[0])

    def evaluate(self, X, truth, mask=None, true_category=None, match_categories: bool = False):
        """Every section 6.2 figure via ``cap_torch.metrics.evaluate``."""
        log_post, logits = self.factors(X)
        return metrics.evaluate(log_post, logits, truth, mask, true_category, n_categories=self.cfg.n_categories,
                                match_categories=match_categories)

    # -- new affordances (section 6.6) -----------------------------------------------------------------
    def learn_new_affordance(self, X, y, mask=None, eps: float = 0.05) -> NewAffordance:
        """Learn affordance(s) ``y`` (F,) or (F, K') on the frozen categorisation: eq. 67-68 first,
        then a weighted IRLS classifier per category where P is not within ``eps`` of 0 or 1. For DP
        a fresh DP classifier is fitted (DP shares nothing between affordances)."""
        X = check_features(X)
        self._check_fitted()
        yy, mm, _ = check_targets(X, y, mask, None, self.cfg.n_categories)
        if self.spec.model == "dp":
            rng = np.random.default_rng(self.cfg.seed)
            history, states = run_dp(X, yy, mm, self.cfg, rng)
            best = int(np.argmin([h["train_error"] for h in history]))
            return NewAffordance(None, np.full((1, yy.shape[1]), np.nan), np.ones((1, yy.shape[1]), bool), None,
                                 dp=states[best])
        q = np.exp(log_posterior(X=X, mix=self.state_.mix))  # (F, N) p(c | x)
        p_hat, need, coef = new_affordance_classifiers(X, q, yy, mm, eps, self.cfg)
        return NewAffordance(self.state_.mix.copy(), p_hat, need, coef)


def fit_all(X, affordance, mask=None, category=None, cfg: ClassicConfig | None = None,
            algorithms=ALGORITHMS, progress: bool = False) -> dict[str, ClassicCA]:
    """Fit several algorithms on the same frames, sharing the C1 fit the discriminative ones start from."""
    from tqdm.auto import tqdm

    cfg = cfg or ClassicConfig()
    out: dict[str, ClassicCA] = {}
    order = sorted(algorithms, key=lambda a: a != "C1")
    c1 = None
    needs_c1 = any(SPECS[a].discriminative and SPECS[a].model != "dp" for a in algorithms)
    if needs_c1 and "C1" not in algorithms:
        c1 = ClassicCA("C1", cfg).fit(X, affordance, mask, category)
    for name in tqdm(order, desc="classic", disable=not progress):
        model = ClassicCA(name, cfg).fit(X, affordance, mask, category, init=c1)
        if name == "C1":
            c1 = model
        out[name] = model
    return {a: out[a] for a in algorithms}
