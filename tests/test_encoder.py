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
