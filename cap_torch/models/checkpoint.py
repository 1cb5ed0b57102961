"""Checkpoint folders in the Hugging Face layout, written atomically, read without pickles.

- A model folder holds ``config.json`` (the :class:`ModelConfig` plus metadata) and
  ``model.safetensors``.
- A training checkpoint (``checkpoints/last``) holds the same two files plus
  ``best.safetensors`` (the best weights so far) and ``training_state.pt`` (optimizer state,
  step, history), loaded with ``torch.load(weights_only=True)``, which refuses arbitrary objects.

Every folder is built next to its destination and renamed into place, so a killed process
leaves either the old folder or the new one, never a mix; the next write removes what a killed
writer left (``.<name>.tmp-PID``, ``.<name>.old-PID``) and puts back a folder it had moved
aside. A failed write (a full disk) keeps the previous folder and ends in one line naming the
free space. Weights are read only after the shapes in the safetensors header match the model
the config describes, which is worked out without allocating it.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import stat
import struct
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

import cap_torch
from cap_torch.atomic import brief, remove_tree, stale_work_folders, write_error
from cap_torch.config import from_dict, to_dict
from cap_torch.errors import CapError, ConfigError
from cap_torch.models.config import ModelConfig

FORMAT = "cap_torch.CAPModel"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
BEST_FILE = "best.safetensors"
STATE_FILE = "training_state.pt"
#: The one key of a weights file's safetensors metadata (:func:`weights_metadata`).
METADATA_KEY = "cap_torch"


#: A model's ``config.json`` holds its settings and a little metadata: a few kilobytes.
MAX_CONFIG_BYTES = 1 << 20

#: What to do after a failed checkpoint write; the previous folder is still in place.
RESUME_HINT = "the previous folder is kept; free some space and run again with --resume=true to continue"


def recover_folder(path: str | Path) -> list[Path]:
    """Clean up after writers of ``path`` that were killed; returns what was removed.

    A writer killed between moving the old folder aside and renaming the new one into place
    leaves ``path`` missing and the old folder as ``.<name>.old-PID``: that one is put back.
    """
    path = Path(path)
    stale = stale_work_folders(path, ("tmp", "old"))
    olds = [p for p in stale if ".old-" in p.name and not p.is_symlink()]  # a link was planted, never a writer's
    if olds and not path.exists():
        os.replace(olds[-1], path)
        stale.remove(olds[-1])
    for p in stale:
        remove_tree(p)
    return stale


def write_folder_atomic(path: str | Path, write: Callable[[Path], None], then: str = RESUME_HINT) -> Path:
    """Call ``write(tmp)`` on a fresh sibling folder, then swap it into ``path``.

    Any failure to write (``OSError``, a safetensors or torch serialisation error on a full
    disk) removes the sibling, keeps ``path`` as it was and raises a :class:`CapError` that ends
    with ``then``.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    old = path.with_name(f".{path.name}.old-{os.getpid()}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        recover_folder(path)
        for p in (tmp, old):
            if p.exists() or p.is_symlink():
                remove_tree(p)  # a link there is removed, never followed
        tmp.mkdir()
        write(tmp)
        for f in sorted(tmp.rglob("*")):  # an ensemble's folder holds member folders
            if f.is_file():
                with open(f, "rb") as fh:
                    os.fsync(fh.fileno())
        if path.exists():
            os.replace(path, old)
        os.replace(tmp, path)
    except (OSError, SafetensorError, RuntimeError) as exc:
        if old.exists() and not path.exists():
            os.replace(old, path)
        raise write_error(path, exc, then) from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(old, ignore_errors=True)
    return path


def _state_for_disk(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}


def config_json(model, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "cap_torch_version": cap_torch.__version__,
        "model": to_dict(model.config),
        **dict(extra or {}),
    }


def weights_metadata(model) -> dict[str, str]:
    """The safetensors metadata of ``model``'s weights: one key (safetensors keeps the keys of
    its metadata in no fixed order, and a file must not differ between processes) holding the
    format and the affordance and category names in the order of the weights' rows, so that a
    ``config.json`` whose names were reordered since is caught on loading (:func:`check_names`)."""
    cfg = model.config
    return {METADATA_KEY: json.dumps({"format": FORMAT, "affordances": list(cfg.affordances), "categories": list(cfg.categories)})}


def save_model(model, path: str | Path, *, extra: Mapping[str, Any] | None = None) -> Path:
    """Write ``config.json`` + ``model.safetensors`` for ``model`` into ``path``."""
    state = _state_for_disk(model)
    meta = config_json(model, extra)
    names = weights_metadata(model)

    def write(tmp: Path) -> None:
        (tmp / CONFIG_FILE).write_text(json.dumps(meta, indent=2))
        save_file(state, str(tmp / WEIGHTS_FILE), metadata=names)

    return write_folder_atomic(path, write, then="nothing was replaced; free some space and run the command again")


#: Model settings that were removed (set by no preset, no gain measured; the rows of
#: docs/results/generalization.md keep the measurements), each with the value that meant "off".
#: A config.json written before holds them: at that value they are dropped, at another the
#: model cannot be rebuilt by this version and is refused.
REMOVED_MODEL_KEYS: dict[str, Any] = {"unshuffle": 1, "residual": False, "dropout": 0.0, "pool": "avg", "test_mirror": False,
                                       "category_dim": 0, "shared_heads": False, "init_scale": 1.0,
                                       "fixed_labels": True, "augment.scale": 0.0}


def without_removed_keys(model_meta: Mapping[str, Any], source: str | Path) -> dict[str, Any]:
    """``model_meta`` (a config.json's ``model`` table) without the removed settings at their
    old defaults; a removed setting at any other value raises one :class:`CapError` line."""
    out = dict(model_meta)
    for key, off in REMOVED_MODEL_KEYS.items():
        table, name = out, key
        if "." in key:
            section, name = key.split(".", 1)
            if not isinstance(out.get(section), Mapping):
                continue
            table = out[section] = dict(out[section])
        if name in table:
            value = table.pop(name)
            if value != off or isinstance(value, bool) != isinstance(off, bool):
                raise CapError(f"{source} holds model.{key}={value!r}, a setting this version no longer has (only its "
                               f"old default {off!r} loads); load the model with the cap_torch that trained it, or train it again")
    return out


def read_config(path: str | Path) -> tuple[ModelConfig, dict[str, Any]]:
    """The :class:`ModelConfig` and the whole metadata of the folder ``path``."""
    path = Path(path)
    cfg_path = path / CONFIG_FILE
    if not path.is_dir():
        raise CapError(f"no checkpoint folder at {path}; pass a folder written by save_pretrained or train.py (runs/NAME/model)")
    if (path / "ensemble.json").is_file():
        raise CapError(f"{path} holds an ensemble of models; load it with cap_torch.models.load_pretrained")
    if not cfg_path.is_file() or not (path / WEIGHTS_FILE).is_file():
        raise CapError(f"{path} is not a cap_torch checkpoint: it needs {CONFIG_FILE} and {WEIGHTS_FILE}")
    if cfg_path.stat().st_size > MAX_CONFIG_BYTES:
        raise CapError(f"{cfg_path} is {cfg_path.stat().st_size} bytes, past the {MAX_CONFIG_BYTES} a model's settings take; "
                       "it is damaged: re-export the model or train it again")
    try:
        meta = json.loads(cfg_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise CapError(f"{cfg_path} is corrupt ({brief(exc)}); re-export the model or train it again") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CapError(f"{cfg_path} is not a {FORMAT} config (format={meta.get('format') if isinstance(meta, dict) else None!r})")
    version = meta.get("format_version", 0)
    if not isinstance(version, int) or isinstance(version, bool):
        raise CapError(f"{cfg_path} has format_version={version!r}; expected an integer (the file is damaged)")
    if version > FORMAT_VERSION:
        raise CapError(f"{path} was written by a newer cap_torch (format {version}); upgrade cap_torch")
    model_meta = meta.get("model", {})
    if not isinstance(model_meta, dict):
        raise CapError(f"{cfg_path}: 'model' must be a table of settings, got {model_meta!r}")
    try:
        cfg = from_dict(ModelConfig, without_removed_keys(model_meta, cfg_path))
    except ConfigError as exc:
        raise CapError(f"{cfg_path} holds an invalid model config: {exc}") from None
    return cfg, meta


_DTYPE_BYTES = {"F64": 8, "F32": 4, "F16": 2, "BF16": 2, "I64": 8, "I32": 4, "I16": 2, "I8": 1, "U8": 1, "BOOL": 1}
#: A header past this size is not one this code wrote (a model's header is a few KB).
MAX_HEADER_BYTES = 16 * 1024 * 1024


def read_header(file: str | Path) -> dict[str, tuple[int, ...]]:
    """The tensor shapes a safetensors file declares, checked against the file's size.

    Reads only the header: a damaged or hostile file is refused before any tensor is read.
    """
    return _parse_header(file)[0]


def read_metadata(file: str | Path) -> dict[str, str]:
    """The ``__metadata__`` table of a safetensors file's header (empty when it has none)."""
    return _parse_header(file)[1]


def _parse_header(file: str | Path) -> tuple[dict[str, tuple[int, ...]], dict[str, str]]:
    file = Path(file)

    def bad(why: str) -> CapError:
        return CapError(f"{file} is corrupt or truncated ({why}); restore it or train again")

    try:
        st = file.stat()
        if not stat.S_ISREG(st.st_mode):
            raise bad("not a regular file")
        size = st.st_size
        with open(file, "rb") as f:
            head = f.read(8)
            if len(head) < 8:
                raise bad(f"{size} bytes, too short for a safetensors header")
            (n,) = struct.unpack("<Q", head)
            if n > min(MAX_HEADER_BYTES, size - 8):
                raise bad(f"header claims {n} bytes in a {size}-byte file")
            raw = f.read(n)
    except OSError as exc:
        raise CapError(f"cannot read {file}: {exc.strerror or brief(exc)}") from None
    try:
        header = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise bad("the header is not JSON") from None
    if not isinstance(header, dict):
        raise bad("the header is not a table")
    data_bytes = size - 8 - n
    shapes: dict[str, tuple[int, ...]] = {}
    metadata = header.get("__metadata__") or {}
    if not isinstance(metadata, dict) or not all(isinstance(v, str) for v in metadata.values()):
        raise bad("the header's metadata is not a table of strings")
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        try:
            dtype, shape, (begin, end) = entry["dtype"], entry["shape"], entry["data_offsets"]
            if not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in (*shape, begin, end)):
                raise TypeError
            want = math.prod(shape) * _DTYPE_BYTES[dtype]
        except (KeyError, TypeError, ValueError):
            raise bad(f"tensor {name!r} has a malformed entry") from None
        if not begin <= end <= data_bytes or end - begin != want:
            raise bad(f"tensor {name!r} of shape {shape} does not fit bytes {begin}..{end} of {data_bytes}")
        shapes[name] = tuple(shape)
    return shapes, metadata


def check_names(file: Path, cfg: ModelConfig, cfg_path: Path) -> None:
    """Refuse ``file`` when the affordance or category names its metadata records (in the order
    of the weights' rows) differ from ``cfg``'s: reordered names would swap the predictions."""
    meta = read_metadata(file)
    if METADATA_KEY not in meta:
        return  # written before the names were recorded: nothing to compare with
    try:
        stored = json.loads(meta[METADATA_KEY])
    except (json.JSONDecodeError, RecursionError):
        stored = None
    if not isinstance(stored, dict):
        raise CapError(f"{file} is corrupt (its metadata {METADATA_KEY!r} is not a JSON table); restore it or train again")
    for key in ("affordances", "categories"):
        if key in stored and stored[key] != list(getattr(cfg, key)):
            raise CapError(f"{cfg_path}: model.{key}={list(getattr(cfg, key))} but {file.name} holds the weights of "
                           f"{stored[key]!r} in that order; the names do not match the weights: restore config.json or train again")


#: Buffers that may be -inf or NaN: a threshold not fitted (-inf, or NaN once the weight average
#: of training has averaged two -inf), which ``CAPModel.ood_margin`` treats as no threshold.
_UNFITTED_OK = ("ood_threshold", "ood_feature_threshold")
#: Buffers with a range: ``name -> (low, high, low_open)``.
_RANGES = {"category_temperature": (0.0, math.inf, True), "affordance_temperature": (0.0, math.inf, True),
           "track_correlation": (0.0, 1.0, False)}


def check_values(file: Path, tensors: Mapping[str, torch.Tensor], model: torch.nn.Module) -> None:
    """Refuse weights stored as integers or booleans where the model has floating point ones,
    any NaN or infinite weight (an unfitted threshold may be -inf or NaN), and temperatures or
    a frame correlation out of their range, naming the file, the tensor and the value."""
    want = model.state_dict()
    for name, t in tensors.items():
        if name not in want:
            continue
        if want[name].is_floating_point() and not t.is_floating_point():
            raise CapError(f"{file}: tensor {name!r} is stored as {str(t.dtype).removeprefix('torch.')}, but weights are "
                           "floating point; the file is damaged or not a cap_torch model: restore it or train again")
        if not t.is_floating_point():
            continue
        ok = torch.isfinite(t)
        if name.rsplit(".", 1)[-1] in _UNFITTED_OK:
            ok |= (t == -math.inf) | torch.isnan(t)
        if not bool(ok.all()):
            bad = t[~ok]
            raise CapError(f"{file}: tensor {name!r} holds {bad.numel()} non-finite value(s) (first {float(bad[0])}); "
                           "predictions from it would be NaN: restore the file or train again")
        limits = _RANGES.get(name.rsplit(".", 1)[-1])
        if limits is not None and t.numel():
            low, high, low_open = limits
            bad = t[(t <= low if low_open else t < low) | (t > high)]
            if bad.numel():
                interval = f"{'(' if low_open else '['}{low:g}, {high:g}]"
                raise CapError(f"{file}: tensor {name!r} holds {float(bad[0])!r}, outside {interval}; the file is damaged: "
                               "restore it or train again")


#: Settings that make the model build one module per unit, with the most a checkpoint may
#: claim: past these a damaged or hostile config.json would take minutes just to be built.
MAX_MODULE_COUNTS = {"blocks_per_stage": 64, "affordances": 64, "categories": 1024, "n_components": 1024}


def expected_shapes(cfg: ModelConfig, source: str | Path = "the config") -> dict[str, tuple[int, ...]]:
    """The state-dict shapes of a model built from ``cfg``, without allocating its tensors."""
    from cap_torch.models.cap_model import CAPModel

    for name, most in MAX_MODULE_COUNTS.items():
        value = getattr(cfg, name)
        count = value if isinstance(value, int) else len(value)
        if count > most:
            raise CapError(f"{source} claims model.{name} of {count}; at most {most} is plausible, so the file is damaged")

    try:
        with torch.device("meta"):
            model = CAPModel(cfg)
    except CapError:
        raise
    except (TypeError, ValueError, RuntimeError, OverflowError, MemoryError) as exc:
        raise CapError(f"{source} describes a model that cannot be built ({brief(exc, 120)}); it is damaged or "
                       "from another version") from None
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


def check_shapes(file: Path, expected: Mapping[str, tuple[int, ...]]) -> None:
    """Refuse ``file`` unless its header declares exactly the tensors ``expected`` names."""
    found = read_header(file)
    missing = sorted(set(expected) - set(found))
    extra = sorted(set(found) - set(expected))
    reshaped = sorted(k for k in set(found) & set(expected) if tuple(found[k]) != tuple(expected[k]))
    if missing or extra or reshaped:
        detail = "; ".join(
            f"{label}: {keys[:4]}" for label, keys in (("missing", missing), ("unexpected", extra), ("other shape", reshaped)) if keys
        )
        raise CapError(
            f"{file} does not match its config.json (a checkpoint from another config?): {detail}. "
            "Load it with the config it was saved with"
        )


def _load_tensors(file: Path, map_location: str) -> dict[str, torch.Tensor]:
    try:
        return load_file(str(file), device=map_location)
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise CapError(f"{file} is corrupt or truncated ({brief(exc)}); restore it or train again") from None


def load_weights(file: Path, model: torch.nn.Module, map_location: str = "cpu") -> None:
    """Load a safetensors file into ``model``, refusing missing, extra or reshaped tensors
    (checked from the header, before the tensors are read)."""
    check_shapes(file, {k: tuple(v.shape) for k, v in model.state_dict().items()})
    tensors = _load_tensors(file, map_location)
    check_values(file, tensors, model)
    model.load_state_dict(tensors)


def load_model(path: str | Path, *, map_location: str = "cpu"):
    """Rebuild a :class:`CAPModel` from folder ``path``, in eval mode.

    The weights file's header is checked against the shapes ``config.json`` implies before the
    model is allocated, so a config claiming a huge model fails at once with one line.
    """
    from cap_torch.models.cap_model import CAPModel

    path = Path(path)
    cfg, _ = read_config(path)
    check_shapes(path / WEIGHTS_FILE, expected_shapes(cfg, path / CONFIG_FILE))
    check_names(path / WEIGHTS_FILE, cfg, path / CONFIG_FILE)
    model = CAPModel(cfg)
    tensors = _load_tensors(path / WEIGHTS_FILE, map_location)
    check_values(path / WEIGHTS_FILE, tensors, model)
    model.load_state_dict(tensors)
    return model.to(map_location).eval()


def save_checkpoint(
    path: str | Path,
    model,
    *,
    best_state: Mapping[str, torch.Tensor],
    training_state: Mapping[str, Any],
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write a resumable training checkpoint (see the module docstring) into ``path``."""
    state = _state_for_disk(model)
    best = {k: v.detach().cpu().contiguous().clone() for k, v in best_state.items()}
    meta = config_json(model, extra)
    names = weights_metadata(model)

    def write(tmp: Path) -> None:
        (tmp / CONFIG_FILE).write_text(json.dumps(meta, indent=2))
        save_file(state, str(tmp / WEIGHTS_FILE), metadata=names)
        save_file(best, str(tmp / BEST_FILE), metadata=names)
        torch.save(dict(training_state), tmp / STATE_FILE)

    return write_folder_atomic(path, write)


def load_checkpoint(path: str | Path, model, *, map_location: str = "cpu") -> tuple[dict[str, torch.Tensor], dict[str, Any], dict[str, Any]]:
    """Load ``path``'s current weights into ``model``; return ``(best_state, training_state, meta)``.

    ``model`` must have been built from the same :class:`ModelConfig`; the caller compares
    ``meta`` with its own settings before calling this.
    """
    path = Path(path)
    cfg, meta = read_config(path)
    check_names(path / WEIGHTS_FILE, cfg, path / CONFIG_FILE)
    load_weights(path / WEIGHTS_FILE, model, map_location)
    if (path / BEST_FILE).is_file():
        check_shapes(path / BEST_FILE, {k: tuple(v.shape) for k, v in model.state_dict().items()})
        check_names(path / BEST_FILE, cfg, path / CONFIG_FILE)
    try:
        best = load_file(str(path / BEST_FILE), device=map_location)
        state = torch.load(path / STATE_FILE, map_location=map_location, weights_only=True)
    except FileNotFoundError as exc:
        raise CapError(f"training checkpoint {path} is incomplete ({exc.filename} missing); delete it to start over") from None
    except Exception as exc:  # an unpickling refusal or a truncated file
        raise CapError(f"training checkpoint {path} is corrupt ({brief(exc)}); delete it to start over") from None
    check_values(path / BEST_FILE, best, model)
    return best, state, meta
