"""Section 6.1.2's features on hand-made images with hand-computed answers."""

import numpy as np
import pytest

from cap_torch.classic import ClassicConfig, FeatureExtractor
from cap_torch.classic.histograms import PCA, edge_code_histogram, edge_codes, hs_histogram
from cap_torch.errors import CapError


def solid(rgb, size=16):
    return np.broadcast_to(np.array(rgb, np.uint8), (1, size, size, 3)).copy()


# OpenCV's 8-bit HSV: hue in 0..179 (degrees / 2), saturation 0..255. With 18 x 16 bins a hue
# bin spans 10 units and a saturation bin 16 units; flat index = hue_bin * 16 + sat_bin.
@pytest.mark.parametrize(
    "rgb, hue_bin, sat_bin",
    [
        ((255, 0, 0), 0, 15),  # red: H = 0, S = 255
        ((0, 255, 0), 6, 15),  # green: H = 60
        ((0, 0, 255), 12, 15),  # blue: H = 120
        ((255, 255, 0), 3, 15),  # yellow: H = 30
        ((128, 128, 128), 0, 0),  # grey: S = 0
        ((255, 128, 128), 0, 7),  # pink: S = 255 * (1 - 128/255) = 127 -> bin 7
    ],
)
def test_pure_colour_fills_one_hs_bin(rgb, hue_bin, sat_bin):
    h = hs_histogram(solid(rgb))
    assert h.shape == (1, 288)
    expected = np.zeros(288)
    expected[hue_bin * 16 + sat_bin] = 1.0
    np.testing.assert_array_equal(h[0], expected)


def test_two_colour_image_splits_mass_by_area():
    img = solid((255, 0, 0), 20)
    img[0, :5] = (0, 0, 255)  # a quarter of the rows
    h = hs_histogram(img)[0]
    assert h[0 * 16 + 15] == pytest.approx(0.75) and h[12 * 16 + 15] == pytest.approx(0.25)


def test_edge_codes_of_a_hand_drawn_edge_map():
    e = np.zeros((5, 6), bool)
    e[2, 1:5] = True  # a horizontal run of 4
    e[1, 3] = True  # a spur above its third pixel
    codes = edge_codes(e)
    # up=1, right=2, down=4, left=8
    assert codes[2, 1] == 2  # right only
    assert codes[2, 2] == 2 + 8
    assert codes[2, 3] == 1 + 2 + 8  # up, right, left
    assert codes[2, 4] == 8
    assert codes[1, 3] == 4  # down only
    assert (codes[~e] == -1).all()


def test_vertical_step_edge_gives_up_down_codes():
    img = np.zeros((1, 24, 32, 3), np.uint8)
    img[0, :, 16:] = 255  # Canny marks one full-height column
    h = edge_code_histogram(img)[0]  # bins are codes 1..15
    # 22 inner pixels have up and down neighbours (code 5); the top one only down (4), the
    # bottom one only up (1)
    expected = np.zeros(15)
    expected[5 - 1], expected[4 - 1], expected[1 - 1] = 22 / 24, 1 / 24, 1 / 24
    np.testing.assert_allclose(h, expected)


def test_horizontal_step_edge_gives_left_right_codes():
    img = np.zeros((1, 24, 32, 3), np.uint8)
    img[0, 12:] = 255
    h = edge_code_histogram(img)[0]
    expected = np.zeros(15)
    expected[10 - 1], expected[2 - 1], expected[8 - 1] = 30 / 32, 1 / 32, 1 / 32
    np.testing.assert_allclose(h, expected)


def test_blank_image_has_no_edges():
    assert edge_code_histogram(solid((10, 200, 30)))[0].sum() == 0


def test_pca_matches_sklearn_up_to_sign():
    decomposition = pytest.importorskip("sklearn.decomposition")
    rng = np.random.default_rng(0)
    Z = rng.normal(size=(50, 8)) @ rng.normal(size=(8, 8))
    ours = PCA(3, whiten=False).fit(Z).transform(Z)
    ref = decomposition.PCA(3).fit_transform(Z)
    np.testing.assert_allclose(np.abs(ours), np.abs(ref), rtol=1e-8, atol=1e-10)
    white = PCA(3, whiten=True).fit(Z).transform(Z)
    np.testing.assert_allclose(white.var(0, ddof=1), 1.0, rtol=1e-10)


def test_extractor_fits_pca_on_training_images_only():
    rng = np.random.default_rng(1)
    train = rng.integers(0, 256, size=(30, 16, 16, 3), dtype=np.uint8)
    other = rng.integers(0, 256, size=(5, 16, 16, 3), dtype=np.uint8)
    fx = FeatureExtractor(ClassicConfig()).fit(train)
    Xtr = fx.transform(train)
    assert Xtr.shape == (30, 15)
    np.testing.assert_allclose(Xtr.mean(0), 0.0, atol=1e-10)  # centred on the training set
    before = fx.transform(other)
    fx2 = FeatureExtractor(ClassicConfig()).fit(np.concatenate([train, other]))
    assert not np.allclose(fx2.transform(other), before)  # so the fit set matters
    np.testing.assert_allclose(fx.transform(other), before)  # and transform does not refit


def test_bad_images_raise_caperror():
    with pytest.raises(CapError, match="uint8 RGB"):
        hs_histogram(np.zeros((2, 8, 8, 3), np.float32))
    with pytest.raises(CapError, match="before fit"):
        FeatureExtractor().transform(solid((1, 2, 3)))
