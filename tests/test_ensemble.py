"""The log-linear pool of several fits (cap_torch.models.ensemble): its math against a brute-force
computation, its folders, its ONNX export and its out-of-distribution margin."""

import json

import numpy as np
import pytest
import torch

from cap_torch.errors import CapError
from cap_torch.interface import FittedModel
from cap_torch.models import CAPEnsemble, CAPModel, ModelConfig, load_pretrained
from cap_torch.models.export import export_onnx, onnx_session

CFG = ModelConfig(image_size=16, channels=(4, 8), blocks_per_stage=0, embed_dim=6)


def members(n: int, cfg: ModelConfig = CFG) -> list[CAPModel]:
    out = []
    for seed in range(n):
        torch.manual_seed(seed)
        m = CAPModel(cfg).eval()
        with torch.no_grad():  # distinct, calibrated-looking members
            m.category_temperature.fill_(1.0 + 0.3 * seed)
            m.affordance_temperature.copy_(torch.linspace(0.8, 1.4, cfg.n_affordances) + 0.1 * seed)
            m.track_correlation.fill_(0.1 * (seed + 1))
        out.append(m)
    return out


def frames(n: int = 5, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, 16, 16, 3), dtype=np.uint8)


def test_pool_is_the_normalised_geometric_mean_of_posteriors_and_the_mean_of_logits():
    ms = members(3)
    ens = CAPEnsemble(ms).eval()
    with torch.no_grad():
        ens.category_temperature.fill_(1.7)
        ens.affordance_temperature.copy_(torch.linspace(0.5, 2.0, CFG.n_affordances))
    x = frames()
    lp, lg = ens.factors(x)
    # brute force, in float64 from the members' own probabilities
    posts = np.stack([m.factors(x)[0].double().exp().numpy() for m in ms])  # (M, B, N)
    geo = np.prod(posts, axis=0) ** (1 / 3)
    geo = geo ** (1 / 1.7)
    np.testing.assert_allclose(lp.exp().numpy(), geo / geo.sum(1, keepdims=True), rtol=1e-4, atol=1e-6)
    probs = np.stack([torch.sigmoid(m.factors(x)[1]).double().numpy() for m in ms])  # (M, B, N, K)
    odds = np.prod(probs / (1 - probs), axis=0) ** (1 / 3)  # the geometric mean of the odds
    logit = np.log(odds) / np.linspace(0.5, 2.0, CFG.n_affordances)
    np.testing.assert_allclose(lg.double().numpy(), logit, rtol=1e-4, atol=1e-5)
    assert ens.track_correlation.item() == pytest.approx(0.2)  # the members' mean until calibrated
    prior = np.stack([m.prior for m in ms])
    np.testing.assert_allclose(ens.prior, np.prod(prior, 0) ** (1 / 3) / (np.prod(prior, 0) ** (1 / 3)).sum(), rtol=1e-6)


def test_a_pool_of_copies_predicts_what_the_member_predicts():
    m = members(1)[0]
    ens = CAPEnsemble([m, m, m]).eval()
    x = frames()
    for a, b in zip(ens.factors(x), m.factors(x)):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ens.log_p_z(x), m.log_p_z(x))


def test_chain_probability_is_the_members_chain_logits_averaged_over_the_pools_temperature():
    chain = ModelConfig(image_size=16, channels=(4, 8), blocks_per_stage=0, embed_dim=6, learner="ca_chain")
    ms = members(3, chain)
    with torch.no_grad():
        for seed, m in enumerate(ms):  # chain constants of their own, far from the initial ones
            m.heads.logit.copy_(torch.randn(m.heads.logit.shape, generator=torch.Generator().manual_seed(seed)) * 2)
    ens = CAPEnsemble(ms).eval()
    t = torch.linspace(0.5, 2.0, chain.n_affordances)
    with torch.no_grad():
        ens.affordance_temperature.copy_(t)
    # by hand, in float64: each member's P(a | c) back to its logit, averaged, over T_k
    logit = np.mean([np.log(m.chain_probability / (1 - m.chain_probability)) for m in ms], axis=0) / t.double().numpy()
    want = 1 / (1 + np.exp(-logit))  # (N, K)
    assert ens.chain_probability.shape == (chain.n_categories, chain.n_affordances)
    assert ens.chain_probability.dtype == np.float64
    np.testing.assert_allclose(ens.chain_probability, want, rtol=1e-5, atol=1e-6)
    assert np.ptp(want) > 0.5  # the members' constants differ, so averaging is tested
    # the same numbers the pooled factors of any frame carry (the chain does not look at it)
    np.testing.assert_allclose(torch.sigmoid(ens.factors(frames(2))[1]).double().numpy(), np.stack([want] * 2), rtol=1e-5, atol=1e-6)
    assert CAPEnsemble(members(2)).chain_probability is None  # CA-full
    assert isinstance(ens, FittedModel)  # the whole fitted-model interface, as a single model's


def test_members_of_other_settings_are_refused():
    a = members(1)[0]
    b = CAPModel(ModelConfig(image_size=16, channels=(4, 8), blocks_per_stage=0, embed_dim=7))
    with pytest.raises(CapError, match=r"member 1 differs from member 0 in \['embed_dim'\]"):
        CAPEnsemble([a, b])
    with pytest.raises(CapError, match="at least one"):
        CAPEnsemble([])


def test_out_of_distribution_is_the_mean_margin_to_each_members_threshold():
    ms = members(2)
    x = frames(8)
    scores = [m.log_p_z(x) for m in ms]
    with torch.no_grad():
        for m, s in zip(ms, scores):
            m.ood_threshold.fill_(float(s.median()))  # no feature density: the log p(z) flag
    ens = CAPEnsemble(ms)
    margin = torch.stack([s - float(s.median()) for s in scores]).mean(0)
    torch.testing.assert_close(ens.ood_margin(x), margin)
    assert torch.equal(ens.out_of_distribution(x), margin < 0)
    assert 0 < int(ens.out_of_distribution(x).sum()) < len(x)


def test_folder_round_trip_and_loader(tmp_path):
    ens = CAPEnsemble(members(2)).eval()
    with torch.no_grad():
        ens.category_temperature.fill_(1.3)
        ens.track_correlation.fill_(0.35)
    path = ens.save_pretrained(tmp_path / "pool", extra={"note": "kept"})
    meta = json.loads((path / "ensemble.json").read_text())
    assert meta["members"] == ["member0", "member1"] and meta["note"] == "kept"
    for name in meta["members"]:  # every member is an ordinary model folder
        assert isinstance(load_pretrained(path / name), CAPModel)
    loaded = load_pretrained(path)
    assert isinstance(loaded, CAPEnsemble) and float(loaded.track_correlation) == pytest.approx(0.35)
    x = frames()
    for a, b in zip(loaded.factors(x), ens.factors(x)):
        torch.testing.assert_close(a, b)
    with pytest.raises(CapError, match="holds an ensemble of models; load it with cap_torch.models.load_pretrained"):
        CAPModel.from_pretrained(path)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no work folder left


@pytest.mark.parametrize("edit, message", [
    (lambda m: m.update(members=[]), "'members' must list"),
    (lambda m: m.update(members=["../elsewhere"]), "'members' must list"),
    (lambda m: m.update(format="other"), "is not a cap_torch.CAPEnsemble file"),
    (lambda m: m.update(format_version=99), "format_version=99"),
    (lambda m: m.pop("track_correlation"), "malformed"),
])
def test_damaged_ensemble_files_end_in_one_line(tmp_path, edit, message):
    path = CAPEnsemble(members(2)).save_pretrained(tmp_path / "pool")
    meta = json.loads((path / "ensemble.json").read_text())
    edit(meta)
    (path / "ensemble.json").write_text(json.dumps(meta))
    with pytest.raises(CapError, match=message):
        load_pretrained(path)
    (path / "ensemble.json").write_text("{not json")
    with pytest.raises(CapError, match="is corrupt"):
        load_pretrained(path)


def test_onnx_export_of_the_pool_matches_pytorch(tmp_path):
    ens = CAPEnsemble(members(3)).eval()
    with torch.no_grad():
        ens.affordance_temperature.fill_(1.5)
    path = export_onnx(ens, tmp_path / "pool.onnx")  # checked inside; compare here too
    x = frames(4, seed=3)
    lp_o, lg_o = onnx_session(path).run(None, {"images": x})
    lp_t, lg_t = ens.factors(x)
    np.testing.assert_allclose(lg_o, lg_t.numpy(), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.exp(lp_o), lp_t.exp().numpy(), atol=1e-5)


def test_calibration_fits_the_pools_own_temperatures_and_keeps_the_members():
    from cap_torch.models.calibration import CORRELATIONS, fit_temperatures, track_nll
    from cap_torch.models.ensemble import calibrate
    from cap_torch.models.frames import FrameTensors

    ms = members(2)
    before = [m.affordance_temperature.clone() for m in ms]
    ens = CAPEnsemble(ms).eval()
    x = torch.as_tensor(frames(40, seed=5))
    lp, lg = ens.factors(x)  # the raw pool (temperatures 1)
    y = (torch.rand(40, CFG.n_affordances, generator=torch.Generator().manual_seed(0)) < 0.3).float()
    mask = torch.ones_like(y, dtype=torch.bool)
    zeros = torch.zeros(40, dtype=torch.long)
    data = FrameTensors(images=x, affordance=y, mask=mask, category=zeros, gt_affordance=y, gt_mask=mask, gt_category=zeros,
                        track=torch.arange(40) // 5)
    calibrate(ens, data, batch_size=16)
    tc, ta = fit_temperatures(lp, lg, y, mask.float())  # the reference: the same fit on the pooled factors
    assert float(ens.category_temperature) == pytest.approx(tc, rel=1e-4)
    torch.testing.assert_close(ens.affordance_temperature, ta, rtol=1e-4, atol=1e-5)
    assert not torch.allclose(ta, torch.ones_like(ta))
    lp2, lg2 = ens.factors(x)
    prior = ens.category_head.log_prior().detach()
    nll = [track_nll(lp2, lg2, data.track, y, mask, log_prior=prior, correlation=r) for r in CORRELATIONS]
    assert float(ens.track_correlation) == CORRELATIONS[int(np.argmin(nll))]
    for m, t in zip(ms, before):
        assert torch.equal(m.affordance_temperature, t)
