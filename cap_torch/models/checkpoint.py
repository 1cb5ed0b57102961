"""Checkpoint folders in the Hugging Face layout, written atomically, read without pickles.

- A model folder holds ``config.json`` (the :class:`ModelConfig` plus metadata) and
  ``model.safetensors``.
- A training checkpoint (``checkpoints/last``) holds the same two files plus
  ``best.safetensors`` (the best weights so far) and ``training_state.pt`` (optimizer state,
  step, history), loaded with ``torch.load(weights_only=True)``, which refuses arbitrary objects.

Every folder is built next to its destination and renamed into place, so a killed process
leaves either the old folder or the new one, never a mix.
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
from cap_torch.config import from_dict, to_dict
from cap_torch.errors import CapError, ConfigError
from cap_torch.models.config import ModelConfig

FORMAT = "cap_torch.CAPModel"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
BEST_FILE = "best.safetensors"
STATE_FILE = "training_state.pt"


def write_folder_atomic(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)`` on a fresh sibling folder, then swap it into ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    old = path.with_name(f".{path.name}.old-{os.getpid()}")
    for p in (tmp, old):
        if p.exists():
            shutil.rmtree(p)
    tmp.mkdir()
    try:
        write(tmp)
        for f in tmp.iterdir():
            with open(f, "rb") as fh:
                os.fsync(fh.fileno())
        if path.exists():
            os.replace(path, old)
        os.replace(tmp, path)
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


def save_model(model, path: str | Path, *, extra: Mapping[str, Any] | None = None) -> Path:
    """Write ``config.json`` + ``model.safetensors`` for ``model`` into ``path``."""
    state = _state_for_disk(model)
    meta = config_json(model, extra)

    def write(tmp: Path) -> None:
        (tmp / CONFIG_FILE).write_text(json.dumps(meta, indent=2))
        save_file(state, str(tmp / WEIGHTS_FILE), metadata={"format": FORMAT})

    return write_folder_atomic(path, write)


def read_config(path: str | Path) -> tuple[ModelConfig, dict[str, Any]]:
    """The :class:`ModelConfig` and the whole metadata of the folder ``path``."""
    path = Path(path)
    cfg_path = path / CONFIG_FILE
    if not path.is_dir():
        raise CapError(f"no checkpoint folder at {path}; pass a folder written by save_pretrained or train.py (runs/NAME/model)")
    if not cfg_path.is_file() or not (path / WEIGHTS_FILE).is_file():
        raise CapError(f"{path} is not a cap_torch checkpoint: it needs {CONFIG_FILE} and {WEIGHTS_FILE}")
    try:
        meta = json.loads(cfg_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CapError(f"{cfg_path} is corrupt ({exc}); re-export the model or train it again") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CapError(f"{cfg_path} is not a {FORMAT} config (format={meta.get('format') if isinstance(meta, dict) else None!r})")
    if meta.get("format_version", 0) > FORMAT_VERSION:
        raise CapError(f"{path} was written by a newer cap_torch (format {meta['format_version']}); upgrade cap_torch")
    try:
        cfg = from_dict(ModelConfig, meta.get("model", {}))
    except ConfigError as exc:
        raise CapError(f"{cfg_path} holds an invalid model config: {exc}") from None
    return cfg, meta


def load_weights(file: Path, model: torch.nn.Module, map_location: str = "cpu") -> None:
    """Load a safetensors file into ``model``, refusing missing, extra or reshaped tensors."""
    try:
        state = load_file(str(file), device=map_location)
    except (SafetensorError, OSError, ValueError) as exc:
        raise CapError(f"{file} is corrupt or truncated ({exc}); restore it or train again") from None
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    extra = sorted(set(state) - set(expected))
    reshaped = sorted(k for k in set(state) & set(expected) if state[k].shape != expected[k].shape)
    if missing or extra or reshaped:
        detail = "; ".join(
            f"{label}: {keys[:4]}" for label, keys in (("missing", missing), ("unexpected", extra), ("other shape", reshaped)) if keys
        )
        raise CapError(
            f"{file} does not match its config.json (a checkpoint from another config?): {detail}. "
            "Load it with the config it was saved with"
        )
    model.load_state_dict(state)


def load_model(path: str | Path, *, map_location: str = "cpu"):
    """Rebuild a :class:`CAPModel` from folder ``path``, in eval mode."""
    from cap_torch.models.cap_model import CAPModel

    path = Path(path)
    cfg, _ = read_config(path)
    model = CAPModel(cfg)
    load_weights(path / WEIGHTS_FILE, model, map_location)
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

    def write(tmp: Path) -> None:
        (tmp / CONFIG_FILE).write_text(json.dumps(meta, indent=2))
        save_file(state, str(tmp / WEIGHTS_FILE), metadata={"format": FORMAT})
        save_file(best, str(tmp / BEST_FILE), metadata={"format": FORMAT})
        torch.save(dict(training_state), tmp / STATE_FILE)

    return write_folder_atomic(path, write)


def load_checkpoint(path: str | Path, model, *, map_location: str = "cpu") -> tuple[dict[str, torch.Tensor], dict[str, Any], dict[str, Any]]:
    """Load ``path``'s current weights into ``model``; return ``(best_state, training_state, meta)``.

    ``model`` must have been built from the same :class:`ModelConfig`; the caller compares
    ``meta`` with its own settings before calling this.
    """
    path = Path(path)
    _, meta = read_config(path)
    load_weights(path / WEIGHTS_FILE, model, map_location)
    try:
        best = load_file(str(path / BEST_FILE), device=map_location)
        state = torch.load(path / STATE_FILE, map_location=map_location, weights_only=True)
    except FileNotFoundError as exc:
        raise CapError(f"training checkpoint {path} is incomplete ({exc.filename} missing); delete it to start over") from None
    except Exception as exc:  # an unpickling refusal or a truncated file
        raise CapError(f"training checkpoint {path} is corrupt ({exc}); delete it to start over") from None
    return best, state, meta
