"""Category rules, rule-breaking variants and the per-variant / per-distance error breakdown,
against hand-counted examples."""

import numpy as np
import pytest
import torch

from cap_torch import rules
from cap_torch.models.calibration import affordance_rates

CATS = ("box", "chair")
AFFS = ("movable", "supportive")


def _frames():
    # box objects 0 (movable), 1 (bolted: not movable); chair objects 2 (movable), 3 (no casters); one frame of
    # object 1 has its supportive value unknown
    cat = np.array([0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 0, 0])
    track = np.array([0, 0, 0, 1, 1, 1, 2, 2, 3, 3, 4, 4])
    y = np.array([[1, 0]] * 3 + [[0, 0]] * 3 + [[1, 0]] * 2 + [[0, 0]] * 2 + [[1, 0]] * 2, dtype=float)
    known = np.ones_like(y, dtype=bool)
    known[5, 1] = False
    return cat, track, y, known


def test_the_rule_is_each_categorys_majority_and_the_breakers_are_named():
    cat, track, y, known = _frames()
    rule = rules.category_rule(cat, y, known, n_categories=3)
    np.testing.assert_array_equal(rule, [[True, False], [False, False], [False, False]])  # chairs: 2 of 4 movable is no majority
    odd = rules.breaks(rule, cat, y, known)
    assert odd[:, 0].tolist() == [False] * 3 + [True] * 3 + [True] * 2 + [False] * 2 + [False] * 2
    assert not odd[:, 1].any()
    names = rules.variants(rule, cat, y, known, CATS, AFFS)
    assert names.tolist() == [rules.RULE] * 3 + ["box: not movable"] * 3 + ["chair: movable"] * 2 + [rules.RULE] * 4


def test_breakdown_counts_frames_and_fused_objects_per_variant_and_distance_band():
    cat, track, y, known = _frames()
    rule = np.array([[True, False], [True, False]])  # chairs are movable
    names = rules.variants(rule, cat, y, known, CATS, AFFS)
    pred = y.astype(bool).copy()
    pred[3, 0] = pred[4, 0] = True  # two of the bolted box's three frames say movable
    pred[8, 0] = True  # one frame of the chair without casters too
    pred[0, 1] = True  # and one frame of a movable box says supportive
    fused = np.array([[True, False], [False, False], [True, False], [True, False], [True, False]])  # objects 0..4
    dist = np.array([0.5, 1.0, 3.0, 0.5, 1.0, 3.0, 1.0, 1.0, 2.0, 3.0, 0.5, 0.5])
    out = rules.breakdown(pred, y, known, track, names, fused_pred=fused, fused_tracks=np.arange(5), distance=dist,
                          exceptions=rules.breaks(rule, cat, y, known), bands=(0.75, 1.25, 2.5))
    v = out["variants"]
    assert list(v) == [rules.RULE, "box: not movable", "chair: not movable"]
    assert v[rules.RULE] == {"frames": 7, "objects": 3, "frame_error": pytest.approx(1 / 7), "object_error": 0.0}
    assert v["box: not movable"] == {"frames": 3, "objects": 1, "frame_error": pytest.approx(2 / 3), "object_error": 0.0}
    assert v["chair: not movable"] == {"frames": 2, "objects": 1, "frame_error": 0.5, "object_error": 1.0}
    d = out["distance"]
    assert list(d) == ["< 0.75 m", "0.75-1.25 m", "1.25-2.5 m", ">= 2.5 m"]
    # frames 0, 3, 10, 11: frame 0 (supportive) and 3 (bolted) wrong; of the bolted pairs there, frame 3's is missed
    assert d["< 0.75 m"] == {"frames": 4, "frame_error": 0.5, "exception_pairs": 1, "exception_error": 1.0}
    assert d["0.75-1.25 m"] == {"frames": 4, "frame_error": 0.25, "exception_pairs": 1, "exception_error": 1.0}
    assert d["1.25-2.5 m"] == {"frames": 1, "frame_error": 1.0, "exception_pairs": 1, "exception_error": 1.0}
    assert d[">= 2.5 m"]["exception_pairs"] == 2 and d[">= 2.5 m"]["exception_error"] == 0.0


def test_breakdown_refuses_fused_predictions_that_miss_a_track():
    cat, track, y, known = _frames()
    names = np.array([rules.RULE] * len(cat), dtype=object)
    with pytest.raises(ValueError, match="fused_tracks"):
        rules.breakdown(y > 0.5, y, known, track, names, fused_pred=np.zeros((4, 2), bool), fused_tracks=np.arange(4))


def test_camera_distance_adds_the_camera_offset_along_the_heading():
    state = np.array([[-1.24, 0.0, 0.0], [0.0, -2.0, np.pi / 2], [3.0, 4.0 - rules.CAMERA_OFFSET, np.pi / 2]])
    np.testing.assert_allclose(rules.camera_distance(state), [1.0, 2.0 - rules.CAMERA_OFFSET, 5.0])


def test_affordance_rates_are_posterior_weighted_mean_probabilities():
    log_post = torch.log(torch.tensor([[0.75, 0.25], [0.5, 0.5]], dtype=torch.float64))
    logits = torch.logit(torch.tensor([[[0.2], [0.6]], [[0.4], [1.0 - 1e-9]]], dtype=torch.float64))
    rate = affordance_rates(log_post, logits)
    np.testing.assert_allclose(rate[:, 0].numpy(), [(0.75 * 0.2 + 0.5 * 0.4) / 1.25, (0.25 * 0.6 + 0.5 * (1 - 1e-9)) / 0.75])


class _Fixed:
    """A stand-in for a fitted model's factors on a fixed set of frames (calibration needs only these)."""

    has_categories = False

    def __init__(self, logits):
        self.logits = logits
        self.track_correlation = torch.tensor(0.5)
        self.affordance_prior = torch.zeros(1, logits.shape[-1])
        self.affordance_correlation = torch.tensor(1.0)

    def factors(self, images, batch_size=512):
        return torch.zeros(len(self.logits), 1), self.logits


def test_fitted_fusion_lets_the_frames_that_see_an_exception_decide():
    from types import SimpleNamespace

    from cap_torch.models.calibration import fit_affordance_fusion

    # 40 tracks of 10 frames; a quarter of the objects are exceptions (a = 0). Frames that cannot
    # see the cue say the prior (a = 1 with 3/4); in each exception's track two frames see it
    rng = np.random.default_rng(0)
    prior = np.log(3.0)
    logits, values, track = [], [], []
    for t in range(40):
        odd = t % 4 == 0
        lg = np.full(10, prior) + rng.normal(0, 0.05, 10)
        if odd:
            lg[[2, 5]] = -4.0
        logits.append(lg)
        values.append(np.full(10, 0.0 if odd else 1.0))
        track.append(np.full(10, t))
    logits = torch.tensor(np.concatenate(logits), dtype=torch.float32).view(-1, 1, 1)
    data = SimpleNamespace(images=torch.zeros(len(logits)), track=torch.tensor(np.concatenate(track)),
                           affordance=torch.tensor(np.concatenate(values), dtype=torch.float32).view(-1, 1),
                           mask=torch.ones(len(logits), 1, dtype=torch.bool))
    model = _Fixed(logits)
    rho = fit_affordance_fusion(model, data)
    rate = torch.sigmoid(logits).mean()
    torch.testing.assert_close(model.affordance_prior, torch.logit(rate).view(1, 1))
    assert rho < 0.5 and float(model.affordance_correlation) == rho
    # every exception's fused prediction is now right; averaged logits would have called all ten movable
    from cap_torch import inference
    from cap_torch.models.calibration import fusion

    ids, fp, fl = inference.fuse_tracks(*model.factors(None), data.track, **fusion(model))
    assert (inference.marginal(fp, fl)[::4, 0] < 0.5).all() and (inference.marginal(fp, fl)[1::4, 0] > 0.5).all()
    _, fp1, fl1 = inference.fuse_tracks(*model.factors(None), data.track, **fusion(model, affordance_correlation=1.0))
    assert (inference.marginal(fp1, fl1)[::4, 0] > 0.5).all()
