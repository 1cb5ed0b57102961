"""Runs as LeRobot datasets (lerobot's own ``LeRobotDataset.create / add_frame / save_episode``).

Per frame: ``observation.image`` (colour), ``observation.depth`` (metres, NaN -> 0 = no return),
``observation.state`` (x, y, heading), ``action`` (forward speed, turn rate) and the robot's own
traversability signals: ``label`` (1 drove freely, -1 stopped by the terrain, 0 neither),
``bumper``, ``current``, ``slip``. The dataset is written into a hidden folder and renamed into
place once complete; :func:`read_episodes` reads one back with plain ``LeRobotDataset``.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from cap_torch.atomic import remove_tree
from cap_torch.errors import CapError

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")


def features(h: int, w: int) -> dict:
    return {
        "observation.image": {"dtype": "image", "shape": (h, w, 3), "names": ["height", "width", "channels"]},
        "observation.depth": {"dtype": "float32", "shape": (h, w), "names": ["height", "width"]},
        "observation.state": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "heading"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["linear", "angular"]},
        "label": {"dtype": "int64", "shape": (1,), "names": None},
        "signals": {"dtype": "float32", "shape": (3,), "names": ["bumper", "current", "slip"]},
    }


def write_dataset(root: Path, episodes: list[list[dict]], fps: float, overwrite: bool = False, task: str = "drive") -> Path:
    """Write ``episodes`` (lists of :class:`~cap_torch.nav.loop.Navigator` frame records) to ``root``."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    episodes = [e for e in episodes if e]
    if not episodes:
        raise CapError("nothing to record: the run has no frames")
    check_out(root, overwrite)
    work = root.with_name(f".{root.name}.partial-{os.getpid()}")  # this writer's own
    remove_tree(work)
    work.parent.mkdir(parents=True, exist_ok=True)
    h, w = episodes[0][0]["rgb"].shape[:2]
    ds = LeRobotDataset.create(repo_id=f"cap_torch/{root.name}", fps=int(round(fps)), features=features(h, w),
                               root=work, robot_type="cap_torch_lagr", use_videos=False)
    for ep in episodes:
        for f in ep:
            ds.add_frame({
                "task": task,
                "observation.image": f["rgb"],
                "observation.depth": np.nan_to_num(f["depth"], nan=0.0).astype(np.float32),
                "observation.state": np.asarray(f["pose"], np.float32),
                "action": np.asarray(f["cmd"], np.float32),
                "label": np.array([f["label"]], np.int64),
                "signals": np.array([f["bumper"], f["current"], f["slip"]], np.float32),
            })
        ds.save_episode()
    ds.finalize()
    shutil.rmtree(work / "images", ignore_errors=True)
    if root.exists() or root.is_symlink():
        remove_tree(root)  # a link is removed, never followed
    os.replace(work, root)
    return root


def check_out(root: Path, overwrite: bool) -> None:
    """Refuse ``--out`` before a run when the recording could not be written there."""
    if (root.exists() or root.is_symlink()) and not overwrite:
        raise CapError(f"output folder {root} already exists; choose another --out, or pass --overwrite=true")
    for folder in root.parents:
        if folder.exists() and not folder.is_dir():
            raise CapError(f"--out={root}: {folder} is a file, not a folder; choose another --out")


def read_episodes(root: Path) -> list[list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """(rgb, depth, pose) frames per episode of a dataset written by :func:`write_dataset`."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise CapError(f"{root} is not a recorded nav dataset (no meta/info.json); record one with "
                       "`python -m cap_torch.nav run --record=true`")
    ds = LeRobotDataset(f"cap_torch/{root.name}", root=root)
    if "observation.depth" not in ds.features:
        raise CapError(f"dataset {root} has no 'observation.depth'; it was not recorded by cap_torch.nav")
    out: dict[int, list] = {}
    for i in range(len(ds)):
        item = ds[i]
        rgb = (item["observation.image"].numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8)
        depth = item["observation.depth"].numpy()
        depth = np.where(depth > 0, depth, np.nan).astype(np.float32)
        out.setdefault(int(item["episode_index"]), []).append((rgb, depth, item["observation.state"].numpy()))
    return [out[k] for k in sorted(out)]
