"""The typed interface every fitted category-affordance model offers (section 5.6).

At test time a CA model, learned or classic, reduces to two factors of its inputs (frames for a
:class:`~cap_torch.models.CAPModel`, histogram features for the classic
:class:`~cap_torch.classic.ClassicCA`):

- ``log_post``: log p(c | x), ``(B, N)``;
- ``logits``: logit p(a^k = 1 | c, x), ``(B, N, K)``; DP is the one-category case ``N = 1``.

:class:`~cap_torch.models.CAPModel`, :class:`~cap_torch.models.CAPEnsemble` and
:class:`~cap_torch.classic.ClassicCA` implement :class:`FittedModel`; a new affordance learned on a
frozen categorization (``NewAffordanceHead``, the classic ``NewAffordance``) is a :class:`Factors`.
The code that drives several learners (``cap_torch.experiments``' runner and units, through
``experiments.fitted.Fitted``) sees them only through these protocols; each pipeline's own module
knows its model's class. :mod:`cap_torch.inference` and :mod:`cap_torch.metrics` take the two
factors.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Factors(Protocol):
    """Anything that maps its inputs to the two factors (a model, or a new affordance on one)."""

    def factors(self, inputs: Any) -> tuple[Any, Any]:
        """``(log_post (B, N), logits (B, N, K))`` as arrays or tensors."""
        ...


@runtime_checkable
class FittedModel(Factors, Protocol):
    """A trained CA or DP model: its two factors and the parameters its categorization exposes."""

    @property
    def affordances(self) -> tuple[str, ...]:
        """The K affordances, in the order of the last axis of ``logits``."""
        ...

    @property
    def n_categories(self) -> int:
        """N, the width of ``log_post`` (1 for DP)."""
        ...

    @property
    def prior(self) -> np.ndarray | None:
        """P(C) ``(N,)`` as float64; None for DP, which has no categories."""
        ...

    @property
    def chain_probability(self) -> np.ndarray | None:
        """P(a^k = 1 | c) ``(N, K)`` as float64 for a CA-chain model (eq. 18); None otherwise."""
        ...
