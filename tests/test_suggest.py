"""Choosing the next experiment (eq. 61): expected gains against brute-force enumeration."""

from __future__ import annotations

import itertools
import json
import math

import cv2
import numpy as np
import pytest
import torch

from cap_torch import inference as I
from cap_torch.errors import CapError, run_cli
from cap_torch.models import CAPModel, ModelConfig
from cap_torch.models.synthetic import synthetic_frames
from cap_torch.prediction import main


def brute_gain(post, p1, observed, mask, k, objective, include_self=True):
    """Expected reduction of the summed loss over the unmeasured affordances (k known after the
    experiment; without ``include_self`` the others alone) by explicit enumeration of (category,
    every affordance configuration) and of experiment k's outcome."""
    n, kk = p1.shape
    joint = {}
    for a in itertools.product((0, 1), repeat=kk):
        if any(mask[j] and a[j] != observed[j] for j in range(kk)):
            continue  # inconsistent with what was measured
        joint[a] = sum(post[c] * math.prod(p1[c, j] if a[j] else 1 - p1[c, j] for j in range(kk)) for c in range(n))
    total = sum(joint.values())

    def loss(dist, j):
        z = sum(dist.values())
        p = sum(v for a, v in dist.items() if a[j] == 1) / z
        if objective == "error":
            return min(p, 1 - p)
        return -sum(q * math.log(q) for q in (p, 1 - p) if q > 0)

    gain = loss(joint, k) if include_self else 0.0
    for j in range(kk):
        if mask[j] or j == k:
            continue
        after = 0.0
        for v in (0, 1):
            part = {a: w for a, w in joint.items() if a[k] == v}
            pv = sum(part.values()) / total
            if pv > 0:
                after += pv * loss(part, j)
        gain += loss(joint, j) - after
    return gain


def random_case(seed, n, k):
    rng = np.random.default_rng(seed)
    log_post = torch.log_softmax(torch.tensor(rng.normal(size=n) * 2), 0)
    logits = torch.tensor(rng.normal(size=(n, k)) * 3)
    mask = rng.random(k) < 0.35
    observed = np.where(mask, rng.integers(0, 2, k), -1).astype(float)  # -1: the unknown sentinel
    return log_post, logits, observed, mask


@pytest.mark.parametrize("include_self", [True, False])
@pytest.mark.parametrize("objective", ["error", "entropy"])
@pytest.mark.parametrize("seed,n,k", [(0, 2, 2), (1, 3, 3), (2, 4, 4), (3, 5, 5), (4, 3, 5)])
def test_expected_gain_equals_brute_force(seed, n, k, objective, include_self):
    log_post, logits, observed, mask = random_case(seed, n, k)
    got = I.expected_gain(log_post[None], logits[None], torch.tensor(observed)[None], torch.tensor(mask)[None], objective=objective,
                          include_self=include_self)[0]
    post, p1 = log_post.exp().numpy(), torch.sigmoid(logits).numpy()
    for j in range(k):
        if mask[j]:
            assert math.isnan(float(got[j]))
        else:
            assert float(got[j]) == pytest.approx(brute_gain(post, p1, observed, mask, j, objective, include_self), abs=1e-12)
            assert float(got[j]) >= 0.0


@pytest.mark.parametrize("seed", range(4))
def test_ranking_equals_brute_force_with_costs_and_budget(seed):
    log_post, logits, observed, mask = random_case(10 + seed, 4, 5)
    cost = np.random.default_rng(seed).uniform(0.5, 3.0, 5)
    budget = float(np.sort(cost)[3])  # the dearest experiment or two do not fit
    post, p1 = log_post.exp().numpy(), torch.sigmoid(logits).numpy()
    brute = {j: brute_gain(post, p1, observed, mask, j, "error") for j in range(5) if not mask[j] and cost[j] <= budget}
    brute = {j: 0.0 if abs(g) < 1e-12 else g for j, g in brute.items()}  # no decision flips: exactly no gain
    expected = sorted(brute, key=lambda j: (-brute[j] / cost[j], -brute[j], cost[j], j))
    ranked = I.rank_experiments(log_post, logits, observed, mask, cost=cost, budget=budget)
    assert [e.affordance for e in ranked] == expected
    assert all(e.cost <= budget for e in ranked) and not any(mask[e.affordance] for e in ranked)
    for e in ranked:
        assert e.gain_per_cost == pytest.approx(brute[e.affordance] / cost[e.affordance], abs=1e-12)
        assert e.informs == pytest.approx(brute_gain(post, p1, observed, mask, e.affordance, "error", False), abs=1e-12)


def test_a_cheap_experiment_that_reveals_the_category_comes_first():
    # two equally likely categories: a0 and a2 follow the category, a1 is a coin flip in both
    log_post = torch.log(torch.tensor([0.5, 0.5], dtype=torch.float64))
    logits = torch.logit(torch.tensor([[0.99, 0.5, 0.9], [0.01, 0.5, 0.1]], dtype=torch.float64))
    ranked = I.rank_experiments(log_post, logits)
    # by hand: every affordance is a coin flip now (error 0.5 each). After a0 = 1, p(c0) = 0.99
    # and p(a2 = 1) = 0.99 * 0.9 + 0.01 * 0.1 = 0.892, so a2's error falls to 0.108 (the same
    # for a0 = 0): measuring a0 gains its own 0.5 and 0.392 on a2; a1 gains its own 0.5 alone
    gains = {e.affordance: (e.gain, e.informs) for e in ranked}
    assert gains[0] == pytest.approx((0.892, 0.392), abs=1e-12) and gains[2] == pytest.approx((0.892, 0.392), abs=1e-12)
    assert gains[1] == (pytest.approx(0.5, abs=1e-12), 0.0)
    assert {e.affordance for e in ranked[:2]} == {0, 2} and ranked[2].affordance == 1  # a0 and a2 tie
    ranked = I.rank_experiments(log_post, logits, cost=[10.0, 1.0, 1.0])
    assert [e.affordance for e in ranked] == [2, 1, 0]  # 0.892, 0.5 and 0.0892 per unit cost
    ranked = I.rank_experiments(log_post, logits, cost=[10.0, 1.0, 20.0], budget=5.0)
    assert [e.affordance for e in ranked] == [1]  # only the coin flip is affordable
    ranked = I.rank_experiments(log_post, logits, [1.0, 0.0, 0.0], [True, False, False])
    # once a0 = 1 is known, a2's error is 0.108 and neither tells anything about the other
    assert [e.affordance for e in ranked] == [1, 2] and ranked[0].informs == ranked[1].informs == 0.0
    assert [e.gain for e in ranked] == pytest.approx([0.5, 0.108], abs=1e-12)


def test_dp_gains_nothing_from_another_affordance():
    torch.manual_seed(0)
    model = CAPModel(ModelConfig(learner="dp", image_size=16, channels=(4, 8), blocks_per_stage=0, embed_dim=3)).eval()
    with torch.no_grad():
        model.heads.weight.normal_(0, 2)
        model.heads.bias.normal_(0, 1)
    images = np.random.default_rng(0).integers(0, 256, (6, 16, 16, 3), dtype=np.uint8)
    log_post, logits = model.factors(images)
    assert log_post.shape[1] == 1
    p = torch.sigmoid(logits[:, 0].double())  # (6, 3)
    own = {"error": torch.minimum(p, 1 - p), "entropy": -(p * p.log() + (1 - p) * (1 - p).log())}
    measured = torch.tensor([[True, False, False]] * 6)
    for objective in I.OBJECTIVES:
        assert (I.expected_gain(log_post, logits, objective=objective, include_self=False) == 0).all()
        gain = I.expected_gain(log_post, logits, torch.ones(6, 3), measured, objective=objective, include_self=False)
        assert torch.isnan(gain[:, 0]).all() and (gain[:, 1:] == 0).all()
        # what is left is each affordance's own uncertainty: DP measures the least certain first
        torch.testing.assert_close(I.expected_gain(log_post, logits, objective=objective), own[objective], atol=1e-12, rtol=0)


def test_bad_arguments_are_refused():
    log_post, logits = torch.zeros(2, dtype=torch.float64), torch.zeros(2, 3, dtype=torch.float64)
    with pytest.raises(CapError, match="positive finite"):
        I.rank_experiments(log_post, logits, cost=[1.0, 0.0, 1.0])
    with pytest.raises(CapError, match="3 positive"):
        I.rank_experiments(log_post, logits, cost=[1.0, 1.0])
    with pytest.raises(CapError, match="budget"):
        I.rank_experiments(log_post, logits, budget=-1)
    with pytest.raises(CapError, match="objective"):
        I.expected_gain(log_post[None], logits[None], objective="variance")
    with pytest.raises(CapError, match="one frame or track"):
        I.rank_experiments(torch.zeros(2, 2), torch.zeros(2, 2, 3))


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    from test_train import write_dataset

    root = tmp_path_factory.mktemp("suggest")
    torch.manual_seed(0)
    model = CAPModel(ModelConfig(image_size=16, channels=(4, 8), blocks_per_stage=0, embed_dim=3)).eval()
    with torch.no_grad():
        model.heads.weight.normal_(0, 1)
        model.heads.bias.normal_(0, 2)
        model.category_head.mean.mul_(0.1)  # several categories plausible per frame
    model.save_pretrained(root / "model")
    frames = synthetic_frames(1, 2, image_size=16, seed=3, label_fraction=1.0)
    paths = []
    for i, img in enumerate(frames.images[:2]):
        p = root / f"f{i}.png"
        cv2.imwrite(str(p), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        paths.append(str(p))
    return root / "model", paths, frames, write_dataset(root / "ds", frames)


def _cli(capsys, *args):
    rc = run_cli(main, list(args))
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_predict_suggest_prints_the_ranking(saved, capsys):
    model_dir, paths, frames, _ = saved
    args = ["--suggest", "--measured", "movable=1", "--cost", "supportive=4", "--budget", "5"]
    rc, out, err = _cli(capsys, str(model_dir), *paths, *args, "--json")
    assert rc == 0, err
    model = CAPModel.from_pretrained(model_dir)
    log_post, logits = model.factors(frames.images[:2])
    for i, rec in enumerate(json.loads(out)):
        ranked = I.rank_experiments(log_post[i], logits[i], [0.0, 1.0, 0.0], [False, True, False], cost=[1.0, 1.0, 4.0], budget=5.0)
        assert [s["affordance"] for s in rec["suggest"]] == [model.config.affordances[e.affordance] for e in ranked]
        assert [s["expected_gain"] for s in rec["suggest"]] == pytest.approx([e.gain for e in ranked], abs=1e-6)
        assert [s["informs"] for s in rec["suggest"]] == pytest.approx([e.informs for e in ranked], abs=1e-6)
        assert {s["affordance"] for s in rec["suggest"]} == {"traversable", "supportive"}
    rc, out, err = _cli(capsys, str(model_dir), paths[0], "--suggest", "--budget", "0.5")
    assert rc == 0 and "next experiment" in out and "none within the budget" in out
    rc, out, _ = _cli(capsys, str(model_dir), paths[0], "--suggest", "--objective", "entropy")
    assert rc == 0 and "reduction of entropy" in out and out.count(">") == 2  # three candidates


def test_predict_suggest_per_episode_ranks_the_fused_track(saved, capsys):
    model_dir, _, frames, ds = saved
    rc, out, err = _cli(capsys, str(model_dir), str(ds), "--per-episode", "--suggest", "--json")
    assert rc == 0, err
    recs = json.loads(out)
    model = CAPModel.from_pretrained(model_dir)
    lp, lg = model.factors(frames.images)
    _, fp, fl = I.fuse_tracks(lp, lg, frames.episode, log_prior=model.category_head.log_prior().detach(),
                              correlation=float(model.track_correlation))
    assert len(recs) == len(fp)
    for i, rec in enumerate(recs):
        gains = I.expected_gain(fp[i : i + 1], fl[i : i + 1])[0]
        got = {s["affordance"]: s["expected_gain"] for s in rec["suggest"]}
        assert got == pytest.approx(dict(zip(model.config.affordances, gains.tolist())), abs=1e-6)


@pytest.mark.parametrize("args, message", [
    (["--cost", "movable=2"], "only apply with --suggest"),
    (["--suggest", "--cost", "movable=0"], "positive number"),
    (["--suggest", "--cost", "sittable=1"], "not affordances of this model"),
])
def test_bad_suggest_options_give_one_line(saved, capsys, args, message):
    model_dir, paths, _, _ = saved
    rc, _, err = _cli(capsys, str(model_dir), paths[0], *args)
    assert rc == 2 and message in err and "Traceback" not in err
