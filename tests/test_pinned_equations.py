"""Where the classic (NumPy) and the learned (PyTorch) pipelines each write an equation, the two
implementations are pinned together here on random inputs; the experiments call one of them."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cap_torch import inference
from cap_torch.classic import irls
from cap_torch.classic.gmm import GaussianMixture
from cap_torch.classic.models import chain_probabilities, log_bernoulli, log_marginal
from cap_torch.models import likelihood
from cap_torch.models.category_head import diag_gaussian_log_prob, fit_diag_gmm
from cap_torch.models.new_affordance import clipped_rate, fit_logistic

SEEDS = range(5)


def _factors(rng, b=40, n=4, k=3):
    log_post = torch.log_softmax(torch.as_tensor(rng.normal(size=(b, n)) * 2), dim=1)  # (B, N)
    logits = torch.as_tensor(rng.normal(size=(b, n, k)) * 3)  # (B, N, K)
    y = torch.as_tensor(rng.integers(0, 2, size=(b, k)).astype(np.float64))  # (B, K)
    mask = torch.as_tensor(rng.random((b, k)) < 0.7)  # (B, K)
    return log_post, logits, y, mask


@pytest.mark.parametrize("seed", SEEDS)
def test_eq67_68_clipped_rate_is_the_classic_chain_probabilities(seed):
    rng = np.random.default_rng(seed)
    q = rng.dirichlet(np.ones(5), size=30)  # (F, N)
    q[:, 4] = 0.0  # a category no frame reaches: 1/2
    q /= q.sum(1, keepdims=True)
    y = rng.integers(0, 2, size=30).astype(np.float64)
    obs = rng.random(30) < 0.8
    ref = chain_probabilities(q=q, y=y[:, None], mask=obs[:, None], eps=0.05)[:, 0]  # (N,)
    p, p_hat, _ = clipped_rate(torch.as_tensor(y), torch.as_tensor(obs), torch.as_tensor(q), eps=0.05)
    np.testing.assert_allclose(p.double().numpy(), ref, rtol=1e-6)  # clipped_rate returns float32
    assert p_hat[4] == 0.5 and ref[4] == 0.5


@pytest.mark.parametrize("seed", SEEDS)
def test_eq43_torch_newton_is_the_classic_irls(seed):
    """``fit_logistic`` shrinks the weights by l2 * max(sum w, 1) and the bias by 1e-8."""
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(60, 3))
    y = (z @ np.array([1.0, -2.0, 0.5]) + rng.normal(size=60) > 0).astype(np.float64)
    w = rng.random(60)
    l2 = 0.05
    weight, bias = fit_logistic(torch.as_tensor(z), torch.as_tensor(y), torch.as_tensor(w), l2=l2, n_iter=50)
    ref, _ = irls.irls(X=z, y=y, w=w, l2=l2 * max(w.sum(), 1.0), l2_bias=1e-8, max_iter=100, tol=1e-12)
    np.testing.assert_allclose(weight.double().numpy(), ref[0, :-1], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(bias), ref[0, -1], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("seed", SEEDS)
def test_diagonal_em_of_the_category_head_is_the_classic_gaussian_mixture(seed):
    """Same start, same E- and M-steps, and ``reg_covar`` with one meaning: the variance a
    component uses is its estimate plus ``reg_covar`` (the head keeps the estimate in ``log_var``
    and adds ``reg_covar`` in the density; the classic mixture stores the sum)."""
    rng = np.random.default_rng(seed)
    z = torch.as_tensor(np.concatenate([rng.normal(size=(30, 2)), rng.normal(size=(30, 2)) * 0.5 + 3.0]))
    reg = 1e-3
    mean0, log_var0, log_w0 = fit_diag_gmm(z, 3, n_iter=0, reg_covar=reg, seed=seed)  # the head's k-means++ start
    mean, log_var, log_w = fit_diag_gmm(z, 3, n_iter=15, reg_covar=reg, seed=seed)
    gm = GaussianMixture(3, reg_covar=reg, tol=0.0, max_iter=15, means_init=mean0.numpy(),
                         variances_init=(log_var0.exp() + reg).numpy(), weights_init=log_w0.exp().double().numpy(),
                         warn_convergence=False).fit(z.numpy())
    np.testing.assert_allclose(mean.numpy(), gm.means_, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose((log_var.exp() + reg).numpy(), gm.variances_, rtol=1e-6)
    np.testing.assert_allclose(log_w.exp().numpy(), gm.weights_, rtol=1e-6)
    # and the densities agree: the head's diag_gaussian_log_prob against the classic score
    comp = diag_gaussian_log_prob(z, mean=mean, log_var=log_var, reg_covar=reg) + log_w  # (S, M)
    np.testing.assert_allclose(torch.logsumexp(comp, 1).numpy(), gm.score_samples(z.numpy()), rtol=1e-8)


@pytest.mark.parametrize("seed", SEEDS)
def test_eq42_bernoulli_terms_are_one_function(seed):
    log_post, logits, y, mask = _factors(np.random.default_rng(seed))
    terms = inference.log_affordance_terms(logits, y)  # (B, N, K) eq. 42
    np.testing.assert_allclose(log_bernoulli(logits=logits.numpy(), y=y.numpy()[:, None, :]), terms.numpy(),
                               rtol=1e-12, atol=1e-12)
    masked = torch.where(mask.unsqueeze(1), terms, torch.zeros(())).sum(-1)  # (B, N)
    assert torch.equal(likelihood.affordance_log_lik(logits=logits, targets=y, mask=mask), masked)


@pytest.mark.parametrize("seed", SEEDS)
def test_eq60_marginal_is_one_function(seed):
    log_post, logits, _, _ = _factors(np.random.default_rng(seed))
    ref = inference.marginal(log_post, logits).numpy()  # (B, K) eq. 60
    np.testing.assert_allclose(np.exp(log_marginal(log_post=log_post.numpy(), logits=logits.numpy())), ref,
                               rtol=1e-12)
