"""Temperature scaling of a trained model's two factors, fitted on held-out outcomes.

A model trained to near-zero training loss on a few dozen objects is over-confident on new
ones. Temperature scaling divides the category scores and the affordance logits by positive
scalars fitted to minimise the negative log-likelihood of held-out measured outcomes under
eq. 60's marginal; it keeps the fitted weights and, for DP, every decision (a logit's sign does
not change). The temperatures are buffers of :class:`~cap_torch.models.CAPModel`, so they travel
in the checkpoint and in the ONNX export.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

#: Temperatures are kept within [1 / LIMIT, LIMIT].
LIMIT = 20.0


def scaled_marginal_log_prob(log_post: torch.Tensor, logits: torch.Tensor, *, log_t_category: torch.Tensor,
                             log_t_affordance: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """log p(a^k = 1 | x) and log p(a^k = 0 | x) (eq. 60) with the scores of ``log_post (B, N)``
    divided by exp(``log_t_category``) and ``logits (B, N, K)`` by exp(``log_t_affordance``) (K,)."""
    lp = torch.log_softmax(log_post / log_t_category.exp(), dim=1).unsqueeze(-1)  # (B, N, 1)
    lg = logits / log_t_affordance.exp()  # (B, N, K)
    return torch.logsumexp(lp + F.logsigmoid(lg), dim=1), torch.logsumexp(lp + F.logsigmoid(-lg), dim=1)  # (B, K) x2


def temperature_nll(log_post, logits, targets, mask, *, log_t_category, log_t_affordance) -> torch.Tensor:
    """Mean negative log-likelihood of the observed outcomes ``targets (B, K)`` where ``mask``."""
    log1, log0 = scaled_marginal_log_prob(log_post, logits, log_t_category=log_t_category, log_t_affordance=log_t_affordance)
    ll = torch.where(targets > 0.5, log1, log0)  # (B, K)
    return -(ll * mask).sum() / mask.sum().clamp_min(1)


def fit_temperatures(log_post: torch.Tensor, logits: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor, *,
                     categories: bool = True, max_iter: int = 100) -> tuple[float, torch.Tensor]:
    """The category temperature and the per-affordance temperatures ``(K,)`` minimising
    :func:`temperature_nll` (L-BFGS in log space). ``categories=False`` keeps the category
    temperature at 1 (DP, whose single category makes it meaningless)."""
    lp, lg = log_post.detach().double(), logits.detach().double()
    y, m = targets.detach().double(), mask.detach().double()
    k = lg.shape[-1]
    log_tc = torch.zeros((), dtype=torch.float64, requires_grad=categories)
    log_ta = torch.zeros(k, dtype=torch.float64, requires_grad=True)
    params = [log_ta, log_tc] if categories else [log_ta]
    opt = torch.optim.LBFGS(params, lr=0.5, max_iter=max_iter, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = temperature_nll(lp, lg, y, m, log_t_category=log_tc, log_t_affordance=log_ta)
        loss.backward()
        return loss

    opt.step(closure)
    bound = float(torch.log(torch.tensor(LIMIT)))
    tc = float(log_tc.detach().clamp(-bound, bound).exp())
    ta = log_ta.detach().clamp(-bound, bound).exp()
    # an affordance never observed has no gradient and keeps 1
    ta = torch.where(m.sum(0) > 0, ta, torch.ones_like(ta))
    return tc, ta.float()


@torch.no_grad()
def fit_temperature(model, data, *, batch_size: int = 512) -> tuple[float, torch.Tensor]:
    """Fit and store ``model``'s temperatures on ``data`` (a ``FrameTensors`` of held-out frames,
    scored on its observed outcomes). Returns ``(category_temperature, affordance_temperature (K,))``."""
    model.category_temperature.fill_(1.0)
    model.affordance_temperature.fill_(1.0)
    log_post, logits = model.factors(data.images, batch_size=batch_size)
    with torch.enable_grad():
        tc, ta = fit_temperatures(log_post, logits, data.affordance, data.mask.float(), categories=model.has_categories)
    model.category_temperature.fill_(tc)
    model.affordance_temperature.copy_(ta.to(model.affordance_temperature))
    return tc, ta


#: Candidate frame correlations for :func:`fit_track_correlation`.
CORRELATIONS = (0.0, 0.02, 0.05, 0.1, 0.2, 0.35, 0.5, 0.75, 1.0)


def fusion(model, *, correlation: float | None = None, affordance_correlation: float | None = None, attention=None) -> dict:
    """The keyword arguments of :func:`cap_torch.inference.fuse_tracks` that ``model`` (a
    :class:`~cap_torch.models.CAPModel` or a pool) was calibrated with: its category prior, frame
    correlation and, where fitted, its affordance prior and affordance correlation. ``correlation``
    / ``affordance_correlation`` replace the model's own values (for fitting them). ``attention``
    (:func:`track_attention` of the frames to be fused) is passed on when it is not ``None``."""
    log_prior = model.category_head.log_prior().detach().cpu() if model.has_categories else None
    prior = getattr(model, "affordance_prior", None)
    rho_a = float(getattr(model, "affordance_correlation", 1.0)) if affordance_correlation is None else affordance_correlation
    return {"log_prior": log_prior, "correlation": float(model.track_correlation) if correlation is None else correlation,
            "affordance_prior": None if prior is None else prior.detach().cpu(), "affordance_correlation": rho_a,
            **({} if attention is None else {"attention": attention})}


def track_attention(model, images, *, batch_size: int = 512):
    """The bag attention's scores ``(B, K)`` of ``model`` on ``images`` (the per-frame weights of
    :func:`cap_torch.inference.fuse_tracks`), or ``None`` for a model (or pool) trained without bags."""
    fn = getattr(model, "track_attention", None)
    return None if fn is None else fn(images, batch_size=batch_size)


def track_nll(log_post, logits, track, targets, mask, **fusion) -> float:
    """Mean negative log-likelihood of every frame's observed outcomes under its track's fused
    marginals (:func:`cap_torch.inference.fuse_tracks` with keywords ``fusion``, then eq. 60)."""
    from cap_torch import inference

    ids, fp, fl = inference.fuse_tracks(log_post, logits, track, **fusion)
    # in float64: a confident track's p rounds to 1 in float32, and 0 * log(0) would be NaN
    p = inference.marginal(fp.double(), fl.double()).clamp(1e-12, 1 - 1e-12)[torch.searchsorted(ids, torch.as_tensor(track).long())]  # (B, K)
    y, m = torch.as_tensor(targets, dtype=p.dtype), torch.as_tensor(mask).bool()
    ll = torch.where(m, torch.where(y > 0.5, p.log(), torch.log1p(-p)), 0.0)
    return float(-ll.sum() / m.sum().clamp_min(1))


def _choose(scores: list[float], *, ties_keep_larger: bool = False) -> float:
    """The correlation of the least score; ties keep the smaller correlation (the larger with
    ``ties_keep_larger``)."""
    return CORRELATIONS[min(range(len(scores)), key=lambda i: (scores[i], -i if ties_keep_larger else i))]


@torch.no_grad()
def fit_track_correlation(model, data, *, batch_size: int = 512) -> float:
    """Choose ``model.track_correlation`` among :data:`CORRELATIONS` by the held-out track NLL
    (:func:`track_nll`) of ``data`` (a ``FrameTensors``); ties keep the smaller correlation."""
    log_post, logits = model.factors(data.images, batch_size=batch_size)
    att = track_attention(model, data.images, batch_size=batch_size)
    best = _choose([track_nll(log_post, logits, data.track, data.affordance, data.mask, **fusion(model, correlation=r, attention=att))
                    for r in CORRELATIONS])
    model.track_correlation.fill_(best)
    return best


#: Affordance rates are clipped to [RATE_EPS, 1 - RATE_EPS] before their logit is taken.
RATE_EPS = 1e-3


def affordance_rates(log_post: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    """p(a^k = 1 | c) ``(N, K)``: each category's mean predicted probability over frames, every frame
    counted by its posterior ``p(c | x)``: the rate a frame that shows nothing beyond its category
    is predicted at."""
    q = log_post.exp()  # (B, N)
    p = torch.sigmoid(logits)  # (B, N, K)
    return (q.unsqueeze(-1) * p).sum(0) / q.sum(0).clamp_min(1e-12).unsqueeze(-1)  # (N, K)


@torch.no_grad()
def fit_affordance_fusion(model, data, *, batch_size: int = 512) -> float:
    """Fit ``model.affordance_prior`` (the logits of :func:`affordance_rates` on held-out frames
    ``data``) and choose ``model.affordance_correlation`` among :data:`CORRELATIONS` by the track
    NLL with the model's frame correlation; 1 keeps the averaged logits of
    :func:`cap_torch.inference.fuse_tracks`. Ties keep the larger correlation (the average)."""
    log_post, logits = model.factors(data.images, batch_size=batch_size)
    rate = affordance_rates(log_post, logits).clamp(RATE_EPS, 1 - RATE_EPS)
    model.affordance_prior.copy_(torch.logit(rate).to(model.affordance_prior))
    att = track_attention(model, data.images, batch_size=batch_size)
    best = _choose([track_nll(log_post, logits, data.track, data.affordance, data.mask,
                              **fusion(model, affordance_correlation=r, attention=att))
                    for r in CORRELATIONS], ties_keep_larger=True)
    model.affordance_correlation.fill_(best)
    return best
