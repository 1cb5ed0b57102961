"""The models' math against independent references: torch.distributions, brute-force sums."""

import dataclasses
import itertools
import math

import numpy as np
import pytest
import torch
from torch.distributions import Categorical, Independent, MixtureSameFamily, Normal

from cap_torch import inference
from cap_torch.errors import CapError, ConfigError
from cap_torch.models import CAPModel, ModelConfig
from cap_torch.models import likelihood as L
from cap_torch.models.category_head import MixtureCategoryHead, fit_diag_gmm
from cap_torch.models.regression import ssr

TINY = dict(image_size=16, channels=(4, 8), blocks_per_stage=0, embed_dim=3)


def _head(seed=0, n=3, m=2, d=4):
    torch.manual_seed(seed)
    h = MixtureCategoryHead(n, m, d, reg_covar=1e-3)
    with torch.no_grad():
        h.log_var.normal_(0, 0.5)
        h.weight_logit.normal_()
        h.prior_logit.normal_()
    return h


def test_mixture_log_density_matches_torch_distributions():
    h = _head()
    z = torch.randn(6, 4, dtype=torch.float32) * 2
    ref = []
    for c in range(3):
        var = h.log_var[c].exp() + h.reg_covar  # (M, D)
        mix = MixtureSameFamily(Categorical(logits=h.weight_logit[c]), Independent(Normal(h.mean[c], var.sqrt()), 1))
        ref.append(mix.log_prob(z))
    ref = torch.stack(ref, 1)  # (B, N)
    torch.testing.assert_close(h.log_p_z_given_c(z), ref, atol=1e-5, rtol=1e-5)
    log_pi = Categorical(logits=h.prior_logit).logits
    torch.testing.assert_close(h.log_p_z(z), torch.logsumexp(ref + log_pi, 1), atol=1e-5, rtol=1e-5)
    post = (ref + log_pi).softmax(1)  # eq. 49 by Bayes' rule
    torch.testing.assert_close(h.log_posterior(z).exp(), post, atol=1e-6, rtol=1e-5)
    assert torch.allclose(h.log_posterior(z).exp().sum(1), torch.ones(6))


def test_posterior_is_finite_far_from_every_component():
    h = _head()
    z = torch.full((2, 4), 1e4)
    lp = h.log_posterior(z)
    assert torch.isfinite(lp).all() and torch.allclose(lp.exp().sum(1), torch.ones(2))


def _brute_cll(log_post, logits, targets, mask, category=None):
    """Per-frame log p(a | x) (eq. 28) or log p(a, c | x) (eq. 55) by explicit loops."""
    out = []
    p = torch.sigmoid(logits.double())
    for b in range(log_post.shape[0]):
        terms = []
        for c in range(log_post.shape[1]):
            lik = 1.0
            for k in range(logits.shape[2]):
                if mask[b, k]:
                    lik *= float(p[b, c, k]) if targets[b, k] == 1 else 1 - float(p[b, c, k])
            terms.append(math.exp(float(log_post[b, c])) * lik)
        if category is not None and category[b] >= 0:
            out.append(math.log(terms[int(category[b])]))
        else:
            out.append(math.log(sum(terms)))
    return torch.tensor(out, dtype=torch.float64)


@pytest.fixture
def tiny_case():
    g = torch.Generator().manual_seed(3)
    b, n, k = 5, 3, 4
    log_post = torch.log_softmax(torch.randn(b, n, generator=g, dtype=torch.float64), 1)
    logits = torch.randn(b, n, k, generator=g, dtype=torch.float64) * 2
    targets = torch.randint(0, 2, (b, k), generator=g).double()
    mask = torch.rand(b, k, generator=g) < 0.6
    mask[0] = False  # a frame with no affordance label
    mask[1] = True
    category = torch.tensor([2, -1, 0, -1, 1])
    return log_post, logits, targets, mask, category


def test_cll_equals_brute_force_enumeration(tiny_case):
    log_post, logits, targets, mask, _ = tiny_case
    aff = L.affordance_log_lik(logits=logits, targets=targets, mask=mask)
    got = L.cll_per_frame(log_post=log_post, aff_ll=aff)
    torch.testing.assert_close(got, _brute_cll(log_post, logits, targets, mask), atol=1e-10, rtol=1e-10)
    assert got[0] == 0.0  # no label: log sum_c p(c|x) = 0


def test_fixed_label_objective_equals_brute_force(tiny_case):
    log_post, logits, targets, mask, category = tiny_case
    aff = L.affordance_log_lik(logits=logits, targets=targets, mask=mask)
    got = L.fixed_label_per_frame(log_post=log_post, aff_ll=aff, category=category)
    torch.testing.assert_close(got, _brute_cll(log_post, logits, targets, mask, category), atol=1e-10, rtol=1e-10)
    # frame 0 has only a category label: its term is log p(c | x) (eq. 55 with no affordance)
    assert float(got[0]) == pytest.approx(float(log_post[0, 2]))


def test_objective_averages_contributing_frames(tiny_case):
    log_post, logits, targets, mask, category = tiny_case
    loss28, t28 = L.ca_objective(log_post=log_post, logits=logits, targets=targets, mask=mask, category=category, fixed_labels=False)
    brute = _brute_cll(log_post, logits, targets, mask)
    assert float(loss28) == pytest.approx(-float(brute[1:].mean()), rel=1e-12)  # frame 0 has nothing
    assert int(t28["n_weak"]) == 4 and int(t28["n_strong"]) == 0
    loss57, t57 = L.ca_objective(log_post=log_post, logits=logits, targets=targets, mask=mask, category=category, fixed_labels=True)
    brute57 = _brute_cll(log_post, logits, targets, mask, category)
    assert float(loss57) == pytest.approx(-float(brute57.mean()), rel=1e-12)  # all 5 contribute
    assert int(t57["n_strong"]) == 3 and float(t57["cll_strong"] + t57["cll_weak"]) == pytest.approx(float(brute57.sum()))


def test_ll_is_cll_plus_log_px(tiny_case):
    log_post, logits, targets, mask, _ = tiny_case
    log_px = torch.randn(5, dtype=torch.float64)
    cll = L.cll_per_frame(log_post=log_post, aff_ll=L.affordance_log_lik(logits=logits, targets=targets, mask=mask))
    torch.testing.assert_close(L.ll_per_frame(cll=cll, log_p_x=log_px), cll + log_px)  # eq. 29
    l0, t0 = L.ca_objective(log_post=log_post, logits=logits, targets=targets, mask=mask, log_p_x=log_px)
    l1, _ = L.ca_objective(log_post=log_post, logits=logits, targets=targets, mask=mask)
    assert float(l0) == float(l1)  # log p(x) is reported, not trained on
    assert float(t0["log_p_x"]) == pytest.approx(float(log_px[1:].mean()), rel=1e-12)  # over the frames that contribute


@pytest.mark.parametrize("fixed", [False, True])
def test_masked_affordances_contribute_nothing(tiny_case, fixed):
    log_post, logits, targets, mask, category = tiny_case
    logits = logits.clone().requires_grad_(True)
    junk = torch.where(mask, targets, torch.full_like(targets, -1.0))  # unknown = -1, as on disk
    loss, _ = L.ca_objective(log_post=log_post, logits=logits, targets=junk, mask=mask, category=category, fixed_labels=fixed)
    loss.backward()
    masked_grad = logits.grad.permute(0, 2, 1)[~mask]  # (n_masked, N)
    assert (masked_grad == 0).all()
    assert (logits.grad.permute(0, 2, 1)[mask] != 0).any()
    other = torch.where(mask, targets, torch.full_like(targets, 1e9))
    loss2, _ = L.ca_objective(log_post=log_post, logits=logits.detach(), targets=other, mask=mask, category=category, fixed_labels=fixed)
    assert float(loss2) == float(loss.detach())


def test_balance_weights_by_counting():
    # category 0: a^0 observed 1, 1, 0 (the mask hides a fourth frame); a^1 always 1. Category 1:
    # one frame. The unlabelled frame (-1) counts for neither.
    targets = torch.tensor([[1.0, 1.0], [1.0, 1.0], [0.0, 1.0], [0.0, 1.0], [1.0, 0.0], [0.0, 0.0]])
    mask = torch.tensor([[1, 1], [1, 1], [1, 1], [0, 1], [1, 1], [1, 1]], dtype=torch.bool)
    category = torch.tensor([0, 0, 0, 0, 1, -1])
    w = L.balance_weights(targets, mask, category, 3, power=1.0)
    # rates of (0, 1) for (c=0, k=0) are (1/3, 2/3): weights 3 and 3/2 scaled to average 1 over the frames
    torch.testing.assert_close(w[0, 0], torch.tensor([1.5, 0.75]))
    torch.testing.assert_close(w[0, 0, 0] * 1 / 3 + w[0, 0, 1] * 2 / 3, torch.tensor(1.0))
    # a value never seen (a^1 = 0 in category 0; everything in category 2) takes the other's weight: no shift
    assert (w[0, 1] == 1).all() and (w[2] == 1).all()
    torch.testing.assert_close(L.balance_weights(targets, mask, category, 3, power=0.0), torch.ones(3, 2, 2))
    half = L.balance_weights(targets, mask, category, 3, power=0.5)[0, 0]
    ratio = float(half[0] / half[1])
    assert ratio == pytest.approx(math.sqrt(2.0))  # (rate1 / rate0) ** 0.5
    # DP (one category) pools every observed frame, the unlabelled one too
    dp = L.balance_weights(targets, mask, category, 1, power=1.0)[0, 0]
    assert float(dp[0] / dp[1]) == pytest.approx(3 / 2)  # a^0: three 1s and two 0s observed
    # a rare value's weight is capped by min_rate
    rare = L.balance_weights(torch.tensor([[1.0]] * 99 + [[0.0]]), torch.ones(100, 1, dtype=torch.bool), torch.zeros(100, dtype=torch.long), 1,
                             power=1.0, min_rate=0.05)[0, 0]
    assert float(rare[0] / rare[1]) == pytest.approx(0.99 / 0.05)


def test_weighted_affordance_terms_by_hand(tiny_case):
    log_post, logits, targets, mask, _ = tiny_case
    n, k = logits.shape[1:]
    w = torch.rand(n, k, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64) + 0.2
    got = L.affordance_log_lik(logits=logits, targets=targets, mask=mask, value_weight=w)
    want = torch.zeros(got.shape, dtype=torch.float64)
    for b, c, j in itertools.product(range(logits.shape[0]), range(n), range(k)):
        if mask[b, j]:
            a = int(targets[b, j])
            p = 1 / (1 + math.exp(-(float(logits[b, c, j]) + math.log(float(w[c, j, 1] / w[c, j, 0])))))
            want[b, c] += float(w[c, j, a]) * math.log(p if a else 1 - p)
    torch.testing.assert_close(got, want)
    ones = L.affordance_log_lik(logits=logits, targets=targets, mask=mask, value_weight=torch.ones(n, k, 2, dtype=torch.float64))
    torch.testing.assert_close(ones, L.affordance_log_lik(logits=logits, targets=targets, mask=mask))


@pytest.mark.parametrize("p_true", [0.1, 0.3, 0.85])
def test_weighted_terms_are_maximised_at_the_true_logit(p_true):
    # frames whose a = 1 with probability p_true, one logit l for all: the weighted expected term
    # is largest at l = logit(p_true), whatever the weights (the shift undoes their pull)
    grid = torch.linspace(-6, 6, 24001, dtype=torch.float64)  # one candidate logit per "category"
    w = torch.tensor([3.0, 0.4], dtype=torch.float64).expand(len(grid), 1, 2)  # (G, 1, 2)
    targets = torch.tensor([[1.0], [0.0]], dtype=torch.float64)
    ll = L.affordance_log_lik(logits=grid.view(1, -1, 1).expand(2, -1, 1), targets=targets, mask=torch.ones(2, 1, dtype=torch.bool),
                              value_weight=w)  # (2, G)
    expected = p_true * ll[0] + (1 - p_true) * ll[1]  # (G,)
    best = float(grid[int(expected.argmax())])
    assert best == pytest.approx(math.log(p_true / (1 - p_true)), abs=1e-3)


def test_direct_term_adds_eq9_on_the_same_embedding():
    torch.manual_seed(0)
    cfg = ModelConfig(image_size=16, channels=(8, 16), blocks_per_stage=0, embed_dim=4, direct_weight=0.5)
    model = CAPModel(cfg).eval()
    with torch.no_grad():
        model.direct_heads.weight.normal_(0, 1)
        model.direct_heads.bias.normal_(0, 1)
    batch = {"pixels": torch.rand(5, 3, 16, 16), "affordance": torch.tensor([[1.0, 0, 1], [0, 0, 1], [1, 1, 0], [0, 1, 0], [1, 1, 1]]),
             "affordance_mask": torch.tensor([[1, 1, 1], [1, 0, 1], [0, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=torch.bool),
             "category": torch.tensor([0, -1, 2, 1, -1])}
    loss, info = model(batch)
    z = model.embed_pixels(batch["pixels"])
    log_post, logits = model.factors_from_z(z)
    ca, _ = L.ca_objective(log_post=log_post, logits=logits, targets=batch["affordance"], mask=batch["affordance_mask"],
                           category=batch["category"], fixed_labels=True)
    dl = (z @ model.direct_heads.weight[0].T + model.direct_heads.bias[0]).detach()  # (B, K)
    nll = []
    for b in range(5):
        if batch["affordance_mask"][b].any():
            nll.append(-sum(math.log(torch.sigmoid(dl[b, k] if batch["affordance"][b, k] else -dl[b, k]))
                            for k in range(3) if batch["affordance_mask"][b, k]))
    assert float(info["direct_nll"]) == pytest.approx(sum(nll) / len(nll), rel=1e-5)  # frame 2 has no affordance
    assert float(loss.detach()) == pytest.approx(float(ca.detach()) + 0.5 * sum(nll) / len(nll), rel=1e-5)
    # predictions do not use it: the same weights without the term predict the same
    plain = CAPModel(dataclasses.replace(cfg, direct_weight=0.0)).eval()
    plain.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("direct_heads")})
    torch.testing.assert_close(plain.factors(batch["pixels"])[1], model.factors(batch["pixels"])[1])
    with pytest.raises(ConfigError, match="direct_weight=-1"):
        ModelConfig(direct_weight=-1)


def test_objective_is_finite_for_extreme_and_empty_batches():
    log_post = torch.log_softmax(torch.tensor([[0.0, -1e4], [-1e4, 0.0]]), 1)
    logits = torch.tensor([[[1e4], [-1e4]], [[-1e4], [1e4]]], requires_grad=True)
    targets = torch.tensor([[0.0], [0.0]])
    loss, _ = L.ca_objective(log_post=log_post, logits=logits, targets=targets, mask=torch.ones(2, 1, dtype=bool))
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(logits.grad).all()
    logits.grad = None
    empty, _ = L.ca_objective(log_post=log_post, logits=logits, targets=targets, mask=torch.zeros(2, 1, dtype=bool))
    empty.backward()
    assert float(empty.detach()) == 0.0 and (logits.grad == 0).all()


def test_chain_model_is_full_model_with_constant_heads():
    torch.manual_seed(0)
    chain = CAPModel(ModelConfig(learner="ca_chain", **TINY)).eval()
    full = CAPModel(ModelConfig(learner="ca_full", **TINY)).eval()
    with torch.no_grad():
        chain.heads.logit.normal_(0, 2)
        full.encoder.load_state_dict(chain.encoder.state_dict())
        full.category_head.load_state_dict(chain.category_head.state_dict())
        full.heads.weight.zero_()
        full.heads.bias.copy_(chain.heads.logit)
    imgs = np.random.default_rng(0).integers(0, 256, (4, 16, 16, 3), dtype=np.uint8)
    for a, b in zip(chain.factors(imgs), full.factors(imgs)):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6)
    batch = {
        "pixels": torch.from_numpy(imgs).permute(0, 3, 1, 2).float() / 255,
        "affordance": torch.tensor([[1.0, 0, 1], [0, 0, 0], [1, 1, 1], [0, 1, 0]]),
        "affordance_mask": torch.tensor([[1, 1, 0], [0, 0, 0], [1, 1, 1], [0, 1, 0]], dtype=bool),
        "category": torch.tensor([3, 0, -1, -1]),
    }
    assert float(chain(batch)[0]) == pytest.approx(float(full(batch)[0]), abs=1e-6)


def _brute_conditional(log_post, logits, obs, mask, k):
    p = torch.sigmoid(logits.double())
    num = den = 0.0
    for c in range(log_post.shape[0]):
        w = math.exp(float(log_post[c]))
        for j in range(logits.shape[1]):
            if j != k and mask[j]:
                w *= float(p[c, j]) if obs[j] == 1 else 1 - float(p[c, j])
        num += w * float(p[c, k])
        den += w
    return num / den


def test_eq61_and_eq62_on_model_factors_match_brute_force():
    torch.manual_seed(1)
    model = CAPModel(ModelConfig(learner="ca_full", affordances=("traversable", "movable", "supportive", "magnetic"), **TINY)).eval()
    with torch.no_grad():
        model.heads.weight.normal_(0, 2)
        model.heads.bias.normal_(0, 2)
        model.category_head.mean.normal_(0, 0.3)
    imgs = np.random.default_rng(1).integers(0, 256, (3, 16, 16, 3), dtype=np.uint8)
    log_post, logits = model.factors(imgs)
    obs = torch.tensor([[1.0, 0, 1, 0], [0, 1, 1, 1], [1, 1, 0, 0]])
    mask = torch.tensor([[1, 1, 0, 0], [0, 1, 1, 1], [1, 0, 0, 1]], dtype=bool)
    got = inference.conditional(log_post, logits, obs, mask)
    for b in range(3):
        for k in range(4):
            assert float(got[b, k]) == pytest.approx(_brute_conditional(log_post[b], logits[b], obs[b], mask[b], k), rel=1e-5)
    a_hat, lp = inference.joint_map(log_post, logits)
    p = torch.sigmoid(logits.double())
    for b in range(3):
        best, best_p = None, -1.0
        for a in itertools.product((0, 1), repeat=4):
            pa = sum(math.exp(float(log_post[b, c])) * math.prod(float(p[b, c, k]) if a[k] else 1 - float(p[b, c, k]) for k in range(4))
                     for c in range(log_post.shape[1]))
            if pa > best_p:
                best, best_p = a, pa
        assert tuple(int(v) for v in a_hat[b]) == best
        assert math.exp(float(lp[b])) == pytest.approx(best_p, rel=1e-5)


def test_joint_prediction_refuses_k_beyond_the_enumeration_limit():
    k = inference.MAX_JOINT_K + 1
    with pytest.raises(CapError, match="K <= 12"):
        inference.joint_map(torch.zeros(1, 2), torch.zeros(1, 2, k))


def test_dp_factors_have_one_category():
    torch.manual_seed(0)
    for mode in ("shared", "separate"):
        model = CAPModel(ModelConfig(learner="dp", dp_mode=mode, **TINY))
        lp, lg = model.factors(np.zeros((2, 16, 16, 3), np.uint8))
        assert lp.shape == (2, 1) and (lp == 0).all() and lg.shape == (2, 1, 3)
    assert len(model.encoders) == 3 and model.embed(np.zeros((2, 16, 16, 3), np.uint8)).shape == (2, 9)


def test_nan_batch_and_bad_images_are_refused():
    model = CAPModel(ModelConfig(**TINY))
    batch = {
        "pixels": torch.full((2, 3, 16, 16), float("nan")),
        "affordance": torch.zeros(2, 3),
        "affordance_mask": torch.ones(2, 3, dtype=bool),
    }
    with pytest.raises(CapError, match="NaN"):
        model(batch)
    with pytest.raises(CapError, match="32x32 but the model takes 16x16"):
        model.factors(np.zeros((1, 32, 32, 3), np.uint8))
    with pytest.raises(CapError, match="float images must be"):
        model.factors(np.zeros((1, 16, 16, 3), np.float32))
    with pytest.raises(CapError, match="NaN"):
        model.factors(torch.full((1, 3, 16, 16), float("nan")))


def test_add_category_keeps_existing_categories():
    torch.manual_seed(0)
    model = CAPModel(ModelConfig(learner="ca_full", **TINY)).eval()
    imgs = np.random.default_rng(0).integers(0, 256, (8, 16, 16, 3), dtype=np.uint8)
    z = model.embed(imgs)
    before = model.category_head.log_p_z_given_c(z).detach()
    prior_before = model.category_head.log_prior().detach()
    new = np.random.default_rng(1).integers(200, 256, (12, 16, 16, 3), dtype=np.uint8)
    aff = np.tile([0.0, 1.0, 0.0], (12, 1))
    aff[0, 1] = 0.0  # 11 of 12 movable
    idx = model.add_category(new, name="robot", affordance=aff, prior=0.2, eps=0.05)
    assert idx == 7 and model.config.categories[-1] == "robot"
    after = model.category_head.log_p_z_given_c(z).detach()
    torch.testing.assert_close(after[:, :7], before)  # old categories' densities unchanged
    prior = model.category_head.log_prior().detach().exp()
    assert float(prior[7]) == pytest.approx(0.2, rel=1e-5)
    torch.testing.assert_close(prior[:7] / prior[:7].sum(), prior_before.exp())  # ratios kept
    # eq. 67-68 on the new category's labels: 0 -> eps, 11/12 stays, 0 -> eps
    np.testing.assert_allclose(torch.sigmoid(model.heads.bias[7]).detach().numpy(), [0.05, 11 / 12, 0.05], rtol=1e-5)
    assert (model.heads.weight[7] == 0).all()
    assert (model.factors(new)[0].argmax(1) == 7).float().mean() > 0.5


def test_diag_gmm_em_recovers_two_clusters():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(300, 2, generator=g) * 0.3 + torch.tensor([3.0, 0.0])
    b = torch.randn(100, 2, generator=g) * 0.6 + torch.tensor([-3.0, 1.0])
    mean, log_var, log_w = fit_diag_gmm(torch.cat([a, b]), 2, n_iter=100, reg_covar=1e-6)
    order = mean[:, 0].argsort(descending=True)
    torch.testing.assert_close(mean[order], torch.tensor([[3.0, 0.0], [-3.0, 1.0]]), atol=0.15, rtol=0)
    torch.testing.assert_close(log_w.exp()[order], torch.tensor([0.75, 0.25]), atol=0.01, rtol=0)
    torch.testing.assert_close((log_var.exp()[order]).sqrt(), torch.tensor([[0.3, 0.3], [0.6, 0.6]]), atol=0.08, rtol=0)


def test_ssr_of_eq87_by_hand():
    log_post = torch.log(torch.tensor([[0.25, 0.75], [1.0, 1e-30]]))
    values = torch.tensor([[[0.2, 0.4], [0.6, 0.8]], [[0.5, 0.1], [0.9, 0.9]]])
    targets = torch.tensor([[0.5, 1.0], [0.0, 0.1]])
    mask = torch.tensor([[True, True], [True, False]])
    # frame 0: preds 0.25*0.2+0.75*0.6 = 0.5, 0.25*0.4+0.75*0.8 = 0.7; frame 1: 0.5 (second masked)
    expected = (0.5 - 0.5) ** 2 + (1.0 - 0.7) ** 2 + (0.0 - 0.5) ** 2
    assert float(ssr(log_post=log_post, values=values, targets=targets, mask=mask)) == pytest.approx(expected, rel=1e-6)
