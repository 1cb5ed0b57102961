"""Protocol sampling (sections 6.3-6.7), new-affordance learners and the truth references."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from cap_torch import schema
from cap_torch.errors import CapError, ConfigError
from cap_torch.experiments import learners as L
from cap_torch.experiments import protocols as P
from cap_torch.experiments import references as R
from cap_torch.experiments.config import ExperimentsConfig
from cap_torch.interface import FittedModel
from cap_torch.models.synthetic import synthetic_frames

BASE = schema.BASE_AFFORDANCES


@pytest.fixture(scope="module")
def frames():
    # every affordance measured, so the protocols decide what survives
    return synthetic_frames(objects_per_category=6, frames_per_object=12, image_size=16,
                            measured=schema.AFFORDANCES, seed=3)


@pytest.fixture(scope="module")
def split(frames):
    return P.object_split(frames, 0.3, seed=0)


def test_object_split_is_disjoint_and_keeps_rows(frames, split):
    pool, test = split
    assert not set(pool.object_id) & set(test.object_id)
    assert len(pool) + len(test) == len(frames)
    np.testing.assert_array_equal(frames.object_id[P.rows(test)], test.object_id)
    # every category is on both sides
    assert set(pool.gt_category) == set(test.gt_category) == set(range(7))


def test_large_protocol(split):
    pool, test = split
    task = P.large(pool, test, affordances=BASE, per_category=20, label_fraction=0.5, seed=1)
    tr = task.train
    np.testing.assert_array_equal(np.bincount(tr.gt_category, minlength=7), [20] * 7)
    cols = P.columns(tr, BASE)
    assert tr.affordance_mask[:, cols].all()
    assert not np.delete(tr.affordance_mask, cols, axis=1).any()  # new affordances hidden
    assert (tr.affordance[~tr.affordance_mask] == schema.UNKNOWN_AFFORDANCE).all()
    per_cat = [(tr.category[tr.gt_category == c] >= 0).sum() for c in range(7)]
    assert per_cat == [10] * 7
    labelled = tr.category >= 0
    np.testing.assert_array_equal(tr.category[labelled], tr.gt_category[labelled])
    # rows point back at the pool's source rows
    assert len(set(task.train_index)) == 140
    assert task.test is test


def test_small_protocol_gives_one_outcome_each(split):
    pool, test = split
    task = P.small(pool, test, affordances=BASE, per_category=6, label_fraction=0.5, seed=2)
    tr = task.train
    assert len(tr) == 42
    assert (tr.affordance_mask.sum(1) == 1).all()
    counts = tr.affordance_mask[:, P.columns(tr, BASE)].sum(0)
    assert counts.sum() == 42 and counts.max() - counts.min() <= 1  # a third each
    assert (tr.category >= 0).sum() == 21


def test_protocol_shortfall_is_noted(split):
    pool, test = split
    task = P.large(pool, test, affordances=BASE, per_category=10_000, label_fraction=0.5, seed=0)
    assert len(task.train) == len(pool)
    assert any("asked" in n for n in task.notes)


def test_unbalanced_keeps_few_rare_labels(split):
    pool, test = split
    task = P.unbalanced(pool, test, affordances=BASE, rare="supportive", rare_labels=5, per_category=10,
                        label_fraction=0.5, seed=0)
    m = task.train.affordance_mask
    assert m[:, schema.AFFORDANCES.index("supportive")].sum() == 5
    assert m[:, schema.AFFORDANCES.index("traversable")].all()


def test_new_affordance_draws(split):
    pool, test = split
    d = P.new_affordance_draws(pool, test, affordances=schema.NEW_AFFORDANCES, sizes=(5, 10, 10_000), draws=3, seed=0)
    assert len(d.sets) == 3 * 2 * 3
    assert any("10000" in n for n in d.notes)
    for (name, size, _), idx in d.sets.items():
        assert len(set(idx)) == size
        sub = d.pool.subset(idx)
        assert sub.affordance_mask[:, schema.AFFORDANCES.index(name)].all()
        assert not sub.affordance_mask[:, : len(BASE)].any()  # base outcomes hidden
        assert not set(sub.object_id) & set(test.object_id)
    # independent draws differ
    assert not np.array_equal(d.sets[("magnetic", 5, 0)], d.sets[("magnetic", 5, 1)])
    again = P.new_affordance_draws(pool, test, affordances=schema.NEW_AFFORDANCES, sizes=(5, 10), draws=3, seed=0)
    np.testing.assert_array_equal(again.sets[("lockable", 10, 2)], d.sets[("lockable", 10, 2)])


def test_unknown_affordance_is_a_cap_error(split):
    pool, test = split
    with pytest.raises(CapError, match="no affordance"):
        P.large(pool, test, affordances=("slippery",), per_category=2, label_fraction=0.5, seed=0)


def test_chain_probability_eq67_hand_case():
    q = np.array([[1.0, 0.0], [0.5, 0.5], [0.0, 1.0]])
    y = np.array([1.0, 0.0, 0.0])
    # c0: 1 / 1.5; c1: 0 / 1.5 -> clamped to eps (eq. 68)
    np.testing.assert_allclose(L.chain_probability(q=q, y=y, eps=0.05), [2 / 3, 0.05])
    np.testing.assert_allclose(L.chain_probability(q=np.array([[1.0, 0.0]]), y=np.array([1.0]), eps=0.1), [0.9, 0.5])


def _fake_base(frames, n=3, d=2, seed=0):
    """A frozen categorization with fixed posteriors and features, as a Fitted."""
    rng = np.random.default_rng(seed)
    post = rng.dirichlet(np.ones(n), size=len(frames))
    feats = rng.normal(size=(len(frames), d))
    by_row = {int(r): i for i, r in enumerate(P.rows(frames))}

    def pick(fr):
        return np.array([by_row[int(r)] for r in P.rows(fr)])

    class Frozen:  # a cap_torch.interface.FittedModel whose inputs are row indices
        affordances, n_categories, prior, chain_probability = BASE, n, None, None

        def factors(self, idx):
            return np.log(post[idx]), np.zeros((len(idx), n, 3))

    assert isinstance(Frozen(), FittedModel)
    return L.Fitted(L.Spec("classic", "F3"), Frozen(), inputs=pick, appearance_fn=lambda fr: feats[pick(fr)],
                    objective="CLL", fixed=True), post, feats


def test_new_affordance_learners_match_references(split):
    pool, _ = split
    d = P.new_affordance_draws(pool, pool, affordances=("flammable",), sizes=(60,), draws=1, seed=0)
    train = d.pool.subset(d.sets[("flammable", 60, 0)])
    base, post, feats = _fake_base(d.pool)
    rows = np.flatnonzero(np.isin(P.rows(d.pool), P.rows(train)))
    y = train.affordance[:, schema.AFFORDANCES.index("flammable")]
    chain = L.new_affordance_model("ca_chain", base, train, "flammable", eps=0.05, l2=1.0)
    q = post[rows]
    expected = np.clip((q * y[:, None]).sum(0) / q.sum(0), 0.05, 0.95)
    np.testing.assert_allclose(chain.chain, expected)
    lp, lg = chain.factors(train)
    assert lg.shape == (60, 3, 1)
    np.testing.assert_allclose(np.exp(lp), q)
    # probe and CA-full against scikit-learn's weighted logistic regression (l2 = 1 / C)
    from sklearn.linear_model import LogisticRegression

    x = (feats[rows] - feats[rows].mean(0)) / (feats[rows].std(0) + 1e-6)
    probe = L.new_affordance_model("probe", base, train, "flammable", eps=0.05, l2=0.5)
    ref = LogisticRegression(C=2.0, tol=1e-10, max_iter=1000).fit(x, y)
    np.testing.assert_allclose(probe.coef[0, :-1], ref.coef_[0], atol=2e-3)
    full = L.new_affordance_model("ca_full", base, train, "flammable", eps=0.05, l2=0.5)
    for c in range(3):
        ref = LogisticRegression(C=2.0, tol=1e-10, max_iter=1000).fit(x, y, sample_weight=q[:, c])
        np.testing.assert_allclose(full.coef[c, :-1], ref.coef_[0], atol=2e-3)


def test_label_noise_and_oracle_hand_cases(frames):
    noisy = replace(frames, affordance=frames.affordance.copy())
    col = schema.AFFORDANCES.index("movable")
    flip = np.flatnonzero(noisy.affordance_mask[:, col])[:9]
    noisy.affordance[flip, col] = 1 - noisy.affordance[flip, col]
    ln = R.label_noise(noisy)
    assert ln["affordance"][col] == pytest.approx(9 / noisy.affordance_mask[:, col].sum())
    assert ln["affordance"][0] == 0.0
    assert ln["overall"] == pytest.approx(9 / noisy.affordance_mask.sum())
    # oracle: chairs and boxes are mixed on "movable"; every other base affordance is set by the category
    pool, test = P.object_split(frames, 0.3, seed=0)
    o = R.oracle(pool, test, BASE)
    assert o["affordance"][0] == 0.0 and o["affordance"][2] == 0.0
    mixed = np.isin(test.gt_category, [0, 2])
    assert o["affordance"][1] <= mixed.mean() + 1e-12
    assert o["chain_error"] <= o["bound"]


def test_true_categorization_utilities_prefer_seven_categories(frames):
    t = R.true_categorization(frames, schema.AFFORDANCES)
    assert t["7 categories"]["model"] > t["furniture / other"]["model"]
    assert t["7 categories"]["gluck"] >= 0 and t["furniture / other"]["gluck"] >= 0


@pytest.mark.parametrize(
    "kw,match",
    [
        ({"seeds": ()}, "seeds"),
        ({"test_fraction": 1.0}, "test_fraction"),
        ({"algorithms": ("C9",)}, "algorithms"),
        ({"base_affordances": ("magnetic",)}, "both base and new"),
        ({"new_affordance_base": "DP"}, "new_affordance_base"),
    ],
)
def test_config_validation_names_the_value(kw, match):
    with pytest.raises(ConfigError, match=match):
        ExperimentsConfig(**kw)


@pytest.mark.parametrize(
    "table,name,value",
    [("classic", "algorithms", ["C1"]), ("classic", "affordances", ["movable"]), ("classic", "test_fraction", 0.5),
     ("classic", "split_seed", 3), ("model", "learner", "dp"), ("model", "dp_mode", "separate"),
     ("model", "affordances", ["movable"]), ("model", "image_size", 32)],
)
def test_keys_every_run_sets_itself_are_refused_naming_the_key(table, name, value):
    from cap_torch.config import from_dict, to_dict

    with pytest.raises(ConfigError, match=rf"^experiments\.{table}\.{name}=.* is not read: every run sets it from "):
        from_dict(ExperimentsConfig, {table: {name: value}})
    from_dict(ExperimentsConfig, {table: {name: to_dict(ExperimentsConfig())[table][name]}})  # the default is accepted


def test_quickened_shrinks_every_protocol():
    q = ExperimentsConfig().quickened()
    assert q.seeds == (0,) and q.large.per_category <= 12 and q.new_affordance.draws <= 2
    assert max(q.new_affordance.sizes) <= 20 and q.fit.steps <= 10


def test_ca_full_new_affordance_is_the_classic_library(split):
    """The experiments' CA-full and CA-chain give the classic library's own new-affordance answer."""
    from cap_torch.classic import FeatureExtractor
    from cap_torch.classic.algorithms import new_affordance_classifiers

    pool, test = split
    cfg = ExperimentsConfig().quickened()
    cfg = replace(cfg, classic=replace(cfg.classic, n_restarts=1, max_iter=5))
    base = L.fit(L.Spec("classic", "F3"), pool, BASE, cfg, seed=0)
    assert base.model.__class__.__name__ == "ClassicCA" and isinstance(base.model, FittedModel)
    d = P.new_affordance_draws(pool, test, affordances=("flammable",), sizes=(40,), draws=1, seed=1)
    train = d.pool.subset(d.sets[("flammable", 40, 0)])
    col = schema.AFFORDANCES.index("flammable")
    y = train.affordance[:, col].astype(np.float64)
    # the library, called directly on the base's features
    fx = FeatureExtractor(L.classic_config(cfg, BASE, 0)).fit(pool.images)
    x_train, x_test = fx.transform(train.images), fx.transform(test.images)
    lib = base.model.learn_new_affordance(x_train, y, eps=0.05)
    lp_ref, lg_ref = lib.factors(x_test)
    full = L.new_affordance_model("ca_full", base, train, "flammable", eps=0.05, l2=123.0)
    lp, lg = full.factors(test)
    assert lg.shape == (len(test), base.model.cfg.n_categories, 1)
    np.testing.assert_allclose(lp, lp_ref, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(lg, lg_ref, rtol=1e-10, atol=1e-10)
    # l2 is the library's own, not the experiments' argument: 123 would shrink the weights to ~0
    q = np.exp(base.factors(train)[0])  # (F, N)
    p_hat, need, coef = new_affordance_classifiers(x_train, q, y[:, None], np.ones((len(y), 1), bool), 0.05,
                                                   base.model.cfg)
    assert need.any()
    np.testing.assert_allclose(full.coef, coef[:, 0], rtol=1e-10, atol=1e-10)
    # CA-chain: eqs. 67-68 by hand on the same posteriors
    chain = L.new_affordance_model("ca_chain", base, train, "flammable", eps=0.05, l2=1.0)
    expected = np.clip((q * y[:, None]).sum(0) / q.sum(0), 0.05, 0.95)
    np.testing.assert_allclose(chain.chain, expected, rtol=1e-6)
    np.testing.assert_allclose(chain.chain, np.clip(p_hat[:, 0], 0.05, 0.95), rtol=1e-6)
