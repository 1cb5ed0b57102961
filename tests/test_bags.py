"""Bags of a track's frames (cap_torch.models.bags): the attention pool by hand, the bag NLL by
brute force, the bag sampling, bit-identical frame batches without bags, and the fusion with
attention against today's and against a hand computation."""

import math

import numpy as np
import pytest
import torch

from cap_torch import inference
from cap_torch.errors import CapError, ConfigError
from cap_torch.models import CAPModel, ModelConfig, TrainConfig, bags, fit, likelihood
from cap_torch.models.synthetic import synthetic_frames
from cap_torch.models.training import batch_indices, training_indices


def _factors(b, n, k, seed=0):
    g = torch.Generator().manual_seed(seed)
    log_post = torch.log_softmax(2 * torch.randn(b, n, generator=g, dtype=torch.float64), 1)
    logits = 3 * torch.randn(b, n, k, generator=g, dtype=torch.float64)
    return log_post, logits


def test_gated_scores_follow_ilse_eq_9_by_hand():
    V, U, w = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2), torch.nn.Linear(2, 1)
    with torch.no_grad():
        V.weight.copy_(torch.tensor([[1.0, 0.0], [0.0, 2.0]]))
        V.bias.zero_()
        U.weight.copy_(torch.tensor([[0.0, 1.0], [1.0, 1.0]]))
        U.bias.copy_(torch.tensor([0.5, 0.0]))
        w.weight.copy_(torch.tensor([[2.0, -1.0]]))
        w.bias.fill_(0.25)
    z = torch.tensor([[0.5, -1.0]])
    gate = 1 / (1 + math.exp(0.5))  # sigmoid(U z) = sigmoid(-0.5) in both rows
    h = [math.tanh(0.5) * gate, math.tanh(-2.0) * gate]  # tanh(V z) * sigmoid(U z)
    expected = 2 * h[0] - h[1] + 0.25
    assert bags.gated_scores(z=z, V=V, U=U, w=w).item() == pytest.approx(expected, rel=1e-6)


def test_attention_pool_of_frame_log_odds_by_hand():
    # one bag of three frames, two affordances; the second is not measured on frame 2
    scores = torch.tensor([[[0.0, 1.0], [math.log(3.0), 0.0], [math.log(4.0), 5.0]]], dtype=torch.float64)  # (1, 3, 2)
    mask = torch.tensor([[[True, True], [True, True], [True, False]]])
    frame = torch.tensor([[[1.0, -2.0], [2.0, 4.0], [-1.0, 100.0]]], dtype=torch.float64)
    log_a = bags.bag_log_attention(scores=scores, mask=mask)
    a = log_a.exp()[0]
    np.testing.assert_allclose(a[:, 0].numpy(), [1 / 8, 3 / 8, 4 / 8])
    e = math.e
    np.testing.assert_allclose(a[:, 1].numpy(), [e / (e + 1), 1 / (e + 1), 0.0])
    pooled = bags.bag_logits(frame_logits=frame, log_attention=log_a)[0]
    assert pooled[0].item() == pytest.approx(1 / 8 * 1.0 + 3 / 8 * 2.0 + 4 / 8 * -1.0)
    assert pooled[1].item() == pytest.approx(-2 * e / (e + 1) + 4 / (e + 1))


def test_frame_log_odds_are_those_of_eq_60():
    log_post, logits = _factors(5, 3, 2)
    p = inference.marginal(log_post, logits)
    torch.testing.assert_close(bags.frame_log_odds(log_post=log_post, logits=logits), torch.logit(p))


def _brute_bag_nll(log_post, logits, scores, targets, mask, t, category=None, value_weight=None):
    """Per bag, per affordance, in plain Python loops."""
    b, n, k = logits.shape
    total, bags_used = 0.0, 0
    for g in range(b // t):
        rows = range(g * t, g * t + t)
        bag_sum, seen = 0.0, False
        if value_weight is not None:
            q = np.zeros(n)
            for i in rows:
                if category is not None and category[i] >= 0:
                    q[int(category[i])] += 1 / t
                else:
                    q += np.exp(log_post[i].numpy()) / t
        for j in range(k):
            obs = [i for i in rows if mask[i, j]]
            if not obs:
                continue
            seen = True
            y = sum(float(targets[i, j]) for i in obs) / len(obs)
            ex = {i: math.exp(float(scores[i, j])) for i in obs}
            z = sum(ex.values())
            lo = 0.0
            for i in obs:
                p1 = sum(math.exp(float(log_post[i, c])) / (1 + math.exp(-float(logits[i, c, j]))) for c in range(n))
                lo += ex[i] / z * math.log(p1 / (1 - p1))
            w = 1.0
            if value_weight is not None:
                vw = value_weight.double().numpy()
                lo += sum(q[c] * math.log(vw[c, j, 1] / vw[c, j, 0]) for c in range(n))
                w = sum(q[c] * vw[c, j, 0] for c in range(n)) + y * sum(q[c] * (vw[c, j, 1] - vw[c, j, 0]) for c in range(n))
            p = 1 / (1 + math.exp(-lo))
            bag_sum += -w * (y * math.log(p) + (1 - y) * math.log(1 - p))
        if seen:
            total += bag_sum
            bags_used += 1
    return total / max(bags_used, 1)


@pytest.mark.parametrize("weighted", [False, True])
def test_bag_nll_equals_brute_force_per_bag_enumeration(weighted):
    b, n, k, t = 12, 3, 2, 4
    log_post, logits = _factors(b, n, k, seed=4)
    g = torch.Generator().manual_seed(5)
    scores = torch.randn(b, k, generator=g, dtype=torch.float64)
    targets = (torch.rand(b, k, generator=g) > 0.5).double()
    targets[4:8, 0] = torch.tensor([1.0, 1.0, 0.0, 1.0])  # a bag whose frames disagree: a soft target of 3/4
    mask = torch.rand(b, k, generator=g) > 0.2
    mask[8:12] = False  # a bag with nothing measured does not count
    category = torch.tensor([0, 0, 0, 0, -1, -1, -1, -1, 2, 2, -1, -1])
    vw = likelihood.balance_weights(targets, mask, category, n, 1.0) if weighted else None
    loss, terms = bags.bag_nll(log_post=log_post, logits=logits, scores=scores, targets=targets, mask=mask, bag_frames=t,
                               category=category, value_weight=vw)
    assert int(terms["n_bags"]) == 2
    expected = _brute_bag_nll(log_post, logits, scores, targets, mask, t, category=category, value_weight=vw)
    assert loss.item() == pytest.approx(expected, rel=1e-5)


def test_attention_moves_the_bag_to_its_informative_frame():
    # a bag of a not-movable object: three frames say "movable", one says "not"; attention on the
    # one frame that says "not" gives a lower NLL than uniform attention
    log_post = torch.zeros(4, 1, dtype=torch.float64)
    logits = torch.tensor([[[3.0]], [[3.0]], [[3.0]], [[-4.0]]], dtype=torch.float64)
    targets, mask = torch.zeros(4, 1, dtype=torch.float64), torch.ones(4, 1, dtype=torch.bool)
    uniform, _ = bags.bag_nll(log_post=log_post, logits=logits, scores=torch.zeros(4, 1), targets=targets, mask=mask, bag_frames=4)
    focused, _ = bags.bag_nll(log_post=log_post, logits=logits, scores=torch.tensor([[0.0], [0.0], [0.0], [5.0]]), targets=targets,
                              mask=mask, bag_frames=4)
    assert uniform.item() == pytest.approx(math.log1p(math.exp(5 / 4)))  # pooled log-odds (9 - 4) / 4
    assert focused.item() < uniform.item()


def test_bag_sampling_is_deterministic_and_draws_whole_bags_of_training_tracks():
    track = torch.tensor([3] * 10 + [7] * 2 + [1] * 6 + [9] * 5)
    used = torch.tensor([i for i in range(len(track)) if i not in (0, 18, 19, 20, 21, 22)])  # track 9 has no labelled frame
    groups = bags.track_groups(track, used)
    assert [int(track[gr[0]]) for gr in groups] == [1, 3, 7]
    seen = set()
    for step in range(7):
        a = bags.bag_indices(step, groups, bag_frames=4, batch_size=8, seed=3)
        assert torch.equal(a, bags.bag_indices(step, groups, bag_frames=4, batch_size=8, seed=3))
        assert a.shape == (8,)
        assert set(a.tolist()) <= set(used.tolist())
        for bag in a.view(2, 4):
            assert len(set(track[bag].tolist())) == 1  # one track per bag
            tid = int(track[bag[0]])
            seen.add(tid)
            if tid != 7:  # enough frames: drawn without replacement
                assert len(set(bag.tolist())) == 4
    assert seen == {1, 3, 7}
    assert not torch.equal(bags.bag_indices(0, groups, bag_frames=4, batch_size=8, seed=3),
                           bags.bag_indices(0, groups, bag_frames=4, batch_size=8, seed=4))
    # each epoch of 1 bag per step visits every track once
    firsts = [int(track[bags.bag_indices(s, groups, bag_frames=2, batch_size=2, seed=0)[0]]) for s in range(3)]
    assert sorted(firsts) == [1, 3, 7]


def test_no_bags_gives_todays_frame_batches_bit_for_bit():
    used = torch.arange(3, 103)
    cfg = TrainConfig(batch_size=16, seed=5)
    for step in (0, 1, 6, 7, 40):
        assert torch.equal(training_indices(step, used, None, cfg), used[batch_indices(step, len(used), 16, 5)])


def test_fit_without_bags_is_repeatable_without_attention_and_with_bags_trains_it():
    frames = synthetic_frames(objects_per_category=3, frames_per_object=8, image_size=16, seed=1)
    mcfg = ModelConfig(image_size=16, channels=(4, 8), embed_dim=4, blocks_per_stage=0)
    tcfg = TrainConfig(steps=6, batch_size=16, eval_every=6, warmup_steps=1, num_threads=1)
    a, _ = fit(frames, None, mcfg, tcfg, progress=False)
    b, _ = fit(frames, None, mcfg, tcfg, progress=False)
    assert a.bag_attention is None and a.track_attention(frames.images[:3]) is None
    for (na, ta), (nb, tb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert na == nb and torch.equal(ta, tb)
    m, hist = fit(frames, None, ModelConfig(image_size=16, channels=(4, 8), embed_dim=4, blocks_per_stage=0, bag_weight=1.0),
                  TrainConfig(steps=6, batch_size=16, eval_every=6, warmup_steps=1, num_threads=1, bag_frames=4), progress=False)
    assert m.bag_attention is not None
    assert "train/bag_nll" in hist[-1] and math.isfinite(hist[-1]["train/bag_nll"])
    init = CAPModel(m.config).bag_attention.w.weight
    assert not torch.equal(m.bag_attention.w.weight, init)  # the bag term reached the attention
    assert m.track_attention(frames.images[:5]).shape == (5, m.config.n_affordances)


def test_bag_settings_are_checked_in_one_line():
    with pytest.raises(ConfigError, match="fit.bag_frames=5"):
        TrainConfig(batch_size=64, bag_frames=5)
    with pytest.raises(ConfigError, match="fit.bag_frames=1"):
        TrainConfig(bag_frames=1)
    with pytest.raises(ConfigError, match="model.bag_weight=-1"):
        ModelConfig(bag_weight=-1.0)
    with pytest.raises(ConfigError, match="dp_mode"):
        ModelConfig(learner="dp", dp_mode="separate", bag_weight=1.0)
    frames = synthetic_frames(objects_per_category=1, frames_per_object=4, image_size=16)
    with pytest.raises(CapError, match="fit.bag_frames=8"):
        fit(frames, None, ModelConfig(image_size=16, channels=(4,), embed_dim=4, bag_weight=1.0), TrainConfig(steps=1), progress=False)


def test_saved_model_keeps_its_attention_and_old_layout_without_it(tmp_path):
    cfg = ModelConfig(image_size=16, channels=(4, 8), embed_dim=4, blocks_per_stage=0, bag_weight=0.5)
    torch.manual_seed(0)
    m = CAPModel(cfg).eval()
    m.save_pretrained(tmp_path / "m")
    back = CAPModel.from_pretrained(tmp_path / "m")
    imgs = np.random.default_rng(0).integers(0, 255, (3, 16, 16, 3), dtype=np.uint8)
    torch.testing.assert_close(back.track_attention(imgs), m.track_attention(imgs))
    plain = CAPModel(ModelConfig(image_size=16, channels=(4, 8), embed_dim=4, blocks_per_stage=0))
    assert not any(k.startswith("bag_attention") for k in plain.state_dict())


@pytest.mark.parametrize("prior", [False, True])
def test_fuse_tracks_with_uniform_attention_is_todays_fusion(prior):
    log_post, logits = _factors(9, 3, 2, seed=6)
    track = torch.tensor([4, 4, 1, 1, 1, 4, 8, 1, 4])
    kw = dict(log_prior=torch.tensor([0.2, 0.3, 0.5]).log(), correlation=0.2)
    if prior:
        kw.update(affordance_prior=torch.randn(3, 2, dtype=torch.float64), affordance_correlation=0.35)
    today = inference.fuse_tracks(log_post, logits, track, **kw)
    for att in (torch.zeros(9), torch.full((9, 2), 3.5), torch.tensor([1.0, 1.0, -2.0, -2.0, -2.0, 1.0, 7.0, -2.0, 1.0])):
        got = inference.fuse_tracks(log_post, logits, track, attention=att, **kw)
        for x, y in zip(today, got):
            torch.testing.assert_close(x, y, rtol=0, atol=1e-12)


def test_fuse_tracks_attention_weighs_the_evidence_by_hand():
    log_post, logits = _factors(3, 2, 1, seed=7)
    prior = torch.tensor([[0.5], [-1.0]], dtype=torch.float64)
    att = torch.tensor([[0.0], [math.log(2.0)], [math.log(5.0)]], dtype=torch.float64)
    rho = 0.5
    _, _, got = inference.fuse_tracks(log_post, logits, torch.zeros(3), affordance_prior=prior, affordance_correlation=rho,
                                      attention=att)
    r = torch.tensor([1.0, 2.0, 5.0], dtype=torch.float64) * 3 / 8  # softmax times 3 frames
    q = log_post.exp() + 1e-12
    for c in range(2):
        qr = q[:, c] * r
        n_c = qr.sum()
        expected = prior[c, 0] + (qr * (logits[:, c, 0] - prior[c, 0])).sum() / (1 + rho * (n_c - 1))
        assert got[0, c, 0].item() == pytest.approx(expected.item(), rel=1e-10)
    _, _, avg = inference.fuse_tracks(log_post, logits, torch.zeros(3), attention=att)
    for c in range(2):
        qr = q[:, c] * r
        assert avg[0, c, 0].item() == pytest.approx(((qr * logits[:, c, 0]).sum() / qr.sum()).item(), rel=1e-10)


def test_fuse_tracks_refuses_bad_attention_in_one_line():
    log_post, logits = _factors(4, 2, 3)
    with pytest.raises(CapError, match="attention must be"):
        inference.fuse_tracks(log_post, logits, torch.zeros(4), attention=torch.zeros(4, 2))
    with pytest.raises(CapError, match="NaN or infinite"):
        inference.fuse_tracks(log_post, logits, torch.zeros(4), attention=torch.tensor([0.0, math.nan, 0.0, 0.0]))


def test_a_grown_affordance_counts_its_frames_alike_and_reloads(tmp_path):
    cfg = ModelConfig(image_size=16, channels=(4, 8), embed_dim=4, blocks_per_stage=0, bag_weight=1.0)
    torch.manual_seed(1)
    m = CAPModel(cfg).eval()
    imgs = np.random.default_rng(1).integers(0, 255, (4, 16, 16, 3), dtype=np.uint8)
    before = m.track_attention(imgs)
    n = m.config.n_categories
    m.add_affordance("grown", bias=torch.zeros(n), weight=torch.zeros(n, cfg.embed_dim))
    after = m.track_attention(imgs)
    assert after.shape == (4, cfg.n_affordances + 1)
    torch.testing.assert_close(after[:, :-1], before)
    assert torch.equal(after[:, -1], torch.zeros(4))
    m.save_pretrained(tmp_path / "g")
    torch.testing.assert_close(CAPModel.from_pretrained(tmp_path / "g").track_attention(imgs), after)
