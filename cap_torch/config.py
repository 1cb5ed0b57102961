"""Named presets plus ``--key=value`` overrides, parsed into validated dataclasses.

A preset is ``configs/NAME.toml``. Each entry point reads its own table of it (``[sim]``,
``[train]``, ``[classic]``, ``[experiments]``); a missing table means that entry point's defaults.
Overrides address dataclass fields by name, nested ones with dots (``--model.embed_dim=32``);
``-`` and ``_`` are interchangeable. Unknown keys and values of the wrong type raise
:class:`~cap_torch.errors.ConfigError` naming the key, and so do two checks every dataclass
gets for free: a ``float`` setting must be a finite number (``nan`` and ``inf`` are refused),
and an integer setting named ``seed``, ``*_seed`` or ``seeds`` must lie in ``0..2**32 - 1``.
Range checks live in each dataclass's ``__post_init__``; :func:`check_positive`,
:func:`check_range`, :func:`check_count` and :func:`check_finite` word them the same way
everywhere, with the section's prefix (``fit.lr=-1.0 must be > 0``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import tomllib
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from cap_torch.errors import ConfigError, not_regular

T = TypeVar("T")

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


def preset_names(config_dir: Path = CONFIG_DIR) -> list[str]:
    """Names of the presets in ``config_dir``."""
    return sorted(p.stem for p in config_dir.glob("*.toml"))


def load_preset(name: str, section: str, config_dir: Path = CONFIG_DIR) -> dict[str, Any]:
    """Table ``section`` of preset ``name`` (a name in ``configs/`` or a path to a ``.toml``)."""
    path = Path(name)
    if path.suffix != ".toml":
        path = config_dir / f"{name}.toml"
    if (kind := not_regular(path)) is not None:  # never opened: a FIFO would block the read
        raise ConfigError(f"preset {path} is {kind}, not a regular file; pass a .toml file or one of {preset_names(config_dir)}")
    if not path.is_file():
        raise ConfigError(
            f"no preset {name!r} (looked for {path}); choose one of {preset_names(config_dir)} "
            "or pass a path to a .toml file"
        )
    try:
        with path.open("rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"preset {path} is not valid TOML: {exc}") from None
    table = data.get(section, {})
    if not isinstance(table, dict):
        raise ConfigError(f"preset {path}: [{section}] must be a table, got {table!r}")
    return table


#: Seeds go to NumPy's and torch's generators, which take ``0..2**32 - 1`` everywhere.
MAX_SEED = 2**32 - 1


def _label(section: str, name: str) -> str:
    return f"{section}.{name}" if section else name


def check_finite(section: str, name: str, value: float) -> None:
    """Raise a :class:`ConfigError` naming ``section.name`` unless ``value`` is a finite number."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{_label(section, name)}={value!r} must be a finite number")


def check_positive(section: str, name: str, value: float, *, allow_zero: bool = False) -> None:
    """Raise a :class:`ConfigError` unless ``value`` is a finite number > 0 (>= 0 with ``allow_zero``)."""
    check_finite(section, name, value)
    if value < 0 or (value == 0 and not allow_zero):
        raise ConfigError(f"{_label(section, name)}={value!r} must be {'>= 0' if allow_zero else '> 0'}")


def check_range(section: str, name: str, value: float, low: float, high: float, unit: str = "", *,
                open_low: bool = False, open_high: bool = False) -> None:
    """Raise a :class:`ConfigError` unless ``low <= value <= high`` (and finite); ``open_low`` /
    ``open_high`` leave that end out, and the message then writes the interval as ``[0, 1)``.
    ``unit`` follows the range in the message (``m/s``, or a note such as ``(0 = off)``)."""
    check_finite(section, name, value)
    if not ((value > low if open_low else value >= low) and (value < high if open_high else value <= high)):
        span = f"{'(' if open_low else '['}{low}, {high}{')' if open_high else ']'}" if open_low or open_high else f"{low}..{high}"
        raise ConfigError(f"{_label(section, name)}={value!r} must lie in {span}{' ' + unit if unit else ''}")


def check_count(section: str, name: str, value: int, low: int = 1, high: int | None = None, unit: str = "") -> None:
    """Raise a :class:`ConfigError` unless ``value`` is an integer (not a bool) in ``low..high``
    (``high=None``: no upper bound)."""
    whole = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if not whole or value < low or (high is not None and value > high):
        if high is None:
            need = f"must be an integer >= {low}"
        else:
            need = f"must lie in {low}..{high}" if whole else f"must be an integer in {low}..{high}"
        raise ConfigError(f"{_label(section, name)}={value!r} {need}{' ' + unit if unit else ''}")


def _is_seed(key: str) -> bool:
    last = key.rsplit(".", 1)[-1].replace("-", "_")
    return last in ("seed", "seeds") or last.endswith("_seed")


def _field_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if f.init}


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Convert ``value`` (a TOML value or a command-line string) to annotation ``tp``."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return _to_union(value, typing.get_args(tp), key)
    if origin is typing.Literal:
        return _to_literal(value, typing.get_args(tp), key)
    if origin in (tuple, list):
        return _to_sequence(value, origin, typing.get_args(tp), key)
    if origin in (dict, Mapping) or tp is dict:
        return _to_table(value, key)
    if tp is Any:
        return value
    for scalar, convert in _SCALARS:
        if tp is scalar:
            return convert(value, key)
    raise ConfigError(f"{key}: unsupported config type {tp!r}")


def _to_union(value: Any, args: tuple, key: str) -> Any:
    """The first member of ``args`` that takes ``value`` (``none``/``null`` for an optional one)."""
    if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
        if type(None) in args:
            return None
    errors = []
    for arg in args:
        if arg is type(None):
            continue
        try:
            return _coerce(value, arg, key)
        except ConfigError as exc:
            errors.append(str(exc))
    raise ConfigError(errors[0] if errors else f"{key}: cannot be {value!r}")


def _to_literal(value: Any, choices: tuple, key: str) -> Any:
    for choice in choices:
        if value == choice or (isinstance(value, str) and str(choice) == value):
            return choice
    raise ConfigError(f"{key}={value!r} is not one of {list(choices)}")


def _to_sequence(value: Any, origin: type, args: tuple, key: str) -> tuple | list:
    """A list or tuple (comma-separated on the command line), each item converted."""
    if isinstance(value, str):
        value = [v for v in (s.strip() for s in value.split(",")) if v] if value.strip() else []
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{key}={value!r}: expected a list (comma-separated on the command line)")
    if origin is tuple and args and args[-1] is not Ellipsis:
        if len(value) != len(args):
            raise ConfigError(f"{key}={value!r}: expected {len(args)} values")
        items = [_coerce(v, a, key) for v, a in zip(value, args)]
    else:
        item_tp = args[0] if args else Any
        items = [_coerce(v, item_tp, key) for v in value]
    return tuple(items) if origin is tuple else items


def _to_table(value: Any, key: str) -> dict:
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except json.JSONDecodeError:
            raise ConfigError(f"{key}={value!r}: expected a JSON object") from None
    if not isinstance(value, dict):
        raise ConfigError(f"{key}={value!r}: expected a table")
    return dict(value)


def _to_bool(value: Any, key: str) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.lower() in ("true", "1", "yes", "on"):
        return True
    if isinstance(value, str) and value.lower() in ("false", "0", "no", "off"):
        return False
    raise ConfigError(f"{key}={value!r}: expected true or false")


def _to_int(value: Any, key: str) -> int:
    """An integer; a seed (``seed``, ``seeds``, ``*_seed``) must also lie in 0..MAX_SEED."""
    if isinstance(value, bool):
        raise ConfigError(f"{key}={value!r}: expected an integer")
    if isinstance(value, int):
        number = value
    else:
        try:
            number = int(str(value))
        except ValueError:
            raise ConfigError(f"{key}={value!r}: expected an integer") from None
    if _is_seed(key) and not 0 <= number <= MAX_SEED:
        raise ConfigError(f"{key}={number}: a seed must lie in 0..{MAX_SEED}")
    return number


def _to_float(value: Any, key: str) -> float:
    if isinstance(value, bool):
        raise ConfigError(f"{key}={value!r}: expected a number")
    try:
        number = float(value)
    except (TypeError, ValueError, OverflowError):
        raise ConfigError(f"{key}={value!r}: expected a number") from None
    if not math.isfinite(number):
        raise ConfigError(f"{key}={value!r}: expected a finite number (nan and inf are not settings)")
    return number


def _to_str(value: Any, key: str) -> str:
    if not isinstance(value, str):
        raise ConfigError(f"{key}={value!r}: expected a string")
    return value


def _to_path(value: Any, key: str) -> Path:
    if not isinstance(value, (str, Path)):
        raise ConfigError(f"{key}={value!r}: expected a path")
    return Path(value)


#: The scalar annotations a config field may have, and their converters.
_SCALARS = ((bool, _to_bool), (int, _to_int), (float, _to_float), (str, _to_str), (Path, _to_path))


def from_dict(cls: type[T], data: Mapping[str, Any], prefix: str = "") -> T:
    """Build dataclass ``cls`` from a (nested) mapping, rejecting unknown keys."""
    types_ = _field_types(cls)
    kwargs: dict[str, Any] = {}
    for raw_key, value in data.items():
        name = raw_key.replace("-", "_")
        key = f"{prefix}{raw_key}"
        if name not in types_:
            raise ConfigError(
                f"unknown config key {key!r}; valid keys here: {sorted(types_)}"
            )
        tp = types_[name]
        if _is_dataclass_type(tp):
            if isinstance(value, tp):
                kwargs[name] = value
                continue
            if not isinstance(value, Mapping):
                raise ConfigError(f"{key} is a table of settings, got {value!r}")
            kwargs[name] = from_dict(tp, value, prefix=f"{key}.")
        else:
            kwargs[name] = _coerce(value, tp, key)
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{prefix or cls.__name__}: {exc}") from None


def to_dict(cfg: Any) -> dict[str, Any]:
    """JSON-ready view of a config dataclass (paths and tuples become strings and lists)."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, Path):
            return str(v)
        return v

    return plain(cfg)


def parse_overrides(args: Sequence[str]) -> dict[str, Any]:
    """``["--a.b=1", "--c", "2"]`` -> ``{"a": {"b": "1"}, "c": "2"}`` (values stay strings)."""
    out: dict[str, Any] = {}
    i = 0
    args = list(args)
    while i < len(args):
        arg = args[i]
        if not arg.startswith("--") or arg == "--":
            raise ConfigError(f"unexpected argument {arg!r}; overrides look like --key=value")
        body = arg[2:]
        if "=" in body:
            key, value = body.split("=", 1)
        elif i + 1 < len(args) and not args[i + 1].startswith("--"):
            key, value = body, args[i + 1]
            i += 1
        else:
            raise ConfigError(f"override {arg!r} has no value; write --{body}=VALUE")
        node = out
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override --{key} conflicts with an earlier --{part}")
        node[parts[-1]] = value
        i += 1
    return out


def merge_tables(base: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in extra.items():
        k = k.replace("-", "_")
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = merge_tables(dict(out[k]), v)
        else:
            out[k] = v
    return out


def load_config(
    cls: type[T],
    section: str,
    preset: str = "default",
    overrides: Sequence[str] | Mapping[str, Any] = (),
    config_dir: Path = CONFIG_DIR,
    refused: Mapping[str, str] | None = None,
    adjust: Callable[[T], T] | None = None,
) -> T:
    """Preset ``preset``'s table ``section``, updated by ``overrides``, as a validated ``cls``.

    ``refused`` maps dotted keys that this entry point accepts nowhere (they would load and change
    nothing) to what to do instead; a preset or override that sets one is an error naming it.
    ``adjust`` changes the preset's config before the overrides apply (the experiments'
    ``--quick`` scaling), so an override still has the last word."""
    data = {k.replace("-", "_"): v for k, v in load_preset(preset, section, config_dir).items()}
    extra = parse_overrides(overrides) if not isinstance(overrides, Mapping) else overrides
    check_refused(section, merge_tables(data, extra), refused or {})
    if adjust is not None:
        data = to_dict(adjust(from_dict(cls, data)))
    return from_dict(cls, merge_tables(data, extra))


def check_refused(section: str, table: Mapping[str, Any], refused: Mapping[str, str]) -> None:
    """Refuse each dotted key of ``refused`` that ``table`` sets (it would load and change
    nothing): one error naming the key, its value and what to do instead."""
    for dotted, instead in refused.items():
        node: Any = table
        for part in dotted.split("."):
            node = node.get(part, _ABSENT) if isinstance(node, Mapping) else _ABSENT
        if node is not _ABSENT:
            raise ConfigError(f"{section + '.' if section else ''}{dotted}={node!r} has no effect here; {instead}")


_ABSENT = object()
