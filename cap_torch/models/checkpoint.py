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
free space. The weights files are read through :mod:`.weights`, which trusts nothing in them;
``CAPModel.from_pretrained`` rebuilds a model from a folder.
"""

from __future__ import annotations

import json
import os
import shutil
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
from cap_torch.models.weights import METADATA_KEY, check_names, check_shapes, check_values, load_weights

FORMAT = "cap_torch.CAPModel"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
BEST_FILE = "best.safetensors"
STATE_FILE = "training_state.pt"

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
    ``config.json`` whose names were reordered since is caught on loading (:func:`.weights.check_names`)."""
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
