"""Growing a trained model: a new affordance on the frozen categorisation (section 6.6), a new
category (section 8.2.3), and ``python -m cap_torch.extend`` around both."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cap_torch.errors import CapError
from cap_torch.models import CAPModel, ModelConfig, export_onnx, load_pretrained

TINY = dict(image_size=16, channels=(4, 8), blocks_per_stage=0, embed_dim=3)


def _images(n, seed=0, low=0):
    return np.random.default_rng(seed).integers(low, 256, (n, 16, 16, 3), dtype=np.uint8)


@pytest.mark.parametrize("learner, shared", [("ca_full", False), ("ca_full", True), ("ca_chain", False)])
def test_add_affordance_keeps_every_old_output_bit_identical(learner, shared, tmp_path):
    torch.manual_seed(0)
    model = CAPModel(ModelConfig(learner=learner, shared_heads=shared, direct_weight=1.0, **TINY)).eval()
    with torch.no_grad():
        model.affordance_temperature.copy_(torch.tensor([0.7, 1.3, 1.1]))
    images = _images(600)  # more than one chunk of model.factors
    lp0, lg0 = model.factors(images)
    n = model.config.n_categories
    weight = torch.randn(n, 3) if learner == "ca_full" else None
    bias = torch.randn(n)
    assert model.add_affordance("magnetic", bias=bias, weight=weight) == 3
    lp1, lg1 = model.factors(images)
    assert torch.equal(lp1, lp0) and torch.equal(lg1[..., :3], lg0)  # bit for bit
    z = model.embed(images)
    expected = bias if weight is None else z @ weight.T + bias  # (B, N)
    torch.testing.assert_close(lg1[..., 3], expected.expand_as(lg1[..., 3]), atol=1e-5, rtol=1e-5)
    model.save_pretrained(tmp_path / "m")
    again = load_pretrained(tmp_path / "m")
    assert again.config.affordances[-1] == "magnetic" and again.config.grown_affordances == 1
    assert torch.equal(again.factors(images)[1], lg1)
    export_onnx(again, tmp_path / "m.onnx")  # checked against PyTorch by onnxruntime
    with pytest.raises(CapError, match="already exists"):
        model.add_affordance("magnetic", bias=bias)


def test_add_affordance_refuses_dp_and_bad_shapes():
    dp = CAPModel(ModelConfig(learner="dp", **TINY))
    with pytest.raises(CapError, match="DP model"):
        dp.add_affordance("magnetic", bias=torch.zeros(1))
    model = CAPModel(ModelConfig(**TINY))
    with pytest.raises(CapError, match=r"bias \(7,\)"):
        model.add_affordance("magnetic", bias=torch.zeros(3))
    chain = CAPModel(ModelConfig(learner="ca_chain", **TINY))
    with pytest.raises(CapError, match="bias"):
        chain.add_affordance("magnetic", bias=torch.zeros(7), weight=torch.ones(7, 3))


def test_add_category_leaves_the_other_categories_untouched_and_saves(tmp_path):
    torch.manual_seed(0)
    model = CAPModel(ModelConfig(**TINY)).eval()
    model.add_affordance("magnetic", bias=torch.zeros(7), weight=torch.randn(7, 3))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    images = _images(40)
    lp0, _ = model.factors(images)
    new = _images(30, seed=1, low=180)
    z = model.embed(new)
    y = np.zeros((30, 4), np.float32)
    y[:, 1] = (z[:, 0] > z[:, 0].median()).numpy()  # movable varies within the new category, with its look
    y[:, 3] = 1.0
    idx = model.add_category(new, name="robot", affordance=y, classifiers=True, eps=0.05)
    assert idx == 7
    for key, old in before.items():
        now = model.state_dict()[key]
        if key.startswith(("category_head.", "heads.", "grown_heads.", "ood_feature_mean")):
            assert torch.equal(now[:7], old), key  # the old categories' rows are as they were
        else:
            assert torch.equal(now, old), key
    lp1, lg1 = model.factors(images)
    torch.testing.assert_close(lp1[:, :7] - lp1[:, :1], lp0 - lp0[:, :1], atol=1e-5, rtol=0)  # posterior ratios kept
    assert bool(model.heads.weight[7, 1].abs().sum() > 0)  # movable got a classifier
    assert bool((model.heads.weight[7, [0, 2]] == 0).all()) and bool((model.grown_heads[0].weight[7] == 0).all())
    np.testing.assert_allclose(torch.sigmoid(model.grown_heads[0].bias[7]).detach().numpy(), [0.95], rtol=1e-6)  # eq. 68's clip
    model.save_pretrained(tmp_path / "m")
    assert torch.equal(load_pretrained(tmp_path / "m").factors(images)[1], lg1)
