"""The encoder's optional residual blocks and dropout."""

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
