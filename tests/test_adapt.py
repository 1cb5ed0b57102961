"""A changed appearance condition (section 8.2.3's "winter"): the recorder's ``sim.appearance``
option, and adapting a model's category mixtures to it (``python -m cap_torch.extend --adapt``)."""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import pytest
import torch

from cap_torch import schema
from cap_torch.data import load_frames
from cap_torch.errors import CapError
from cap_torch.extend.adapt import adapt_member, add_condition, condition_components
from cap_torch.models import CAPModel, ModelConfig, export_onnx, load_pretrained, ood
from cap_torch.sim.config import SimConfig

TINY = dict(image_size=16, channels=(4, 8), blocks_per_stage=0, embed_dim=3)


# -- the recorder's option ---------------------------------------------------------------------

def _scene_hash(cfg: SimConfig) -> str:
    from cap_torch.sim.objects import sample_instance
    from cap_torch.sim.scene import build_scene

    h = hashlib.sha256()
    for i in range(21):
        rng = np.random.default_rng(i)
        obj = sample_instance(rng, schema.CATEGORIES[i % len(schema.CATEGORIES)], i, cfg)
        h.update(build_scene(obj, rng, cfg).xml.encode())
    return h.hexdigest()


def test_default_appearance_builds_the_world_it_built_before_the_option():
    # the MJCF of 21 episodes (three of each category) as main wrote it before sim.appearance
    # existed; a deliberate change of the default world updates this hash
    assert _scene_hash(SimConfig()) == "8b718c25d04d171220eaf1ec5cbe2b81faaea429ee5c8323e52d399175c45d31"
    assert _scene_hash(SimConfig(appearance="winter")) != _scene_hash(SimConfig())


def test_unknown_appearance_names_the_choices():
    from cap_torch.errors import ConfigError

    with pytest.raises(ConfigError, match=r"sim.appearance='summer' is unknown; choose from \['default', 'winter'\]"):
        SimConfig(appearance="summer")


def test_the_dataset_card_names_a_changed_appearance_and_the_default_card_does_not():
    from cap_torch.sim.card import Counts, dataset_card

    winter = dataset_card("winter", SimConfig(appearance="winter"), 5, Counts())
    assert "record --seed 5 --appearance=winter`" in winter and "Appearance condition `winter`" in winter
    default = dataset_card("default", SimConfig(), 0, Counts())
    assert "appearance" not in default.lower()


@pytest.mark.slow  # four episodes simulated and rendered twice
def test_winter_changes_the_pixels_but_not_the_labels_or_the_physics():
    from cap_torch.sim.episodes import run_episode
    from cap_torch.sim.gl import OffscreenRenderer

    base = dict(image_size=32, clutter_max=1, fps=2)
    renderer = OffscreenRenderer(32, 32)
    try:
        for i in (0, 1, 3, 6):  # box, cabinet, door, ground
            a = run_episode(i, 7, SimConfig(**base), renderer)
            b = run_episode(i, 7, SimConfig(**base, appearance="winter"), renderer)
            assert len(a.frames) == len(b.frames) and a.instance == b.instance
            assert np.array_equal(a.truth, b.truth) and np.array_equal(a.visible, b.visible)
            for key in (schema.STATE, schema.ACTION, schema.AFFORDANCE, schema.AFFORDANCE_MASK, schema.CATEGORY):
                assert np.array_equal(np.stack([f[key] for f in a.frames]), np.stack([f[key] for f in b.frames])), key
            ia, ib = (np.stack([f[schema.IMAGE] for f in e.frames]) for e in (a, b))
            # another look (the pale floor can make a frame brighter, not darker) ...
            assert np.abs(ib.astype(int) - ia.astype(int)).mean() > 15, i
            # ... and a colder one: blue outweighs red by far more than under the default light
            cast = [float(x[..., 2].mean() - x[..., 0].mean()) for x in (ia, ib)]
            assert cast[1] > cast[0] + 15, (i, cast)
    finally:
        renderer.close()


# -- the mixtures' new components -----------------------------------------------------------------

def test_condition_components_are_the_frames_moments_shrunk_to_the_old_variance():
    from cap_torch.models.category_head import MixtureCategoryHead

    torch.manual_seed(0)
    head = MixtureCategoryHead(3, 2, 2, reg_covar=1e-3)
    with torch.no_grad():
        head.log_var.fill_(0.0)  # every old component: variance 1 + reg
    z = torch.tensor([[0.0, 2.0], [2.0, 2.0], [4.0, -1.0]])
    labels = torch.tensor([0, 0, 1])
    mean, log_var, counts = condition_components(head, z, labels, prior_frames=2.0)
    assert counts.tolist() == [2, 1, 0]
    torch.testing.assert_close(mean[0], torch.tensor([1.0, 2.0]))
    # category 0: frame variance (1, 0) on 2 frames, old variance 1.001 on 2: (2 * v + 2 * 1.001) / 4
    torch.testing.assert_close(log_var[0].exp() + 1e-3, torch.tensor([1.0005, 0.5005]), atol=1e-5, rtol=0)
    # category 2 has no frame: its old mean moved by the others' mean shift, its old variance
    w = head.log_weight().exp()
    old_mean = (w[..., None] * head.mean).sum(1)  # (N, D)
    shift = (2 * (mean[0] - old_mean[0]) + 1 * (mean[1] - old_mean[1])) / 3
    torch.testing.assert_close(mean[2], old_mean[2] + shift)
    torch.testing.assert_close(log_var[2].exp() + 1e-3, torch.full((2,), 1.001), atol=1e-5, rtol=0)
    old_log_w = head.log_weight().clone()
    add_condition(head, mean, log_var, weight=0.25)
    lw = head.log_weight()
    torch.testing.assert_close(lw[:, 2].exp(), torch.full((3,), 0.25))
    torch.testing.assert_close(lw[:, :2], old_log_w + np.log(0.75))  # old ratios kept
    with pytest.raises(CapError, match="weight=1.0 must be in"):
        add_condition(head, mean, log_var, weight=1.0)


def _old_and_new(n=240, seed=0):
    """Frames of an old condition (bright noise) and of a new one (the same frames dim and blue)."""
    rng = np.random.default_rng(seed)
    old = rng.integers(60, 256, (n, 16, 16, 3), dtype=np.uint8)
    new = (old.astype(float) * np.array([0.35, 0.4, 0.6])).astype(np.uint8)
    return old, new


def _tiny_fitted(old, learner="ca_full"):
    torch.manual_seed(0)
    model = CAPModel(ModelConfig(learner=learner, **TINY)).eval()
    ood.fit_feature_density(model, old, quantile=0.01)
    return model


@pytest.mark.slow  # about 10 s on 2 cores (two ONNX-checked folders)
def test_adaptation_keeps_the_old_posteriors_within_the_bound_and_fits_the_new_frames(tmp_path):
    old, new = _old_and_new()
    model = _tiny_fitted(old)
    n = model.config.n_categories
    labels = torch.arange(60) % n
    before_old = model.factors(old)[0]
    z_new = model.embed(new[:60])
    with torch.no_grad():
        ll_before = model.category_head.log_p_z_given_c(z_new).gather(1, labels[:, None]).mean()
    assert float(model.out_of_distribution(new[60:]).float().mean()) > 0.9  # the condition is noticed
    adapted = adapt_member(model, new[:60], labels)
    assert adapted.config.n_components == 3 and adapted.config.conditions == 2 and adapted.config.condition_gaussians == n
    # the old condition: p'(c | x) = (1 - g) p(c | x) + g p_new(c | z) with g the new condition's
    # weight (adapt.py's docstring): total variation at most g, log p' >= log p + log(1 - g) ...
    after_old = adapted.factors(old)[0]
    with torch.no_grad():
        feats = ood.stage_features(adapted.encoder, torch.from_numpy(old).permute(0, 3, 1, 2).float() / 255)
        g = adapted.log_condition(feats)[:, -1].exp()  # (B,)
    tv = 0.5 * (after_old.exp() - before_old.exp()).abs().sum(1)
    assert bool((tv <= g + 1e-5).all()), float((tv - g).max())
    assert bool((after_old >= before_old + torch.log1p(-g)[:, None] - 1e-4).all())
    # ... which is tiny where the stage features are sure of the old condition
    assert float(g.max()) < 1e-3 and float(tv.max()) < 1e-3
    # the new condition: its frames are likelier under their categories and no longer flagged
    with torch.no_grad():
        ll_after = adapted.category_head.log_p_z_given_c(z_new).gather(1, labels[:, None]).mean()
    assert float(ll_after) > float(ll_before) + 1.0
    assert float(adapted.out_of_distribution(new[60:]).float().mean()) < 0.1
    assert float(adapted.out_of_distribution(old).float().mean()) <= float(model.out_of_distribution(old).float().mean())
    # the affordance heads are the old ones
    for key, value in model.heads.state_dict().items():
        assert torch.equal(adapted.heads.state_dict()[key], value), key
    # the folder holds the new shapes: it reloads with the same outputs and exports to ONNX
    adapted.save_pretrained(tmp_path / "m")
    again = load_pretrained(tmp_path / "m")
    assert again.config == adapted.config
    for x in (old[:20], new[:20]):
        torch.testing.assert_close(again.factors(x)[0], adapted.factors(x)[0])
    export_onnx(again, tmp_path / "m.onnx")  # checked against PyTorch by onnxruntime
    twice = adapt_member(again, new[:30], labels[:30])  # a second condition stacks on the first
    assert twice.config.conditions == 3 and twice.config.n_components == 4
    assert tuple(twice.gaussian_condition.shape) == (3 * n, 3) and twice.gaussian_condition.sum(1).eq(1).all()


def test_a_category_added_after_an_adaptation_saves_and_loads(tmp_path):
    old, new = _old_and_new(80)
    model = adapt_member(_tiny_fitted(old), new[:30], torch.arange(30) % 7)
    model.add_category(old[:10], name="robot")
    model.save_pretrained(tmp_path / "m")
    assert load_pretrained(tmp_path / "m").config.categories[-1] == "robot"


def test_a_new_affordance_on_an_adapted_model_weighs_the_categories_by_its_conditions():
    from types import SimpleNamespace

    from cap_torch.extend import embed_members, factors_from_z
    from cap_torch.extend.source import Source
    from cap_torch.models import learn_new_affordance
    from cap_torch.models.new_affordance import clipped_rate

    old, new = _old_and_new(80)
    model = adapt_member(_tiny_fitted(old), new[:30], torch.arange(30) % 7).eval()
    images = np.concatenate([old, new])
    y = np.random.default_rng(1).integers(0, 2, (len(images), 1)).astype(np.float32)
    frames = SimpleNamespace(images=images, affordance_names=("magnetic",), affordance=y, affordance_mask=np.ones_like(y, bool))
    lp, lg = model.factors(images)  # the pixel path: eq. 49 per condition, mixed by g(x)
    (e,) = embed_members(Source(None, model, [model], {}), frames)
    lp_z, lg_z = factors_from_z(model, [e])
    torch.testing.assert_close(lp_z, lp, atol=1e-5, rtol=0)
    torch.testing.assert_close(lg_z, lg, atol=1e-5, rtol=0)
    with torch.no_grad():
        without = torch.log_softmax(model.category_head.log_joint(e.z), 1)  # every component at once: not the model's posterior
    assert float((without - lp).abs().max()) > 1e-2
    p_ref = clipped_rate(torch.from_numpy(y[:, 0]), torch.ones(len(y), dtype=torch.bool), lp.exp(), eps=0.05)[0]
    for head in (learn_new_affordance(model, frames, "magnetic", classifiers=False),
                 learn_new_affordance(model, frames, "magnetic", classifiers=False, z=e.z, log_condition=e.log_condition)):
        torch.testing.assert_close(head.p, p_ref, atol=1e-5, rtol=0)
    # eq. 87's prediction on the adapted model mixes the regressions by the same posterior
    from cap_torch.models.regression import RegressionHead, mixture_prediction

    reg = RegressionHead(model, model.config.n_categories, 1, model.config.embed_dim)
    with torch.no_grad():
        reg.weight.normal_()
        reg.bias.normal_()
        want = mixture_prediction(log_post=lp, values=reg.values(e.z))
    torch.testing.assert_close(reg.predict(images), want, atol=1e-5, rtol=1e-5)


def test_config_refuses_half_an_adaptation():
    from cap_torch.errors import ConfigError

    with pytest.raises(ConfigError, match="model.conditions=2 with model.condition_gaussians=0"):
        ModelConfig(conditions=2, **TINY)


# -- python -m cap_torch.extend --adapt ------------------------------------------------------------

@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """A tiny CA-full model, a pool of two, a default-condition dataset they know and its winter
    version (the same frames dim and blue), one without category labels and one of another size."""
    from test_train import write_dataset

    from cap_torch.models import CAPEnsemble
    from cap_torch.models.synthetic import synthetic_frames

    root = tmp_path_factory.mktemp("adapt")
    frames = synthetic_frames(3, 6, image_size=16, seed=1, label_fraction=1.0)
    winter = dataclasses.replace(frames, images=(frames.images.astype(float) * np.array([0.35, 0.4, 0.6])).astype(np.uint8))
    members = []
    for seed in (0, 1):
        torch.manual_seed(seed)
        m = CAPModel(ModelConfig(**TINY)).eval()
        ood.fit_feature_density(m, frames.images, quantile=0.01)
        members.append(m)
    members[0].save_pretrained(root / "single")
    CAPEnsemble(members).save_pretrained(root / "pool")
    unlabelled = dataclasses.replace(winter, category=np.full_like(winter.category, -1))
    return {"single": root / "single", "pool": root / "pool", "winter": write_dataset(root / "winter", winter),
            "unlabelled": write_dataset(root / "unlabelled", unlabelled),
            "ds32": write_dataset(root / "ds32", synthetic_frames(1, 2, image_size=32, seed=3))}


def _extend(capsys, *args):
    from cap_torch.errors import run_cli
    from cap_torch.extend.__main__ import main

    rc = run_cli(main, [str(a) for a in args])
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.mark.slow  # the module's folders take 10-30 s to build on 2 cores
@pytest.mark.parametrize("which", ["single", "pool"])
def test_cli_adapts_writes_a_card_and_the_folder_round_trips(folders, which, tmp_path, capsys):
    out = tmp_path / "adapted"
    rc, text, err = _extend(capsys, folders[which], "--adapt", "winter", "--dataset", folders["winter"], "--train-frames", 40, "--out", out)
    assert rc == 0, err
    assert "adapted to 'winter' from" in text and "flagged" in text
    card = (out / "README.md").read_text()
    assert "adaptation to the appearance condition `winter`" in card and "| before |" in card and "| after |" in card
    model = load_pretrained(out)
    source = load_pretrained(folders[which])
    assert model.config.conditions == 2 and model.config.n_components == source.config.n_components + 1
    images = np.asarray(load_frames(folders["winter"]).images[:16])
    assert float(model.ood_margin(images).mean()) > float(source.ood_margin(images).mean())
    for a, b in zip(getattr(model, "members", [model]), getattr(source, "members", [source])):
        for key, value in b.heads.state_dict().items():
            assert torch.equal(a.heads.state_dict()[key], value), key
    export_onnx(model, tmp_path / "m.onnx")


@pytest.mark.slow  # the module's folders take 10-30 s to build on 2 cores
@pytest.mark.parametrize("case, message", [
    ("image size", "are 32x32 but the model takes 16x16"),
    ("no labels", "carries a label of the model's categories"),
    ("exists", "already exists"),
    ("not a model", "is not a cap_torch checkpoint"),
    ("frames", "--train-frames 0 must be at least 1"),
    ("frames without adapt", "--train-frames draws the frames of a new affordance or an adaptation"),
])
def test_bad_input_ends_in_one_line_and_no_output(folders, case, message, tmp_path, capsys):
    out = tmp_path / "out"
    model, dataset, extra = folders["single"], folders["winter"], ["--adapt", "winter"]
    if case == "image size":
        dataset = folders["ds32"]
    elif case == "no labels":
        dataset = folders["unlabelled"]
    elif case == "exists":
        out.mkdir()
    elif case == "not a model":
        model = folders["winter"]
    elif case == "frames":
        extra += ["--train-frames", "0"]
    else:
        extra = ["--new-category", "robot", "--train-frames", "5"]
    rc, _, err = _extend(capsys, model, *extra, "--dataset", dataset, "--out", out)
    assert rc == 2 and message in err, err
    assert err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err
    if case == "exists":
        assert not any(out.iterdir())
    else:
        assert not out.exists() and not list(out.parent.glob(f".{out.name}.*"))
