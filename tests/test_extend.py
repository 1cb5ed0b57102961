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


@pytest.mark.parametrize("learner", ["ca_full", "ca_chain", "dp"])
def test_add_affordance_keeps_every_old_output_bit_identical(learner, tmp_path):
    torch.manual_seed(0)
    model = CAPModel(ModelConfig(learner=learner, direct_weight=1.0, **TINY)).eval()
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


def test_add_affordance_refuses_separate_encoders_and_bad_shapes():
    dp = CAPModel(ModelConfig(learner="dp", dp_mode="separate", **TINY))
    with pytest.raises(CapError, match="one encoder per affordance"):
        dp.add_affordance("magnetic", bias=torch.zeros(1))
    with pytest.raises(CapError, match=r"bias \(1,\)"):
        CAPModel(ModelConfig(learner="dp", **TINY)).add_affordance("magnetic", bias=torch.zeros(7))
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
        if key.startswith(("category_head.", "heads.", "grown_heads.", "ood_feature_mean", "affordance_prior")):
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


# -- python -m cap_torch.extend on folders that train.py wrote ---------------------------------

SIX = ("box", "cabinet", "chair", "door", "shelf", "table")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A six-category dataset that measures all six affordances, models trained on three of
    them (train.py's smoke preset: one CA-full fit, one CA-chain fit, a pool of two CA-full
    fits), a seven-category dataset and one of another image size."""
    import importlib.util

    from test_train import ROOT, write_dataset

    from cap_torch import schema
    from cap_torch.errors import run_cli
    from cap_torch.models.synthetic import synthetic_frames

    root = tmp_path_factory.mktemp("extend")
    ds6 = write_dataset(root / "ds6", synthetic_frames(4, 4, image_size=16, seed=1, label_fraction=1.0, measured=schema.AFFORDANCES,
                                                       categories=SIX))
    ds7 = write_dataset(root / "ds7", synthetic_frames(4, 4, image_size=16, seed=2, label_fraction=1.0, measured=schema.AFFORDANCES))
    ds32 = write_dataset(root / "ds32", synthetic_frames(1, 2, image_size=32, seed=3, measured=schema.AFFORDANCES, categories=SIX))
    spec = importlib.util.spec_from_file_location("train_script", ROOT / "train.py")
    train = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(train)
    common = ["--config", "smoke", f"--dataset={ds6}", f"--model.categories={','.join(SIX)}", "--fit.num_threads=1", "--jobs=1"]
    assert run_cli(train.main, [*common, f"--out_dir={root / 'single'}", "--learners=ca_full,ca_chain,dp"]) == 0
    assert run_cli(train.main, [*common, f"--out_dir={root / 'pool'}", "--learners=ca_full", "--members.ca_full=2"]) == 0
    return {"full": root / "single" / "smoke" / "model", "chain": root / "single" / "smoke" / "ca_chain" / "model",
            "dp": root / "single" / "smoke" / "dp" / "model",
            "pool": root / "pool" / "smoke" / "model", "ds6": ds6, "ds7": ds7, "ds32": ds32}


def _extend(capsys, *args):
    from cap_torch.errors import run_cli
    from cap_torch.extend.__main__ import main

    rc = run_cli(main, [str(a) for a in args])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _python_learner(src, dataset, name, learner):
    """What the Python API learns from the same training split: one head per member."""
    from cap_torch.data import load_frames, split_by_object
    from cap_torch.extend import SPLIT
    from cap_torch.models import learn_new_affordance

    frames = load_frames(dataset)
    col = list(frames.affordance_names).index(name)
    frames = frames.subset(np.flatnonzero(frames.affordance_mask[:, col]))
    train = split_by_object(frames, SPLIT, seed=0)[0]
    members = getattr(src, "members", [src])
    return [learn_new_affordance(m, train, name, eps=0.05, classifiers=learner == "ca_full") for m in members], frames


@pytest.mark.slow  # the module's two smoke training runs take 15-30 s on 2 cores
@pytest.mark.parametrize("which", ["full", "chain", "pool"])
def test_extended_checkpoint_predicts_old_affordances_bit_identically(runs, which, tmp_path, capsys):
    import json

    from cap_torch.models import CAPEnsemble

    src_dir, out = runs[which], tmp_path / "grown"
    rc, stdout, err = _extend(capsys, src_dir, "--new-affordance", "magnetic", "--dataset", runs["ds6"], "--out", out)
    assert rc == 0, err
    assert "new affordance 'magnetic'" in stdout
    src, grown = load_pretrained(src_dir), load_pretrained(out)
    assert isinstance(grown, CAPEnsemble) == (which == "pool")
    assert grown.config.affordances == ("traversable", "movable", "supportive", "magnetic")
    heads, frames = _python_learner(src, runs["ds6"], "magnetic", json.loads(
        (out / ("ensemble.json" if which == "pool" else "config.json")).read_text())["extensions"][-1]["learner"])
    images = frames.images
    lp0, lg0 = src.factors(images)
    lp1, lg1 = grown.factors(images)
    assert torch.equal(lp1, lp0) and torch.equal(lg1[..., :3], lg0)  # bit for bit
    # the new affordance is the Python learner's head (pooled: the members' mean logit)
    members = getattr(src, "members", [src])
    expected = torch.stack([h.logits_from_z(m.embed(images))[..., 0] for h, m in zip(heads, members)]).mean(0)
    torch.testing.assert_close(lg1[..., 3], expected, atol=1e-5, rtol=1e-5)
    if which == "chain":
        assert bool((lg1[..., 3] == lg1[:1, :, 3]).all())  # P(A | c): the same for every frame
    assert (out / "model.onnx").is_file()  # re-exported, checked by onnxruntime
    export_onnx(grown, tmp_path / "again.onnx")
    card = (out / "README.md").read_text()
    assert "## Extension 1: new affordance `magnetic`" in card and f"--dataset {runs['ds6']}" in card
    assert "Test figures on held-out objects" in card and "| training rate |" in card
    # a second extension keeps the first one's outputs too
    rc, _, err = _extend(capsys, out, "--new-affordance", "lockable", "--dataset", runs["ds6"], "--out", tmp_path / "twice")
    assert rc == 0, err
    twice = load_pretrained(tmp_path / "twice")
    assert torch.equal(twice.factors(images)[1][..., :4], lg1)
    card2 = (tmp_path / "twice" / "README.md").read_text()
    assert card2.startswith(card.rstrip("\n")) and "## Extension 2: new affordance `lockable`" in card2


@pytest.mark.slow  # the module's two smoke training runs take 15-30 s on 2 cores
def test_a_dp_model_learns_a_new_affordance_as_one_logistic_probe(runs, tmp_path, capsys):
    from cap_torch.data import load_frames, split_by_object
    from cap_torch.extend import SPLIT
    from cap_torch.models.new_affordance import fit_logistic

    out = tmp_path / "grown"
    rc, stdout, err = _extend(capsys, runs["dp"], "--new-affordance", "magnetic", "--dataset", runs["ds6"], "--out", out)
    assert rc == 0, err
    assert "probe kept" in stdout
    src, grown = load_pretrained(runs["dp"]), load_pretrained(out)
    frames = load_frames(runs["ds6"])
    lp0, lg0 = src.factors(frames.images)
    lp1, lg1 = grown.factors(frames.images)
    assert torch.equal(lp1, lp0) and torch.equal(lg1[..., :3], lg0)
    measuring = frames.subset(np.flatnonzero(frames.affordance_mask[:, 3]))
    train = split_by_object(measuring, SPLIT, seed=0)[0]
    z = src.embed(train.images)
    mu, sd = z.mean(0), z.std(0)
    w, b = fit_logistic((z - mu) / sd, torch.from_numpy(train.affordance[:, 3]), torch.ones(len(train)))
    torch.testing.assert_close(lg1[:, 0, 3], ((src.embed(frames.images) - mu) / sd) @ w + b, atol=1e-4, rtol=1e-4)
    assert "one logistic classifier on the frozen encoder" in (out / "README.md").read_text()


@pytest.mark.slow  # the module's two smoke training runs take 15-30 s on 2 cores
def test_train_frames_learns_from_that_many_frames_drawn_by_the_seed(runs, tmp_path, capsys):
    import json

    from cap_torch.data import load_frames
    from cap_torch.extend import read_source, split_rows
    from cap_torch.models import learn_new_affordance

    out = tmp_path / "grown"
    rc, _, err = _extend(capsys, runs["full"], "--new-affordance", "magnetic", "--dataset", runs["ds6"], "--out", out,
                         "--train-frames", "12", "--seed", "3")
    assert rc == 0, err
    ext = json.loads((out / "config.json").read_text())["extensions"][-1]
    assert ext["frames"]["train"] == 12 and ext["frames"]["train_draw"] == 12
    assert "--train-frames 12" in (out / "README.md").read_text()
    frames = load_frames(runs["ds6"])
    measuring = frames.subset(np.flatnonzero(frames.affordance_mask[:, 3]))
    train = split_rows(measuring, 3)[0]
    draw = np.sort(np.random.default_rng(3).permutation(len(train))[:12])
    src = read_source(runs["full"]).model
    head = learn_new_affordance(src, train.frames.subset(draw), "magnetic", eps=0.05, classifiers=ext["learner"] == "ca_full")
    expected = head.logits_from_z(src.embed(frames.images))[..., 0]
    torch.testing.assert_close(load_pretrained(out).factors(frames.images)[1][..., 3], expected, atol=1e-5, rtol=1e-5)


@pytest.mark.slow  # the module's two smoke training runs take 15-30 s on 2 cores
@pytest.mark.parametrize("which", ["full", "chain", "pool"])
def test_new_category_leaves_the_other_categories_posterior_ratios(runs, which, tmp_path, capsys):
    out = tmp_path / "grown"
    rc, _, err = _extend(capsys, runs[which], "--new-category", "ground", "--dataset", runs["ds7"], "--out", out)
    assert rc == 0, err
    src, grown = load_pretrained(runs[which]), load_pretrained(out)
    assert grown.config.categories == (*SIX, "ground")
    from cap_torch.data import load_frames

    frames = load_frames(runs["ds7"])
    lp0, _ = src.factors(frames.images)
    lp1, _ = grown.factors(frames.images)
    torch.testing.assert_close(lp1[:, :6] - lp1[:, :1], lp0 - lp0[:, :1], atol=1e-4, rtol=0)
    for old, new in zip(getattr(src, "members", [src]), getattr(grown, "members", [grown])):
        now = new.state_dict()
        for key, value in old.state_dict().items():
            rows = now[key][: value.shape[0]] if key.startswith(("category_head.", "heads.", "ood_feature_mean", "affordance_prior")) else now[key]
            assert torch.equal(rows, value), key
    ground = frames.category == list(frames.category_names).index("ground")
    assert (lp1[torch.from_numpy(ground)].argmax(1) == 6).float().mean() > 0.5
    card = (out / "README.md").read_text()
    assert "## Extension 1: new category `ground`" in card and "recognised" in card


@pytest.mark.slow
def test_a_failure_while_writing_leaves_nothing(runs, tmp_path, capsys, monkeypatch):
    import json

    import cap_torch.extend.folder as ext

    def refuse(*args, **kwargs):
        raise CapError("the ONNX export of the extended model differs from PyTorch by 1 (> 1e-05); nothing was written")

    monkeypatch.setattr(ext, "check_export", refuse)
    out = tmp_path / "out"
    rc, _, err = _extend(capsys, runs["full"], "--new-affordance", "magnetic", "--dataset", runs["ds6"], "--out", out)
    assert rc == 2 and "nothing was written" in err
    _no_partial_output(out)
    monkeypatch.undo()
    rc, _, err = _extend(capsys, runs["full"], "--new-affordance", "magnetic", "--dataset", runs["ds6"], "--out", out)
    assert rc == 0, err
    json.loads((out / "config.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in config.json"))


def _no_partial_output(out):
    assert not out.exists() and not list(out.parent.glob(f".{out.name}.*"))


@pytest.mark.slow  # the module's two smoke training runs take 15-30 s on 2 cores
@pytest.mark.parametrize("case, message", [
    ("no such affordance", "the dataset has no affordance 'sittable'"),
    ("not measured", "no frame of the dataset measures"),
    ("image size", "are 32x32 but the model takes 16x16"),
    ("not a model", "is not a cap_torch checkpoint"),
    ("exists", "already exists"),
    ("known affordance", "already predicts 'movable'"),
    ("no such category", "the dataset has no category 'robot'"),
    ("separate dp model", "one encoder per affordance"),
    ("dp new category", "a DP model has no categories to add to"),
    ("too many frames", "--train-frames 100000: the training objects have only"),
    ("frames of a category", "--train-frames draws the frames of a new affordance or an adaptation"),
])
def test_bad_input_ends_in_one_line_and_no_output(runs, case, message, tmp_path, capsys):
    from test_train import write_dataset

    from cap_torch import schema
    from cap_torch.models.synthetic import synthetic_frames

    out = tmp_path / "out"
    model, dataset, what = runs["full"], runs["ds6"], ["--new-affordance", "sittable" if case == "no such affordance" else "magnetic"]
    if case == "not measured":
        dataset = write_dataset(tmp_path / "base", synthetic_frames(1, 2, image_size=16, seed=4, measured=schema.BASE_AFFORDANCES))
    elif case == "image size":
        dataset = runs["ds32"]
    elif case == "not a model":
        model = runs["ds6"]
    elif case == "exists":
        out.mkdir()
    elif case == "known affordance":
        what = ["--new-affordance", "movable"]
    elif case == "no such category":
        what = ["--new-category", "robot"]
    elif case == "separate dp model":
        model = CAPModel(ModelConfig(learner="dp", dp_mode="separate", **TINY)).save_pretrained(tmp_path / "dp")
    elif case == "dp new category":
        model, what = runs["dp"], ["--new-category", "ground"]
        dataset = runs["ds7"]
    elif case == "too many frames":
        what = [*what, "--train-frames", "100000"]
    elif case == "frames of a category":
        what, dataset = ["--new-category", "ground", "--train-frames", "5"], runs["ds7"]
    rc, _, err = _extend(capsys, model, *what, "--dataset", dataset, "--out", out)
    assert rc == 2 and message in err, err
    assert err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err
    if case == "exists":
        assert not any(out.iterdir())
    else:
        _no_partial_output(out)
