"""Presets and overrides: typos and bad values are errors that name the key."""

import math
from dataclasses import dataclass, field
from typing import Literal

import pytest

from cap_torch.config import from_dict, load_config, parse_overrides, to_dict
from cap_torch.errors import ConfigError, run_cli


@dataclass
class Inner:
    """A nested table."""

    width: int = 8
    """Channels."""
    rates: tuple[float, ...] = (0.1, 0.2)
    """A list."""


@dataclass
class Outer:
    """A config with every supported field type."""

    name: str = "x"
    steps: int = 10
    lr: float = 1e-3
    flag: bool = False
    mode: Literal["a", "b"] = "a"
    limit: int | None = None
    inner: Inner = field(default_factory=Inner)

    def __post_init__(self):
        if self.steps < 1:
            raise ConfigError(f"steps={self.steps} must be >= 1")


@pytest.fixture
def presets(tmp_path):
    (tmp_path / "p.toml").write_text('[train]\nsteps = 3\nflag = true\n[train.inner]\nwidth = 4\n')
    return tmp_path


def test_preset_then_overrides(presets):
    cfg = load_config(Outer, "train", "p", ["--lr=0.5", "--inner.rates", "1,2,3", "--mode=b", "--limit=none"], presets)
    assert (cfg.steps, cfg.flag, cfg.lr, cfg.mode, cfg.limit) == (3, True, 0.5, "b", None)
    assert cfg.inner == Inner(width=4, rates=(1.0, 2.0, 3.0))
    assert to_dict(cfg)["inner"]["rates"] == [1.0, 2.0, 3.0]


def test_missing_section_gives_defaults(presets):
    assert load_config(Outer, "sim", "p", [], presets) == Outer()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--stpes=3"], "unknown config key 'stpes'"),
        (["--inner.widht=3"], "unknown config key 'inner.widht'"),
        (["--steps=three"], "steps='three': expected an integer"),
        (["--flag=maybe"], "flag='maybe': expected true or false"),
        (["--mode=c"], "mode='c' is not one of"),
        (["--steps=0"], "steps=0 must be >= 1"),
        (["--lr"], "has no value"),
        (["positional"], "unexpected argument 'positional'"),
    ],
)
def test_bad_overrides_name_the_key(presets, args, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        load_config(Outer, "train", "p", args, presets)


def test_missing_preset_lists_the_choices(presets):
    with pytest.raises(ConfigError, match=r"no preset 'nope'.*\['p'\]"):
        load_config(Outer, "train", "nope", [], presets)


def test_shipped_presets_parse():
    import tomllib

    from cap_torch.config import CONFIG_DIR, preset_names

    assert {"default", "smoke"} <= set(preset_names())
    for name in preset_names():
        with (CONFIG_DIR / f"{name}.toml").open("rb") as f:
            tomllib.load(f)


def test_run_cli_prints_one_line(capsys):
    def main(argv):
        from_dict(Outer, {"bogus": 1})

    assert run_cli(main, []) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: unknown config key 'bogus'")


def test_parse_overrides_nests():
    assert parse_overrides(["--a.b=1", "--c", "2"]) == {"a": {"b": "1"}, "c": "2"}


@pytest.mark.parametrize(
    "section, kw, message",
    [
        ("fit", {"lr": math.nan}, r"^fit\.lr=nan must be a finite number$"),
        ("fit", {"weight_decay": math.nan}, r"^fit\.weight_decay=nan must be a finite number$"),
        ("fit", {"steps": 0}, r"^fit\.steps=0 must be an integer >= 1$"),
        ("fit", {"ema_decay": 1.0}, r"^fit\.ema_decay=1\.0 must lie in \[0, 1\)$"),
        ("model", {"reg_covar": math.nan}, r"^model\.reg_covar=nan must be a finite number$"),
        ("model", {"embed_dim": 0}, r"^model\.embed_dim=0 must be an integer >= 1$"),
        ("model.augment", {"hue": math.nan}, r"^model\.augment\.hue=nan must be a finite number$"),
        ("train", {"split": (0.5, 0.5, math.nan)}, r"^split=nan must be a finite number$"),
        ("classic", {"eps": math.nan}, r"^classic\.eps=nan must be a finite number$"),
        ("classic", {"eps": 0.5}, r"^classic\.eps=0\.5 must lie in \(0, 0\.5\) \(e\.g\. 0\.05\)$"),
        ("experiments", {"test_fraction": math.nan}, r"^experiments\.test_fraction=nan must be a finite number$"),
        ("experiments.large", {"label_fraction": math.nan}, r"^experiments\.large\.label_fraction=nan must be a finite"),
        ("experiments.new_affordance", {"l2": -1.0}, r"^experiments\.new_affordance\.l2=-1\.0 must be >= 0$"),
        ("sim", {"carpet_fraction": math.nan}, r"^sim\.carpet_fraction=nan must be a finite number$"),
        ("nav.world", {"cell": math.nan}, r"^world\.cell=nan must be a finite number$"),
    ],
)
def test_every_section_refuses_nan_and_bad_values_naming_its_prefix(section, kw, message):
    # built directly, so only __post_init__ stands between a NaN and the run (from_dict refuses it earlier)
    from cap_torch.classic.config import ClassicConfig
    from cap_torch.experiments.config import ExperimentsConfig, LargeConfig, NewAffordanceConfig
    from cap_torch.models.config import AugmentConfig, JobConfig, ModelConfig, TrainConfig
    from cap_torch.nav.config import WorldConfig
    from cap_torch.sim.config import SimConfig

    cls = {"fit": TrainConfig, "model": ModelConfig, "model.augment": AugmentConfig, "train": JobConfig,
           "classic": ClassicConfig, "experiments": ExperimentsConfig, "experiments.large": LargeConfig,
           "experiments.new_affordance": NewAffordanceConfig, "sim": SimConfig, "nav.world": WorldConfig}[section]
    with pytest.raises(ConfigError, match=message):
        cls(**kw)


def test_shared_checks_word_counts_and_half_open_ranges():
    from cap_torch.config import check_count, check_range

    with pytest.raises(ConfigError, match=r"^fit\.steps=2\.5 must be an integer >= 1$"):
        check_count("fit", "steps", 2.5)
    with pytest.raises(ConfigError, match=r"^jobs=True must be an integer in 1\.\.64$"):
        check_count("", "jobs", True, 1, 64)
    with pytest.raises(ConfigError, match=r"^a\.b=0 must lie in \(0, 1\]$"):
        check_range("a", "b", 0, 0, 1, open_low=True)
    check_count("fit", "warmup_steps", 0, low=0)
    check_range("a", "b", 1, 0, 1, open_low=True)


@pytest.mark.parametrize("name", ["default", "smoke"])
def test_shipped_presets_build_every_section(name):
    from cap_torch.classic.config import ClassicConfig
    from cap_torch.experiments.config import ExperimentsConfig
    from cap_torch.models.config import JobConfig
    from cap_torch.nav.config import NavConfig
    from cap_torch.sim.config import SimConfig

    for cls, section in ((JobConfig, "train"), (ClassicConfig, "classic"), (ExperimentsConfig, "experiments"),
                         (SimConfig, "sim"), (NavConfig, "nav")):
        load_config(cls, section, name)


@pytest.mark.parametrize("key, value, says", [
    ("model.learner", "dp", "--learners="),
    ("model.second_view", "true", "dataset's cameras"),
    ("model.grown_affordances", "1", "growing writes it"),
    ("model.conditions", "2", "growing writes it"),
])
def test_train_refuses_the_model_keys_that_each_fit_sets_itself(key, value, says, capsys):
    """Each of these would load and change nothing (the fit overwrites it): train.py refuses it in one line."""
    import train
    from cap_torch.errors import run_cli

    rc = run_cli(train.main, ["--config", "smoke", f"--{key}={value}"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and f"train.{key}={value!r} has no effect here" in err and says in err, err
    train.parse(["--config", "smoke", "--model.embed_dim=4"])  # a key that does change the run still loads
