"""Eqs. 60-62 against brute-force enumeration of the joint p(c, a | x)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from cap_torch import inference as I
from cap_torch.errors import CapError


def random_factors(rng, b, n, k):
    log_post = torch.log_softmax(torch.tensor(rng.normal(size=(b, n)) * 2), dim=1)
    logits = torch.tensor(rng.normal(size=(b, n, k)) * 3)
    return log_post, logits


def brute_joint(log_post, logits):
    """p(c, a | x) for every frame, category and configuration: dict a -> (B, N) array."""
    post = log_post.exp().numpy()
    p1 = torch.sigmoid(logits).numpy()
    k = logits.shape[-1]
    out = {}
    for a in itertools.product((0, 1), repeat=k):
        like = np.ones(post.shape)
        for j, v in enumerate(a):
            like = like * (p1[..., j] if v else 1 - p1[..., j])
        out[a] = post * like
    return out


@pytest.mark.parametrize("n,k", [(1, 1), (1, 3), (3, 2), (4, 4)])
def test_marginal_eq60(n, k):
    rng = np.random.default_rng(n * 10 + k)
    log_post, logits = random_factors(rng, 5, n, k)
    joint = brute_joint(log_post, logits)
    expected = np.stack([sum(p.sum(1) for a, p in joint.items() if a[j] == 1) for j in range(k)], axis=1)
    np.testing.assert_allclose(I.marginal(log_post, logits).numpy(), expected, atol=1e-12)


def test_marginal_of_dp_is_the_sigmoid():
    logits = torch.tensor([[[0.0, 2.0, -1.0]]], dtype=torch.float64)
    np.testing.assert_allclose(I.marginal(torch.zeros(1, 1, dtype=torch.float64), logits).numpy(), torch.sigmoid(logits[:, 0]).numpy())


@pytest.mark.parametrize("n,k", [(2, 2), (3, 3), (4, 4)])
def test_conditional_eq61(n, k):
    rng = np.random.default_rng(100 + n * 10 + k)
    b = 6
    log_post, logits = random_factors(rng, b, n, k)
    observed = rng.integers(0, 2, size=(b, k)).astype(float)
    mask = rng.random((b, k)) < 0.6
    observed[~mask] = -1.0  # the dataset's "unknown" sentinel must not leak in
    joint = brute_joint(log_post, logits)
    expected = np.zeros((b, k))
    for i in range(b):
        for j in range(k):
            others = [m for m in range(k) if m != j and mask[i, m]]
            num = den = 0.0
            for a, p in joint.items():
                if all(a[m] == observed[i, m] for m in others):
                    den += p[i].sum()
                    num += p[i].sum() if a[j] == 1 else 0.0
            expected[i, j] = num / den
    got = I.conditional(log_post, logits, torch.tensor(observed), torch.tensor(mask)).numpy()
    np.testing.assert_allclose(got, expected, atol=1e-10)


def test_conditional_with_nothing_measured_is_the_marginal():
    rng = np.random.default_rng(7)
    log_post, logits = random_factors(rng, 4, 3, 3)
    got = I.conditional(log_post, logits, torch.zeros(4, 3), torch.zeros(4, 3, dtype=torch.bool))
    np.testing.assert_allclose(got.numpy(), I.marginal(log_post, logits).numpy(), atol=1e-12)


def test_category_posterior_after_measurements():
    rng = np.random.default_rng(8)
    log_post, logits = random_factors(rng, 5, 3, 3)
    observed = rng.integers(0, 2, size=(5, 3)).astype(float)
    mask = np.array([[1, 0, 1]] * 5, dtype=bool)
    joint = brute_joint(log_post, logits)
    expected = np.zeros((5, 3))
    for a, p in joint.items():
        keep = np.all((np.array(a)[None] == observed) | ~mask, axis=1)  # (B,)
        expected += p * keep[:, None]
    expected /= expected.sum(1, keepdims=True)
    got = I.category_posterior(log_post, logits, torch.tensor(observed), torch.tensor(mask)).numpy()
    np.testing.assert_allclose(got, expected, atol=1e-12)
    np.testing.assert_allclose(I.category_posterior(log_post, logits).numpy(), log_post.exp().numpy())


@pytest.mark.parametrize("n,k", [(1, 3), (3, 3), (5, 4)])
def test_joint_map_eq62(n, k):
    rng = np.random.default_rng(200 + n * 10 + k)
    log_post, logits = random_factors(rng, 8, n, k)
    joint = brute_joint(log_post, logits)
    configs = list(joint)
    probs = np.stack([joint[a].sum(1) for a in configs], axis=1)  # (B, 2**K)
    a_hat, log_p = I.joint_map(log_post, logits, batch_size=3)
    np.testing.assert_array_equal(a_hat.numpy(), np.array(configs)[probs.argmax(1)])
    np.testing.assert_allclose(log_p.numpy(), np.log(probs.max(1)), atol=1e-10)
    lp = I.joint_log_prob(log_post, logits, I.all_configurations(k))
    np.testing.assert_allclose(lp.exp().numpy(), probs, atol=1e-12)
    np.testing.assert_allclose(lp.exp().sum(1).numpy(), 1.0, atol=1e-12)


def test_joint_map_limits_and_shapes():
    with pytest.raises(CapError, match="K <= "):
        I.joint_map(torch.zeros(1, 1), torch.zeros(1, 1, I.MAX_JOINT_K + 1))
    with pytest.raises(CapError, match="expected log_post"):
        I.marginal(torch.zeros(2, 3), torch.zeros(2, 2, 1))
    a_hat, lp = I.joint_map(torch.zeros(0, 2), torch.zeros(0, 2, 3))
    assert a_hat.shape == (0, 3) and lp.shape == (0,)
