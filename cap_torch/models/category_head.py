"""The category head: a diagonal Gaussian mixture per category in embedding space, turned into
p(c | z) by the softmax-with-mixture form of eq. 49.

Being generative in z, the head also gives p(z | c) and p(z), so a category can be appended
without touching the others (section 8.2.3) and frames far from every category can be flagged.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from cap_torch.errors import CapError

LOG_2PI = math.log(2 * math.pi)


def diag_gaussian_log_prob(z: torch.Tensor, *, mean: torch.Tensor, log_var: torch.Tensor, reg_covar: float) -> torch.Tensor:
    """log N(z; mean, exp(log_var) + reg_covar) for every component: ``(B, *C)``.

    ``z`` is ``(B, D)``; ``mean`` and ``log_var`` are ``(*C, D)`` for any component shape ``C``.
    """
    var = log_var.exp() + reg_covar  # (*C, D)
    zz = z.reshape(z.shape[0], *([1] * (mean.ndim - 1)), z.shape[1])  # (B, 1.., D)
    sq = (zz - mean).square() / var  # (B, *C, D)
    return -0.5 * (sq + var.log() + LOG_2PI).sum(-1)  # (B, *C)


def mixture_log_prob(z: torch.Tensor, *, mean: torch.Tensor, log_var: torch.Tensor, log_weight: torch.Tensor, reg_covar: float) -> torch.Tensor:
    """log p(z | c) = logsumexp_m(log w_cm + log N(z; mu_cm, sigma_cm^2)): ``(B, N)``.

    ``mean``, ``log_var`` are ``(N, M, D)``; ``log_weight`` is ``(N, M)``, normalised over M.
    """
    comp = diag_gaussian_log_prob(z, mean=mean, log_var=log_var, reg_covar=reg_covar)  # (B, N, M)
    return torch.logsumexp(comp + log_weight, dim=-1)  # (B, N)


class MixtureCategoryHead(nn.Module):
    """N categories, each a mixture of M diagonal Gaussians in z, with learnable log priors."""

    def __init__(self, n_categories: int, n_components: int, embed_dim: int, *, reg_covar: float = 1e-3) -> None:
        super().__init__()
        self.reg_covar = reg_covar
        self.mean = nn.Parameter(torch.randn(n_categories, n_components, embed_dim))  # (N, M, D)
        self.log_var = nn.Parameter(torch.zeros(n_categories, n_components, embed_dim))  # (N, M, D)
        self.weight_logit = nn.Parameter(torch.zeros(n_categories, n_components))  # (N, M)
        self.prior_logit = nn.Parameter(torch.zeros(n_categories))  # (N,)

    @property
    def n_categories(self) -> int:
        return self.mean.shape[0]

    def log_prior(self) -> torch.Tensor:
        """log pi_c, ``(N,)``."""
        return torch.log_softmax(self.prior_logit, dim=0)

    def log_weight(self) -> torch.Tensor:
        """log w_cm, ``(N, M)``."""
        return torch.log_softmax(self.weight_logit, dim=1)

    def log_p_z_given_c(self, z: torch.Tensor) -> torch.Tensor:
        """log p(z | c): ``(B, N)``."""
        return mixture_log_prob(z, mean=self.mean, log_var=self.log_var, log_weight=self.log_weight(), reg_covar=self.reg_covar)

    def log_joint(self, z: torch.Tensor) -> torch.Tensor:
        """log pi_c + log p(z | c): ``(B, N)``."""
        return self.log_prior() + self.log_p_z_given_c(z)

    def log_p_z(self, z: torch.Tensor) -> torch.Tensor:
        """log p(z) = logsumexp_c(log pi_c + log p(z | c)): ``(B,)``."""
        return torch.logsumexp(self.log_joint(z), dim=1)

    def log_posterior(self, z: torch.Tensor) -> torch.Tensor:
        """log p(c | z), eq. 49 in log space: ``(B, N)``."""
        return torch.log_softmax(self.log_joint(z), dim=1)  # eq. 49

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.log_posterior(z)

    @torch.no_grad()
    def add_category(self, z: torch.Tensor, *, prior: float | None = None, n_iter: int = 50, seed: int = 0) -> int:
        """Append a category fitted to embeddings ``z`` ``(S, D)`` of its frames (section 8.2.3).

        The existing categories keep their parameters, and their priors keep their ratios;
        the new one gets prior ``prior`` (default 1 / (N + 1)). Returns the new index.
        """
        m, d = self.mean.shape[1:]
        if z.ndim != 2 or z.shape[1] != d:
            raise CapError(f"add_category needs embeddings (S, {d}), got {tuple(z.shape)}")
        if z.shape[0] < m:
            raise CapError(f"add_category needs at least {m} frames (one per component), got {z.shape[0]}")
        prior = 1.0 / (self.n_categories + 1) if prior is None else float(prior)
        if not 0.0 < prior < 1.0:
            raise CapError(f"prior={prior!r} must be in (0, 1)")
        mean, log_var, log_w = fit_diag_gmm(z.detach().float().cpu(), m, n_iter=n_iter, reg_covar=self.reg_covar, seed=seed)
        dev = self.mean.device
        new_logit = math.log(prior / (1 - prior)) + torch.logsumexp(self.prior_logit, 0)
        self.mean = nn.Parameter(torch.cat([self.mean, mean[None].to(dev)]))
        self.log_var = nn.Parameter(torch.cat([self.log_var, log_var[None].to(dev)]))
        self.weight_logit = nn.Parameter(torch.cat([self.weight_logit, log_w[None].to(dev)]))
        self.prior_logit = nn.Parameter(torch.cat([self.prior_logit, new_logit.view(1)]))
        return self.n_categories - 1


def fit_diag_gmm(z: torch.Tensor, m: int, *, n_iter: int = 50, reg_covar: float = 1e-3, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """EM for an M-component diagonal Gaussian mixture on ``z`` ``(S, D)``.

    Returns ``(mean (M, D), log_var (M, D), log_weight (M,))``; ``log_var`` is such that
    ``exp(log_var) + reg_covar`` is the fitted variance. Initialised by k-means++ seeding.
    """
    g = torch.Generator().manual_seed(seed)
    s, d = z.shape
    centers = [z[torch.randint(s, (1,), generator=g)].squeeze(0)]
    for _ in range(1, m):
        d2 = torch.stack([(z - c).square().sum(1) for c in centers]).min(0).values  # (S,)
        p = d2 / d2.sum() if d2.sum() > 0 else torch.full_like(d2, 1.0 / s)
        centers.append(z[torch.multinomial(p, 1, generator=g)].squeeze(0))
    mean = torch.stack(centers)  # (M, D)
    var = z.var(0, unbiased=False).clamp_min(reg_covar).expand(m, d).clone()  # (M, D)
    log_w = torch.full((m,), -math.log(m))
    for _ in range(n_iter):
        lp = diag_gaussian_log_prob(z, mean=mean, log_var=(var - reg_covar).clamp_min(1e-12).log(), reg_covar=reg_covar) + log_w  # (S, M)
        resp = torch.softmax(lp, dim=1)  # (S, M) E-step
        nk = resp.sum(0) + 10 * torch.finfo(z.dtype).eps  # (M,)
        mean = resp.T @ z / nk[:, None]  # (M, D)
        var = (resp.T @ z.square()) / nk[:, None] - mean.square() + reg_covar  # (M, D)
        var = var.clamp_min(reg_covar)
        log_w = (nk / nk.sum()).log()
    return mean, (var - reg_covar).clamp_min(1e-12).log(), log_w
