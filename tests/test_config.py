"""Presets and overrides: typos and bad values are errors that name the key."""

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
