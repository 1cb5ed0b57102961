"""The results cache: one JSON document per unit under ``OUT/cache/<key>.json``.

A unit's key (:func:`key`) hashes its settings, a fingerprint of the frames it uses and the
source of the code that computes it (:func:`code_version`), so a re-run recomputes only units
whose inputs changed. Entries are written through :func:`cap_torch.atomic.write_text_atomic`.
"""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

import numpy as np

import cap_torch
from cap_torch.atomic import write_text_atomic
from cap_torch.data import Frames

_PKG = Path(cap_torch.__file__).resolve().parent
#: Sources whose change invalidates cached results.
CODE_PATHS = ("classic", "models", "experiments", "metrics.py", "inference.py", "utility.py", "data")
#: ...except those that only render cached results (tables and figures are remade on every run).
RENDERING = ("experiments/report.py", "experiments/claims.py", "experiments/plots.py")
#: Bumped whenever what a cached unit means changes (2: new affordances by the libraries' learners).
CACHE_SCHEMA = 2


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """Hash of the sources, taken once per process: the code that was imported computes the results."""
    h = hashlib.sha256(f"{cap_torch.__version__}/schema{CACHE_SCHEMA}".encode())
    for rel in CODE_PATHS:
        path = _PKG / rel
        for f in sorted(path.rglob("*.py")) if path.is_dir() else [path]:
            if f.is_file() and f.relative_to(_PKG).as_posix() not in RENDERING:
                h.update(str(f.relative_to(_PKG)).encode())
                h.update(f.read_bytes())
    return h.hexdigest()[:16]


def fingerprint(frames: Frames) -> str:
    """Hash of everything a learner or an evaluation reads from ``frames``."""
    h = hashlib.sha256()
    for a in (frames.images, frames.affordance, frames.affordance_mask, frames.category,
              frames.gt_affordance, frames.gt_category, frames.object_id):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(repr((frames.affordance_names, frames.category_names)).encode())
    return h.hexdigest()[:16]


def key(payload: dict) -> str:
    """The cache key of ``payload`` (a unit's description, or a fitted learner's in one process)."""
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:20]


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"cannot store {type(o)} in the results cache")


class Cache:
    """JSON results under ``root``."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def get(self, key: str) -> dict | None:
        path = self.root / f"{key}.json"
        if not path.is_file():
            return None
        try:
            entry = json.loads(path.read_text())
        except (OSError, ValueError, RecursionError):  # damaged (JSONDecodeError, UnicodeDecodeError): computed again
            return None
        return entry if isinstance(entry, dict) else None

    def put(self, key: str, value: dict) -> None:
        write_text_atomic(self.root / f"{key}.json", json.dumps(value, default=_json_default))
