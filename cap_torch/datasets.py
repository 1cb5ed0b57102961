"""Where a missing recording comes from: the simulator's command line, in a subprocess.

The learners (``train.py``, ``python -m cap_torch.experiments``) never import the simulator; when
the dataset they are given does not exist they may have it recorded by
``python -m cap_torch.sim record`` in a child process, and read it as any other dataset.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from cap_torch.errors import CapError


def record_if_missing(root: str | Path, preset: str, episodes: int) -> Path:
    """``root``; when it does not exist and ``episodes`` > 0, first recorded by
    ``python -m cap_torch.sim record --config PRESET --out ROOT --episodes N --seed 0`` in a child
    process. A failed recording is one :class:`CapError` line."""
    root = Path(root)
    if root.exists() or episodes <= 0:
        return root
    cmd = [sys.executable, "-m", "cap_torch.sim", "record", "--config", preset, "--out", str(root),
           "--episodes", str(episodes), "--seed", "0"]
    print(f"no dataset at {root}; recording one: {' '.join(cmd[1:])}", file=sys.stderr)
    done = subprocess.run(cmd)
    if done.returncode != 0 or not root.exists():
        raise CapError(f"recording the dataset at {root} failed (exit {done.returncode}); run the command above by hand")
    return root
