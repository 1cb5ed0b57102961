"""Writing cap_torch datasets: LeRobot datasets recorded offline and moved into place whole.

:class:`DatasetWriter` records episodes through lerobot's own ``LeRobotDataset.create`` /
``add_frame`` / ``save_episode`` / ``finalize`` into a hidden work folder, fixes the image
statistics, writes the dataset card and only then moves the folder into place, so a killed run
never leaves a folder that loads as if complete; a failed write (a full disk) removes the work
folder, keeps whatever was at the destination and ends in one line naming the free space.
:func:`lerobot_features` gives the LeRobot feature specs it writes; :func:`move_into_place` and
:func:`recover_swap` are the final rename and what finishes one that a killed process left.

Writing goes through lerobot's own ``save_episode``, with three of its per-frame steps replaced,
only while :meth:`DatasetWriter.add_episode` saves an episode and only for the lerobot and
datasets versions they were checked against (:mod:`cap_torch.lerobot_shim`); the files written
are byte for byte those of lerobot's own code.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from cap_torch import lerobot_shim, schema
from cap_torch.atomic import os_error_in, remove_tree, write_error, write_text_atomic
from cap_torch.data.offline import quiet_datasets
from cap_torch.data.stats import image_stats
from cap_torch.data.swap import move_into_place, recover_swap
from cap_torch.errors import CapError


def lerobot_features(
    image_size: int, property_features: Mapping[str, Mapping] | None = None, *, continuous: bool = False, second_camera: str | None = None
) -> dict[str, dict]:
    """The LeRobot ``features`` dict of a cap_torch dataset (names are part of the API);
    ``continuous`` adds the optional continuous affordances (:data:`schema.CONTINUOUS_FEATURES`),
    ``second_camera`` the rig's second camera (:data:`schema.BUMPER` or the oracle :data:`schema.FOVEA`,
    the front image's size)."""
    k = len(schema.AFFORDANCES)
    feats: dict[str, dict] = {
        schema.IMAGE: {"dtype": "image", "shape": (image_size, image_size, 3), "names": ["height", "width", "channels"]},
        schema.STATE: {"dtype": "float32", "shape": (6,), "names": ["x", "y", "theta", "v", "vy", "omega"]},
        schema.ACTION: {"dtype": "float32", "shape": (2,), "names": ["linear", "angular"]},
        schema.AFFORDANCE: {"dtype": "float32", "shape": (k,), "names": list(schema.AFFORDANCES)},
        schema.AFFORDANCE_MASK: {"dtype": "bool", "shape": (k,), "names": list(schema.AFFORDANCES)},
        schema.CATEGORY: {"dtype": "int64", "shape": (1,), "names": list(schema.CATEGORIES)},
        schema.GT_AFFORDANCE: {"dtype": "float32", "shape": (k,), "names": list(schema.AFFORDANCES)},
        schema.GT_CATEGORY: {"dtype": "int64", "shape": (1,), "names": list(schema.CATEGORIES)},
        schema.GT_OBJECT_ID: {"dtype": "int64", "shape": (1,), "names": None},
    }
    if second_camera is not None:
        if second_camera not in schema.CAMERAS[1:]:
            raise CapError(f"second_camera={second_camera!r} is not one of {list(schema.CAMERAS[1:])}")
        feats[second_camera] = dict(feats[schema.IMAGE])
    if continuous:
        c = list(schema.CONTINUOUS)
        feats[schema.CONTINUOUS_VALUE] = {"dtype": "float32", "shape": (len(c),), "names": c}
        feats[schema.CONTINUOUS_MASK] = {"dtype": "bool", "shape": (len(c),), "names": c}
        feats[schema.CONTINUOUS_CENSORED] = {"dtype": "bool", "shape": (len(c),), "names": c}
    for name, spec in (property_features or {}).items():
        key = name if name.startswith("gt.") else f"gt.{name}"
        feats[key] = {"dtype": spec.get("dtype", "float32"), "shape": tuple(spec.get("shape", (1,))), "names": spec.get("names")}
    return feats


class DatasetWriter:
    """Record episodes into a LeRobot dataset at ``root``, atomically.

    Frames go to ``.<root>.partial`` first; :meth:`finalize` closes lerobot's writers, rewrites
    the image statistics, writes the dataset card and renames the folder to ``root``.
    ``overwrite=True`` replaces an existing dataset only at that final rename, which checks
    again that ``root`` did not appear meanwhile. A write that fails (a full disk) removes the
    work folder and raises a :class:`CapError`; ``root`` is left as it was.
    """

    def __init__(
        self,
        root: str | Path,
        *,
        fps: float,
        image_size: int,
        property_features: Mapping[str, Mapping] | None = None,
        continuous: bool = False,
        second_camera: str | None = None,
        repo_id: str | None = None,
        overwrite: bool = False,
        robot_type: str = "cap_torch_office_robot",
    ) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        quiet_datasets()
        self.root = Path(root)
        if self.root.exists() and not overwrite:
            raise CapError(
                f"output folder {self.root} already exists; choose another --out, or pass "
                "--overwrite to replace it"
            )
        if not (8 <= image_size <= 512):
            raise CapError(f"image_size={image_size} is outside 8..512")
        self.overwrite = overwrite
        self.work = self.root.with_name(f".{self.root.name}.partial")
        self.repo_id = repo_id or f"cap_torch/{self.root.name}"
        self.image_size = image_size
        self.features = lerobot_features(image_size, property_features, continuous=continuous, second_camera=second_camera)
        with self._writing():
            recover_swap(self.root)
            if self.work.exists():
                shutil.rmtree(self.work)
            self.work.parent.mkdir(parents=True, exist_ok=True)
            self._dataset = LeRobotDataset.create(
                repo_id=self.repo_id,
                fps=int(round(fps)),
                features=self.features,
                root=self.work,
                robot_type=robot_type,
                use_videos=False,
            )
        # every frame's image of each camera, for the statistics over all pixels
        self._all_images: dict[str, list[np.ndarray]] = {k: [] for k, v in self.features.items() if v["dtype"] == "image"}
        self.n_frames = 0
        self.n_episodes = 0

    def add_episode(self, frames: Sequence[Mapping[str, object]], task: str = "affordance experiments") -> None:
        """Add one episode; each frame maps feature names of :func:`lerobot_features` to values."""
        if not frames:
            raise CapError("an episode needs at least one frame")
        for frame in frames:
            row = {"task": task}
            for key, spec in self.features.items():
                if key not in frame:
                    raise CapError(f"frame is missing feature {key!r}")
                value = frame[key]
                if spec["dtype"] == "image":
                    img = np.asarray(value)
                    if img.dtype != np.uint8 or img.shape != (self.image_size, self.image_size, 3):
                        raise CapError(
                            f"{key} must be uint8 {(self.image_size, self.image_size, 3)}, got "
                            f"{img.dtype} {img.shape}"
                        )
                    self._all_images[key].append(img)
                    row[key] = img
                else:
                    row[key] = np.asarray(value, dtype=spec["dtype"]).reshape(spec["shape"])
            self._dataset.add_frame(row)
        with self._writing(), warnings.catch_warnings(), lerobot_shim.faster_save_episode({k: v[-len(frames) :] for k, v in self._all_images.items()}):
            # lerobot's histogram of the bool mask casts to uint8 and says so on every episode
            warnings.filterwarnings("ignore", message="Converting input from bool", category=RuntimeWarning)
            self._dataset.save_episode()
        self.n_frames += len(frames)
        self.n_episodes += 1

    def finalize(self, card: str = "", extra_info: Mapping[str, object] | None = None) -> Path:
        """Close the dataset, fix its statistics, write the card, move it into place."""
        if self.n_episodes == 0:
            raise CapError("no episodes were recorded; nothing to finalize")
        with self._writing():
            self._finalize(card, extra_info)
        self._all_images.clear()
        return self.root

    @contextlib.contextmanager
    def _writing(self):
        """Turn a failed write into one line, removing the half-written work folder."""
        try:
            yield
        except Exception as exc:
            cause = os_error_in(exc)
            if cause is None or isinstance(exc, CapError):
                raise
            remove_tree(self.work)
            raise write_error(self.work, cause, f"nothing at {self.root} was changed; free some space and record again") from None

    def _finalize(self, card: str, extra_info: Mapping[str, object] | None) -> None:
        from lerobot.datasets.utils import write_stats

        self._dataset.finalize()
        # the PNGs lerobot wrote while recording are embedded in the parquet files by now
        shutil.rmtree(self.work / "images", ignore_errors=True)
        stats = dict(self._dataset.meta.stats or {})
        for key, images in self._all_images.items():
            stats[key] = image_stats(np.stack(images))
        write_stats(stats, self.work)
        info_path = self.work / "meta" / "info.json"
        info = json.loads(info_path.read_text())
        info["cap_torch"] = {
            "affordances": list(schema.AFFORDANCES),
            "categories": list(schema.CATEGORIES),
            **dict(extra_info or {}),
        }
        write_text_atomic(info_path, json.dumps(info, indent=4))
        write_text_atomic(self.work / "README.md", card or default_card(self.repo_id, self.n_episodes, self.n_frames))
        move_into_place(self.work, self.root, overwrite=self.overwrite)


def default_card(repo_id: str, n_episodes: int, n_frames: int) -> str:
    return (
        f"# {repo_id}\n\nA cap_torch affordance dataset: {n_episodes} episodes, {n_frames} frames.\n\n"
        f"Affordances (index order): {', '.join(schema.AFFORDANCES)}.\n"
        f"Categories (index order): {', '.join(schema.CATEGORIES)}.\n"
    )
