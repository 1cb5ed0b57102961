"""One interface over the learners the experiments compare, and the registry of their pipelines.

``fit(spec, train, affordances, cfg, seed=...) -> Fitted``; ``fitted.factors(frames) ->
(log_post (B, N), logits (B, N, K))`` in NumPy, for any learner. Each pipeline is one module
implementing :class:`~.fitted.Pipeline` over models that implement
:class:`cap_torch.interface.FittedModel`; adding one is that module and one line in
:data:`PIPELINES`. New affordances on a frozen categorization: :mod:`.new_affordances`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from cap_torch.data import Frames
from cap_torch.experiments.classic_learners import ClassicFeatures, ClassicPipeline, classic_config
from cap_torch.experiments.config import ExperimentsConfig
from cap_torch.experiments.fitted import Fitted, Pipeline, Spec, pipeline, targets
from cap_torch.experiments.learned_learners import LearnedPipeline, model_config
from cap_torch.experiments.new_affordances import NewAffordanceModel, chain_probability, new_affordance_model
from cap_torch.experiments.registry import PIPELINES

PIPELINES.update(classic=ClassicPipeline(), learned=LearnedPipeline())

__all__ = ["PIPELINES", "ClassicFeatures", "Fitted", "NewAffordanceModel", "Pipeline", "Spec", "chain_probability",
           "classic_config", "fit", "model_config", "needs_c1", "new_affordance_model", "specs", "starts_from",
           "targets"]


def specs(cfg: ExperimentsConfig) -> list[Spec]:
    """Every learner a run of ``cfg`` trains, pipeline by pipeline in ``PIPELINES``' order."""
    return [Spec(p, n) for p in PIPELINES if p in cfg.pipelines for n in PIPELINES[p].names(cfg)]


def starts_from(spec: Spec) -> Spec | None:
    """The learner whose fit on the same frames ``spec`` starts from (C1 for C3-C5, F3, F4)."""
    name = pipeline(spec.pipeline).starts_from(spec.name)
    return None if name is None else Spec(spec.pipeline, name)


def needs_c1(spec: Spec) -> bool:
    """Whether ``spec`` starts from another fit (the discriminative classic CA algorithms)."""
    return starts_from(spec) is not None


def fit(spec: Spec, train: Frames, affordances, cfg: ExperimentsConfig, *, seed: int,
        feature_cache: dict | None = None, init: Fitted | None = None,
        features: Callable[[Frames], np.ndarray] | None = None, steps: int = 0) -> Fitted:
    """Train ``spec`` on ``train`` for ``affordances`` (learner seed ``seed``).

    ``init`` is the fit of :func:`starts_from` on the same frames (fitted by the learner itself when
    omitted); ``features`` reuses a fitted classic feature extractor (a tiny training set is too
    small to fit the PCA on); ``steps`` overrides a learned model's ``fit.steps``.
    """
    return pipeline(spec.pipeline).fit(spec, train, tuple(affordances), cfg, seed=seed, feature_cache=feature_cache,
                                       init=init, features=features, steps=steps)
