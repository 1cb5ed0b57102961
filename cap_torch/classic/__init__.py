"""The classic reference pipeline: histogram features, Gaussian mixtures, IRLS, Table 4's algorithms.

Public API (used by ``cap_torch.experiments``)::

    from cap_torch.classic import ALGORITHMS, ClassicConfig, ClassicCA, FeatureExtractor

    ALGORITHMS == ("DP", "C1", "C2", "C3", "C4", "C5", "F1", "F2", "F3", "F4")

    fx = FeatureExtractor(cfg).fit(train_images)          # (F, H, W, 3) uint8 RGB; PCA on train only
    X = fx.transform(images)                              # (F, 15)

    model = ClassicCA("F3", cfg).fit(X, affordance, mask, category, init=None)
    #   affordance (F, K) 0/1 (ignored outside mask), mask (F, K) bool, category (F,) int, -1 unknown;
    #   init: a fitted C1 ClassicCA on the same frames for C3-C5/F3/F4 (fitted here if omitted)
    log_post, logits = model.factors(X)                  # (F, N), (F, N, K); DP: (F, 1) zeros
    model.predict_proba(X)                                # (F, K)  eq. 60
    model.predict_joint(X)                                # (F, K)  eq. 62
    model.category_posterior(X)                           # (F, N)  eq. 49
    model.evaluate(X, truth, mask, true_category)         # cap_torch.metrics.Evaluation
    model.history                                         # per iteration: LL, CLL, approx_CLL,
                                                          #   train_error, train_category_error, objective
    model.selected_iteration                              # the iteration kept (lowest training error)
    new = model.learn_new_affordance(X, y, mask=None, eps=0.05)
    new.factors(X)                                        # (F, N), (F, N, K')
    model.fit_frames(frames)                              # features + cfg.affordances from a Frames

    fit_all(X, affordance, mask, category, cfg)           # {algorithm: ClassicCA}, one shared C1 fit

Modules: ``histograms`` (the features of section 6.1.2), ``gmm`` (P(X|C), eqs. 36-37), ``irls`` (section 5.2.3),
``discriminative`` (subset gradient ascent, eqs. 47 and 52), ``models`` (CA-chain eqs. 67-68,
CA-full, direct search eq. 53), ``dp`` (direct perception), ``algorithms`` (Table 4 and
section 6.2's selection and restarts), ``estimator`` (``ClassicCA``), ``checks`` (named warnings),
``synthetic`` (test data). Run ``python -m cap_torch.classic --config NAME --dataset DIR`` to fit
the ten algorithms on a recorded dataset and print their errors.
"""

from cap_torch.classic.checks import (
    ClassicWarning,
    ConvergenceWarning,
    DegenerateCovarianceWarning,
    EmptyCategoryWarning,
    OneClassAffordanceWarning,
    SmallCategoryWarning,
)
from cap_torch.classic.config import ALGORITHMS, ClassicConfig
from cap_torch.classic.estimator import ClassicCA, NewAffordance, fit_all
from cap_torch.classic.histograms import FeatureExtractor

__all__ = [
    "ALGORITHMS",
    "ClassicCA",
    "ClassicConfig",
    "ClassicWarning",
    "ConvergenceWarning",
    "DegenerateCovarianceWarning",
    "EmptyCategoryWarning",
    "FeatureExtractor",
    "NewAffordance",
    "OneClassAffordanceWarning",
    "SmallCategoryWarning",
    "fit_all",
]
