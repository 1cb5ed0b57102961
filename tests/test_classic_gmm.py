"""The classic mixture code against scikit-learn, torch.distributions and brute force."""

import warnings

import numpy as np
import pytest
import torch

from cap_torch.classic.gmm import GaussianMixture, Mixture, component_log_density, log_joint, m_step

sklearn_mixture = pytest.importorskip("sklearn.mixture")


def blobs(n=300, d=4, seed=0):
    rng = np.random.default_rng(seed)
    centres = rng.normal(scale=4.0, size=(3, d))
    lab = rng.integers(0, 3, n)
    return centres[lab] + rng.normal(size=(n, d)) * rng.uniform(0.5, 2.0, size=(3, d))[lab]


def test_component_density_matches_torch_distributions():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(7, 3))
    mean = rng.normal(size=(2, 4, 3))
    log_var = rng.normal(scale=0.5, size=(2, 4, 3))
    got = component_log_density(X=X, mean=mean, log_var=log_var)  # (7, 2, 4)
    dist = torch.distributions.Independent(
        torch.distributions.Normal(torch.tensor(mean), torch.tensor(np.exp(0.5 * log_var))), 1)
    want = dist.log_prob(torch.tensor(X)[:, None, None, :]).numpy()
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("n_iter", [1, 5, 30])
def test_em_matches_sklearn_from_same_initialisation(n_iter):
    X = blobs()
    rng = np.random.default_rng(3)
    w0 = np.array([0.2, 0.3, 0.5])
    mu0 = X[rng.choice(len(X), 3, replace=False)]
    var0 = np.ones((3, X.shape[1])) * X.var(0)
    ours = GaussianMixture(3, reg_covar=1e-6, tol=0.0, max_iter=n_iter, weights_init=w0, means_init=mu0,
                           variances_init=var0).fit(X)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # sklearn warns about non-convergence with tol=0
        ref = sklearn_mixture.GaussianMixture(3, covariance_type="diag", reg_covar=1e-6, tol=0.0, max_iter=n_iter,
                                              weights_init=w0, means_init=mu0, precisions_init=1.0 / var0).fit(X)
    np.testing.assert_allclose(ours.weights_, ref.weights_, rtol=1e-9)
    np.testing.assert_allclose(ours.means_, ref.means_, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(ours.variances_, ref.covariances_, rtol=1e-9)
    np.testing.assert_allclose(ours.lower_bound_, ref.lower_bound_, rtol=1e-10)
    np.testing.assert_allclose(ours.score_samples(X), ref.score_samples(X), rtol=1e-9)


def test_em_log_likelihood_never_decreases():
    X = blobs(seed=5)
    gm = GaussianMixture(4, reg_covar=0.0, tol=0.0, max_iter=0, seed=0).fit(X)
    lls = []
    for _ in range(60):
        ll, log_resp = gm._e_step(X)
        gm._m_step(X, log_resp)
        lls.append(ll)
    assert np.all(np.diff(lls) >= -1e-10 * abs(lls[0]))
    assert lls[-1] > lls[0] + 1e-3  # and it did move


def test_weighted_m_step_equals_replicated_frames():
    """Integer weights must give the M-step of the data with each frame repeated that often."""
    rng = np.random.default_rng(2)
    X = rng.normal(size=(40, 3))
    counts = rng.integers(0, 4, size=40)
    mix = Mixture(np.log(np.array([0.4, 0.6])), np.log(np.full((2, 2), 0.5)), rng.normal(size=(2, 2, 3)),
                  np.zeros((2, 2, 3)))
    # two categories with complementary posteriors
    q = np.stack([np.linspace(0, 1, 40), 1 - np.linspace(0, 1, 40)], 1)
    _, log_resp = log_joint(X=X, mix=mix)
    weighted = m_step(X=X, weights=q * counts[:, None], log_resp=log_resp, mix=mix, reg_covar=0.0)
    rep = np.repeat(np.arange(40), counts)
    replicated = m_step(X=X[rep], weights=q[rep], log_resp=log_resp[rep], mix=mix, reg_covar=0.0)
    for a, b in zip((weighted.log_prior, weighted.log_weight, weighted.mean, weighted.log_var),
                    (replicated.log_prior, replicated.log_weight, replicated.mean, replicated.log_var)):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
    # eq. 36: the priors are the mean posteriors
    qc = (q * counts[:, None]).sum(0)
    np.testing.assert_allclose(np.exp(weighted.log_prior), qc / qc.sum())


def test_category_without_weight_keeps_its_parameters():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(20, 2))
    mix = Mixture(np.log([0.5, 0.5]), np.log(np.full((2, 1), 1.0)), rng.normal(size=(2, 1, 2)), np.zeros((2, 1, 2)))
    q = np.stack([np.ones(20), np.zeros(20)], 1)
    _, log_resp = log_joint(X=X, mix=mix)
    new = m_step(X=X, weights=q, log_resp=log_resp, mix=mix, reg_covar=1e-6)
    assert np.all(np.isfinite(new.mean)) and np.all(np.isfinite(new.log_var)) and np.isfinite(new.log_prior).all()
    np.testing.assert_array_equal(new.mean[1], mix.mean[1])
    np.testing.assert_allclose(new.mean[0, 0], X.mean(0))
