"""The encoder's optional residual blocks, dropout and pooling."""

import torch

from cap_torch.models import CAPModel, ModelConfig
from cap_torch.models.encoder import Encoder, ResidualBlock


def test_residual_block_starts_as_the_identity_after_relu_and_learns():
    torch.manual_seed(0)
    block = ResidualBlock(4).eval()
    x = torch.randn(2, 4, 8, 8)
    torch.testing.assert_close(block(x), torch.relu(x))
    block.train()
    out = block(torch.randn(3, 4, 8, 8))
    out.sum().backward()
    assert block.body[1][1].weight.grad.abs().sum() > 0  # the zero-initialised scale gets a gradient


def test_encoder_variants_keep_shapes_and_dropout_acts_only_in_training():
    torch.manual_seed(0)
    x = torch.rand(4, 3, 16, 16)
    for residual in (False, True):
        enc = Encoder((4, 8), 5, 1, residual=residual, dropout=0.5)
        assert enc(x).shape == (4, 5)
        enc.eval()
        torch.testing.assert_close(enc(x), enc(x))
        enc.train()
        assert not torch.equal(enc(x), enc(x))
    plain = CAPModel(ModelConfig(image_size=16, channels=(4, 8)))
    assert not any("dropout" in k for k in plain.state_dict())  # no dropout: same checkpoint keys as before


def test_avgmax_pooling_concatenates_the_mean_and_the_max_of_the_last_map():
    torch.manual_seed(0)
    x = torch.rand(3, 3, 16, 16)
    enc = Encoder((4, 8), 5, 0, pool="avgmax").eval()
    assert enc.proj.in_features == 16
    fmap = enc.features((x - 0.5) / 0.25)  # (B, 8, 4, 4)
    pooled = torch.cat([fmap.mean(dim=(2, 3)), fmap.flatten(2).max(dim=2).values], dim=1)  # brute force
    torch.testing.assert_close(enc(x), enc.proj(pooled))
    # one bright pixel changes the max-pooled half by more than the averaged half
    spot = x.clone()
    spot[:, :, 7, 7] = 1.0
    delta = (enc.features((spot - 0.5) / 0.25) - fmap).abs()
    assert delta.amax(dim=(2, 3)).sum() > delta.mean(dim=(2, 3)).sum()


def test_pool_is_validated_and_kept_in_the_checkpoint(tmp_path):
    import pytest

    from cap_torch.errors import ConfigError

    with pytest.raises(ConfigError, match="model.pool='sum'"):
        ModelConfig(image_size=16, channels=(4, 8), pool="sum")
    model = CAPModel(ModelConfig(image_size=16, channels=(4, 8), pool="avgmax"))
    loaded = CAPModel.from_pretrained(model.save_pretrained(tmp_path / "m"))
    assert loaded.config.pool == "avgmax"
    imgs = torch.randint(0, 256, (2, 16, 16, 3), dtype=torch.uint8)
    torch.testing.assert_close(loaded.factors(imgs), model.factors(imgs))


def test_unshuffle_on_a_doubled_frame_is_the_plain_encoder_with_summed_first_weights():
    # each 2x2 block of a nearest-neighbour doubled frame holds one pixel four times, so the
    # first conv on the unshuffled frame sums its four sub-pixel weights per colour channel
    torch.manual_seed(0)
    x = torch.rand(3, 3, 16, 16)
    big = x.repeat_interleave(2, dim=2).repeat_interleave(2, dim=3)  # (3, 3, 32, 32)
    fine = Encoder((4, 8), 5, 1, unshuffle=2).eval()
    coarse = Encoder((4, 8), 5, 1).eval()
    assert isinstance(fine.unshuffle, torch.nn.PixelUnshuffle)
    assert fine.state_dict().keys() == coarse.state_dict().keys()  # the unshuffle has no parameters
    w = fine.features[0][0].weight  # (4, 12, 3, 3): channel c * 4 + sub-pixel
    assert w.shape == (4, 12, 3, 3)
    state = dict(fine.state_dict())
    state["features.0.0.weight"] = w.detach().view(4, 3, 4, 3, 3).sum(dim=2)
    coarse.load_state_dict(state)
    torch.testing.assert_close(fine(big), coarse(x))
    # the OOD features pool after the same stages (the high-pass energy is of the frame itself)
    from cap_torch.models import ood

    torch.testing.assert_close(ood.stage_features(fine, big)[:, 3:], ood.stage_features(coarse, x)[:, 3:])


def test_unshuffle_is_validated_kept_in_the_checkpoint_and_exported(tmp_path):
    import numpy as np
    import pytest

    from cap_torch.errors import ConfigError
    from cap_torch.models.export import check_onnx, export_onnx

    with pytest.raises(ConfigError, match="not a multiple of model.unshuffle=3"):
        ModelConfig(image_size=32, channels=(4, 8), unshuffle=3)
    with pytest.raises(ConfigError, match=r"side 4 after model.unshuffle=4\) is too small for 3"):
        ModelConfig(image_size=16, channels=(4, 8, 8), unshuffle=4)
    with pytest.raises(ConfigError, match="model.unshuffle=0"):
        ModelConfig(image_size=16, unshuffle=0)
    model = CAPModel(ModelConfig(image_size=32, channels=(4, 8), unshuffle=2)).eval()
    loaded = CAPModel.from_pretrained(model.save_pretrained(tmp_path / "m"))
    assert loaded.config.unshuffle == 2
    imgs = torch.randint(0, 256, (2, 32, 32, 3), dtype=torch.uint8)
    torch.testing.assert_close(loaded.factors(imgs), model.factors(imgs))
    path = export_onnx(loaded, tmp_path / "m.onnx")  # refuses to write a file that disagrees with torch
    check_onnx(loaded, path, np.random.default_rng(1).integers(0, 256, (3, 32, 32, 3), dtype=np.uint8))


def test_test_mirror_averages_the_frame_and_its_mirror_outside_training_only(tmp_path):
    import numpy as np

    from cap_torch.models.export import check_onnx, export_onnx

    torch.manual_seed(0)
    model = CAPModel(ModelConfig(image_size=16, channels=(4, 8), test_mirror=True)).eval()
    x = torch.rand(3, 3, 16, 16)
    plain = model._embed
    torch.testing.assert_close(model.embed_pixels(x), 0.5 * (plain(x) + plain(x.flip(-1))))
    torch.testing.assert_close(model.embed_pixels(x.flip(-1)), model.embed_pixels(x))  # mirror invariant
    model.train()
    assert model.encoder.training
    torch.manual_seed(1)
    a = model.embed_pixels(x)
    torch.manual_seed(1)
    torch.testing.assert_close(a, plain(x))  # training sees each frame once
    model.eval()
    imgs = np.random.default_rng(0).integers(0, 256, (4, 16, 16, 3), dtype=np.uint8)
    torch.testing.assert_close(model.factors(imgs[:, :, ::-1].copy()), model.factors(imgs))
    check_onnx(model, export_onnx(model, tmp_path / "m.onnx"), imgs[:, :, ::-1])  # the export averages too
