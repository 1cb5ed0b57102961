"""Category utilities (chapter VII) against the printed Table 10, brute-force sums and appendices E-F."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from cap_torch import utility as U
from cap_torch.errors import CapError

# Table 10, the printed ground-truth parameters (A^1..A^6).
S7 = np.array(
    [
        [0, 0.717, 0, 0, 0, 1.00],  # box
        [0, 0, 0, 1.00, 1.00, 0],  # cabinet
        [0, 0.841, 0, 0, 0, 1.00],  # chair
        [0, 0, 0, 0.126, 0.874, 0.874],  # door
        [0, 0, 1.00, 1.00, 0, 0],  # shelf
        [0, 0, 1.00, 0, 0, 1.00],  # table
        [1.00, 0, 0, 0, 0, 0.740],  # ground
    ]
)
P7 = np.full(7, 1 / 7)  # printed as 0.143
S2 = np.array(
    [
        [0, 0.210, 0.500, 0.500, 0.250, 0.500],  # furniture
        [0.333, 0.239, 0, 0.042, 0.292, 0.872],  # non-furniture
    ]
)
P2 = np.array([0.571, 0.429])


def brute_gluck(prior, dist):
    """eq. 69 written as loops over categories, attributes and values."""
    n, k, v = dist.shape
    total = 0.0
    for kk in range(k):
        marg = [sum(prior[c] * dist[c, kk, a] for c in range(n)) for a in range(v)]
        for c in range(n):
            total += prior[c] * sum(dist[c, kk, a] ** 2 - marg[a] ** 2 for a in range(v))
    return total


def random_case(rng, n, k, v=2):
    prior = rng.dirichlet(np.ones(n))
    dist = rng.dirichlet(np.ones(v), size=(n, k))  # (N, K, V)
    return prior, dist


def test_table10_model_utilities():
    assert round(U.model_utility(prior=P7, s=S7), 2) == 5.75
    assert round(U.model_utility(prior=P2, s=S2), 2) == 4.09


def test_table10_per_affordance_and_tensor_input():
    per = U.model_utility(prior=torch.tensor(P7), s=torch.tensor(S7), per_attribute=True)
    assert per.shape == (6,)
    # A^1 (traversable) and A^3 (supportive) are determined by the category: U_M = 1
    np.testing.assert_allclose(per[[0, 2]], [1.0, 1.0])
    # A^2: box and chair are mixed, p^2 + (1-p)^2 weighted by 1/7
    expected = (5 + (0.717**2 + 0.283**2) + (0.841**2 + 0.159**2)) / 7
    assert per[1] == pytest.approx(expected)


def test_gluck_is_model_minus_base_and_matches_brute_force():
    rng = np.random.default_rng(0)
    for n, k, v in [(2, 1, 2), (3, 4, 2), (7, 6, 2), (5, 3, 4)]:
        prior, dist = random_case(rng, n, k, v)
        g = U.gluck_utility(prior=prior, dist=dist)
        assert g == pytest.approx(brute_gluck(prior, dist), abs=1e-12)
        # Claim 3
        assert g == pytest.approx(
            U.model_utility(prior=prior, dist=dist) - U.base_utility(prior=prior, dist=dist), abs=1e-12
        )
        assert U.gluck_utility(prior=prior, dist=dist, average=True) == pytest.approx(g / n)


def test_base_utility_hand_value():
    # p(A = 1) = 0.6: 0.6^2 + 0.4^2 = 0.52 whatever the categorization (section 7.1.2)
    prior = np.array([0.5, 0.5])
    s = np.array([[0.2], [1.0]])
    assert U.base_utility(prior=prior, s=s) == pytest.approx(0.52)
    assert U.model_utility(prior=prior, s=s) == pytest.approx(0.5 * (0.04 + 0.64) + 0.5 * 1.0)


def test_one_category_has_zero_gluck_utility():
    # a single category is independent of every attribute: U_M = U_0 (Claim 1)
    s = np.array([[0.3, 0.9, 0.5]])
    assert U.gluck_utility(prior=[1.0], s=s) == pytest.approx(0.0, abs=1e-15)
    assert U.model_utility(prior=[1.0], s=s) == pytest.approx(U.base_utility(prior=[1.0], s=s))


def test_binary_s_equals_two_valued_dist():
    rng = np.random.default_rng(1)
    prior, dist = random_case(rng, 4, 3, 2)
    s = dist[..., 1]
    for fn in (U.base_utility, U.model_utility, U.gluck_utility):
        assert fn(prior=prior, s=s) == pytest.approx(fn(prior=prior, dist=dist))


def test_batched_matches_loop():
    rng = np.random.default_rng(2)
    cases = [random_case(rng, 5, 3) for _ in range(4)]
    prior = np.stack([c[0] for c in cases])
    s = np.stack([c[1][..., 1] for c in cases])
    batched = U.gluck_utility(prior=prior, s=s)
    assert batched.shape == (4,)
    np.testing.assert_allclose(batched, [U.gluck_utility(prior=p, s=x) for p, x in zip(prior, s)])


def test_appendix_e_non_negative_on_random_cases():
    rng = np.random.default_rng(3)
    for _ in range(200):
        n = int(rng.integers(1, 9))
        prior, dist = random_case(rng, n, int(rng.integers(1, 5)), int(rng.integers(2, 5)))
        assert U.gluck_utility(prior=prior, dist=dist) >= -1e-12
        # eq. 93: z^T (diag P - P P^T) z = sum_{i<j} p_i p_j (z_i - z_j)^2
        z = rng.normal(size=n)
        quad = z @ (np.diag(prior) - np.outer(prior, prior)) @ z
        pairs = sum(prior[i] * prior[j] * (z[i] - z[j]) ** 2 for i, j in itertools.combinations(range(n), 2))
        assert quad == pytest.approx(pairs, abs=1e-12)


def brute_confused(prior, dist, f):
    """p(C_hat) and p(A = v | C_hat) from the joint p(C, C_hat, A) = P(C) P(A|C) F (eq. 98)."""
    n, k, v = dist.shape
    m = f.shape[1]
    p_hat = np.zeros(m)
    d_hat = np.zeros((m, k, v))
    for i, j in itertools.product(range(n), range(m)):
        p_hat[j] += prior[i] * f[i, j]
        d_hat[j] += prior[i] * f[i, j] * dist[i]
    return p_hat, d_hat / p_hat[:, None, None]


@pytest.mark.parametrize("n,m,k,v", [(3, 3, 2, 2), (7, 7, 6, 2), (4, 6, 3, 3), (5, 2, 2, 2)])
def test_appendix_f_identity_on_random_cases(n, m, k, v):
    rng = np.random.default_rng(n * 100 + m)
    for _ in range(20):
        prior, dist = random_case(rng, n, k, v)
        f = rng.dirichlet(np.ones(m) * 0.7, size=n)
        ud = U.empirical_utility(prior=prior, dist=dist, confusion=f)
        p_hat, d_hat = brute_confused(prior, dist, f)
        assert ud == pytest.approx(U.model_utility(prior=p_hat, dist=d_hat), abs=1e-12)
        p2, d2 = U.confusion_parameters(prior=prior, dist=dist, confusion=f)
        np.testing.assert_allclose(p2, p_hat)
        np.testing.assert_allclose(d2, d_hat)
        # recognition error can only lose predictiveness (section 7.2.2)
        assert ud <= U.model_utility(prior=prior, dist=dist) + 1e-12


def test_eq86_extremes():
    rng = np.random.default_rng(4)
    prior, dist = random_case(rng, 5, 3)
    # perfect recognition: U_D = U_M
    assert U.empirical_utility(prior=prior, dist=dist, confusion=np.eye(5) * 9) == pytest.approx(
        U.model_utility(prior=prior, dist=dist)
    )
    # recognition that ignores the category: one predicted class, U_D = U_0
    assert U.empirical_utility(prior=prior, dist=dist, confusion=np.ones((5, 1))) == pytest.approx(
        U.base_utility(prior=prior, dist=dist)
    )


def test_empirical_from_data_reproduces_eq86_when_counts_are_exact():
    # 3 true categories x 20 frames; F in quarters (5 frames per cell); S in fifths, so the
    # recorded data satisfy eq. 98 exactly and the data estimate must equal eq. 86.
    prior = np.array([1, 1, 1]) / 3
    f = np.array([[0.75, 0.25, 0.0], [0.25, 0.5, 0.25], [0.0, 0.25, 0.75]])
    s = np.array([[0.2, 1.0], [0.6, 0.0], [0.8, 0.4]])
    pred, vals = [], []
    for c in range(3):
        for j in range(3):
            cell = int(round(f[c, j] * 20))
            for r in range(cell):
                pred.append(j)
                vals.append([int(r % 5 < round(s[c, kk] * 5)) for kk in range(2)])
    pred, vals = np.array(pred), np.array(vals)
    got = U.empirical_utility(labels=pred, values=vals, n_categories=3)
    assert got == pytest.approx(U.empirical_utility(prior=prior, s=s, confusion=f), abs=1e-12)
    # the one-hot posterior is the same partition
    assert U.empirical_utility(posterior=np.eye(3)[pred], values=vals) == pytest.approx(got)


def test_empirical_from_data_hand_case_with_missing_values():
    # category 0: attribute 0 = [1, 1, 0], attribute 1 = [1, ?, ?]; category 1: attr 0 = [0], attr 1 = [0]
    labels = np.array([0, 0, 0, 1])
    values = np.array([[1, 1], [1, -1], [0, -1], [0, 0]])
    prior_k, dist = U.estimate_parameters(labels=labels, values=values)
    np.testing.assert_allclose(prior_k, [[0.75, 0.25], [0.5, 0.5]])
    np.testing.assert_allclose(dist[:, :, 1], [[2 / 3, 1.0], [0.0, 0.0]])
    expected = 0.75 * (4 / 9 + 1 / 9) + 0.25 * 1 + 0.5 * 1 + 0.5 * 1
    assert U.empirical_utility(labels=labels, values=values) == pytest.approx(expected)
    # the same missing entries given by a mask instead of a sentinel
    mask = values >= 0
    assert U.empirical_utility(labels=labels, values=np.abs(values), mask=mask) == pytest.approx(expected)


def test_empirical_from_soft_posterior_hand_case():
    q = np.array([[0.5, 0.5], [1.0, 0.0]])
    values = np.array([[1], [0]])
    # P_hat = [0.75, 0.25]; p(A=1|c0) = 0.5/1.5 = 1/3, p(A=1|c1) = 1
    expected = 0.75 * (1 / 9 + 4 / 9) + 0.25 * 1.0
    assert U.empirical_utility(posterior=q, values=values) == pytest.approx(expected)


def test_multi_valued_attribute_uses_every_value():
    labels = np.array([0, 0, 1, 1, 1, 1])
    values = np.array([[0], [2], [1], [1], [1], [2]])  # 3 values
    # U_M = 1/3 * (1/4 + 1/4) + 2/3 * (9/16 + 1/16)
    expected = (1 / 3) * 0.5 + (2 / 3) * (10 / 16)
    assert U.empirical_utility(labels=labels, values=values) == pytest.approx(expected)
    prior_k, dist = U.estimate_parameters(labels=labels, values=values)
    assert dist.shape == (2, 1, 3)
    marg = np.array([1, 3, 2]) / 6
    assert U.base_utility(prior=prior_k[0], dist=dist) == pytest.approx((marg**2).sum())


def test_claim2_bound_hand_case_and_random():
    prior = np.array([0.5, 0.5])
    s = np.array([[0.2], [0.9]])
    assert U.chain_error(prior=prior, s=s) == pytest.approx(0.5 * 0.2 + 0.5 * 0.1)
    assert U.chain_error_bound(prior=prior, s=s) == pytest.approx(1 - 0.75)
    # equality exactly when every p(A|C) is 0, 1/2 or 1 (max(p, 1-p) = 1/2 or the error is 0)
    s_eq = np.array([[0.5, 1.0, 0.0], [0.0, 0.5, 1.0]])
    assert U.chain_error(prior=prior, s=s_eq) == pytest.approx(U.chain_error_bound(prior=prior, s=s_eq))
    rng = np.random.default_rng(5)
    for _ in range(200):
        prior, dist = random_case(rng, int(rng.integers(1, 8)), int(rng.integers(1, 6)), int(rng.integers(2, 4)))
        err = U.chain_error(prior=prior, dist=dist, per_attribute=True)
        bound = U.chain_error_bound(prior=prior, dist=dist, per_attribute=True)
        assert np.all(err <= bound + 1e-12)
    # Table 10: the 7-category ground truth bounds the chain error at 1 - 5.75 / 6
    assert U.chain_error(prior=P7, s=S7) <= U.chain_error_bound(prior=P7, s=S7)
    assert U.chain_error_bound(prior=P7, s=S7) == pytest.approx(1 - U.model_utility(prior=P7, s=S7) / 6)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(prior=[0.5, 0.4], s=[[0.1], [0.2]]), "summing to 1"),
        (dict(prior=[0.5, 0.5], s=[[0.1], [1.2]]), r"\[0, 1\]"),
        (dict(prior=[0.5, 0.5], s=[[0.1]]), "N=2"),
        (dict(prior=[1.0]), "exactly one of s"),
    ],
)
def test_bad_parameters_raise_cap_error(kwargs, match):
    with pytest.raises(CapError, match=match):
        U.model_utility(**kwargs)


def test_bad_data_raise_cap_error():
    with pytest.raises(CapError, match="exponentiate"):
        U.empirical_utility(posterior=np.log([[0.5, 0.5]]), values=[[1]])
    with pytest.raises(CapError, match="labels must lie"):
        U.empirical_utility(labels=[0, 3], values=[[1], [0]], n_categories=2)
    with pytest.raises(CapError, match="row of the confusion"):
        U.empirical_utility(prior=[0.5, 0.5], s=[[0.1], [0.2]], confusion=[[1, 0], [0, 0]])
