"""Table 4's algorithms: monotone objectives, brute-force likelihoods, selection and bad input."""

import itertools
import warnings

import numpy as np
import pytest

from cap_torch.classic import (
    ALGORITHMS,
    ClassicCA,
    ClassicConfig,
    DegenerateCovarianceWarning,
    EmptyCategoryWarning,
    OneClassAffordanceWarning,
    SmallCategoryWarning,
    fit_all,
)
from cap_torch.classic.algorithms import fixed_log_mask, stats
from cap_torch.classic.gmm import component_log_density
from cap_torch.classic.models import chain_probabilities
from cap_torch.classic.synthetic import make_category_data
from cap_torch.errors import CapError


@pytest.fixture(scope="module")
def data():
    return make_category_data(30, dim=5, separation=1.5, seed=3)


def cfg(**kw):
    base = dict(n_restarts=1, max_iter=15, init_iter=20, dp_iter=10, tol=0.0)
    base.update(kw)
    return ClassicConfig(**base)


@pytest.fixture(scope="module")
def fitted(data):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fit_all(data.X, data.affordance, data.mask, data.category, cfg())


@pytest.mark.parametrize("alg", ["C1", "C2", "F1", "F2"])
def test_generative_em_never_decreases_the_ll(data, alg):
    model = ClassicCA(alg, cfg(reg_covar=0.0, max_iter=25)).fit(data.X, data.affordance, data.mask, data.category)
    obj = np.array([h["objective"] for h in model.history])  # LL (eq. 56 or 27), minus F's L2 term
    assert len(obj) == 26
    assert np.all(np.diff(obj) >= -1e-8 * np.abs(obj[0])), np.diff(obj).min()
    assert obj[-1] > obj[0]
    if alg.startswith("C"):
        np.testing.assert_array_equal(obj, [h["LL"] for h in model.history])


@pytest.mark.parametrize("alg", ["C3", "C4", "C5", "F3", "F4"])
def test_discriminative_runs_never_decrease_the_cll(data, alg):
    model = ClassicCA(alg, cfg(max_iter=20)).fit(data.X, data.affordance, data.mask, data.category)
    obj = np.array([h["objective"] for h in model.history])
    assert np.all(np.diff(obj) >= -1e-8 * np.abs(obj[0])), np.diff(obj).min()
    assert obj[-1] > obj[0] + 1.0


def brute_force(X, y, mask, category, state, fix):
    """LL (eqs. 27/56), CLL (eqs. 28/57) and Appendix D's approximate CLL with explicit loops."""
    N = state.mix.log_prior.shape[0]
    logits = state.logits(X)
    ll = cll = approx = 0.0
    for n in range(X.shape[0]):
        px_c = np.array([np.exp(state.mix.log_prior[c]) * np.sum(
            np.exp(state.mix.log_weight[c]) * np.exp(component_log_density(
                X=X[n:n + 1], mean=state.mix.mean[c], log_var=state.mix.log_var[c])[0])) for c in range(N)])
        p1 = 1 / (1 + np.exp(-logits[n]))  # (N, K)
        pa_c = np.prod(np.where(mask[n], np.where(y[n] == 1, p1, 1 - p1), 1.0), axis=1)  # (N,)
        allowed = np.ones(N) if not (fix and category[n] >= 0) else np.eye(N)[category[n]]
        ll += np.log(np.sum(allowed * pa_c * px_c))
        cll += np.log(np.sum(allowed * pa_c * px_c) / px_c.sum())
        for k in np.flatnonzero(mask[n]):
            pk = np.where(y[n, k] == 1, p1[:, k], 1 - p1[:, k])
            approx += np.log(np.sum(allowed * pk * px_c) / px_c.sum())
    return ll, cll, approx


@pytest.mark.parametrize("alg, fix", [("C1", True), ("F2", False)])
def test_recorded_ll_cll_equal_brute_force(data, fitted, alg, fix):
    sub = data.subset(np.arange(25))
    state = fitted[alg].state_
    c = ClassicConfig()
    st, _, _ = stats(sub.X, np.where(sub.mask, sub.affordance, 0), sub.mask, sub.category, state,
                     fixed_log_mask(sub.category, 7, fix), c, False)
    ll, cll, approx = brute_force(sub.X, sub.affordance, sub.mask, sub.category, state, fix)
    assert st["LL"] == pytest.approx(ll, rel=1e-10)
    assert st["CLL"] == pytest.approx(cll, rel=1e-10)
    assert st["approx_CLL"] == pytest.approx(approx, rel=1e-10)


def test_approximate_cll_is_exact_with_one_label_per_frame():
    d = make_category_data(20, dim=4, labels_per_frame=1, seed=1)
    m = ClassicCA("C1", cfg(max_iter=3)).fit(d.X, d.affordance, d.mask, d.category)
    for h in m.history:
        assert h["approx_CLL"] == pytest.approx(h["CLL"], rel=1e-12)


def test_chain_probabilities_eqs_67_68_by_hand():
    q = np.array([[1.0, 0.0], [0.5, 0.5], [0.0, 1.0], [1.0, 0.0]])
    y = np.array([[1.0], [1.0], [0.0], [1.0]])
    mask = np.array([[True], [True], [True], [False]])
    p = chain_probabilities(q=q, y=y, mask=mask, eps=0.05)
    # category 0: (1 + 0.5) / (1 + 0.5) = 1 -> clipped to 0.95; category 1: 0.5 / 1.5
    np.testing.assert_allclose(p[:, 0], [0.95, 1 / 3])


def test_selection_keeps_the_earliest_lowest_training_error(fitted):
    for alg, model in fitted.items():
        errors = [h["train_error"] for h in model.history]
        assert model.selected_iteration == int(np.argmin(errors)), alg
        assert model.history[model.selected_iteration]["train_error"] == min(errors)


def test_discriminative_runs_start_from_c1_and_never_end_worse(fitted):
    c1 = fitted["C1"].history[fitted["C1"].selected_iteration]["train_error"]
    for alg in ("C3", "C4", "C5", "F3", "F4"):
        model = fitted[alg]
        assert model.history[model.selected_iteration]["train_error"] <= c1 + 1e-12, alg


def test_best_restart_is_kept(data):
    m = ClassicCA("C2", cfg(n_restarts=3, max_iter=5)).fit(data.X, data.affordance, data.mask, data.category)
    scores = [r.score for r in m.runs_]
    assert len(scores) == 3 and scores == sorted(scores)
    assert m.history is m.runs_[0].history


def test_predictions_equal_brute_force_eqs_60_62(data, fitted):
    X = data.X[:12]
    for alg in ("DP", "C4", "F3"):
        model = fitted[alg]
        log_post, logits = model.factors(X)
        assert log_post.shape == (12, 1 if alg == "DP" else 7) and logits.shape[-1] == 3
        post, p1 = np.exp(log_post), 1 / (1 + np.exp(-logits))
        np.testing.assert_allclose(model.predict_proba(X), (post[..., None] * p1).sum(1), rtol=1e-10)  # eq. 60
        np.testing.assert_allclose(model.category_posterior(X).sum(1), 1.0)
        best = []
        for n in range(12):  # eq. 62 by enumeration
            scores = {a: np.sum(post[n] * np.prod(np.where(np.array(a) == 1, p1[n], 1 - p1[n]), 1))
                      for a in itertools.product((0, 1), repeat=3)}
            best.append(max(scores, key=scores.get))
        np.testing.assert_array_equal(model.predict_joint(X), np.array(best))


def test_every_algorithm_reports_through_shared_evaluation(data, fitted):
    assert tuple(fitted) == ALGORITHMS
    for alg, model in fitted.items():
        ev = model.evaluate(data.X, data.true_affordance, None, data.true_category)
        assert 0 <= ev.average_error <= ev.group_error <= 1
        assert np.isnan(ev.category_error) == (alg == "DP")
        assert ev.average_error < 0.3, alg  # learned something (chance is ~0.4 for "movable")
        for h in model.history:
            assert all(np.isfinite(h[key]) for key in ("CLL", "approx_CLL", "train_error"))


def test_new_affordance_uses_classifiers_only_where_needed(fitted, data):
    model = fitted["F3"]
    X = data.X
    # category 2 (chair) has mixed values; the others are all 0 or all 1
    y = np.where(data.true_category == 2, data.true_affordance[:, 1], (data.true_category >= 4).astype(float))
    new = model.learn_new_affordance(X, y, eps=0.05)
    q = model.category_posterior(X)
    np.testing.assert_allclose(new.p_hat[:, 0], (q * y[:, None]).sum(0) / q.sum(0))  # eq. 67
    for c in range(7):
        near = new.p_hat[c, 0] <= 0.05 or new.p_hat[c, 0] >= 0.95
        assert new.classifier[c, 0] == (not near)
        if near:
            assert np.all(new.coef[c, 0, :-1] == 0)
            p = np.clip(new.p_hat[c, 0], 0.05, 0.95)
            assert new.coef[c, 0, -1] == pytest.approx(np.log(p / (1 - p)))
    assert new.classifier[2, 0]
    log_post, logits = new.factors(X)
    assert logits.shape == (len(X), 7, 1)
    assert ((new.predict_proba(X)[:, 0] > 0.5) != y).mean() < 0.25
    dp_new = fitted["DP"].learn_new_affordance(X, y)
    assert dp_new.factors(X)[1].shape == (len(X), 1, 1)


# -- bad input ------------------------------------------------------------------------------------


def test_nan_features_raise_caperror(data):
    X = data.X.copy()
    X[4, 2] = np.nan
    with pytest.raises(CapError, match="NaN or infinite.*frame 4"):
        ClassicCA("C1", cfg()).fit(X, data.affordance, data.mask, data.category)


@pytest.mark.parametrize("bad, match", [
    (dict(category=9), "0..6 or be -1"),
    (dict(affordance=0.5), "must be 0 or 1"),
])
def test_bad_labels_raise_caperror(data, bad, match):
    aff, cat = data.affordance.copy(), data.category.copy()
    if "category" in bad:
        cat[0] = bad["category"]
    else:
        aff[0, 0] = bad["affordance"]
    with pytest.raises(CapError, match=match):
        ClassicCA("C1", cfg()).fit(data.X, aff, data.mask, cat)


def finite(model):
    mix = model.state_.mix
    return all(np.isfinite(a).all() for a in (mix.log_prior, mix.log_weight, mix.mean, mix.log_var))


def test_empty_and_small_categories_warn_and_stay_finite(data):
    cat = data.category.copy()
    cat[cat == 3] = -1  # no labelled door
    one = np.flatnonzero(cat == 5)
    cat[one[1:]] = -1  # a single labelled table, fewer than its 2 components
    for alg in ("C1", "F4"):
        with pytest.warns(EmptyCategoryWarning, match=r"\[3\]"), pytest.warns(SmallCategoryWarning):
            m = ClassicCA(alg, cfg(max_iter=5)).fit(data.X, data.affordance, data.mask, cat)
        assert finite(m) and np.isfinite(m.predict_proba(data.X)).all()


def test_one_class_affordance_warns_and_predicts_that_class(data):
    aff = data.affordance.copy()
    aff[data.mask[:, 0], 0] = 0.0  # nobody is traversable
    for alg in ("DP", "F1", "C5"):
        with pytest.warns(OneClassAffordanceWarning, match="affordance 0 has 0 positive"):
            m = ClassicCA(alg, cfg(max_iter=5)).fit(data.X, aff, data.mask, data.category)
        p = m.predict_proba(data.X)
        assert np.isfinite(p).all() and (p[:, 0] < 0.5).all(), alg


def test_constant_feature_warns_degenerate_covariance(data):
    X = data.X.copy()
    X[:, 1] = 3.0
    with pytest.warns(DegenerateCovarianceWarning):
        m = ClassicCA("C2", cfg(reg_covar=0.0, max_iter=3)).fit(X, data.affordance, data.mask, data.category)
    assert finite(m) and np.isfinite(m.predict_proba(X)).all()


def test_unfitted_and_bad_algorithm_raise_caperror():
    with pytest.raises(CapError, match="unknown algorithm"):
        ClassicCA("C9")
    with pytest.raises(CapError, match="not fitted"):
        ClassicCA("C1").predict_proba(np.zeros((2, 3)))
