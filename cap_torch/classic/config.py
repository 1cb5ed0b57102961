"""Settings of the classic pipeline, one flat dataclass read from a preset's ``[classic]`` table."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from cap_torch.config import check_count, check_finite, check_positive, check_range
from cap_torch.errors import ConfigError

#: Table 4's ten learning algorithms, in its order.
ALGORITHMS: tuple[str, ...] = ("DP", "C1", "C2", "C3", "C4", "C5", "F1", "F2", "F3", "F4")


@dataclass
class ClassicConfig:
    """Hyper-parameters of the features, the models and the ten learning algorithms."""

    # --- models -------------------------------------------------------------------------------
    n_categories: int = 7
    """Number of object categories N; category labels must lie in ``0 .. N-1``."""
    n_components: int = 2
    """Diagonal Gaussian components per category in P(X|C) (section 6.1.2 uses 2)."""
    dp_components: int = 3
    """Components of each class-conditional mixture of the DP classifier (3 for a=1, 3 for a=0)."""
    dp_model: Literal["gmm", "logistic"] = "gmm"
    """DP classifier: class-conditional mixtures trained on the CLL, or logistic regression."""
    eps: float = 0.05
    """Clipping of the chain probabilities P(A|C) into [eps, 1 - eps] (eq. 68)."""
    l2: float = 1.0
    """L2 penalty on logistic-regression weights (the intercept uses ``l2_bias``)."""
    l2_bias: float = 1e-3
    """L2 penalty on logistic-regression intercepts; keeps one-class fits finite."""
    reg_covar: float = 1e-6
    """Added to every diagonal variance estimate of a mixture component (scikit-learn's
    ``reg_covar``): the variance a component uses is its M-step estimate plus this. The learned
    category head (``model.reg_covar``) means the same, with its estimate ``exp(log_var)``."""
    min_log_var: float = -9.0
    """Floor of the log-variances during gradient search, so that no component collapses."""
    # --- training -----------------------------------------------------------------------------
    max_iter: int = 60
    """Outer iterations of every GEM or direct-search run (the selected one may be earlier)."""
    init_iter: int = 100
    """EM iterations of the per-category mixtures fitted on the labelled frames at start."""
    tol: float = 1e-6
    """Stop a run once its objective gains less than ``tol`` per frame in an iteration (0: never)."""
    n_restarts: int = 3
    """Random restarts per algorithm; the one with the lowest training error is kept."""
    seed: int = 0
    """Seed of the restarts' random initialisations and category orders."""
    gmm_steps: int = 1
    """Weighted EM steps of each category mixture per generative GEM iteration (eq. 37)."""
    irls_steps: int = 2
    """Newton (IRLS) steps of the CA-full classifiers per GEM iteration (eq. 39)."""
    subset_steps: int = 1
    """Sweeps over the categories of the subset gradient search per iteration (Algorithm 2)."""
    dp_iter: int = 60
    """Gradient iterations of the DP mixtures on the CLL (or Newton steps for logistic DP)."""
    # --- features -----------------------------------------------------------------------------
    hs_bins: tuple[int, int] = (18, 16)
    """Hue and saturation bins of the colour histogram (section 6.1.2: 18 x 16 = 288)."""
    hs_components: int = 10
    """PCA dimensions kept of the hue-saturation histogram."""
    edge_components: int = 5
    """PCA dimensions kept of the 15-bin edge-code histogram."""
    canny_low: float = 50.0
    """Lower hysteresis threshold of the Canny detector."""
    canny_high: float = 150.0
    """Upper hysteresis threshold of the Canny detector."""
    whiten: bool = True
    """Scale each PCA coordinate to unit variance on the training images."""
    # --- command line -------------------------------------------------------------------------
    algorithms: tuple[str, ...] = ALGORITHMS
    """Algorithms that ``python -m cap_torch.classic`` fits."""
    affordances: tuple[str, ...] = ("traversable", "movable", "supportive")
    """Affordance columns to learn; names from ``cap_torch.schema.AFFORDANCES``."""
    test_fraction: float = 0.3
    """Fraction of object instances held out for testing by the command line."""
    split_seed: int = 0
    """Seed of the train/test split by object instance."""

    def __post_init__(self) -> None:
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise ConfigError(msg)

        for name in ("n_categories", "n_components", "dp_components", "max_iter", "n_restarts",
                     "gmm_steps", "irls_steps", "subset_steps", "dp_iter", "hs_components",
                     "edge_components"):
            check_count("classic", name, getattr(self, name))
        check_count("classic", "init_iter", self.init_iter, low=0)
        check_range("classic", "eps", self.eps, 0, 0.5, "(e.g. 0.05)", open_low=True, open_high=True)
        for name in ("l2", "l2_bias", "reg_covar", "tol"):
            check_positive("classic", name, getattr(self, name), allow_zero=True)
        check_finite("classic", "min_log_var", self.min_log_var)
        need(self.dp_model in ("gmm", "logistic"),
             f"classic.dp_model={self.dp_model!r} must be 'gmm' or 'logistic'")
        need(len(self.hs_bins) == 2 and all(isinstance(b, int) and b >= 1 for b in self.hs_bins),
             f"classic.hs_bins={self.hs_bins!r} must be two positive bin counts, e.g. 18,16")
        need(self.hs_components <= self.hs_bins[0] * self.hs_bins[1],
             f"classic.hs_components={self.hs_components} exceeds the {self.hs_bins[0] * self.hs_bins[1]} "
             "histogram bins")
        need(self.edge_components <= 15, f"classic.edge_components={self.edge_components} must be <= 15")
        check_positive("classic", "canny_low", self.canny_low, allow_zero=True)
        check_finite("classic", "canny_high", self.canny_high)
        need(self.canny_low <= self.canny_high,
             f"classic.canny_low={self.canny_low} and canny_high={self.canny_high} need 0 <= low <= high")
        bad = [a for a in self.algorithms if a not in ALGORITHMS]
        need(not bad and len(self.algorithms) > 0,
             f"classic.algorithms has unknown {bad or 'empty list'}; choose from {list(ALGORITHMS)}")
        check_range("classic", "test_fraction", self.test_fraction, 0, 1, open_low=True, open_high=True)
        need(len(self.affordances) > 0, "classic.affordances is empty; name at least one affordance")
