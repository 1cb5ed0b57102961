"""Section 6.2 metrics on hand-computed cases, Hungarian matching against brute force, table 7 view."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from cap_torch import metrics as M
from cap_torch.errors import CapError

PRED = np.array([[1, 0, 1], [0, 0, 1], [1, 1, 0], [0, 1, 1]])
TRUTH = np.array([[1, 0, 0], [0, 1, 1], [1, 1, 0], [1, 1, 1]])


def test_per_affordance_average_group_independent_hand_case():
    # one mistake in each column; rows 0, 1 and 3 hold a mistake
    np.testing.assert_allclose(M.affordance_errors(PRED, TRUTH), [0.25, 0.25, 0.25])
    assert M.average_error(PRED, TRUTH) == pytest.approx(3 / 12)  # eq. 63
    assert M.group_error(PRED, TRUTH) == pytest.approx(3 / 4)  # eq. 64
    assert M.independent_group_error([0.25, 0.25, 0.25]) == pytest.approx(1 - 0.75**3)  # eq. 66


def test_masked_entries_do_not_count():
    mask = np.ones_like(TRUTH, dtype=bool)
    mask[3, 0] = False  # hides row 3's only mistake
    np.testing.assert_allclose(M.affordance_errors(PRED, TRUTH, mask), [0.0, 0.25, 0.25])
    assert M.average_error(PRED, TRUTH, mask) == pytest.approx(2 / 11)
    # only frames with every affordance known enter the group error
    assert M.group_error(PRED, TRUTH, mask) == pytest.approx(2 / 3)
    # a column that is never known has no error rate
    mask[:, 2] = False
    assert np.isnan(M.affordance_errors(PRED, TRUTH, mask)[2])
    assert np.isnan(M.group_error(PRED, TRUTH, mask))


def test_eq65_group_error_bounds_average_error_on_random_cases():
    rng = np.random.default_rng(0)
    for _ in range(100):
        pred = rng.random((int(rng.integers(1, 30)), int(rng.integers(1, 6)))) < 0.5
        truth = rng.random(pred.shape) < 0.5
        g, a = M.group_error(pred, truth), M.average_error(pred, truth)
        assert g >= a - 1e-12
        # and the group error never exceeds the sum of the per-affordance errors (union bound)
        assert g <= M.affordance_errors(pred, truth).sum() + 1e-12


def test_independent_estimate_is_exact_for_independent_errors():
    # errors on affordance 0 at rows {0, 1} and on affordance 1 at rows {0, 2} out of 4:
    # independent by construction (P(e0, e1) = 1/4 = 1/2 * 1/2), so eq. 66 is exact
    truth = np.zeros((4, 2), dtype=int)
    pred = np.array([[1, 1], [1, 0], [0, 1], [0, 0]])
    per = M.affordance_errors(pred, truth)
    assert M.independent_group_error(per) == pytest.approx(M.group_error(pred, truth))


def test_confusion_matrix_hand_case():
    f = M.confusion_matrix([0, 0, 1, 2, -1], [0, 1, 1, 1, 0], 3)
    np.testing.assert_array_equal(f, [[1, 1, 0], [0, 1, 0], [0, 1, 0]])
    f = M.confusion_matrix([0, 1], [3, 0], 2, 4)
    np.testing.assert_array_equal(f, [[0, 0, 0, 1], [1, 0, 0, 0]])


@pytest.mark.parametrize("n_true,n_pred", [(3, 3), (5, 5), (4, 6), (6, 4)])
def test_hungarian_matching_matches_brute_force(n_true, n_pred):
    rng = np.random.default_rng(n_true * 10 + n_pred)
    for _ in range(10):
        conf = rng.integers(0, 20, size=(n_true, n_pred))
        perm = M.match_categories(conf)
        got = sum(conf[perm[j], j] for j in range(n_pred) if perm[j] >= 0)
        assert len({p for p in perm if p >= 0}) == min(n_true, n_pred)  # one-to-one
        best = 0
        if n_pred >= n_true:
            for cols in itertools.permutations(range(n_pred), n_true):
                best = max(best, sum(conf[i, cols[i]] for i in range(n_true)))
        else:
            for rows in itertools.permutations(range(n_true), n_pred):
                best = max(best, sum(conf[rows[j], j] for j in range(n_pred)))
        assert got == best


def test_category_error_with_and_without_matching():
    true = np.array([0, 0, 1, 1, 2, 2, -1])
    learned = np.array([2, 2, 0, 0, 1, 0, 1])  # a relabelling of the truth, one frame off
    assert M.category_error(true, learned, 3) == pytest.approx(1.0)
    assert M.category_error(true, learned, 3, match=True) == pytest.approx(1 / 6)
    assert np.isnan(M.category_error([-1, -1], [0, 1], 2))


def _deterministic_logits(table):
    """logits (1, N, K) of categories whose affordances are the given 0/1 rows."""
    return (np.asarray(table, dtype=float) * 2 - 1)[None] * 30.0


def test_evaluate_joint_vs_marginal_prediction():
    # three categories each hold two of three affordances; the marginals (0.61, 0.60, 0.59)
    # all exceed 1/2, so per-affordance prediction says (1, 1, 1), a set no category has.
    logits = _deterministic_logits([[1, 1, 0], [1, 0, 1], [0, 1, 1], [0, 0, 0]])
    log_post = np.log([[0.31, 0.30, 0.29, 0.10]])
    truth = np.array([[1, 1, 0]])
    ev = M.evaluate(log_post, logits, truth)
    np.testing.assert_allclose(ev.affordance_error, [0, 0, 1])
    assert ev.average_error == pytest.approx(1 / 3)
    assert ev.group_error == 0.0  # eq. 62 picks category 0's set
    assert ev.group_error_marginal == 1.0
    ev_m = M.evaluate(log_post, logits, truth, joint=False)
    assert ev_m.group_error == 1.0
    assert ev.as_dict(["a", "b", "c"])["error/c"] == 1.0


def test_evaluate_category_error_and_confusion():
    logits = np.zeros((4, 2, 1))
    log_post = np.log(np.array([[0.9, 0.1], [0.8, 0.2], [0.3, 0.7], [0.4, 0.6]]))
    true_cat = np.array([1, 1, 0, 0])
    ev = M.evaluate(log_post, logits, np.zeros((4, 1)), true_category=true_cat, n_categories=2)
    assert ev.category_error == 1.0
    np.testing.assert_array_equal(ev.confusion, [[0, 2], [2, 0]])
    ev = M.evaluate(
        log_post, logits, np.zeros((4, 1)), true_category=true_cat, n_categories=2, match_categories=True
    )
    assert ev.category_error == 0.0
    # DP (one category) has no category error
    dp = M.evaluate(np.zeros((4, 1)), np.zeros((4, 1, 1)), np.zeros((4, 1)), true_category=true_cat)
    assert np.isnan(dp.category_error)


def test_shape_mismatch_is_a_cap_error():
    with pytest.raises(CapError, match="must match"):
        M.affordance_errors(np.zeros((3, 2)), np.zeros((3, 3)))


def test_recategorization_regroups_by_signature():
    # learned categories: 0 -> (1, 0), 1 -> (0, 0), 2 -> (1, 0) (chain: same logits on every frame)
    table = [[1, 0], [0, 0], [1, 0]]
    true = np.array([0, 0, 0, 1, 1, 2, 2, 2, 2, -1])
    learned = np.array([2, 2, 0, 1, 1, 0, 0, 0, 1, 1])
    q = np.full((10, 3), 0.05)
    q[np.arange(10), learned] = 0.9
    logits = np.repeat(_deterministic_logits(table), 10, axis=0)
    rc = M.recategorization(np.log(q), logits, true, n_categories=3, prior=[0.2, 0.5, 0.3], min_share=0.2)
    np.testing.assert_array_equal(rc.signature, np.array(table, dtype=bool))
    assert rc.groups == [[0, 2], [1]]
    np.testing.assert_array_equal(rc.column_order, [0, 2, 1])
    np.testing.assert_array_equal(rc.confusion, [[1, 0, 2], [0, 2, 0], [3, 1, 0]])
    np.testing.assert_array_equal(rc.by_signature, [[3, 0], [0, 2], [3, 1]])
    # true 0 goes mostly to learned 2 (position 1), true 1 to learned 1 (position 2), true 2 to learned 0
    np.testing.assert_array_equal(rc.row_order, [2, 0, 1])
    np.testing.assert_array_equal(rc.regrouped, [[3, 0, 1], [1, 2, 0], [0, 0, 2]])
    # learned 0 holds frames of true 0 (1 of 4) and true 2 (3 of 4); learned 1 has true 1 (2 of 4) and 2 (1 of 4)
    assert rc.correspondence == [[2, 0], [1, 2], [0]]
    np.testing.assert_allclose(rc.posterior_frequency, q.mean(0))
    np.testing.assert_allclose(rc.affordance_prob, np.array(table), atol=1e-9)
    md = rc.table(["box", "cabinet", "chair"], ["t", "m"])
    assert md.splitlines()[2].startswith("| C=1 | 20.0% | 1.000 | 0.000 | chair/box |")
    assert len(md.splitlines()) == 5


def test_recategorization_full_model_weights_by_posterior():
    # CA-full: P(A|C) differs per frame; the view reports its posterior-weighted mean
    q = np.array([[1.0, 0.0], [0.5, 0.5]])
    p1 = np.array([[[0.9], [0.5]], [[0.3], [0.7]]])
    logits = np.log(p1 / (1 - p1))
    with np.errstate(divide="ignore"):
        rc = M.recategorization(np.log(q), logits, [0, 1], n_categories=2)
    np.testing.assert_allclose(rc.affordance_prob[:, 0], [(0.9 + 0.5 * 0.3) / 1.5, 0.7])
    assert np.isnan(rc.prior).all()
