"""Training-time augmentation (colour turns, saturation) against hand-computed references."""

import math

import pytest
import torch
from augment_reference import each_element_finite, one_change_after_another

from cap_torch.errors import ConfigError
from cap_torch.models import AugmentConfig
from cap_torch.models.cap_model import all_finite
from cap_torch.models.encoder import LUMA, apply_augment, augment, augment_draws, hue_rotation

COLOUR_ONLY = dict(flip=False, shift=0, brightness=0.0, contrast=0.0)


def soft_colours(seed: int, b: int = 5) -> torch.Tensor:
    """Frames near mid-grey, so no colour change below reaches the [0, 1] clamp."""
    g = torch.Generator().manual_seed(seed)
    return 0.5 + 0.15 * (2 * torch.rand(b, 3, 6, 6, generator=g) - 1)  # (B, 3, H, W)


def test_a_third_of_a_turn_permutes_the_channels():
    # about the grey axis, 120 degrees take red to green, green to blue and blue to red
    x = torch.rand(2, 3, 4, 4)
    turned = torch.einsum("bij,bjhw->bihw", hue_rotation(torch.full((2,), 2 * math.pi / 3)), x)
    torch.testing.assert_close(turned, x[:, [2, 0, 1]])
    torch.testing.assert_close(hue_rotation(torch.zeros(1))[0], torch.eye(3))


def test_hue_turns_keep_grey_the_channel_sum_and_the_chroma_length():
    cfg = AugmentConfig(**COLOUR_ONLY, hue=0.5)
    grey = torch.rand(4, 1, 5, 5).expand(4, 3, 5, 5)
    torch.testing.assert_close(augment(grey, cfg, torch.Generator().manual_seed(0)), grey)
    x = soft_colours(1)
    y = augment(x, cfg, torch.Generator().manual_seed(0))
    torch.testing.assert_close(y.sum(1), x.sum(1))  # projection on the grey axis
    chroma = lambda v: (v - v.mean(1, keepdim=True)).norm(dim=1)  # noqa: E731
    torch.testing.assert_close(chroma(y), chroma(x))
    assert (y - x).abs().max() > 0.01  # it did turn the colours


def test_saturation_keeps_luma_and_scales_chroma_by_one_factor_per_frame():
    x = soft_colours(2)
    y = augment(x, AugmentConfig(**COLOUR_ONLY, saturation=0.5), torch.Generator().manual_seed(3))
    luma = lambda v: (v * LUMA.view(1, 3, 1, 1)).sum(1, keepdim=True)  # noqa: E731
    torch.testing.assert_close(luma(y), luma(x))
    ratio = (y - luma(y)) / (x - luma(x))  # (B, 3, H, W), one value per frame
    per_frame = ratio.flatten(1)
    torch.testing.assert_close(per_frame, per_frame[:, :1].expand_as(per_frame), rtol=1e-3, atol=1e-3)
    assert ((per_frame >= 0.5 - 1e-4) & (per_frame <= 1.5 + 1e-4)).all()


def test_augmentation_is_a_function_of_the_generator_seed_and_stays_in_range():
    cfg = AugmentConfig(hue=0.5, saturation=0.9, brightness=0.5, contrast=0.5)
    x = torch.rand(8, 3, 16, 16)
    a = augment(x, cfg, torch.Generator().manual_seed(7))
    assert torch.equal(a, augment(x, cfg, torch.Generator().manual_seed(7)))
    assert not torch.equal(a, augment(x, cfg, torch.Generator().manual_seed(8)))
    assert a.min() >= 0 and a.max() <= 1


@pytest.mark.parametrize("key,value", [("hue", 0.7), ("hue", -0.1), ("saturation", 1.0)])
def test_bad_colour_settings_name_the_value(key, value):
    with pytest.raises(ConfigError, match=f"augment.{key}={value}"):
        AugmentConfig(**{key: value})



@pytest.mark.parametrize("n_views", [1, 2])
@pytest.mark.parametrize("settings", [
    dict(hue=0.05, saturation=0.5),  # the preset's
    dict(flip=False, shift=0, brightness=0.0, contrast=0.0),
    dict(flip=True, shift=0, brightness=0.0, contrast=0.0),
    dict(flip=False, shift=3, brightness=0.0, contrast=0.5),
    dict(hue=0.5, saturation=0.9, brightness=0.5, contrast=0.5, shift=2),
])
def test_the_one_pass_augmentation_is_the_changes_one_after_another(settings, n_views):
    cfg = AugmentConfig(**settings)
    g = torch.Generator().manual_seed(n_views)
    pixels = torch.rand(9, 3, 8, 8 * n_views, generator=g)
    draws = augment_draws(9, cfg, g)
    want = one_change_after_another(pixels, cfg, draws, n_views)
    got = apply_augment(pixels, cfg, draws, n_views)
    torch.testing.assert_close(got, want, rtol=0, atol=2e-6)
    assert got.data_ptr() != pixels.data_ptr()  # the input is left as it was
    if settings.get("shift", 4) or settings.get("flip", True):
        assert not torch.equal(got, pixels)


@pytest.mark.parametrize("planted", [None, math.nan, math.inf, -math.inf, 3e38])
def test_the_one_pass_finiteness_check_is_the_element_by_element_one(planted):
    x = torch.rand(4, 3, 5, 5)
    if planted is not None:
        x[2, 1, 3, 4] = planted
        x[0, 0, 0, 0] = planted if planted == 3e38 else x[0, 0, 0, 0]  # two huge finite values overflow the sum
    assert all_finite(x) is each_element_finite(x)
