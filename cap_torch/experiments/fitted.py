"""What the experiments hold of a trained learner, and what a pipeline of learners provides.

A :class:`Fitted` wraps a :class:`cap_torch.interface.FittedModel` with the map from
``Frames`` to that model's inputs, so every learner answers
``fitted.factors(frames) -> (log_post (B, N), logits (B, N, K))`` in NumPy. A :class:`Pipeline`
(the classic algorithms, the learned models, or one a user adds) says how to train its learners;
:data:`~.registry.PIPELINES` holds them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from cap_torch.data import Frames
from cap_torch.errors import CapError
from cap_torch.experiments.config import ExperimentsConfig
from cap_torch.experiments.protocols import columns
from cap_torch.experiments.registry import PIPELINES
from cap_torch.interface import Factors, FittedModel

#: A pipeline's answer for a new affordance on a frozen categorization (section 6.6):
#: ``(answer on the base's inputs, P(A = 1 | c) (N,), per-category coefficients or None)``,
#: or None where the pipeline leaves that learner to the experiments.
NewAnswer = tuple[Factors, np.ndarray, np.ndarray | None] | None


class Pipeline(Protocol):
    """A family of learners the experiments run side by side (one module each)."""

    scratch: str  # the learner trained from scratch on a new affordance (a DP)
    probe_base: str | None  # the learner whose frozen encoder the linear probe reads, if any

    def names(self, cfg: ExperimentsConfig) -> tuple[str, ...]:
        """The learners of this pipeline a run of ``cfg`` trains."""
        ...

    def label(self, name: str) -> str:
        """The learner's name in the report (``"C3"``, ``"CNN-ca_chain"``)."""
        ...

    def family(self, name: str) -> str:
        """``"dp"``, ``"chain"`` or ``"full"``."""
        ...

    def settings(self, cfg: ExperimentsConfig) -> dict:
        """The settings a cached result depends on."""
        ...

    def starts_from(self, name: str) -> str | None:
        """The learner of this pipeline whose fit on the same frames this one starts from."""
        ...

    def new_affordance_base(self, cfg: ExperimentsConfig) -> str:
        """The learner whose categorization is frozen for new affordances."""
        ...

    def scratch_draws(self, cfg: ExperimentsConfig) -> int | None:
        """Draws of a learning curve the scratch learner trains on (None: all)."""
        ...

    def fit(self, spec: Spec, train: Frames, affordances: tuple[str, ...], cfg: ExperimentsConfig, *, seed: int,
            feature_cache: dict | None, init: Fitted | None, features: Callable | None, steps: int) -> Fitted:
        ...


def pipeline(name: str) -> Pipeline:
    if name not in PIPELINES:
        raise CapError(f"unknown pipeline {name!r}; use one of {sorted(PIPELINES)}")
    return PIPELINES[name]



def memo_get(memo: dict, obj: Any, what: str) -> Any:
    """What :func:`memo_put` stored for this very ``obj`` under ``what``, else None. Entries are
    keyed by ``(id(obj), what)`` and hold ``obj``: an id is unique only among live objects, so a
    hit must be the object itself."""
    hit = memo.get((id(obj), what))
    return hit[1] if hit is not None and hit[0] is obj else None


def memo_put(memo: dict, obj: Any, what: str, value: Any) -> None:
    """Store ``value`` for ``obj`` under ``what`` (the entry keeps ``obj`` alive)."""
    memo[(id(obj), what)] = (obj, value)

@dataclass(frozen=True)
class Spec:
    """What to train: learner ``name`` of pipeline ``pipeline``."""

    pipeline: str
    name: str

    @property
    def label(self) -> str:
        return pipeline(self.pipeline).label(self.name)

    @property
    def family(self) -> str:
        return pipeline(self.pipeline).family(self.name)


@dataclass
class Fitted:
    """A trained learner reduced to what the experiments need."""

    spec: Spec
    model: FittedModel
    inputs: Callable[[Frames], Any]  # frames -> what ``model.factors`` takes
    appearance_fn: Callable[[Frames], Any]  # what a new affordance is learned on (features, embeddings)
    objective: str  # "LL" or "CLL"
    fixed: bool | None  # category labels fixed in training; None for DP
    history: list[dict] = field(default_factory=list)  # one dict per iteration / evaluation
    # the pipeline's own new-affordance learner: (kind, training frames, outcomes, name, eps) -> NewAnswer
    new_affordance: Callable[[str, Frames, np.ndarray, str, float], NewAnswer] | None = None
    _memo: dict = field(default_factory=dict, repr=False)

    @property
    def affordances(self) -> tuple[str, ...]:
        return self.model.affordances

    @property
    def prior(self) -> np.ndarray | None:
        return self.model.prior

    @property
    def chain_probability(self) -> np.ndarray | None:
        return self.model.chain_probability

    def _cached(self, what: str, frames: Frames, fn):
        # a frozen model sees the same test set for every draw of a learning curve
        hit = memo_get(self._memo, frames, what)
        if hit is not None:
            return hit
        out = fn(frames)
        if len(frames) >= 100:
            memo_put(self._memo, frames, what, out)
        return out

    def factors(self, frames: Frames) -> tuple[np.ndarray, np.ndarray]:
        def run(fr):
            log_post, logits = self.model.factors(self.inputs(fr))
            return as_numpy(log_post), as_numpy(logits)

        return self._cached("factors", frames, run)

    def appearance(self, frames: Frames) -> np.ndarray:
        """The appearance vectors ``(B, D)`` a new affordance's classifiers read."""
        return self._cached("appearance", frames, lambda fr: as_numpy(self.appearance_fn(fr)))


def as_numpy(x) -> np.ndarray:
    """A tensor or array as a float64 NumPy array (a copy)."""
    x = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    return x.astype(np.float64)


def targets(frames: Frames, names) -> tuple[np.ndarray, np.ndarray]:
    """Recorded outcomes ``(F, K)`` (0 where unknown) and their mask for the named columns."""
    cols = columns(frames, names)
    mask = frames.affordance_mask[:, cols].astype(bool)
    return np.where(mask, frames.affordance[:, cols], 0.0).astype(np.float64), mask


def history_records(raw) -> list[dict]:
    """Per-iteration records with lower-case keys (``ll``, ``cll``, ...) and an ``iter`` index."""
    out = []
    for i, rec in enumerate(raw or []):
        rec = dict(rec) if isinstance(rec, dict) else dataclasses.asdict(rec) if dataclasses.is_dataclass(rec) else {}
        clean = {"iter": i}
        for k, v in rec.items():
            if isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool):
                clean[str(k).lower()] = float(v)
        out.append(clean)
    return out
