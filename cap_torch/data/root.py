"""The cheap first check of a dataset folder, before any file is read in full:
:func:`check_dataset_root` (the folder, ``meta/info.json`` and the files lerobot needs),
:func:`read_json`, :func:`record_command` (the command the errors suggest) and
:func:`regular_files` (no FIFO or device is ever opened as a data file)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from cap_torch import schema
from cap_torch.atomic import brief
from cap_torch.errors import CapError

#: The files a finalized LeRobot v3 dataset must have before lerobot is allowed to open it.
_REQUIRED_FILES = ("meta/info.json", "meta/stats.json", "meta/tasks.parquet")
_REQUIRED_DIRS = ("data", "meta/episodes")


#: Hidden work folders a recording of ``root`` leaves while it runs, with what they hold.
_WORK_FOLDERS = (
    (".{}.chunks", "an unfinished recording; finish it with the same command plus --resume"),
    (".{}.merging", "an unfinished merge; rerun the recording with --resume"),
    (".{}.partial", "an unfinished recording"),
)


def _unfinished(root: Path) -> str:
    for pattern, what in _WORK_FOLDERS:
        work = root.with_name(pattern.format(root.name))
        if work.exists():
            return f" ({what}: {work})"
    return ""


def record_command(root: str | Path, preset: str = "default") -> str:
    """The command that records a dataset at ``root`` with preset ``preset``'s ``[sim]`` table."""
    return f"python -m cap_torch.sim record --config {preset} --out {root}"


def read_json(path: Path, fix: str) -> dict:
    """A JSON object from ``path``; a missing, unreadable or damaged file is one :class:`CapError`."""
    try:
        data = json.loads(path.read_bytes())
    except OSError as exc:
        raise CapError(f"cannot read {path}: {exc.strerror or brief(exc)}; {fix}") from None
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise CapError(f"{path} is not valid JSON ({brief(exc, 80)}); {fix}") from None
    if not isinstance(data, dict):
        raise CapError(f"{path} must hold a JSON object, got {type(data).__name__}; {fix}")
    return data


def _info_problem(info: dict) -> str | None:
    """What makes ``meta/info.json`` unusable, or ``None``."""
    version = info.get("codebase_version")
    if not isinstance(version, str) or not version.startswith("v3"):
        return f"codebase_version={version!r} (cap_torch reads LeRobot v3 datasets)"
    fps = info.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not 0 < fps < 1e6:
        return f"fps={fps!r} is not a positive number"
    for key in ("total_frames", "total_episodes"):
        v = info.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            return f"{key}={v!r} is not a count"
    feats = info.get("features")
    if not isinstance(feats, dict):
        return "it has no 'features' table"
    for key, spec in feats.items():
        if not isinstance(spec, dict) or not isinstance(spec.get("dtype"), str):
            return f"feature {key!r} has no dtype"
        shape = spec.get("shape")
        if not isinstance(shape, list) or not all(isinstance(d, int) and not isinstance(d, bool) and 0 < d <= 4096 for d in shape):
            return f"feature {key!r} has shape {shape!r}"
        names = spec.get("names")
        if names is not None and not (isinstance(names, (list, dict))):
            return f"feature {key!r} has names {names!r}"
    return None


def check_dataset_root(root: str | Path) -> Path:
    """Raise a :class:`CapError` unless ``root`` holds a complete cap_torch dataset."""
    root = Path(root)
    if not root.is_dir():
        raise CapError(
            f"no dataset at {root}{_unfinished(root)}; record one with `{record_command(root)}` "
            "(or `make dataset`)"
        )
    missing = [p for p in _REQUIRED_FILES if not (root / p).is_file()]
    missing += [p for p in _REQUIRED_DIRS if not (root / p).is_dir()]
    if missing:
        raise CapError(
            f"dataset at {root} is incomplete (missing {', '.join(missing)}); it was not finalized. "
            "Record it again with `python -m cap_torch.sim record --overwrite ...`"
        )
    again = f"record the dataset again with `{record_command(root)} --overwrite`"
    info = read_json(root / "meta" / "info.json", again)
    problem = _info_problem(info)
    if problem:
        raise CapError(f"{root / 'meta' / 'info.json'} is damaged: {problem}; {again}")
    read_json(root / "meta" / "stats.json", again)
    absent = [k for k in schema.REQUIRED_FEATURES if k not in info["features"]]
    if absent:
        raise CapError(
            f"dataset at {root} has no feature(s) {absent}; it was not recorded by cap_torch.sim "
            "(or by an older version); record it again with `python -m cap_torch.sim record`"
        )
    return root


def regular_files(paths: Sequence[Path], fix: str) -> list[Path]:
    """``paths``, refused unless each is a regular file (after links): a FIFO or a device such
    as /dev/zero would block a reader, or feed a hash for ever."""
    for p in paths:
        if not p.is_file():
            raise CapError(f"{p} is not a regular file (a FIFO, a device, or a link to one); {fix}")
    return list(paths)
