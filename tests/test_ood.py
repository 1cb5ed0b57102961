"""The feature-density out-of-distribution flag against direct linear algebra."""

import numpy as np
import pytest
import torch

from cap_torch.models import CAPModel, ModelConfig, ood
from cap_torch.models.synthetic import synthetic_frames


def test_gaussian_score_is_the_closest_mahalanobis_distance():
    rng = np.random.default_rng(0)
    f = rng.normal(size=(300, 5)) @ rng.normal(size=(5, 5))
    labels = rng.integers(0, 3, 300)
    f[labels == 1] += 4
    means, chol = ood.fit_gaussians(torch.tensor(f), torch.tensor(labels), 3)
    mu = np.stack([f[labels == c].mean(0) for c in range(3)])
    np.testing.assert_allclose(means.numpy(), mu, rtol=1e-5, atol=1e-5)
    centred = f - mu[labels]
    cov = centred.T @ centred / (300 - 3)
    cov = (1 - ood.SHRINKAGE) * cov + ood.SHRINKAGE * np.diag(np.diag(cov))
    np.testing.assert_allclose((chol @ chol.T).numpy(), cov, rtol=1e-4, atol=1e-4)
    x = rng.normal(size=(7, 5)) * 3
    inv = np.linalg.inv(cov)  # the reference may invert; the library solves with the Cholesky factor
    ref = -0.5 * np.min([np.einsum("bi,ij,bj->b", x - m, inv, x - m) for m in mu], axis=0)
    np.testing.assert_allclose(ood.gaussian_score(torch.tensor(x, dtype=torch.float32), means, chol).numpy(), ref, rtol=1e-4)


def test_stage_features_pool_every_stage_and_noisy_frames_are_flagged():
    torch.manual_seed(0)
    cfg = ModelConfig(image_size=16, channels=(4, 8), blocks_per_stage=1, embed_dim=3)
    model = CAPModel(cfg).eval()
    frames = synthetic_frames(4, 6, image_size=16, seed=0)
    pixels = torch.from_numpy(frames.images[:5]).permute(0, 3, 1, 2).float() / 255
    feats = ood.stage_features(model.encoder, pixels)
    assert feats.shape == (5, 15)
    x0 = (pixels - 0.5) / 0.25
    x = model.encoder.features[:2](x0)
    torch.testing.assert_close(feats[:, 3:7], x.mean(dim=(2, 3)))
    # high-pass energy: at one interior pixel by hand, then its mean over the frame
    hp = (x0 - torch.nn.functional.avg_pool2d(x0, 3, 1, 1, count_include_pad=False)).abs()
    assert float(hp[0, 1, 5, 7]) == pytest.approx(abs(float(x0[0, 1, 5, 7] - x0[0, 1, 4:7, 6:9].mean())), rel=1e-5)
    torch.testing.assert_close(feats[:, :3], hp.mean(dim=(2, 3)))
    ood.fit_feature_density(model, frames.images, quantile=0.01)
    density = model.feature_log_density(frames.images)  # (B,)
    torch.testing.assert_close(density, ood.gaussian_score(ood.stage_features(model.encoder, torch.from_numpy(
        frames.images).permute(0, 3, 1, 2).float() / 255), model.ood_feature_mean, model.ood_feature_chol))
    threshold = float(model.ood_feature_threshold)
    assert threshold == pytest.approx(float(torch.quantile(density.double(), 0.01)), rel=1e-4, abs=1e-4)
    torch.testing.assert_close(model.ood_margin(frames.images), density - threshold)  # the fitted flag's margin
    assert model.out_of_distribution(frames.images).float().mean() <= 0.05  # ~1% of training frames
    noisy = np.clip(frames.images.astype(int) + np.random.default_rng(1).normal(0, 60, frames.images.shape), 0, 255).astype(np.uint8)
    assert model.out_of_distribution(noisy).float().mean() > 0.5  # an untrained tiny encoder already sees the noise


def test_moments_over_batches_give_the_gaussians_of_all_features_at_once():
    rng = np.random.default_rng(3)
    f = rng.normal(size=(101, 6)) @ rng.normal(size=(6, 6)) + 50.0  # far from 0: the shift keeps the sums accurate
    labels = rng.integers(0, 4, 101)
    labels[labels == 2] = 1  # class 2 has no frames: its mean is the overall mean
    moments = ood.Moments(4)
    for lo in range(0, 101, 10):
        moments.add(torch.tensor(f[lo : lo + 10]), torch.tensor(labels[lo : lo + 10]))
    means, chol = moments.gaussians()
    mu = np.stack([f[labels == c].mean(0) if (labels == c).any() else f.mean(0) for c in range(4)])
    np.testing.assert_allclose(means.numpy(), mu, rtol=1e-6)
    centred = f - mu[labels]
    cov = centred.T @ centred / (101 - 4)
    cov = (1 - ood.SHRINKAGE) * cov + ood.SHRINKAGE * np.diag(np.diag(cov))
    np.testing.assert_allclose((chol.double() @ chol.double().T).numpy(), cov, rtol=1e-5, atol=1e-6)


def test_training_pass_gives_in_one_pass_what_the_three_passes_give():
    torch.manual_seed(0)
    model = CAPModel(ModelConfig(image_size=16, channels=(4, 8), blocks_per_stage=1, embed_dim=3)).eval()
    images = synthetic_frames(4, 6, image_size=16, seed=2).images
    moments, labels, lpz = ood.training_pass(model, images, batch_size=7)
    pixels = torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255
    with torch.no_grad():
        feats = ood.stage_features(model.encoder, pixels)
        for got, want in zip(moments.gaussians(), ood.fit_gaussians(feats, labels, model.config.n_categories)):
            torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(ood.stage_features(model.encoder, pixels, with_z=True)[1], model.embed(images), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(lpz, model.log_p_z(images), rtol=1e-5, atol=1e-4)
    assert torch.equal(labels, model.factors(images)[0].argmax(1))


def test_the_score_does_not_depend_on_a_features_scale_and_a_constant_feature_is_kept_finite():
    # shrinking towards each feature's own variance: rescaling a feature (the high-pass energy's
    # variance is far below the stage activations') leaves every score as it is; towards the mean
    # variance, the small feature would drown in the shrinkage
    rng = np.random.default_rng(5)
    f = rng.normal(size=(400, 4)) @ rng.normal(size=(4, 4))
    labels = rng.integers(0, 2, 400)
    x = rng.normal(size=(9, 4)) * 2
    scale = np.array([0.05, 1.0, 1.0, 1.0])
    ref = ood.gaussian_score(torch.tensor(x, dtype=torch.float32), *ood.fit_gaussians(torch.tensor(f), torch.tensor(labels), 2))
    got = ood.gaussian_score(torch.tensor(x * scale, dtype=torch.float32), *ood.fit_gaussians(torch.tensor(f * scale), torch.tensor(labels), 2))
    torch.testing.assert_close(got, ref, rtol=1e-3, atol=1e-3)
    dead = np.concatenate([f, np.zeros((400, 1))], 1)  # a channel that never fires on the training frames
    means, chol = ood.fit_gaussians(torch.tensor(dead), torch.tensor(labels), 2)
    assert torch.isfinite(chol).all() and bool((chol.diagonal() > 0).all())
    fired = ood.gaussian_score(torch.tensor(np.concatenate([x, np.ones((9, 1))], 1), dtype=torch.float32), means, chol)
    assert bool((fired < ref - 100).all())  # firing where it never fired is far from every Gaussian


@pytest.mark.parametrize("learner, fovea", [("ca_full", False), ("ca_full", True), ("dp", False)])
def test_encoded_gives_the_models_own_figures_from_one_encoder_pass_per_set(learner, fovea, monkeypatch):
    from cap_torch.models.frames import frame_tensors
    from cap_torch.models.scoring import Encoded, rule_breakdown, training_rule
    from cap_torch.models.training import score

    torch.manual_seed(0)
    cfg = ModelConfig(image_size=16, channels=(4, 8), blocks_per_stage=1, embed_dim=3, learner=learner, second_view=fovea)
    model = CAPModel(cfg).eval()
    frames = synthetic_frames(3, 4, image_size=16, seed=0)
    if fovea:  # the second view: the frames mirrored beside them
        frames.images = np.concatenate([frames.images, frames.images[:, :, ::-1]], axis=2)
    ood.fit_feature_density(model, frames.images, quantile=0.1)
    data = frame_tensors(frames, cfg)
    passes, stage_features = [], ood.stage_features
    monkeypatch.setattr(ood, "stage_features", lambda *a, **k: passes.append(len(a[1])) or stage_features(*a, **k))
    cached = Encoded(model, batch_size=5)
    scored = [score(cached, data, batch_size=5), score(cached, frame_tensors(frames, cfg), batch_size=5)]
    with torch.no_grad():
        model.affordance_temperature.mul_(2.0)  # calibration between calls is seen
    after = score(cached, data, batch_size=5)
    assert sum(passes) == len(frames) and max(passes) == 5  # one pass over the frames, in batches of 5
    assert score(model, data, batch_size=5) == pytest.approx(after, rel=1e-5, abs=1e-6, nan_ok=True)
    # the second frame_tensors' tensor shares the first's buffer: the same set
    assert scored[0] == pytest.approx(scored[1], nan_ok=True) and scored[0] != pytest.approx(after, nan_ok=True)
    for name in ("feature_log_density", "ood_margin", "out_of_distribution", *(("log_p_z",) if learner != "dp" else ())):
        torch.testing.assert_close(getattr(cached, name)(frames.images), getattr(model, name)(frames.images, batch_size=5), rtol=1e-5, atol=1e-5)
    rule = training_rule(cfg, data)
    assert rule_breakdown(cached, data, rule)["object_group"] == pytest.approx(rule_breakdown(model, data, rule)["object_group"])
