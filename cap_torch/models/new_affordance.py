"""Learning a new affordance on a frozen categorization (section 6.6).

Two steps (section 6.6.4): estimate P(A^new = 1 | c) from posterior-weighted counts, clipped
to [eps, 1 - eps] (eqs. 67-68); then, only for categories whose estimate is not within eps of
0 or 1, fit a category-specific logistic classifier on the frozen embedding, each frame
weighted by its category posterior (eqs. 39 and 43). The encoder and the mixtures never change.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from cap_torch import inference
from cap_torch.errors import CapError
from cap_torch.models import conditions


def clipped_rate(y: torch.Tensor, observed: torch.Tensor, q: torch.Tensor, *, eps: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Posterior-weighted rate of ``y = 1`` per category.

    ``y (S,)`` in {0, 1}, ``observed (S,)`` bool (the set S_k of eq. 40), ``q (S, N)`` category
    posteriors. Returns ``(p (N,), p_hat (N,), weight (N,))``: the clipped estimate of eq. 68,
    the raw one of eq. 67 (0.5 where a category has no weight) and sum_n q_nc over S_k.
    The classic ``cap_torch.classic.models.chain_probabilities`` is pinned to this by a test.
    """
    obs = observed.bool()
    w = q[obs].double()  # (S_k, N)
    yy = y[obs].double().unsqueeze(1)  # (S_k, 1)
    num = (w * yy).sum(0)  # (N,)
    den = w.sum(0)  # (N,)
    p_hat = torch.where(den > 0, num / den.clamp_min(1e-300), torch.full_like(den, 0.5))  # eq. 67
    p = p_hat.clamp(eps, 1 - eps)  # eq. 68
    return p.float(), p_hat.float(), den.float()


def fit_logistic(z: torch.Tensor, y: torch.Tensor, w: torch.Tensor, *, l2: float = 1e-2, n_iter: int = 30) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted L2-regularised logistic regression by IRLS (Newton steps, eq. 43).

    ``z (S, D)``, ``y (S,)`` in {0, 1}, ``w (S,)`` >= 0. Returns ``(weight (D,), bias ())``.
    Each Newton system is solved by a Cholesky factorisation, never an explicit inverse. This is
    ``cap_torch.classic.irls.irls`` with ``l2 * max(sum w, 1)`` on the weights and 1e-8 on the bias
    (a test pins the two together).
    """
    x = torch.cat([z.double(), torch.ones(len(z), 1, dtype=torch.float64)], 1)  # (S, D+1)
    y, w = y.double(), w.double()
    theta = torch.zeros(x.shape[1], dtype=torch.float64)
    reg = torch.full((x.shape[1],), l2 * max(float(w.sum()), 1.0), dtype=torch.float64)
    reg[-1] = 1e-8  # the bias is not shrunk
    for _ in range(n_iter):
        p = torch.sigmoid(x @ theta)  # (S,)
        grad = x.T @ (w * (p - y)) + reg * theta  # (D+1,)
        hess = (x * (w * p * (1 - p)).unsqueeze(1)).T @ x + torch.diag(reg)  # (D+1, D+1)
        chol = torch.linalg.cholesky(hess)
        step = torch.cholesky_solve(grad.unsqueeze(1), chol).squeeze(1)
        theta = theta - step
        if step.abs().max() < 1e-8:
            break
    return theta[:-1].float(), theta[-1].float()


class NewAffordanceHead(nn.Module):
    """One new affordance on top of a frozen :class:`CAPModel`.

    ``p (N,)``: the clipped P(A^new = 1 | c) (eq. 68); ``classifier (N,)``: categories that got
    a logistic classifier (step 2) instead of the constant; ``weight (N, D)``, ``bias (N,)``.
    """

    def __init__(self, base, name: str, p: torch.Tensor, p_hat: torch.Tensor, classifier: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> None:
        super().__init__()
        self.base = base
        self.name = name
        for p_ in base.parameters():
            p_.requires_grad_(False)
        self.register_buffer("p", p)
        self.register_buffer("p_hat", p_hat)
        self.register_buffer("classifier", classifier)
        self.register_buffer("weight", weight)
        self.register_buffer("bias", bias)

    def logits_from_z(self, z: torch.Tensor) -> torch.Tensor:
        """logit p(a^new = 1 | c, z): ``(B, N, 1)``."""
        lin = z @ self.weight.T + self.bias  # (B, N)
        const = torch.logit(self.p).expand_as(lin)  # (B, N) eq. 68's constant
        return torch.where(self.classifier, lin, const).unsqueeze(-1)

    def head_parameters(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(bias (N,), weight (N, D))`` of this affordance as one classifier per category: the
        fitted one where step 2 ran, zero weights and eq. 68's logit elsewhere (what
        :meth:`CAPModel.add_affordance` takes; its logits are :meth:`logits_from_z`'s)."""
        bias = torch.where(self.classifier, self.bias, torch.logit(self.p))  # (N,)
        weight = torch.where(self.classifier[:, None], self.weight, torch.zeros_like(self.weight))  # (N, D)
        return bias, weight

    def merge_into(self, model) -> int:
        """Append this affordance to ``model`` (its base, or a copy of it) with
        :meth:`CAPModel.add_affordance`; CA-chain models take the constants alone."""
        if model.config.learner == "ca_chain" and bool(self.classifier.any()):
            raise CapError("a ca_chain model holds P(A | c) alone; learn the affordance with classifiers=False")
        bias, weight = self.head_parameters()
        return model.add_affordance(self.name, bias=bias, weight=None if model.config.learner == "ca_chain" else weight)

    def factors(self, images, *, batch_size: int = 512) -> tuple[torch.Tensor, torch.Tensor]:
        """``(log_post (B, N), logits (B, N, 1))`` for the new affordance."""

        def fn(pixels):
            z = self.base.embed_pixels(pixels)
            return self.base.category_head.log_posterior(z), self.logits_from_z(z)

        return self.base.batched(images, fn, batch_size)


def _posterior(model, frames, sel: np.ndarray, col: int, log_post: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    """p(c | x_n, a_n) ``(S, N)`` from the outcomes of the model's own affordances measured on
    rows ``sel`` of ``frames`` (never column ``col``, the new one); p(c | x_n) where there are none."""
    names = list(frames.affordance_names)
    known = [(j, names.index(a)) for j, a in enumerate(model.config.affordances) if a in names and names.index(a) != col]
    if not known:
        return log_post.exp()
    m = np.zeros((len(sel), model.config.n_affordances), dtype=bool)
    v = np.zeros_like(m, dtype=np.float32)
    for j, c in known:
        m[:, j] = np.asarray(frames.affordance_mask)[sel, c]
        v[:, j] = np.where(m[:, j], np.asarray(frames.affordance)[sel, c], 0.0)
    if not m.any():
        return log_post.exp()
    return inference.category_posterior(log_post, logits, torch.from_numpy(v), torch.from_numpy(m)).float()  # eq. 61's weights


def _column(frames, affordance: int | str) -> int:
    """The column of ``frames``' affordances that ``affordance`` (a name or an index) names."""
    names = list(frames.affordance_names)
    if isinstance(affordance, str):
        if affordance not in names:
            raise CapError(f"affordance {affordance!r} is not in the frames ({names})")
        return names.index(affordance)
    col = int(affordance)
    if not 0 <= col < len(names):
        raise CapError(f"affordance index {col} is outside 0..{len(names) - 1}")
    return col


def learn_new_affordance(
    model,
    frames,
    affordance: int | str,
    *,
    eps: float = 0.05,
    use_known_affordances: bool = True,
    l2: float = 1e-2,
    min_weight: float = 3.0,
    classifiers: bool = True,
    z: torch.Tensor | None = None,
    log_condition: torch.Tensor | None = None,
) -> NewAffordanceHead:
    """Learn affordance ``affordance`` (a name or a column of ``frames``) on ``model``'s frozen
    categorization, from the frames where it is observed.

    Category posteriors are p(c | x_n), or p(c | x_n, a_n) when ``use_known_affordances`` and
    the frames also carry outcomes of the model's own affordances (section 6.6.4). Step 2 fits a
    classifier for a category only when its estimate is strictly between eps and 1 - eps and it
    has at least ``min_weight`` posterior mass; ``classifiers=False`` stops after step 1
    (the CA-chain answer of section 6.6.2). ``z (F, D)``, the model's embeddings of every row of
    ``frames`` when the caller already has them (with ``log_condition``, their log condition
    weights, for a model adapted to appearance conditions: :func:`cap_torch.models.conditions.embed`),
    saves the encoder passes.
    """
    if not model.has_categories:
        raise CapError("learn_new_affordance needs a CA model (ca_full or ca_chain); for DP train a new DP model with fit()")
    if not 0.0 <= eps < 0.5:
        raise CapError(f"eps={eps!r} must be in [0, 0.5)")
    names, col = list(frames.affordance_names), _column(frames, affordance)
    obs = torch.from_numpy(np.asarray(frames.affordance_mask)[:, col].astype(bool))
    if not obs.any():
        raise CapError(f"no frame has an observed value of {names[col]!r}; nothing to learn from")
    sel = obs.nonzero().flatten().numpy()
    y = torch.from_numpy(np.asarray(frames.affordance, dtype=np.float32)[sel, col])
    if not torch.isfinite(y).all() or ((y != 0) & (y != 1)).any():
        raise CapError(f"observed values of {names[col]!r} must be 0 or 1")
    if z is None:
        z, log_condition = conditions.embed(model, np.asarray(frames.images)[sel])  # (S, D)
    elif z.shape[0] != len(obs):
        raise CapError(f"z has {z.shape[0]} rows but the frames {len(obs)}")
    else:
        rows = torch.from_numpy(sel)
        z, log_condition = z[rows], None if log_condition is None else log_condition[rows]
    with torch.no_grad():
        log_post, logits = model.factors_from_z(z, log_condition=log_condition)  # (S, N), (S, N, K)
    q = _posterior(model, frames, sel, col, log_post, logits) if use_known_affordances else log_post.exp()
    p, p_hat, weight = clipped_rate(y, torch.ones_like(y, dtype=torch.bool), q, eps=eps)  # step 1
    n, d = q.shape[1], z.shape[1]
    use = classifiers & (p_hat > eps) & (p_hat < 1 - eps) & (weight >= min_weight)  # step 2 (6.6.4)
    w_all, b_all = torch.zeros(n, d), torch.logit(p)
    for c in torch.nonzero(use).flatten().tolist():
        w_all[c], b_all[c] = fit_logistic(z, y, q[:, c], l2=l2)
    return NewAffordanceHead(model, names[col], p, p_hat, use, w_all, b_all)
