"""Every accepted setting changes the run, or is refused in one line naming it.

For each entry point (``train.py`` [train], ``python -m cap_torch.experiments`` [experiments],
``python -m cap_torch.classic`` [classic], ``python -m cap_torch.sim record`` [sim]; each
subcommand of ``python -m cap_torch.nav`` [nav run|learn|report] in tests/test_settings_nav.py, which
imports these tools) this module lists every accepted dotted key (every field of its
config dataclass, recursively: ``model.augment.hue``; a table-typed field such as ``members`` or
``ranges`` is one key) and shows that each one is

* read by a tiny real run of the entry point's main code path (so setting it can change the run), or
* refused: the entry point's ``REFUSED`` table (any explicit setting is an error), the
  experiments' ``SET_PER_RUN`` (a value other than the default is) or a nav subcommand's ``UNREAD``
  (a command-line override is); :func:`assert_refused_in_one_line` sets each one on the command line
  and wants one ``error:`` line naming it, before any work; or
* listed in its entry's ``on_branch`` with the setting that turns its branch on. That list is checked too:
  the branch key is accepted, the runs read it and took the other side, and the listed key is
  unread by the runs (an entry whose key the runs do read is stale and fails).

How a read is traced (:class:`ReadTrace`): for the length of a test, monkeypatch replaces each
config class's ``__getattribute__`` and ``__init__``.

* Only the settings count: the instance the entry point's loader returns (``load_config``,
  ``build_config``, ``load_nav_config``, wrapped to adopt its result) and its nested tables carry
  their dotted keys; a copy made from one by ``dataclasses.replace`` carries the keys of the fields
  it copies, not of those it sets (``replace(model, second_view=...)``: a later read of
  ``second_view`` reads the run's own value, not the setting). Instances built otherwise (a
  checkpoint's config read back, a default ``ModelConfig()``) carry none.
* Only the run's reads count: walking up from the read, the first frame outside the config
  machinery decides. Machinery, whose reads are ignored: cap_torch/config.py (``load_config``,
  ``from_dict``, ``to_dict``, ``check_refused``), the dataclasses module (``asdict``, ``replace``,
  the generated ``__eq__`` and ``__repr__``), and every function of a config module that is not a
  property or method of a config class: ``__post_init__``, ``quickened`` and the validation
  helpers. A config class's own properties and methods (``n_views``, ``input_size``,
  ``n_members``) are transparent: their caller decides. So a setting only written down through
  ``to_dict`` (eval.json, a cache key, a checkpoint's identity check) does not count as read.
* Fits run in this process (``jobs=1``): reads in worker processes would not be seen.

The runs use the ``smoke`` preset on tiny data: one recorded dataset of 140 frames of 16 px
(train.py: 20 steps of each learner; the experiments: ``--quick``, every protocol; classic: every
algorithm) and 7 simulated episodes of 16 px (nav's runs: tests/test_settings_nav.py). Each takes tens of seconds on 2 cores, so they are marked slow
(``pytest -m slow``); the refusals and the tracer's self-tests form the unit tier.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import cap_torch.classic.__main__ as classic_main
import cap_torch.experiments.__main__ as experiments_main
import cap_torch.sim.__main__ as sim_main
import train
from cap_torch import schema
from cap_torch.classic.config import ClassicConfig
from cap_torch.config import check_count
from cap_torch.data import DatasetWriter
from cap_torch.errors import run_cli
from cap_torch.experiments.config import SET_PER_RUN, ExperimentsConfig
from cap_torch.models.config import JobConfig
from cap_torch.models.synthetic import synthetic_frames
from cap_torch.sim.config import SimConfig

_MACHINERY = {str(Path(sys.modules["cap_torch.config"].__file__).resolve()), dataclasses.__file__, "<string>"}
_REPLACE = {f.__code__ for f in (dataclasses.replace, getattr(dataclasses, "_replace", None)) if f is not None}


def _is_config(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def config_classes(root: type) -> list[type]:
    """``root`` and the dataclass of every nested table."""
    out, todo = [], [root]
    while todo:
        cls = todo.pop()
        if cls not in out:
            out.append(cls)
            todo += [tp for tp in typing.get_type_hints(cls).values() if _is_config(tp)]
    return out


def accepted_keys(cls: type, prefix: str = "") -> dict[str, tuple[Any, Any]]:
    """Every dotted key a preset or an override may set -> (its annotation, its default)."""
    hints, out = typing.get_type_hints(cls), {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        tp = hints[f.name]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if _is_config(tp):
            out.update(accepted_keys(tp, f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = (tp, default)
    return out


class ReadTrace:
    """Which settings of ``root`` (dotted keys) the run reads; see the module docstring."""

    def __init__(self, root: type):
        self.root, self.classes = root, config_classes(root)
        self.read: dict[str, tuple[str, Any]] = {}  # key -> (where first read, the value read)
        self._keys: dict[int, tuple[object, dict[str, str]]] = {}  # id -> (instance, field -> dotted key)
        self._carried: dict[int, tuple[object, set[str]]] = {}  # replace() frame -> the fields it copied
        bases = {b for c in self.classes for b in c.__mro__ if dataclasses.is_dataclass(b)}
        self._config_files = {str(Path(sys.modules[c.__module__].__file__).resolve()) for c in bases}
        self._transparent = set()
        for cls in bases:
            for name, v in vars(cls).items():
                fn = v.fget if isinstance(v, property) else getattr(v, "__func__", v)
                if hasattr(fn, "__code__") and name != "quickened" and not name.startswith("__"):
                    self._transparent.add(fn.__code__)

    def adopt(self, cfg: object, prefix: str = "") -> None:
        """``cfg`` holds the settings: its fields (and its tables', recursively) carry dotted keys."""
        for f in dataclasses.fields(cfg):
            if dataclasses.is_dataclass(v := object.__getattribute__(cfg, f.name)) and not isinstance(v, type):
                self.adopt(v, f"{prefix}{f.name}.")
        self._keys[id(cfg)] = (cfg, {f.name: prefix + f.name for f in dataclasses.fields(cfg)})

    def keys_of(self, obj: object) -> dict[str, str] | None:
        entry = self._keys.get(id(obj))
        return entry[1] if entry is not None and entry[0] is obj else None

    def by_run(self, frame) -> str | None:
        """Where the run made this read, or None for a read by the config machinery."""
        while frame is not None:
            code = frame.f_code
            if code in self._transparent:
                frame = frame.f_back
                continue
            if code.co_filename in _MACHINERY or code.co_filename in self._config_files:
                return None  # __post_init__, quickened, a validation helper, to_dict, replace, ...
            return f"{Path(code.co_filename).name}:{frame.f_lineno} {code.co_name}"
        return None

    def install(self, monkeypatch) -> None:
        trace = self
        for cls in self.classes:
            names = frozenset(f.name for f in dataclasses.fields(cls))

            def getattribute(obj, name, _orig=cls.__getattribute__, _names=names):
                value = _orig(obj, name)
                if name in _names:
                    caller = sys._getframe(1)
                    if caller.f_code in _REPLACE:  # replace() copies this field into its new instance
                        trace._carried.setdefault(id(caller), (caller, set()))[1].add(name)
                    elif (key := (trace.keys_of(obj) or {}).get(name)) is not None and key not in trace.read:
                        if (where := trace.by_run(caller)) is not None:
                            trace.read[key] = (where, value)
                return value

            def init(obj, *args, _orig=cls.__init__, **kwargs):
                _orig(obj, *args, **kwargs)
                caller = sys._getframe(1)
                if caller.f_code in _REPLACE:
                    copied = trace._carried.pop(id(caller), (None, set()))[1]
                    if (keys := trace.keys_of(caller.f_locals["obj"])) is not None:
                        trace._keys[id(obj)] = (obj, {n: k for n, k in keys.items() if n in copied})

            self._transparent |= {getattribute.__code__, init.__code__}
            monkeypatch.setattr(cls, "__getattribute__", getattribute)
            monkeypatch.setattr(cls, "__init__", init)

    def adopt_results_of(self, monkeypatch, module, name: str) -> None:
        """Wrap the entry point's loader ``module.name``: the ``root`` it returns holds the settings."""
        load = getattr(module, name)

        def loader(*args, **kwargs):
            out = load(*args, **kwargs)
            for v in out if isinstance(out, tuple) else (out,):
                if isinstance(v, self.root):
                    self.adopt(v)
            return out

        monkeypatch.setattr(module, name, loader)


@dataclass
class Entry:
    """An entry point: its settings, its loader, how to call it, what it refuses."""

    root: type
    loader: tuple[Any, str]
    main: Any
    argv: list[str]
    """Arguments before an override, for the refusal checks (``{tmp}``: a scratch folder)."""
    refused: dict[str, str] = field(default_factory=dict)
    refused_unless_default: dict[str, str] = field(default_factory=dict)
    on_branch: dict[str, tuple[str, Any, str]] = field(default_factory=dict)
    """Keys no run here reads, with the branch that does: key -> (branch key, its value there, why); a
    tuple-valued branch key is on that branch when its value holds the given one."""


ENTRIES = {
    "train": Entry(JobConfig, (train, "load_config"), train.main, ["--config", "smoke", "--out_dir={tmp}"], train.REFUSED),
    "experiments": Entry(ExperimentsConfig, (experiments_main, "build_config"), experiments_main.main,
                         ["run", "--config", "smoke", "--out", "{tmp}"], experiments_main.REFUSED, SET_PER_RUN),
    "classic": Entry(ClassicConfig, (classic_main, "load_config"), classic_main.main, ["--config", "smoke", "--dataset", "{tmp}"]),
    "sim": Entry(SimConfig, (sim_main, "load_config"), sim_main.main, ["record", "--config", "smoke", "--out", "{tmp}/ds"]),
}


def unexplained(e: Entry, trace: ReadTrace) -> list[str]:
    """Accepted keys of ``e`` that its runs never read and that it neither refuses nor lists in ``on_branch``."""
    return [k for k in accepted_keys(e.root) if k not in trace.read and k not in e.refused and k not in e.refused_unless_default
            and k not in e.on_branch]


def on_the_branch(read: Any, value: Any) -> bool:
    """A run that read ``read`` took the branch ``value`` (of a tuple-valued key: one of its items)."""
    return value in read if isinstance(read, (tuple, list)) and not isinstance(value, (tuple, list)) else read == value


def branch_problems(e: Entry, trace: ReadTrace) -> list[str]:
    """What is wrong with ``e.on_branch`` given the runs of ``trace``."""
    keys, problems = accepted_keys(e.root), []
    for key, (branch, value, _) in e.on_branch.items():
        if key not in keys or branch not in keys:
            problems.append(f"{key}: {key if key not in keys else branch} is not an accepted key")
        elif key in trace.read:
            problems.append(f"{key} is read by the runs ({trace.read[key][0]}): remove it from on_branch")
        elif branch not in trace.read:
            problems.append(f"{key}: the runs never read its branch key {branch}")
        elif on_the_branch(trace.read[branch][1], value):
            problems.append(f"{key}: the runs took its branch {branch}={value!r} and still did not read it")
    return problems


def other_value(tp: Any, default: Any) -> str:
    """A command-line value of annotation ``tp`` that differs from ``default``."""
    origin = typing.get_origin(tp)
    if origin is typing.Literal:
        return str(next(c for c in typing.get_args(tp) if c != default))
    if tp is bool:
        return str(not default).lower()
    if tp is int:
        return str(default + 1)
    if tp is float:
        return repr(default / 2 + 0.125)
    if origin in (tuple, list):
        return ",".join(str(v) for v in default[:-1]) if len(default) > 1 else ""
    if origin is dict or tp is dict:
        return json.dumps({"x": 1})
    return f"{default}_other"


REFUSED_KEYS = [(name, key) for name, e in ENTRIES.items() for key in (*e.refused, *e.refused_unless_default)]


def assert_refused_in_one_line(name: str, e: Entry, key: str, tmp_path: Path, capsys) -> str:
    """Setting ``key`` on ``e``'s command line stops it before any work, in one line naming it: that line."""
    keys = accepted_keys(e.root)
    assert key in keys, f"{name} refuses {key}, which is not one of its keys"
    value = other_value(*keys[key])
    argv = [a.replace("{tmp}", str(tmp_path)) for a in e.argv]
    assert run_cli(e.main, [*argv, f"--{key}={value}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert f"{key}=" in err and ("has no effect" in err or "is not read" in err), err
    assert list(tmp_path.iterdir()) == [], "refused after work began"
    return err


@pytest.mark.parametrize("entry, key", REFUSED_KEYS, ids=[f"{n}-{k}" for n, k in REFUSED_KEYS])
def test_refused_key_is_one_error_line(entry, key, tmp_path, capsys):
    """A refused key set on the command line stops the entry point before any work, in one line naming it."""
    assert_refused_in_one_line(entry, ENTRIES[entry], key, tmp_path, capsys)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """140 frames of 16 px, every affordance measured, through the project's LeRobot writer."""
    fr = synthetic_frames(objects_per_category=4, frames_per_object=5, image_size=16, measured=schema.AFFORDANCES, seed=1)
    w = DatasetWriter(tmp_path_factory.mktemp("settings") / "ds", fps=4, image_size=16)
    for obj in np.unique(fr.object_id):
        w.add_episode([{
            schema.IMAGE: fr.images[i], schema.STATE: fr.state[i], schema.ACTION: fr.action[i],
            schema.AFFORDANCE: fr.affordance[i], schema.AFFORDANCE_MASK: fr.affordance_mask[i],
            schema.CATEGORY: fr.category[i], schema.GT_AFFORDANCE: fr.gt_affordance[i],
            schema.GT_CATEGORY: fr.gt_category[i], schema.GT_OBJECT_ID: fr.object_id[i],
        } for i in np.flatnonzero(fr.object_id == obj)])
    return w.finalize()


def traced_runs(e: Entry, runs: list[list[str]], monkeypatch) -> ReadTrace:
    """``runs`` (argument lists) of ``e``'s main in this process, under one trace."""
    trace = ReadTrace(e.root)
    trace.install(monkeypatch)
    trace.adopt_results_of(monkeypatch, *e.loader)
    threads = torch.get_num_threads()
    try:
        for argv in runs:
            assert run_cli(e.main, argv) == 0, argv
    finally:
        torch.set_num_threads(threads)  # fit.num_threads sets it for the whole process
    return trace


def check_entry(name: str, e: Entry, trace: ReadTrace) -> None:
    missing = unexplained(e, trace)
    assert not missing, (f"[{name}] accepts {missing}, which no run reads: refuse them (the entry point's REFUSED; "
                         "nav: UNREAD in cap_torch/nav/__main__.py), remove a dead field, or list the branch that reads them in its on_branch")
    assert not branch_problems(e, trace), branch_problems(e, trace)


def check_runs(name: str, runs: list[list[str]], monkeypatch) -> None:
    """``runs`` of entry point ``name`` read every setting it accepts (or list its branch)."""
    check_entry(name, ENTRIES[name], traced_runs(ENTRIES[name], runs, monkeypatch))


@pytest.mark.slow
def test_train_reads_every_setting(dataset, tmp_path, monkeypatch):
    runs = [["--config", "smoke", f"--dataset={dataset}", f"--out_dir={tmp_path}", "--jobs=1", "--fit.num_threads=1"]]
    check_runs("train", runs, monkeypatch)


@pytest.mark.slow
def test_experiments_read_every_setting(dataset, tmp_path, monkeypatch):
    runs = [["run", "--quick", "--config", "smoke", "--dataset", str(dataset), "--out", str(tmp_path), "--progress=false", "--jobs=1"]]
    check_runs("experiments", runs, monkeypatch)


@pytest.mark.slow
def test_classic_reads_every_setting(dataset, monkeypatch):
    check_runs("classic", [["--config", "smoke", "--dataset", str(dataset)]], monkeypatch)


@pytest.mark.slow
def test_sim_record_reads_every_setting(tmp_path, monkeypatch):
    runs = [["record", "--config", "smoke", "--out", str(tmp_path / "ds"), "--episodes", "7", "--image-size", "16", "--quiet"]]
    check_runs("sim", runs, monkeypatch)


# --- the tracer's self-tests: it must be able to fail ------------------------------------------


@dataclass
class PlantedConfig(ClassicConfig):
    """The classic settings with one more field, which the feature extractor never reads."""

    planted_knob: int = 0
    """A setting that changes nothing."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_count("classic", "planted_knob", self.planted_knob, low=0)  # validation reads it: not a read by the run


def test_a_planted_unread_field_is_caught(monkeypatch):
    from cap_torch.classic.histograms import FeatureExtractor
    from cap_torch.config import load_config, to_dict

    trace = ReadTrace(PlantedConfig)
    trace.install(monkeypatch)
    cfg = load_config(PlantedConfig, "classic", "smoke", ["--planted_knob=3"])
    trace.adopt(cfg)
    to_dict(cfg)  # written down, not read
    images = synthetic_frames(1, 2, image_size=16, seed=0).images
    FeatureExtractor(dataclasses.replace(cfg, canny_low=10.0), progress=False).fit_transform(images)
    assert "planted_knob" not in trace.read and "n_restarts" not in trace.read
    assert "canny_low" not in trace.read  # replace() set it: the extractor read the run's value, not the setting
    assert {"hs_bins", "canny_high", "whiten"} <= set(trace.read)  # replace() copied these
    planted = Entry(PlantedConfig, ENTRIES["classic"].loader, classic_main.main, [])
    missing = unexplained(planted, trace)
    assert "planted_knob" in missing and "hs_bins" not in missing
    with pytest.raises(AssertionError, match="planted_knob"):
        check_entry("planted", planted, trace)


def test_properties_are_reads_and_loaders_adopt_only_their_result(monkeypatch):
    from cap_torch.models.frames import frame_tensors

    trace = ReadTrace(JobConfig)
    trace.install(monkeypatch)
    trace.adopt_results_of(monkeypatch, train, "load_config")
    cfg, _ = train.parse(["--config", "smoke", "--model.image_size=16"])
    assert trace.read == {}  # loading and validating read nothing
    assert cfg.model.input_size == (16, 16)  # a property: its caller reads image_size and second_view
    assert {"model.image_size", "model.second_view"} <= set(trace.read)
    frame_tensors(synthetic_frames(1, 1, image_size=16, seed=0), dataclasses.replace(cfg.model, affordances=("movable",)))
    assert "model.categories" in trace.read and "model.affordances" not in trace.read

