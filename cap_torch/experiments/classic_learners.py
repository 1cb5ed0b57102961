"""The classic pipeline in the experiments: Table 4's algorithms on the histogram features.

The rows of Table 4 are the classic library's own (:data:`cap_torch.classic.algorithms.SPECS`);
new affordances on a frozen CA-full categorization go through ``ClassicCA.learn_new_affordance``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cap_torch.classic import ClassicCA, FeatureExtractor
from cap_torch.classic.algorithms import SPECS
from cap_torch.config import to_dict
from cap_torch.data import Frames
from cap_torch.experiments.config import ExperimentsConfig
from cap_torch.experiments.fitted import Fitted, Spec, history_records, memo_get, memo_put, targets


class ClassicFeatures:
    """The classic feature extractor fitted once on a training set, with memoised transforms."""

    def __init__(self, images: np.ndarray, cfg) -> None:
        self.fx = FeatureExtractor(cfg).fit(images)
        self._memo: dict = {}  # memo_get / memo_put, by image array

    def __call__(self, frames: Frames) -> np.ndarray:
        hit = memo_get(self._memo, frames.images, "features")
        if hit is not None:
            return hit
        x = np.asarray(self.fx.transform(frames.images), dtype=np.float64)
        if len(frames) >= 100:  # small subsets are cheap to redo and numerous
            memo_put(self._memo, frames.images, "features", x)
        return x


def classic_config(cfg: ExperimentsConfig, affordances, seed: int):
    """The classic settings of one learner seed, learning ``affordances``."""
    return dataclasses.replace(cfg.classic, affordances=tuple(affordances), seed=int(cfg.classic.seed + seed))


class ClassicPipeline:
    """Table 4: DP, C1-C5, F1-F4."""

    scratch = "DP"
    probe_base = None

    def names(self, cfg: ExperimentsConfig) -> tuple[str, ...]:
        return tuple(cfg.algorithms)

    def label(self, name: str) -> str:
        return name

    def family(self, name: str) -> str:
        return SPECS[name].model

    def settings(self, cfg: ExperimentsConfig) -> dict:
        return to_dict(cfg)["classic"]

    def starts_from(self, name: str) -> str | None:
        # section 6.2: the discriminative CA algorithms start from a C1 fit on the same frames
        return "C1" if SPECS[name].discriminative and SPECS[name].model != "dp" else None

    def new_affordance_base(self, cfg: ExperimentsConfig) -> str:
        return cfg.new_affordance_base

    def scratch_draws(self, cfg: ExperimentsConfig) -> int | None:
        return None

    def fit(self, spec: Spec, train: Frames, affordances, cfg: ExperimentsConfig, *, seed: int,
            feature_cache=None, init: Fitted | None = None, features=None, steps: int = 0) -> Fitted:
        """``features`` reuses a fitted extractor (a tiny training set is too small for the PCA);
        ``steps`` does not apply to the classic algorithms."""
        ccfg = classic_config(cfg, affordances, seed)
        # the session's cache holds the array: a later seed's training set cannot take its id
        feats = features or (memo_get(feature_cache, train.images, "features") if feature_cache is not None else None)
        if feats is None:
            feats = ClassicFeatures(train.images, ccfg)
            if feature_cache is not None:
                memo_put(feature_cache, train.images, "features", feats)
        y, mask = targets(train, affordances)
        model = ClassicCA(spec.name, ccfg).fit(feats(train), y, mask, train.category,
                                               init=None if init is None else init.model)
        row = SPECS[spec.name]

        def new_affordance(kind: str, sub: Frames, y: np.ndarray, name: str, eps: float):
            if kind != "ca_full" or row.model == "dp":
                return None  # CA-chain is eqs. 67-68 on p(c | x): the experiments' own
            lib = model.learn_new_affordance(feats(sub), y, eps=eps)
            return lib, None, lib.coef[:, 0]

        return Fitted(spec=spec, model=model, inputs=feats, appearance_fn=feats,
                      objective="CLL" if row.discriminative else "LL", fixed=None if row.model == "dp" else row.fix,
                      history=history_records(model.history), new_affordance=new_affordance)
