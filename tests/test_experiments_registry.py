"""Adding a learner: one module implementing the Pipeline protocol plus one registry line."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_experiments_report import dataset  # noqa: F401  (a small recorded dataset)

from cap_torch.errors import ConfigError, run_cli
from cap_torch.experiments import learners as L
from cap_torch.experiments.__main__ import main
from cap_torch.experiments.config import ExperimentsConfig
from cap_torch.experiments.fitted import Fitted, Spec, targets
from cap_torch.interface import FittedModel


class BaseRate:
    """DP that predicts each affordance's training frequency for every frame."""

    def __init__(self, affordances, rate: np.ndarray) -> None:
        self.affordances, self.n_categories, self.prior, self.chain_probability = affordances, 1, None, None
        self.logit = np.log(rate) - np.log1p(-rate)  # (K,)

    def factors(self, images):
        return np.zeros((len(images), 1)), np.broadcast_to(self.logit, (len(images), 1, len(self.logit)))


class ToyPipeline:
    scratch, probe_base = "base_rate", None

    def names(self, cfg):
        return ("base_rate",)

    def label(self, name):
        return f"toy-{name}"

    def family(self, name):
        return "dp"

    def settings(self, cfg):
        return {}

    def starts_from(self, name):
        return None

    def new_affordance_base(self, cfg):
        return "base_rate"

    def scratch_draws(self, cfg):
        return None

    def fit(self, spec, train, affordances, cfg, *, seed, feature_cache, init, features, steps):
        y, mask = targets(train, affordances)
        rate = np.clip((y * mask).sum(0) / np.maximum(mask.sum(0), 1), 0.01, 0.99)
        return Fitted(spec, BaseRate(affordances, rate), inputs=lambda fr: fr.images,
                      appearance_fn=lambda fr: fr.images.reshape(len(fr), -1)[:, :4] / 255.0, objective="CLL", fixed=None)


@pytest.fixture
def toy(monkeypatch):
    monkeypatch.setitem(L.PIPELINES, "toy", ToyPipeline())
    yield
    assert "toy" in L.PIPELINES


@pytest.mark.slow
def test_a_registered_learner_runs_through_the_quick_protocols(toy, dataset, tmp_path, capsys):  # noqa: F811
    out = tmp_path / "toy"
    argv = ["run", "--quick", "--config", "smoke", "--dataset", str(dataset), "--out", str(out),
            "--progress=false", "--pipelines=toy", "--protocol", "large,small"]
    assert run_cli(main, argv) == 0
    assert "(2 units computed, 0 from cache" in capsys.readouterr().out
    md = (out / "report.md").read_text()
    assert "| toy-base_rate |" in md
    units = [json.loads(p.read_text()) for p in (out / "cache").glob("*.json")]
    assert sorted(u["protocol"] for u in units) == ["large", "small"]
    assert all(u["pipeline"] == "toy" and u["family"] == "dp" for u in units)
    assert run_cli(main, argv) == 0
    assert "(0 units computed, 2 from cache" in capsys.readouterr().out


def test_the_builtin_models_implement_the_interface():
    from cap_torch.classic import ClassicCA
    from cap_torch.models import CAPModel

    for cls in (ClassicCA, CAPModel):
        for name in ("factors", "affordances", "n_categories", "prior", "chain_probability"):
            assert hasattr(cls, name), (cls, name)
    assert isinstance(BaseRate(("a",), np.array([0.5])), FittedModel)


def test_an_unregistered_pipeline_is_a_config_error():
    with pytest.raises(ConfigError, match="pipelines"):
        ExperimentsConfig(pipelines=("toy",))
    assert Spec("classic", "C3").label == "C3" and L.starts_from(Spec("classic", "C3")) == Spec("classic", "C1")


@pytest.mark.slow
def test_the_feature_cache_never_serves_another_arrays_extractor():
    """A session's feature cache is keyed by the training array's id. An id is unique only among
    live objects: a later seed's training set could take a freed one's id and be served its PCA
    (the cause of a serial run differing from the worker processes). A stale entry under the same
    id is ignored, and the fit equals one made without any cache."""
    from cap_torch import schema
    from cap_torch.models.synthetic import synthetic_frames

    cfg = ExperimentsConfig(pipelines=("classic",))
    aff = ("traversable", "movable")
    train = synthetic_frames(objects_per_category=3, frames_per_object=3, image_size=16, measured=schema.AFFORDANCES, seed=2)
    other = synthetic_frames(objects_per_category=3, frames_per_object=3, image_size=16, measured=schema.AFFORDANCES, seed=5)
    spec = Spec("classic", "DP")
    stale = L.fit(spec, other, aff, cfg, seed=0, feature_cache={}).inputs
    fresh = L.fit(spec, train, aff, cfg, seed=0)
    cache = {(id(train.images), "features"): (other.images, stale)}  # what a reused id looked like
    fit = L.fit(spec, train, aff, cfg, seed=0, feature_cache=cache)
    assert fit.inputs is not stale
    np.testing.assert_array_equal(fit.inputs(train), fresh.inputs(train))
    assert not np.allclose(stale(train), fresh.inputs(train))  # the stale extractor would have mattered
    # the entry made keeps the array alive, and the next fit on it reuses the extractor
    assert cache[(id(train.images), "features")] == (train.images, fit.inputs)
    assert L.fit(spec, train, aff, cfg, seed=0, feature_cache=cache).inputs is fit.inputs


@pytest.mark.parametrize("key", ["fit.checkpoint_every=50", "fit.calibrate=true"])
def test_experiments_refuse_the_fit_keys_they_never_read(key):
    """The protocols fit without checkpoints or a validation split: these keys would load and change nothing."""
    from cap_torch.errors import ConfigError
    from cap_torch.experiments.__main__ import build_config

    with pytest.raises(ConfigError, match=f"experiments.{key.split('=')[0]}=.* has no effect here"):
        build_config("default", [f"--{key}"], quick=False, dataset=None)
    assert build_config("default", ["--fit.steps=7"], quick=False, dataset=None).fit.steps == 7


def test_experiments_refuse_selecting_by_a_validation_split_they_do_not_have():
    from cap_torch.errors import ConfigError
    from cap_torch.experiments.__main__ import build_config

    with pytest.raises(ConfigError, match="experiments.fit.select_by='val'.*set it to 'train'"):
        build_config("default", ["--fit.select_by=val"], quick=False, dataset=None)
    assert build_config("default", ["--fit.select_by=last"], quick=False, dataset=None).fit.select_by == "last"
    assert build_config("smoke", [], quick=True, dataset=None).fit.select_by == "train"
