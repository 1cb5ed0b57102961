"""Weighted IRLS against scikit-learn's weighted logistic regression, and its safeguards."""

import numpy as np
import pytest

from cap_torch.classic.irls import irls, newton_step, objective, with_intercept

linear_model = pytest.importorskip("sklearn.linear_model")


def data(n=200, d=5, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d))
    beta = rng.normal(size=d)
    y = (rng.random(n) < 1 / (1 + np.exp(-(X @ beta + 0.3)))).astype(float)
    w = rng.uniform(0.0, 3.0, size=n)
    return X, y, w


@pytest.mark.parametrize("solver", ["newton-cholesky", "lbfgs"])
@pytest.mark.parametrize("l2", [0.1, 1.0, 10.0])
def test_matches_sklearn_weighted_logistic_regression(solver, l2):
    X, y, w = data()
    coef, _ = irls(X=X, y=y, w=w, l2=l2, l2_bias=0.0, max_iter=50, tol=1e-12)
    # sklearn minimises C * sum_n w_n loss_n + |beta|^2 / 2 with an unpenalised intercept
    ref = linear_model.LogisticRegression(C=1.0 / l2, solver=solver, tol=1e-12, max_iter=10_000)
    ref.fit(X, y, sample_weight=w)
    np.testing.assert_allclose(coef[0, :-1], ref.coef_[0], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(coef[0, -1], ref.intercept_[0], rtol=1e-5, atol=1e-7)


def test_batch_equals_separate_fits():
    X, y, w = data(seed=1)
    rng = np.random.default_rng(2)
    Y = np.stack([y, 1 - y, (rng.random(len(y)) < 0.3).astype(float)], 1)
    W = np.stack([w, w[::-1], np.ones_like(w)], 1)
    batch, _ = irls(X=X, y=Y, w=W, l2=0.5, l2_bias=0.01, tol=1e-12)
    for b in range(3):
        single, _ = irls(X=X, y=Y[:, b], w=W[:, b], l2=0.5, l2_bias=0.01, tol=1e-12)
        np.testing.assert_allclose(batch[b], single[0], rtol=1e-9, atol=1e-10)


def test_gradient_is_zero_at_the_solution():
    X, y, w = data(seed=3)
    coef, _ = irls(X=X, y=y, w=w, l2=2.0, l2_bias=0.5, tol=1e-13)
    Xb = with_intercept(X)
    p = 1 / (1 + np.exp(-(Xb @ coef[0])))
    lam = np.array([2.0] * X.shape[1] + [0.5])
    grad = Xb.T @ (w * (y - p)) - lam * coef[0]
    assert np.abs(grad).max() < 1e-8


def test_step_never_lowers_objective_even_when_separable():
    X, _, _ = data(seed=4)
    y = (X[:, 0] > 0).astype(float)  # separable: Newton overshoots without the halving
    w = np.ones((len(y), 1))
    coef = np.zeros((1, X.shape[1] + 1))
    Xb = with_intercept(X)
    prev = objective(Xb=Xb, y=y[:, None], w=w, coef=coef, l2=1e-6, l2_bias=0.0)[0]
    for _ in range(30):
        coef, j = newton_step(Xb=Xb, y=y[:, None], w=w, coef=coef, l2=1e-6, l2_bias=0.0)
        assert j[0] >= prev - 1e-12
        prev = j[0]
    assert np.all(np.isfinite(coef))


def test_one_class_fit_stays_finite_with_intercept_penalty():
    X, _, _ = data(seed=5)
    coef, _ = irls(X=X, y=np.zeros(len(X)), w=np.ones(len(X)), l2=1.0, l2_bias=1e-3, max_iter=100)
    assert np.all(np.isfinite(coef))
    assert coef[0, -1] < -5  # predicts "no" with high confidence, but finitely
