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
    p(c | x) = sum_k g_k(x) p_k(c | z),  p_k(c | z) = eq. 49 on the components of condition k.

Each condition's posterior is normalised on its own, so components fitted to a few frames of a
new condition (often far likelier than the trained ones, whose frames lie away from their means)
cannot take over a frame of another condition: a frame's posterior moves from the old one by at
most g_new(x) in total variation, and is the old one where the gate is sure of the old condition.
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


def condition_log_p_z_given_c(z: torch.Tensor, head, member: torch.Tensor) -> torch.Tensor:
    """log p_k(z | c) = logsumexp_{m in k}(log w_cm / W_ck + log N(z; mu_cm, sigma_cm^2)): ``(B, N, K)``
    from z ``(B, D)``, the category ``head`` (components ``(N, M, D)``) and the one-hot ``member
    (M, K)`` of each component's condition."""
    lw = head.log_weight()  # (N, M)
    hit = torch.where(member > 0, 0.0, _FAR)  # (M, K)
    log_wk = torch.logsumexp(lw.unsqueeze(-1) + hit, dim=1)  # (N, K): log W_ck
    within = lw - log_wk @ member.T  # (N, M): log w_cm / W_c,k(m)
    comp = diag_gaussian_log_prob(z, mean=head.mean, log_var=head.log_var, reg_covar=head.reg_covar) + within  # (B, N, M)
    return torch.logsumexp(comp.unsqueeze(-1) + hit, dim=2)  # (B, N, K)


def log_posterior(model, z: torch.Tensor, log_g: torch.Tensor, temperature: torch.Tensor) -> torch.Tensor:
    """log p(c | x) = log sum_k g_k(x) softmax_c((log pi_c + log p_k(z | c)) / T): ``(B, N)``, each
    condition's eq. 49 on its own components, mixed by the condition weights ``log_g (B, K)``."""
    joint = model.category_head.log_prior()[:, None] + condition_log_p_z_given_c(z, model.category_head, model.component_condition)
    per = torch.log_softmax(joint / temperature, dim=1)  # (B, N, K): eq. 49 per condition
    return torch.logsumexp(per + log_g.unsqueeze(1), dim=-1)  # (B, N)


def register_buffers(model, cfg, n_features: int) -> None:
    """An adapted model's one-hot memberships: ``component_condition (M, K)`` of its mixture
    components, ``gaussian_condition (R, K)`` of its stage-feature Gaussians, and
    ``condition_whiten (F, F)``, the inverse Cholesky factor of their shared covariance; nothing for
    a model of one condition, so a trained model's weights are what they were."""
    if cfg.conditions == 1:
        return
    model.register_buffer("component_condition", torch.zeros(cfg.n_components, cfg.conditions))
    model.register_buffer("gaussian_condition", torch.zeros(cfg.n_categories + cfg.condition_gaussians, cfg.conditions))
    model.register_buffer("condition_whiten", torch.eye(n_features))


def added_category(model) -> None:
    """A category appended to an adapted model (``add_category``) is learned from frames of the
    first condition: its stage-feature Gaussian, the last row, belongs to it."""
    if model.config.conditions > 1:
        first = torch.eye(model.config.conditions)[:1].to(model.gaussian_condition)
        model.gaussian_condition = torch.cat([model.gaussian_condition, first])


def embed(model, images, *, batch_size: int = 512) -> tuple[torch.Tensor, torch.Tensor | None]:
    """z ``(B, D)`` of ``images`` and, for a model adapted to several conditions, their log
    condition weights ``(B, K)`` (None otherwise): what ``model.factors_from_z`` needs to give
    the factors ``model.factors`` gives."""
    from cap_torch.models import ood

    if model.config.conditions == 1:
        return model.embed(images, batch_size=batch_size), None
    feats, z = model.batched(images, lambda p: ood.stage_features(model.encoder, p, with_z=True), batch_size)
    with torch.no_grad():
        return z, model.log_condition(feats)


def z_and_factors(model, pixels: torch.Tensor) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
    """z (``(B, D)``, ``(B, K, D)`` for DP with separate encoders) and the factors
    ``model.factors_from_pixels`` gives, from one encoder pass over float frames ``pixels``."""
    from cap_torch.models import ood

    if model.config.conditions > 1:
        feats, z = ood.stage_features(model.encoder, pixels, with_z=True)
        return z, model.factors_from_z(z, log_condition=model.log_condition(feats))
    z = model.embed_pixels(pixels)
    return z, model.factors_from_z(z)
