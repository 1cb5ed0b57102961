"""One interface over the classic algorithms and the learned models.

``fit(spec, train, cfg) -> Fitted``; ``fitted.factors(frames) -> (log_post (B, N), logits (B, N, K))``
in NumPy, for any learner. New affordances (section 6.6) on a frozen categorization go through
the libraries' own learners, so the figures are what a user of them gets:

- CA-chain: P(A | C) from the posterior-weighted outcomes (eqs. 67-68), step 1 of 6.6.4 alone;
- CA-full: the two-step method of 6.6.4 (``ClassicCA.learn_new_affordance`` or
  ``cap_torch.models.new_affordance.learn_new_affordance``);
- probe: one logistic regression on the features of a frozen DP encoder;
- DP from scratch: the pipeline's own DP trained on the new affordance alone.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from cap_torch.classic.irls import decision, irls
from cap_torch.data import Frames
from cap_torch.errors import CapError
from cap_torch.experiments.config import ExperimentsConfig
from cap_torch.experiments.protocols import columns

#: Table 4: algorithm -> (model family, objective, categories fixed in training).
CLASSIC_SPECS: dict[str, tuple[str, str, bool | None]] = {
    "DP": ("dp", "CLL", None),
    "C1": ("chain", "LL", True),
    "C2": ("chain", "LL", False),
    "C3": ("chain", "CLL", True),
    "C4": ("chain", "CLL", False),
    "C5": ("chain", "CLL", False),
    "F1": ("full", "LL", True),
    "F2": ("full", "LL", False),
    "F3": ("full", "CLL", True),
    "F4": ("full", "CLL", False),
}
LEARNED_FAMILY = {"dp_separate": "dp", "dp_shared": "dp", "ca_chain": "chain", "ca_full": "full"}


@dataclass
class Spec:
    """What to train: ``pipeline`` "classic" (``name`` an algorithm) or "learned" (a model)."""

    pipeline: str
    name: str

    @property
    def label(self) -> str:
        return self.name if self.pipeline == "classic" else f"CNN-{self.name}"

    @property
    def family(self) -> str:
        return CLASSIC_SPECS[self.name][0] if self.pipeline == "classic" else LEARNED_FAMILY[self.name]


@dataclass
class Fitted:
    """A trained learner reduced to what the experiments need."""

    spec: Spec
    affordances: tuple[str, ...]
    objective: str  # "LL" or "CLL"
    fixed: bool | None  # category labels fixed in training; None for DP
    factors_fn: Callable[[Frames], tuple[np.ndarray, np.ndarray]]
    features_fn: Callable[[Frames], np.ndarray]  # appearance features for new affordances
    history: list[dict] = field(default_factory=list)  # one dict per iteration / evaluation
    prior: np.ndarray | None = None  # (N,) the model's P(C), when it has one
    chain_prob: np.ndarray | None = None  # (N, K) the model's P(A = 1 | C), CA-chain only
    raw: object = None  # the underlying ClassicCA or CAPModel
    _memo: dict = field(default_factory=dict, repr=False)

    def _cached(self, what: str, frames: Frames, fn):
        # a frozen model sees the same test set for every draw of a learning curve; the entry
        # holds the frames so that their id cannot be reused while it is cached
        key = (what, id(frames))
        hit = self._memo.get(key)
        if hit is not None and hit[0] is frames:
            return hit[1]
        out = fn(frames)
        if len(frames) >= 100:
            self._memo[key] = (frames, out)
        return out

    def factors(self, frames: Frames) -> tuple[np.ndarray, np.ndarray]:
        def run(fr):
            log_post, logits = self.factors_fn(fr)
            return _np(log_post).astype(np.float64), _np(logits).astype(np.float64)

        return self._cached("factors", frames, run)

    def features(self, frames: Frames) -> np.ndarray:
        return self._cached("features", frames, lambda fr: _np(self.features_fn(fr)).astype(np.float64))


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def targets(frames: Frames, names) -> tuple[np.ndarray, np.ndarray]:
    """Recorded outcomes ``(F, K)`` (0 where unknown) and their mask for the named columns."""
    cols = columns(frames, names)
    mask = frames.affordance_mask[:, cols].astype(bool)
    return np.where(mask, frames.affordance[:, cols], 0.0).astype(np.float64), mask


def fit(spec: Spec, train: Frames, affordances, cfg: ExperimentsConfig, *, seed: int,
        feature_cache: dict | None = None, init: Fitted | None = None,
        features: Callable[[Frames], np.ndarray] | None = None, steps: int = 0) -> Fitted:
    """Train ``spec`` on ``train`` for ``affordances`` (learner seed ``seed``).

    Classic discriminative algorithms start from ``init``, a C1 fit on the same frames (section
    6.2); without one they fit their own. ``features`` reuses a fitted classic feature extractor
    (a tiny training set is too small to fit the PCA on); ``steps`` overrides ``fit.steps``.
    """
    if spec.pipeline == "classic":
        return _fit_classic(spec, train, tuple(affordances), cfg, seed, feature_cache, init, features)
    if spec.pipeline == "learned":
        return _fit_learned(spec, train, tuple(affordances), cfg, seed, steps)
    raise CapError(f"unknown pipeline {spec.pipeline!r}; use classic or learned")


# -- classic --------------------------------------------------------------------------------------


class _Features:
    """The classic feature extractor fitted once on a training set, with memoised transforms."""

    def __init__(self, images: np.ndarray, cfg) -> None:
        from cap_torch.classic import FeatureExtractor

        self.fx = FeatureExtractor(cfg).fit(images)
        # keyed by the image array's id; the entry keeps the array alive so the id stays unique
        self._memo: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def __call__(self, frames: Frames) -> np.ndarray:
        hit = self._memo.get(id(frames.images))
        if hit is not None and hit[0] is frames.images:
            return hit[1]
        x = np.asarray(self.fx.transform(frames.images), dtype=np.float64)
        if len(frames) >= 100:  # small subsets are cheap to redo and numerous
            self._memo[id(frames.images)] = (frames.images, x)
        return x


def _classic_cfg(cfg: ExperimentsConfig, affordances, seed: int):
    return dataclasses.replace(cfg.classic, affordances=tuple(affordances), seed=int(cfg.classic.seed + seed))


def needs_c1(spec: Spec) -> bool:
    """Whether a classic algorithm starts from a C1 model (the discriminative CA ones)."""
    return spec.pipeline == "classic" and CLASSIC_SPECS[spec.name][1] == "CLL" and spec.name != "DP"


def _fit_classic(spec, train, affordances, cfg, seed, feature_cache, init, features) -> Fitted:
    from cap_torch.classic import ClassicCA

    ccfg = _classic_cfg(cfg, affordances, seed)
    cache_key = (id(train.images), "features")
    feats = features or (feature_cache.get(cache_key) if feature_cache is not None else None)
    if feats is None:
        feats = _Features(train.images, ccfg)
        if feature_cache is not None:
            feature_cache[cache_key] = feats
    y, mask = targets(train, affordances)
    model = ClassicCA(spec.name, ccfg).fit(feats(train), y, mask, train.category,
                                           init=None if init is None else init.raw)
    family, objective, fixed = CLASSIC_SPECS[spec.name]
    prior, chain = _classic_parameters(model)
    return Fitted(
        spec=spec, affordances=affordances, objective=objective, fixed=fixed,
        factors_fn=lambda fr: model.factors(feats(fr)), features_fn=feats,
        history=_history(getattr(model, "history", None) or getattr(model, "history_", None)),
        prior=prior, chain_prob=chain if family == "chain" else None, raw=model,
    )


def _classic_parameters(model) -> tuple[np.ndarray | None, np.ndarray | None]:
    """P(C) and the chain's P(A = 1 | C) of a fitted ClassicCA, where it exposes them."""
    state = getattr(model, "state_", None) or getattr(model, "state", None)
    prior = chain = None
    if state is not None:
        mix = getattr(state, "mix", None)
        for name in ("log_prior", "log_weight_c", "log_pi"):
            if mix is not None and getattr(mix, name, None) is not None:
                prior = np.exp(np.asarray(getattr(mix, name), dtype=np.float64)).reshape(-1)
                break
        if getattr(state, "chain_logit", None) is not None:
            chain = 1.0 / (1.0 + np.exp(-np.asarray(state.chain_logit, dtype=np.float64)))
    return prior, chain


def _history(raw) -> list[dict]:
    """Per-iteration records with lower-case keys (``ll``, ``cll``, ...), whatever the source."""
    if raw is None:
        return []
    if isinstance(raw, dict):
        n = max((len(v) for v in raw.values() if hasattr(v, "__len__")), default=0)
        raw = [{k: v[i] for k, v in raw.items() if hasattr(v, "__len__") and i < len(v)} for i in range(n)]
    out = []
    for i, rec in enumerate(raw):
        rec = dict(rec) if isinstance(rec, dict) else dict(dataclasses.asdict(rec)) if dataclasses.is_dataclass(rec) else {}
        clean = {"iter": i}
        for k, v in rec.items():
            if isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool):
                clean[str(k).lower()] = float(v)
        out.append(clean)
    return out


# -- learned --------------------------------------------------------------------------------------


def model_config(cfg: ExperimentsConfig, name: str, affordances, image_size: int):
    learner = "dp" if name.startswith("dp_") else name
    return dataclasses.replace(
        cfg.model,
        learner=learner,
        dp_mode="separate" if name == "dp_separate" else "shared",
        affordances=tuple(affordances),
        image_size=int(image_size),
    )


def _fit_learned(spec, train, affordances, cfg, seed, steps) -> Fitted:
    from cap_torch.models import fit as fit_model

    mcfg = model_config(cfg, spec.name, affordances, train.images.shape[1])
    tcfg = dataclasses.replace(cfg.fit, seed=int(cfg.fit.seed + seed))
    if steps:
        tcfg = dataclasses.replace(tcfg, steps=steps, warmup_steps=min(tcfg.warmup_steps, steps // 5),
                                   eval_every=min(tcfg.eval_every, steps))
    model, history = fit_model(train, None, mcfg, tcfg, progress=False)
    prior = chain = None
    if model.has_categories:
        prior = torch.exp(model.category_head.log_prior()).detach().cpu().numpy().astype(np.float64)
    if mcfg.learner == "ca_chain":
        z0 = torch.zeros(1, mcfg.embed_dim)
        with torch.no_grad():
            chain = torch.sigmoid(model.heads(z0))[0].cpu().numpy().astype(np.float64)  # (N, K)
    objective = "LL" if cfg.fit.density_weight >= 1.0 else "CLL"
    return Fitted(
        spec=spec, affordances=affordances, objective=objective,
        fixed=None if mcfg.learner == "dp" else mcfg.fixed_labels,
        factors_fn=lambda fr: model.factors(fr.images), features_fn=lambda fr: model.embed(fr.images),
        history=_learned_history(history), prior=prior, chain_prob=chain, raw=model,
    )


def _learned_history(history: list[dict]) -> list[dict]:
    """The training loop's evaluations as ``iter`` (step), per-frame ``cll``, ``ll`` and ``train_error``."""
    out = []
    for rec in _history(history):
        r = {"iter": rec.get("step", rec["iter"])}
        n = rec.get("train/n_weak", 0.0) + rec.get("train/n_strong", 0.0)
        if n > 0:
            r["cll"] = (rec.get("train/cll_weak", 0.0) + rec.get("train/cll_strong", 0.0)) / n
            if "train/log_p_x" in rec:
                r["ll"] = r["cll"] + rec["train/log_p_x"]  # eq. 29
        if "train/error/average" in rec:
            r["train_error"] = rec["train/error/average"]
        out.append(r)
    return out


# -- new affordances on a frozen categorization ---------------------------------------------------
#
# The CA learners are the libraries' own (what a user of ``ClassicCA.learn_new_affordance`` or
# ``cap_torch.models.learn_new_affordance`` gets); this module only adapts them to ``Frames``.


def chain_probability(*, q: np.ndarray, y: np.ndarray, eps: float) -> np.ndarray:
    """P(A = 1 | c) (N,) from posteriors ``q`` (F, N) and outcomes ``y`` (F,) (eqs. 67-68).

    A category no training frame reaches gets 1/2. Computed by the library's
    ``cap_torch.models.new_affordance.clipped_rate``.
    """
    from cap_torch.models.new_affordance import clipped_rate

    q_t = torch.as_tensor(np.asarray(q, dtype=np.float64))  # (F, N)
    y_t = torch.as_tensor(np.asarray(y, dtype=np.float64))  # (F,)
    p, _, _ = clipped_rate(y_t, torch.ones(len(y_t), dtype=torch.bool), q_t, eps=eps)  # eqs. 67-68
    return p.double().numpy()  # (N,)


def _logistic(X: np.ndarray, y: np.ndarray, w: np.ndarray, l2: float) -> np.ndarray:
    """Weighted logistic regressions, one per column of ``w`` (F, B): coef (B, D+1)."""
    y2 = np.broadcast_to(y[:, None], w.shape)
    coef, _ = irls(X=X, y=y2, w=w, l2=l2, l2_bias=1e-3, max_iter=50, warn_convergence=False)
    return coef


def _is_classic(base: Fitted | None) -> bool:
    from cap_torch.classic import ClassicCA

    return base is not None and isinstance(base.raw, ClassicCA)


def _is_learned(base: Fitted | None) -> bool:
    return base is not None and base.raw is not None and hasattr(base.raw, "category_head")


@dataclass
class NewAffordanceModel:
    """A learned new affordance: ``factors(frames) -> (log_post (B, N), logits (B, N, 1))``.

    ``library`` holds the library's own answer where one was used: a classic ``NewAffordance``
    (its ``factors`` take the base's features) or a ``NewAffordanceHead`` (its ``factors`` take
    images). ``chain`` is P(A = 1 | c) (N,) of eq. 68 and ``coef`` (N, D+1) the per-category
    classifiers when the experiments hold them.
    """

    kind: str
    base: Fitted | None
    mean: np.ndarray | None = None
    scale: np.ndarray | None = None
    chain: np.ndarray | None = None  # (N,)
    coef: np.ndarray | None = None  # (N, D+1) or (1, D+1)
    dp: Fitted | None = None
    library: object = None

    def _x(self, frames: Frames) -> np.ndarray:
        return (self.base.features(frames) - self.mean) / self.scale

    def factors(self, frames: Frames) -> tuple[np.ndarray, np.ndarray]:
        if self.kind == "dp":
            return self.dp.factors(frames)
        if self.kind == "probe":
            logits = decision(X=self._x(frames), coef=self.coef)  # (B, 1)
            return np.zeros((len(frames), 1)), logits[:, :, None]
        if self.library is not None:
            from cap_torch.classic.estimator import NewAffordance

            if isinstance(self.library, NewAffordance):
                lp, lg = self.library.factors(self.base.features(frames))  # (B, N), (B, N, 1)
            else:
                with torch.no_grad():
                    lp, lg = self.library.factors(frames.images)  # (B, N), (B, N, 1)
            return _np(lp).astype(np.float64), _np(lg).astype(np.float64)
        log_post, _ = self.base.factors(frames)
        if self.kind == "ca_chain":
            logit = np.log(self.chain) - np.log1p(-self.chain)  # (N,)
            return log_post, np.broadcast_to(logit[None, :, None], (*log_post.shape, 1)).copy()
        return log_post, decision(X=self._x(frames), coef=self.coef)[:, :, None]  # (B, N, 1)


def learn_new_affordance(kind: str, base: Fitted | None, train: Frames, name: str, *, eps: float, l2: float,
                         standardise_on: Frames | None = None, dp_fit: Callable[[Frames], Fitted] | None = None
                         ) -> NewAffordanceModel:
    """Learn affordance ``name`` from the measured frames of ``train`` with learner ``kind``.

    ``ca_full`` is the libraries' two-step method of section 6.6.4: ``ClassicCA.learn_new_affordance``
    on the base's own features for a classic base, ``cap_torch.models.learn_new_affordance`` for a
    learned one (both with their own regularisation; ``l2`` and ``standardise_on`` do not apply).
    ``ca_chain`` is step 1 alone (eqs. 67-68): the learned library with ``classifiers=False``, and
    :func:`chain_probability` (the library's clipping) on p(c | x) for a classic base. ``probe``
    (``l2``, features standardised on ``standardise_on``) and ``dp`` are the experiments' own. A
    base that is neither library model (tests) goes through the classic library's
    ``new_affordance_classifiers`` on its standardised features with ``l2``.
    """
    y, mask = targets(train, [name])
    known = mask[:, 0]
    if known.sum() < 1:
        raise CapError(f"no frame of the training set measures {name!r}")
    if kind == "dp":
        return NewAffordanceModel("dp", None, dp=dp_fit(train))
    if kind not in ("ca_chain", "ca_full", "probe"):
        raise CapError(f"unknown new-affordance learner {kind!r}; use ca_chain, ca_full, probe or dp")
    sub = train.subset(np.flatnonzero(known))
    yk = y[known, 0]
    if kind in ("ca_chain", "ca_full") and _is_learned(base):
        from cap_torch.models.new_affordance import learn_new_affordance as learned_new

        head = learned_new(base.raw, sub, name, eps=eps, classifiers=kind == "ca_full")
        return NewAffordanceModel(kind, base, chain=head.p.double().cpu().numpy(), library=head)
    if kind == "ca_full" and _is_classic(base):
        lib = base.raw.learn_new_affordance(base.features(sub), yk, eps=eps)
        p = chain_probability(q=np.exp(base.factors(sub)[0]), y=yk, eps=eps)  # (N,) for reference only
        return NewAffordanceModel("ca_full", base, chain=p, coef=lib.coef[:, 0], library=lib)
    if kind == "ca_chain":
        q = np.exp(base.factors(sub)[0])  # (F, N): p(c | x), nothing else is measured
        return NewAffordanceModel("ca_chain", base, chain=chain_probability(q=q, y=yk, eps=eps))
    ref = base.features(standardise_on if standardise_on is not None else sub)
    mean, scale = ref.mean(0), ref.std(0) + 1e-6
    x = (base.features(sub) - mean) / scale
    if kind == "probe":
        return NewAffordanceModel("probe", base, mean, scale, coef=_logistic(x, yk, np.ones((len(yk), 1)), l2))
    # ca_full on a base that only exposes posteriors and features
    from cap_torch.classic.algorithms import new_affordance_classifiers
    from cap_torch.classic.config import ClassicConfig

    q = np.exp(base.factors(sub)[0])  # (F, N), eq. 39's weights
    ccfg = ClassicConfig(n_categories=q.shape[1], l2=l2, l2_bias=1e-3)
    _, _, coef = new_affordance_classifiers(x, q, yk[:, None], np.ones((len(yk), 1), bool), eps, ccfg)
    return NewAffordanceModel("ca_full", base, mean, scale, chain=chain_probability(q=q, y=yk, eps=eps),
                              coef=coef[:, 0])
