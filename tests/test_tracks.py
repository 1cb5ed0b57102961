"""Object-level fusion of a track's frames, calibration error and AUROC, against brute force."""

import itertools

import numpy as np
import pytest
import torch

from cap_torch import inference, metrics
from cap_torch.errors import CapError


def _random_factors(b, n, k, seed=0):
    g = torch.Generator().manual_seed(seed)
    log_post = torch.log_softmax(2 * torch.randn(b, n, generator=g, dtype=torch.float64), 1)
    logits = 3 * torch.randn(b, n, k, generator=g, dtype=torch.float64)
    return log_post, logits


def test_independent_frames_give_the_naive_bayes_posterior_by_enumeration():
    log_post, logits = _random_factors(7, 3, 2)
    track = torch.tensor([5, 5, 5, 2, 2, 9, 5])
    prior = torch.tensor([0.5, 0.3, 0.2], dtype=torch.float64)
    ids, fused, _ = inference.fuse_tracks(log_post, logits, track, log_prior=prior.log())
    assert ids.tolist() == [2, 5, 9]
    post = log_post.exp()
    for g, tid in enumerate(ids.tolist()):
        frames = [i for i in range(7) if track[i] == tid]
        # p(c | x_1..T) = p(c) prod_t p(x_t | c) / Z with p(x_t | c) proportional to p(c | x_t) / p(c)
        unnorm = [prior[c].item() * np.prod([post[i, c].item() / prior[c].item() for i in frames]) for c in range(3)]
        np.testing.assert_allclose(fused[g].exp().numpy(), np.array(unnorm) / sum(unnorm), rtol=1e-10)


def test_fully_correlated_frames_give_the_geometric_mean_and_one_frame_is_unchanged():
    log_post, logits = _random_factors(4, 3, 2, seed=1)
    _, fused, fused_logits = inference.fuse_tracks(log_post, logits, torch.zeros(4), correlation=1.0)
    geo = log_post.exp().prod(0) ** 0.25
    np.testing.assert_allclose(fused[0].exp().numpy(), (geo / geo.sum()).numpy(), rtol=1e-10)
    _, one, one_logits = inference.fuse_tracks(log_post[:1], logits[:1], torch.zeros(1), log_prior=torch.tensor([0.2, 0.3, 0.5]).log())
    torch.testing.assert_close(one, log_post[:1])
    torch.testing.assert_close(one_logits, logits[:1])


def test_tempering_interpolates_between_independent_and_copies():
    log_post, logits = _random_factors(5, 4, 1, seed=2)
    track = torch.zeros(5)
    _, lo, _ = inference.fuse_tracks(log_post, logits, track, correlation=0.0)
    _, mid, _ = inference.fuse_tracks(log_post, logits, track, correlation=0.25)
    # w = 1 / (1 + 0.25 * 4) = 1/2 of the summed evidence
    torch.testing.assert_close(mid, torch.log_softmax(0.5 * log_post.sum(0, keepdim=True), 1))
    assert lo.exp().max() >= mid.exp().max()  # more independent evidence, sharper posterior


def test_fused_affordance_logits_are_posterior_weighted_and_feed_the_joint_prediction():
    log_post, logits = _random_factors(6, 3, 3, seed=3)
    track = torch.tensor([0, 0, 0, 1, 1, 1])
    _, fused, fl = inference.fuse_tracks(log_post, logits, track)
    q = log_post.exp()
    expected = (q[:3, :, None] * logits[:3]).sum(0) / q[:3].sum(0)[:, None]
    torch.testing.assert_close(fl[0], expected)
    # eq. 62 on the fused factors equals brute force over the 8 sets
    a_hat, _ = inference.joint_map(fused, fl)
    for g in range(2):
        best = max(itertools.product((0, 1), repeat=3), key=lambda a: sum(
            fused[g, c].exp() * np.prod([torch.sigmoid(fl[g, c, k]) if a[k] else 1 - torch.sigmoid(fl[g, c, k]) for k in range(3)])
            for c in range(3)))
        assert tuple(int(v) for v in a_hat[g]) == best
    # constant (CA-chain) logits stay constant
    chain = logits[:1].expand(6, -1, -1)
    torch.testing.assert_close(inference.fuse_tracks(log_post, chain, track)[2], logits[:1].expand(2, -1, -1))


def test_fuse_tracks_refuses_bad_input():
    log_post, logits = _random_factors(3, 2, 1)
    with pytest.raises(CapError, match="one id per frame"):
        inference.fuse_tracks(log_post, logits, torch.zeros(2))
    with pytest.raises(CapError, match="correlation=2"):
        inference.fuse_tracks(log_post, logits, torch.zeros(3), correlation=2)


def test_evaluate_tracks_scores_one_prediction_per_object():
    # two objects of 3 frames; frame 0 alone is wrong, the fused track is right
    log_post = torch.log(torch.tensor([[0.4, 0.6], [0.9, 0.1], [0.9, 0.1], [0.1, 0.9], [0.2, 0.8], [0.3, 0.7]], dtype=torch.float64))
    logits = torch.tensor([[[4.0], [-4.0]]], dtype=torch.float64).expand(6, -1, -1)
    truth = np.array([[1], [1], [1], [0], [0], [0]])
    cat = np.array([0, 0, 0, 1, 1, 1])
    frame = metrics.evaluate(log_post, logits, truth, true_category=cat)
    obj = metrics.evaluate_tracks(log_post, logits, np.array([3, 3, 3, 8, 8, 8]), truth, true_category=cat)
    assert frame.category_error == pytest.approx(1 / 6) and frame.average_error == pytest.approx(1 / 6)
    assert obj.category_error == 0.0 and obj.group_error == 0.0
    with pytest.raises(CapError, match="changes within a track"):
        metrics.evaluate_tracks(log_post, logits, np.zeros(6), truth)


def test_calibration_error_by_hand():
    # confidences 0.9 (right), 0.9 (wrong), 0.6 (right), 0.6 (right): bins 0.9 -> |0.5 - 0.9|, 0.6 -> |1 - 0.6|
    prob = np.array([[0.9], [0.1], [0.4], [0.6]])
    truth = np.array([[1], [1], [0], [1]])
    assert metrics.calibration_error(prob, truth) == pytest.approx(0.5 * 0.4 + 0.5 * 0.4)
    assert metrics.calibration_error(np.array([[0.8]] * 10), np.array([[1]] * 8 + [[0]] * 2)) == pytest.approx(0.0)
    assert metrics.calibration_error(prob, truth, np.array([[0], [0], [1], [1]])) == pytest.approx(0.4)


def test_auroc_matches_scikit_learn_with_ties():
    from sklearn.metrics import roc_auc_score

    rng = np.random.default_rng(0)
    pos, neg = rng.integers(0, 10, 50), rng.integers(0, 8, 70)
    ref = roc_auc_score(np.r_[np.ones(50), np.zeros(70)], np.r_[pos, neg])
    assert metrics.auroc(pos, neg) == pytest.approx(ref, abs=1e-12)
    assert metrics.auroc([1, 2], [3, 4]) == 0.0 and metrics.auroc([5], [5]) == 0.5


def test_track_correlation_is_chosen_by_held_out_nll():
    from cap_torch.models.calibration import CORRELATIONS, track_nll

    # tracks of near-copies of one ambiguous frame, whose true label is drawn per track:
    # independent-frame fusion is over-confident, so a large correlation must win
    log_post = torch.log(torch.tensor([[0.7, 0.3]], dtype=torch.float64)).expand(1000, -1)
    logits = torch.tensor([[[2.0], [-2.0]]], dtype=torch.float64).expand(1000, -1, -1)
    track = torch.arange(1000) // 10
    p = float(inference.marginal(log_post[:1], logits[:1])[0, 0])  # 0.652
    y = (torch.arange(100) < 65).double().repeat_interleave(10)[:, None]  # 65% of the tracks positive
    scores = [track_nll(log_post, logits, track, y, torch.ones(1000, 1), log_prior=None, correlation=r) for r in CORRELATIONS]
    assert min(range(len(scores)), key=scores.__getitem__) == len(CORRELATIONS) - 1
    assert scores[-1] == pytest.approx(float(-(y * np.log(p) + (1 - y) * np.log(1 - p)).mean()), rel=1e-9)


def test_predict_per_episode_fuses_each_episode(tmp_path):
    from cap_torch.models import CAPModel, ModelConfig
    from cap_torch.models.synthetic import synthetic_frames
    from cap_torch.prediction import predict_tracks

    torch.manual_seed(0)
    model = CAPModel(ModelConfig(image_size=16, channels=(4, 8), blocks_per_stage=0, embed_dim=3)).eval()
    with torch.no_grad():
        model.heads.weight.normal_(0, 1)
        model.track_correlation.fill_(0.2)
    frames = synthetic_frames(2, 3, image_size=16, seed=1, label_fraction=1.0)
    pred = predict_tracks(model, frames)
    episodes = np.unique(frames.episode)
    assert len(pred.names) == len(episodes) and pred.names[0].startswith(f"frames episode {episodes[0]} (")
    lp, lg = model.factors(frames.images)
    ids, fp, fl = inference.fuse_tracks(lp, lg, frames.episode, log_prior=model.category_head.log_prior().detach(), correlation=0.2)
    np.testing.assert_allclose(pred.probability, inference.marginal(fp, fl).numpy(), atol=1e-6)
    np.testing.assert_allclose(pred.category_posterior.sum(1), 1.0, atol=1e-6)
    assert len(predict_tracks(model, frames, limit=2).names) == 2


def test_affordance_evidence_of_independent_frames_is_naive_bayes_by_enumeration():
    # one category (q = 1): p(a | x_1..T) = p(a) prod_t p(a | x_t) / p(a), normalised over a in {0, 1}
    g = torch.Generator().manual_seed(4)
    logits = 2 * torch.randn(5, 1, 2, generator=g, dtype=torch.float64)
    prior = torch.tensor([[0.8, -1.5]], dtype=torch.float64)  # logit p(a | c)
    _, _, fl = inference.fuse_tracks(torch.zeros(5, 1, dtype=torch.float64), logits, torch.zeros(5), affordance_prior=prior,
                                     affordance_correlation=0.0)
    p, p0 = torch.sigmoid(logits[:, 0]), torch.sigmoid(prior[0])  # (5, K), (K,)
    for k in range(2):
        one = p0[k] * torch.prod(p[:, k] / p0[k])
        zero = (1 - p0[k]) * torch.prod((1 - p[:, k]) / (1 - p0[k]))
        np.testing.assert_allclose(torch.sigmoid(fl[0, 0, k]).item(), (one / (one + zero)).item(), rtol=1e-10)


def test_affordance_evidence_reduces_to_the_average_at_correlation_one_and_tempers_between():
    log_post, logits = _random_factors(6, 3, 2, seed=5)
    track = torch.tensor([0, 0, 1, 1, 1, 1])
    prior = torch.randn(3, 2, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    _, _, mean = inference.fuse_tracks(log_post, logits, track)
    _, _, same = inference.fuse_tracks(log_post, logits, track, affordance_prior=prior, affordance_correlation=1.0)
    torch.testing.assert_close(same, mean)
    # rho = 0.5 on the second track: l + w sum_t q_tc (logit_t - l), w = 1 / (1 + 0.5 (n_c - 1)), n_c = sum_t q_tc
    _, _, half = inference.fuse_tracks(log_post, logits, track, affordance_prior=prior, affordance_correlation=0.5)
    q = log_post[2:].exp() + 1e-12  # (4, N)
    n_c = q.sum(0)  # (N,)
    w = 1 / (1 + 0.5 * (n_c - 1))
    expected = prior + w[:, None] * (q[:, :, None] * (logits[2:] - prior)).sum(0)
    torch.testing.assert_close(half[1], expected)
    # a frame that says the prior adds nothing: the strong frame alone decides
    flat = prior.expand(4, 3, 2).clone()
    flat[0, :, 0] = prior[:, 0] - 6.0
    _, _, fused = inference.fuse_tracks(torch.zeros(4, 3, dtype=torch.float64).log_softmax(1), flat, torch.zeros(4),
                                        affordance_prior=prior, affordance_correlation=0.0)
    torch.testing.assert_close(fused[0, :, 0], prior[:, 0] - 6.0 / 3)  # q = 1/3 for each of the 3 categories
    torch.testing.assert_close(fused[0, :, 1], prior[:, 1])


def test_affordance_evidence_rejects_a_prior_of_the_wrong_shape_or_correlation():
    log_post, logits = _random_factors(3, 2, 2)
    with pytest.raises(CapError, match="affordance_prior"):
        inference.fuse_tracks(log_post, logits, torch.zeros(3), affordance_prior=torch.zeros(3, 2), affordance_correlation=0.5)
    with pytest.raises(CapError, match="affordance_correlation"):
        inference.fuse_tracks(log_post, logits, torch.zeros(3), affordance_prior=torch.zeros(2, 2), affordance_correlation=1.5)


def test_track_nll_is_finite_where_a_confident_track_rounds_to_certainty():
    from cap_torch.models.calibration import track_nll

    # 30 confident frames fused as independent: p(a) rounds to 1 in float32 on the unmeasured affordance
    logits = torch.full((30, 1, 2), 25.0)
    targets = torch.tensor([[1.0, 0.0]]).expand(30, 2)
    mask = torch.tensor([[True, False]]).expand(30, 2)
    nll = track_nll(torch.zeros(30, 1), logits, torch.zeros(30), targets, mask, correlation=0.0,
                    affordance_prior=torch.zeros(1, 2), affordance_correlation=0.0)
    assert np.isfinite(nll) and nll == pytest.approx(0.0, abs=1e-9)
