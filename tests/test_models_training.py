"""Training, resuming, checkpoints, ONNX export and the section 6.6 / eq. 87 extensions."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from cap_torch.data import split_by_object
from cap_torch.errors import CapError, ConfigError
from cap_torch.models import CAPModel, ModelConfig, TrainConfig, fit, training
from cap_torch.models.checkpoint import STATE_FILE, WEIGHTS_FILE
from cap_torch.models.export import check_onnx, export_onnx
from cap_torch.models.frames import frame_tensors
from cap_torch.models.new_affordance import clipped_rate, fit_logistic, learn_new_affordance
from cap_torch.models.regression import learn_continuous_affordance, mixture_prediction
from cap_torch.models.synthetic import synthetic_frames

TINY = dict(image_size=16, channels=(8, 16), blocks_per_stage=0, embed_dim=4)
FAST = dict(steps=6, batch_size=16, warmup_steps=1, eval_every=3, checkpoint_every=2, eval_batch_size=64)


@pytest.fixture(scope="module")
def splits():
    frames = synthetic_frames(6, 4, image_size=16, seed=0, label_fraction=1.0, measured=("traversable", "movable", "supportive", "magnetic"))
    return split_by_object(frames, (0.6, 0.2, 0.2), seed=0)


@pytest.fixture(scope="module")
def trained(splits):
    train, val, _ = splits
    torch.set_num_threads(2)
    return fit(train, val, ModelConfig(**TINY), TrainConfig(**{**FAST, "steps": 120, "eval_every": 30, "lr": 1e-2}), progress=False)


def test_fit_learns_and_selects_by_validation(trained, splits):
    model, history = trained
    assert not model.training
    assert [h["step"] for h in history] == [30, 60, 90, 120]
    assert history[-1]["train/loss"] < 0.6 * history[0]["train/loss"]
    best = [h for h in history if h.get("best")]
    assert best and min(h["val/error/average"] for h in history) == best[-1]["val/error/average"]
    # reference: the best constant prediction (each affordance's majority value in training)
    train, val, _ = splits
    k = 4
    majority = train.gt_affordance[:, :k].mean(0) > 0.5
    constant_error = (val.gt_affordance[:, :k] != majority).mean()
    assert best[-1]["val/error/average"] < 0.6 * constant_error
    assert np.isfinite(float(model.ood_threshold))


@pytest.mark.parametrize("balance", [0.0, 1.0])
def test_balanced_training_keeps_the_category_rates(splits, balance):
    # CA-chain's heads are one Bernoulli per (category, affordance): trained with or without the
    # value weights they must end at the training frames' rate, since the weighted terms are
    # scored on shifted logits (weights alone would pull a 2/3 rate to 1/2)
    train, val, _ = splits
    torch.set_num_threads(2)
    cfg = ModelConfig(**TINY, learner="ca_chain")
    model, _ = fit(train, val, cfg, TrainConfig(**{**FAST, "steps": 300, "eval_every": 300, "lr": 3e-2, "balance": balance}), progress=False)
    data = frame_tensors(train, dataclasses.replace(cfg, image_size=16))
    got = torch.sigmoid(model.heads.logit.detach())  # (N, K)
    checked = 0
    for c in range(cfg.n_categories):
        for k in range(cfg.n_affordances):
            rows = (data.category == c) & data.mask[:, k]
            rate = float(data.affordance[rows, k].mean())
            if 0.1 < rate < 0.9:  # the categories whose frames disagree
                assert float(got[c, k]) == pytest.approx(rate, abs=0.04), (c, k)
                checked += 1
    assert checked >= 2


def test_balance_out_of_range_is_refused():
    with pytest.raises(ConfigError, match=r"^fit\.balance=1\.5 must lie in 0\.\.1 "):
        TrainConfig(balance=1.5)


def _interrupted_then_resumed(train, val, mcfg, tcfg, tmp_path, monkeypatch):
    """A reference run, and the same run killed after 4 updates and resumed from its checkpoint."""
    ref, ref_hist = fit(train, val, mcfg, tcfg, progress=False, checkpoint_dir=tmp_path / "a")
    real_update, calls = training.update, []

    def dying_update(*args, **kwargs):
        calls.append(1)
        if len(calls) == 5:
            raise KeyboardInterrupt
        return real_update(*args, **kwargs)

    monkeypatch.setattr(training, "update", dying_update)
    with pytest.raises(KeyboardInterrupt):
        fit(train, val, mcfg, tcfg, progress=False, checkpoint_dir=tmp_path / "b")
    monkeypatch.setattr(training, "update", real_update)
    assert torch.load(tmp_path / "b" / "last" / STATE_FILE, weights_only=True)["step"] == 4
    resumed, hist = fit(train, val, mcfg, tcfg, progress=False, checkpoint_dir=tmp_path / "b")
    return ref, ref_hist, resumed, hist


@pytest.mark.parametrize("ema_decay", [0.0, 0.9])
def test_resume_after_interruption_is_bit_identical(splits, tmp_path, monkeypatch, ema_decay):
    train, val, _ = splits
    mcfg, tcfg = ModelConfig(**TINY), TrainConfig(**{**FAST, "ema_decay": ema_decay})
    ref, ref_hist, resumed, hist = _interrupted_then_resumed(train, val, mcfg, tcfg, tmp_path, monkeypatch)
    a, b = ref.state_dict(), resumed.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert [h["val/error/average"] for h in hist] == [h["val/error/average"] for h in ref_hist]


def test_ema_keeps_the_weight_average(splits):
    train, val, _ = splits
    mcfg = ModelConfig(**TINY)
    averaged, _ = fit(train, val, mcfg, TrainConfig(**{**FAST, "ema_decay": 0.9}), progress=False)
    plain, _ = fit(train, val, mcfg, TrainConfig(**FAST), progress=False)
    assert not torch.equal(averaged.encoder.proj.weight, plain.encoder.proj.weight)


def test_resume_refuses_another_config_and_keeps_the_checkpoint(splits, tmp_path):
    train, val, _ = splits
    fit(train, val, ModelConfig(**TINY), TrainConfig(**FAST), progress=False, checkpoint_dir=tmp_path)
    before = (tmp_path / "last" / WEIGHTS_FILE).read_bytes()
    with pytest.raises(CapError, match="embed_dim"):
        fit(train, val, ModelConfig(**{**TINY, "embed_dim": 5}), TrainConfig(**FAST), progress=False, checkpoint_dir=tmp_path)
    assert (tmp_path / "last" / WEIGHTS_FILE).read_bytes() == before


def test_resume_reads_a_setting_the_checkpoint_predates_as_its_default(splits, tmp_path):
    import json

    train, val, _ = splits
    fit(train, val, ModelConfig(**TINY), TrainConfig(**FAST), progress=False, checkpoint_dir=tmp_path)
    cfg = tmp_path / "last" / "config.json"
    meta = json.loads(cfg.read_text())
    del meta["model"]["grown_affordances"]  # as written before models could grow
    cfg.write_text(json.dumps(meta))
    fit(train, val, ModelConfig(**TINY), TrainConfig(**FAST), progress=False, checkpoint_dir=tmp_path)  # resumes
    meta["model"]["embed_dim"] = 5
    cfg.write_text(json.dumps(meta))
    with pytest.raises(CapError, match="embed_dim: checkpoint has 5"):
        fit(train, val, ModelConfig(**TINY), TrainConfig(**FAST), progress=False, checkpoint_dir=tmp_path)


def test_fit_refuses_other_image_sizes_and_missing_affordances(splits):
    train, val, _ = splits
    with pytest.raises(CapError, match="image_size=16"):
        fit(train, val, ModelConfig(**{**TINY, "image_size": 32}), TrainConfig(**FAST), progress=False)
    with pytest.raises(CapError, match="no affordance"):
        fit(train, val, ModelConfig(**{**TINY, "affordances": ("sittable",)}), TrainConfig(**FAST), progress=False)


def test_separate_dp_trains_without_categories(splits):
    train, _, _ = splits
    m, h = fit(train, None, ModelConfig(**{**TINY, "learner": "dp", "dp_mode": "separate"}), TrainConfig(**FAST), progress=False)
    assert "val/error/average" not in h[-1] and np.isnan(h[-1]["train/error/category"])


@pytest.mark.parametrize("learner", ["ca_full", "ca_chain", "dp"])
def test_save_load_export_round_trip(learner, tmp_path):
    torch.manual_seed(0)
    model = CAPModel(ModelConfig(**{**TINY, "learner": learner})).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    imgs = np.random.default_rng(2).integers(0, 256, (7, 16, 16, 3), dtype=np.uint8)
    model.save_pretrained(tmp_path / "m")
    assert sorted(p.name for p in (tmp_path / "m").iterdir()) == ["config.json", "model.safetensors"]
    loaded = CAPModel.from_pretrained(tmp_path / "m")
    for a, b in zip(model.factors(imgs), loaded.factors(imgs)):
        assert torch.equal(a, b)
    path = export_onnx(loaded, tmp_path / "m.onnx")
    assert check_onnx(model, path, imgs, atol=1e-5) <= 1e-5
    # the check is not blind: a slightly different model's export is refused
    with torch.no_grad():
        next(p for n, p in loaded.named_parameters() if "head" in n).add_(1e-2)
    with pytest.raises(CapError, match="differs from PyTorch"):
        check_onnx(loaded, path, imgs, atol=1e-5)


def test_bad_checkpoints_raise_clear_errors(tmp_path):
    model = CAPModel(ModelConfig(**TINY))
    model.save_pretrained(tmp_path / "ok")
    with pytest.raises(CapError, match="no checkpoint folder"):
        CAPModel.from_pretrained(tmp_path / "missing")
    bad = tmp_path / "trunc"
    model.save_pretrained(bad)
    data = (bad / WEIGHTS_FILE).read_bytes()
    (bad / WEIGHTS_FILE).write_bytes(data[: len(data) // 2])
    with pytest.raises(CapError, match="corrupt or truncated"):
        CAPModel.from_pretrained(bad)
    other = tmp_path / "other"
    model.save_pretrained(other)
    meta = json.loads((other / "config.json").read_text())
    meta["model"]["embed_dim"] = 6
    (other / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CapError, match="another config"):
        CAPModel.from_pretrained(other)
    (other / "config.json").write_text("{not json")
    with pytest.raises(CapError, match="corrupt"):
        CAPModel.from_pretrained(other)


def test_a_checkpoint_with_removed_settings_loads_only_at_their_old_defaults(tmp_path):
    # a model saved before the settings were removed holds them in its config.json
    from cap_torch.models.checkpoint import REMOVED_MODEL_KEYS

    model = CAPModel(ModelConfig(**TINY)).eval()
    path = model.save_pretrained(tmp_path / "m")
    meta = json.loads((path / "config.json").read_text())
    for key, off in REMOVED_MODEL_KEYS.items():
        section, _, name = key.rpartition(".")
        (meta["model"][section] if section else meta["model"])[name] = off
    (path / "config.json").write_text(json.dumps(meta))
    imgs = torch.randint(0, 256, (3, 16, 16, 3), dtype=torch.uint8)
    loaded = CAPModel.from_pretrained(path)
    assert loaded.config == model.config
    assert all(torch.equal(a, b) for a, b in zip(loaded.factors(imgs), model.factors(imgs)))
    for key, off in REMOVED_MODEL_KEYS.items():
        section, _, name = key.rpartition(".")
        changed = json.loads(json.dumps(meta))
        table = changed["model"][section] if section else changed["model"]
        table[name] = not off if isinstance(off, bool) else "avgmax" if isinstance(off, str) else off + 1
        (path / "config.json").write_text(json.dumps(changed))
        with pytest.raises(CapError, match=rf"holds model\.{key}=.*no longer has \(only its old default {off!r} loads\)"):
            CAPModel.from_pretrained(path)


def test_training_state_is_never_unpickled(splits, tmp_path):
    train, val, _ = splits
    fit(train, val, ModelConfig(**TINY), TrainConfig(**FAST), progress=False, checkpoint_dir=tmp_path)

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    import pickle

    (tmp_path / "last" / STATE_FILE).write_bytes(pickle.dumps({"step": 1, "x": Evil()}, protocol=2))
    with pytest.raises(CapError, match="corrupt"):
        fit(train, val, ModelConfig(**TINY), TrainConfig(**FAST), progress=False, checkpoint_dir=tmp_path)


def test_eq67_68_posterior_weighted_rates_by_hand():
    y = torch.tensor([1.0, 0.0, 1.0, 1.0])
    observed = torch.tensor([True, True, True, False])
    q = torch.tensor([[0.5, 0.5, 0.0], [0.25, 0.75, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    p, p_hat, w = clipped_rate(y, observed, q, eps=0.05)
    # category 0: (0.5 + 1) / (0.5 + 0.25 + 1); category 1: 0.5 / 1.25; category 2: no weight
    np.testing.assert_allclose(p_hat, [1.5 / 1.75, 0.4, 0.5], rtol=1e-6)
    np.testing.assert_allclose(w, [1.75, 1.25, 0.0], rtol=1e-6)
    p2, _, _ = clipped_rate(torch.tensor([1.0, 1.0]), torch.tensor([True, True]), torch.tensor([[1.0], [1.0]]), eps=0.05)
    assert float(p2[0]) == pytest.approx(0.95)  # eq. 68 clips 1 to 1 - eps


def test_weighted_irls_matches_scikit_learn():
    from sklearn.linear_model import LogisticRegression

    rng = np.random.default_rng(0)
    z = rng.normal(size=(200, 3))
    y = (z @ [1.5, -2.0, 0.5] + 0.3 + rng.logistic(size=200) > 0).astype(float)
    w = rng.uniform(0.1, 1.0, size=200)
    l2 = 1e-3
    coef, bias = fit_logistic(torch.tensor(z), torch.tensor(y), torch.tensor(w), l2=l2)
    ref = LogisticRegression(C=1.0 / (l2 * w.sum()), tol=1e-10, max_iter=1000).fit(z, y, sample_weight=w)
    np.testing.assert_allclose(coef.numpy(), ref.coef_[0], atol=2e-3)
    assert float(bias) == pytest.approx(float(ref.intercept_[0]), abs=2e-3)


def test_learn_new_affordance_two_steps(trained, splits):
    model, _ = trained
    train, _, test = splits
    head = learn_new_affordance(model, train, "magnetic", eps=0.05, use_known_affordances=False)
    sel = train.affordance_mask[:, 3]
    q = model.factors(train.images[sel])[0].exp().double()  # (S, N)
    y = torch.tensor(train.affordance[sel, 3], dtype=torch.float64)
    expected = ((q * y[:, None]).sum(0) / q.sum(0)).clamp(0.05, 0.95)  # eqs. 67-68 directly
    np.testing.assert_allclose(head.p.numpy(), expected.numpy(), rtol=1e-4)
    inside = (head.p_hat > 0.05) & (head.p_hat < 0.95) & (q.sum(0).float() >= 3.0)
    assert torch.equal(head.classifier, inside)
    log_post, logits = head.factors(test.images)
    assert logits.shape == (len(test), 7, 1)
    chain = ~head.classifier
    torch.testing.assert_close(torch.sigmoid(logits[0, chain, 0]), head.p[chain])
    err = ((torch.sigmoid(logits[..., 0]) * log_post.exp()).sum(1) > 0.5).float().numpy() != test.gt_affordance[:, 3]
    constant_error = (test.gt_affordance[:, 3] != (train.gt_affordance[:, 3].mean() > 0.5)).mean()
    assert err.mean() < 0.75 * constant_error
    with pytest.raises(CapError, match="not in the frames"):
        learn_new_affordance(model, train, "sittable")


def test_continuous_affordance_regression_fits_eq87(trained, splits):
    model, _ = trained
    train, _, _ = splits
    truth = np.linspace(0.1, 0.9, 7)[train.gt_category].astype(np.float32)  # a value per category
    head = learn_continuous_affordance(model, train.images, truth, max_iter=200)
    pred = head.predict(train.images)[:, 0].numpy()
    # the tiny fixture model confuses some categories, so the fit is judged against the best
    # constant (the seed's eq. 87 with one category) rather than against zero
    assert np.sqrt(np.mean((pred - truth) ** 2)) < 0.8 * np.std(truth)
    z = model.embed(train.images[:3])
    lp, _ = model.factors(train.images[:3])
    torch.testing.assert_close(head.predict(train.images[:3]), mixture_prediction(log_post=lp, values=head.values(z)).detach())
    with pytest.raises(CapError, match=r"\[0, 1\]"):
        learn_continuous_affordance(model, train.images, truth + 2)


def test_select_by_scores_records():
    rec = {"step": 30, "train/error/average": 0.2, "val/error/average": 0.1}
    assert training.SelectBy("val").score(rec) == 0.1
    assert training.SelectBy("train").score(rec) == 0.2
    assert training.SelectBy("last").score(rec) < training.SelectBy("last").score({**rec, "step": 20})
    assert training.SelectBy("val").score({"step": 1, "train/error/average": 0.3}) == float("inf")


def test_resume_refuses_another_identity_naming_the_keys(splits, tmp_path):
    train, val, _ = splits
    ident = {"dataset": "a", "split_seed": 0}
    fit(train, val, ModelConfig(**TINY), TrainConfig(**FAST), progress=False, checkpoint_dir=tmp_path, identity=ident)
    meta = json.loads((tmp_path / "last" / "config.json").read_text())
    assert meta["identity"] == ident
    with pytest.raises(CapError, match=r"identity\.split_seed: checkpoint has 0, this run 1"):
        fit(train, val, ModelConfig(**TINY), TrainConfig(**FAST), progress=False, checkpoint_dir=tmp_path, identity={**ident, "split_seed": 1})
    # the same identity resumes a finished run without new steps
    _, hist = fit(train, val, ModelConfig(**TINY), TrainConfig(**FAST), progress=False, checkpoint_dir=tmp_path, identity=ident)
    assert hist[-1]["step"] == FAST["steps"]


def test_non_finite_loss_stops_at_once_and_keeps_the_good_checkpoint(splits, tmp_path, monkeypatch):
    train, val, _ = splits
    tcfg = TrainConfig(**FAST)
    real_forward, calls = CAPModel.forward, []

    def poisoned(self, batch, **kw):
        calls.append(1)
        loss, info = real_forward(self, batch, **kw)
        return (loss * float("nan") if len(calls) == 5 else loss), info

    monkeypatch.setattr(CAPModel, "forward", poisoned)
    with pytest.raises(CapError, match=r"diverged at step 5: the loss is nan.*kept in"):
        fit(train, val, ModelConfig(**TINY), tcfg, progress=False, checkpoint_dir=tmp_path)
    state = torch.load(tmp_path / "last" / STATE_FILE, weights_only=True)
    assert state["step"] == 4  # written at step 4, never overwritten by the diverged run
    from safetensors.torch import load_file

    weights = load_file(str(tmp_path / "last" / WEIGHTS_FILE))
    assert all(torch.isfinite(v).all() for k, v in weights.items() if not k.endswith("threshold"))  # -inf until calibrated


def test_weights_that_go_non_finite_are_never_saved(splits, tmp_path, monkeypatch):
    train, val, _ = splits
    step = torch.optim.AdamW.step

    def overflowing(self, *args, **kwargs):  # a step that overflows the weights, as a far too large lr would
        out = step(self, *args, **kwargs)
        with torch.no_grad():
            self.param_groups[0]["params"][0].fill_(float("inf"))
        return out

    monkeypatch.setattr(torch.optim.AdamW, "step", overflowing)
    with pytest.raises(CapError, match="diverged at step"):
        fit(train, val, ModelConfig(**TINY), TrainConfig(**{**FAST, "warmup_steps": 0}), progress=False, checkpoint_dir=tmp_path)
    assert not (tmp_path / "last").exists()


def test_temperatures_minimise_the_held_out_nll_against_a_grid():
    from cap_torch.models.calibration import fit_temperatures, temperature_nll

    g = torch.Generator().manual_seed(0)
    b, n, k = 400, 3, 2
    log_post = torch.log_softmax(3 * torch.randn(b, n, generator=g), 1)
    logits = 4 * torch.randn(b, n, k, generator=g)
    # outcomes drawn from a flatter model than the over-confident factors
    p = (torch.softmax(log_post / 2.5, 1).unsqueeze(-1) * torch.sigmoid(logits / 3.0)).sum(1)
    y = (torch.rand(b, k, generator=g) < p).double()
    m = torch.ones(b, k, dtype=torch.float64)
    m[:50, 1] = 0
    tc, ta = fit_temperatures(log_post, logits, y, m)
    best = min(
        (float(temperature_nll(log_post.double(), logits.double(), y, m, log_t_category=torch.tensor(a).log(),
                               log_t_affordance=torch.tensor([c, d]).log())), a, c, d)
        for a in torch.linspace(0.5, 6, 23).tolist() for c in torch.linspace(0.5, 6, 12).tolist() for d in torch.linspace(0.5, 6, 12).tolist()
    )
    fitted = float(temperature_nll(log_post.double(), logits.double(), y, m, log_t_category=torch.tensor(tc).log().double(),
                                   log_t_affordance=ta.double().log()))
    assert fitted <= best[0] + 1e-6  # no grid point beats the L-BFGS optimum
    assert tc > 1.2 and (ta > 1.2).all()  # an over-confident model is cooled
    tc1, ta1 = fit_temperatures(log_post, logits, y, m, categories=False)
    assert tc1 == 1.0


def test_calibrated_model_stores_its_temperatures_and_exports_them(splits, tmp_path):
    train, val, _ = splits
    model, _ = fit(train, val, ModelConfig(**TINY), TrainConfig(**{**FAST, "calibrate": True}), progress=False)
    assert float(model.category_temperature) != 1.0 and not torch.equal(model.affordance_temperature, torch.ones(3))
    model.save_pretrained(tmp_path / "m")
    loaded = CAPModel.from_pretrained(tmp_path / "m")
    torch.testing.assert_close(loaded.affordance_temperature, model.affordance_temperature)
    imgs = val.images[:5]
    path = export_onnx(loaded, tmp_path / "m.onnx")
    assert check_onnx(model, path, imgs, atol=1e-5) <= 1e-5


def test_training_error_on_a_fixed_subset(splits):
    train, val, _ = splits
    _, full = fit(train, val, ModelConfig(**TINY), TrainConfig(**FAST), progress=False)
    _, sub = fit(train, val, ModelConfig(**TINY), TrainConfig(**{**FAST, "train_eval_frames": 5}), progress=False)
    # the same training run (the subset changes only what is measured): same validation figures
    assert [h["val/error/average"] for h in sub] == [h["val/error/average"] for h in full]
    data = frame_tensors(train, ModelConfig(**TINY))
    used = torch.nonzero(data.mask.any(1) | (data.category >= 0)).flatten()
    pick = used[torch.randperm(len(used), generator=torch.Generator().manual_seed(0))[:5].sort().values]
    n_known = int(data.mask[pick].sum())
    for h in sub:  # an error rate over the subset's n_known labels
        assert h["train/error/average"] * n_known == pytest.approx(round(h["train/error/average"] * n_known), abs=1e-6)
    assert n_known < int(data.mask[used].sum())
