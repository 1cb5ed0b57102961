"""What makes a dataset this dataset: :func:`dataset_identity`, the fingerprint that resuming a run
checks (``train.run_identity``) and an extended model's card names."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from cap_torch.data.root import check_dataset_root, record_command, regular_files


def dataset_identity(root: str | Path) -> dict[str, object]:
    """What makes the dataset at ``root`` this dataset: its resolved path, its frame and episode
    counts and a SHA-256 over its content (``meta/info.json`` without the recorder's timings,
    ``meta/stats.json`` and the ``data/`` parquet files). Two recordings with the same seed and
    config have the same fingerprint."""
    root = check_dataset_root(root)
    info = json.loads((root / "meta" / "info.json").read_bytes())
    timing = info.get("cap_torch", {}).get("counts", {}) if isinstance(info.get("cap_torch"), dict) else {}
    if isinstance(timing, dict):
        timing.pop("timing", None)
    h = hashlib.sha256(json.dumps(info, sort_keys=True).encode())
    again = f"record the dataset again with `{record_command(root)} --overwrite`"
    for path in regular_files([root / "meta" / "stats.json", *sorted((root / "data").glob("*/*.parquet"))], again):
        h.update(path.relative_to(root).as_posix().encode())
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    from cap_torch import schema

    features = info.get("features") if isinstance(info.get("features"), dict) else {}
    return {
        "path": str(root.resolve()),
        # the name a shared copy goes by (the recorder's repo id, cap_torch/<folder>) and the cameras it holds
        "repo_id": f"cap_torch/{root.resolve().name}",
        "cameras": [k for k in schema.CAMERAS if k in features],
        "frames": int(info["total_frames"]),
        "episodes": int(info["total_episodes"]),
        "sha256": h.hexdigest(),
    }
