"""Subset gradient ascent (eqs. 47, 52) and the direct chain update (eq. 53)."""

import numpy as np
import pytest

from cap_torch.classic.discriminative import Target, gradient, objective, subset_step, subset_sweep
from cap_torch.classic.gmm import Mixture, category_log_density, log_joint
from cap_torch.classic.models import affordance_terms, direct_chain_update


def problem(seed=0, n=60, d=3, n_cat=3, m=2):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d))
    mix = Mixture(np.log(rng.dirichlet(np.ones(n_cat))), np.log(rng.dirichlet(np.ones(m), size=n_cat)),
                  rng.normal(size=(n_cat, m, d)), rng.normal(scale=0.3, size=(n_cat, m, d)))
    q = rng.dirichlet(np.ones(n_cat), size=n)
    q[:5] = 0.0  # frames with no label do not count
    log_h = np.log(rng.uniform(0.05, 1.0, size=(n, n_cat)))
    return X, mix, q, log_h


def total(X, mix, target):
    L, _ = log_joint(X=X, mix=mix)
    return objective(L=L, target=target)


@pytest.mark.parametrize("kind", ["q", "log_h"])
@pytest.mark.parametrize("c", [0, 2])
def test_gradient_matches_finite_differences(kind, c):
    X, mix, q, log_h = problem(seed=1)
    target = Target(q=q) if kind == "q" else Target(log_h=log_h)
    L, _ = log_joint(X=X, mix=mix)
    g = gradient(X=X, mix=mix, c=c, L=L, target=target)
    h = 1e-6
    for name in ("mean", "log_var", "log_weight", "log_prior"):
        arr = getattr(mix, name)
        idx_list = [(c, 0, 1), (c, 1, 2)] if arr.ndim == 3 else [(c, 1)] if arr.ndim == 2 else [(0,), (2,)]
        for idx in idx_list:
            plus, minus = mix.copy(), mix.copy()
            getattr(plus, name)[idx] += h
            getattr(minus, name)[idx] -= h
            if name == "log_prior":  # softmax parameters: renormalise
                plus.log_prior -= np.log(np.exp(plus.log_prior).sum())
                minus.log_prior -= np.log(np.exp(minus.log_prior).sum())
            if name == "log_weight":
                plus.log_weight[c] -= np.log(np.exp(plus.log_weight[c]).sum())
                minus.log_weight[c] -= np.log(np.exp(minus.log_weight[c]).sum())
            fd = (total(X, plus, target) - total(X, minus, target)) / (2 * h)
            got = g[name][idx[1:]] if arr.ndim > 1 else g[name][idx]
            assert got == pytest.approx(fd, rel=1e-5, abs=1e-6), (name, idx)


@pytest.mark.parametrize("kind", ["q", "log_h"])
def test_subset_step_never_decreases_its_objective(kind):
    X, mix, q, log_h = problem(seed=2)
    target = Target(q=q) if kind == "q" else Target(log_h=log_h)
    log_px, _ = category_log_density(X=X, mix=mix)
    f = total(X, mix, target)
    start = f
    rng = np.random.default_rng(0)
    step = 1.0
    for _ in range(120):
        c = int(rng.integers(3))
        mix, log_px, f_new, step = subset_step(X=X, mix=mix, log_px=log_px, c=c, target=target, step=step)
        assert f_new >= f - 1e-12
        assert f_new == pytest.approx(total(X, mix, target), rel=1e-12)  # the cache is exact
        f = f_new
    assert f > start + 1.0  # it made progress


def test_sweep_climbs_to_a_stationary_point():
    X, mix, q, _ = problem(seed=3)
    target = Target(q=q)
    steps = np.ones(3)
    values = []
    for _ in range(200):
        mix, f, steps = subset_sweep(X=X, mix=mix, target=target, steps=steps)
        values.append(f)
    assert np.all(np.diff(values) >= -1e-10)
    L, _ = log_joint(X=X, mix=mix)
    g = gradient(X=X, mix=mix, c=0, L=L, target=target)
    assert np.abs(g["mean"]).max() < 0.05 * np.abs(gradient(X=X, mix=problem(seed=3)[1], c=0,
                                                            L=log_joint(X=X, mix=problem(seed=3)[1])[0],
                                                            target=target)["mean"]).max()


def test_direct_chain_update_is_the_exact_maximiser():
    """Each P(a^k|c) must maximise the CLL with the others fixed: compare to a fine grid."""
    rng = np.random.default_rng(4)
    n, n_cat, k = 80, 3, 2
    log_g = np.log(rng.dirichlet(np.ones(n_cat), size=n))
    y = (rng.random((n, k)) < 0.4).astype(float)
    mask = rng.random((n, k)) < 0.8
    eps = 0.05
    logit0 = rng.normal(size=(n_cat, k))

    def cll(logit_):
        terms = affordance_terms(logits=np.repeat(logit_[None], n, 0), y=y, mask=mask)
        return np.log((np.exp(log_g) * np.exp(terms.sum(-1))).sum(1)).sum()  # eq. 28, brute force

    new = direct_chain_update(log_g=log_g, chain_logit=logit0, y=y, mask=mask, eps=eps, order=[(1, 0)])
    grid = np.linspace(eps, 1 - eps, 2001)
    vals = []
    for p in grid:
        cand = logit0.copy()
        cand[1, 0] = np.log(p / (1 - p))
        vals.append(cll(cand))
    best = grid[int(np.argmax(vals))]
    p_new = 1 / (1 + np.exp(-new[1, 0]))
    assert abs(p_new - best) < 1e-3
    assert cll(new) >= max(vals) - 1e-9
    np.testing.assert_array_equal(np.delete(new.ravel(), 2), np.delete(logit0.ravel(), 2))  # others untouched
    full = direct_chain_update(log_g=log_g, chain_logit=logit0, y=y, mask=mask, eps=eps)
    assert cll(full) >= cll(new) - 1e-9
    p_all = 1 / (1 + np.exp(-full))
    assert np.all((p_all >= eps - 1e-12) & (p_all <= 1 - eps + 1e-12))  # eq. 68's box
