"""Appearance conditions in the category posterior: which condition a frame was seen under,
from its stage features, weighs the category mixtures' components of that condition.

A model adapted to a new appearance condition (``python -m cap_torch.extend --adapt``; section
8.2.3's change of appearance) has components of each category's mixture per condition k and
stage-feature Gaussians per condition (those of the out-of-distribution flag, with their shared
covariance). The frozen encoder can map the new condition's frames of one category next to the
old condition's frames of another in z, so z alone cannot tell the conditions apart; the stage
features (colour and texture statistics of the early layers) can. With

    g_k(x) = softmax_k( max_{r in k} -1/2 Mahalanobis^2(f(x), mu_r) )      (B, K)
    p_k(z | c) = sum_{m in k} w_cm / W_ck N(z; mu_cm, sigma_cm^2),  W_ck = sum_{m in k} w_cm,

eq. 49's density becomes p(z | c, x) = sum_k g_k(x) p_k(z | c), and p(c | x) is the softmax of
log pi_c + log p(z | c, x). A frame of the old condition (g_0 near 1) is categorised by the old
components alone, as before the adaptation.
"""

from __future__ import annotations

import torch

from cap_torch.models.category_head import diag_gaussian_log_prob

_FAR = -1e30  # a finite "minus infinity": the exported graph and the weight checks want finite numbers


def condition_log_weights(features: torch.Tensor, *, means: torch.Tensor, whiten: torch.Tensor, member: torch.Tensor) -> torch.Tensor:
    """log g_k(x) ``(B, K)`` from stage features ``(B, F)``, Gaussian means ``(R, F)``, the
    whitening matrix ``whiten (F, F)`` (the inverse Cholesky factor of their shared covariance, so
    that the exported graph needs a product, not a triangular solve) and the one-hot ``member
    (R, K)`` of each Gaussian's condition."""
    white = (features.unsqueeze(1) - means) @ whiten.T  # (B, R, F)
    score = -0.5 * white.square().sum(-1)  # (B, R)
    per = (score.unsqueeze(-1) + torch.where(member > 0, 0.0, _FAR)).amax(1)  # (B, K): the closest Gaussian of k
    return torch.log_softmax(per, dim=1)


def gated_log_p_z_given_c(z: torch.Tensor, head, log_g: torch.Tensor, member: torch.Tensor) -> torch.Tensor:
    """log p(z | c, x) = log sum_k g_k(x) p_k(z | c): ``(B, N)`` from z ``(B, D)``, the category
    ``head`` (its components ``(N, M, D)``), log g ``(B, K)`` and the one-hot ``member (M, K)``
    of each component's condition."""
    lw = head.log_weight()  # (N, M)
    hit = torch.where(member > 0, 0.0, _FAR)  # (M, K)
    log_wk = torch.logsumexp(lw.unsqueeze(-1) + hit, dim=1)  # (N, K): log W_ck
    within = lw - log_wk @ member.T  # (N, M): log w_cm / W_c,k(m)
    comp = diag_gaussian_log_prob(z, mean=head.mean, log_var=head.log_var, reg_covar=head.reg_covar)  # (B, N, M)
    return torch.logsumexp(comp + within + (log_g @ member.T).unsqueeze(1), dim=-1)  # (B, N)


def register_buffers(model, cfg, n_features: int) -> None:
    """An adapted model's one-hot memberships: ``component_condition (M, K)`` of its mixture
    components, ``gaussian_condition (R, K)`` of its stage-feature Gaussians, and
    ``condition_whiten (F, F)``, the inverse Cholesky factor of their shared covariance."""
    model.register_buffer("component_condition", torch.zeros(cfg.n_components, cfg.conditions))
    model.register_buffer("gaussian_condition", torch.zeros(cfg.n_categories + cfg.condition_gaussians, cfg.conditions))
    model.register_buffer("condition_whiten", torch.eye(n_features))


def log_joint(model, z: torch.Tensor, log_g: torch.Tensor) -> torch.Tensor:
    """log pi_c + log p(z | c, x): ``(B, N)`` (eq. 49's joint with the condition weights)."""
    return model.category_head.log_prior() + gated_log_p_z_given_c(z, model.category_head, log_g, model.component_condition)


def added_category(model) -> None:
    """A category appended to an adapted model (``add_category``) is learned from frames of the
    first condition: its stage-feature Gaussian, the last row, belongs to it."""
    if model.config.conditions > 1:
        first = torch.eye(model.config.conditions)[:1].to(model.gaussian_condition)
        model.gaussian_condition = torch.cat([model.gaussian_condition, first])
