"""cap_torch datasets on disk: LeRobot datasets written and read offline.

:class:`DatasetWriter` records episodes through lerobot's own ``LeRobotDataset.create`` /
``add_frame`` / ``save_episode`` / ``finalize`` into a hidden work folder, fixes the image
statistics, writes the dataset card and only then moves the folder into place, so a killed run
never leaves a folder that loads as if complete. :func:`load_frames` reads one back with
``LeRobotDataset(repo_id, root=...)`` into NumPy arrays (:class:`Frames`), after checking the
files lerobot would otherwise try to fetch from the network.

Writing goes through lerobot's own ``save_episode``, with three of its per-frame steps replaced,
only while :meth:`DatasetWriter.add_episode` saves an episode and only for the lerobot and
datasets versions they were checked against (:mod:`cap_torch.lerobot_shim`); the files written
are byte for byte those of lerobot's own code.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from cap_torch import features as ft
from cap_torch import lerobot_shim
from cap_torch.atomic import write_text_atomic
from cap_torch.errors import CapError

# lerobot reaches for the Hub when a local dataset looks incomplete; cap_torch never downloads.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

#: The files a finalized LeRobot v3 dataset must have before lerobot is allowed to open it.
_REQUIRED_FILES = ("meta/info.json", "meta/stats.json", "meta/tasks.parquet")
_REQUIRED_DIRS = ("data", "meta/episodes")


@dataclass
class Frames:
    """A set of recorded frames as NumPy arrays (F frames, K affordances).

    Experiment outcomes (``affordance``, ``affordance_mask``, ``category``) are what learners
    train on; ``gt_*`` fields are the simulator's truth and are for evaluation only.
    """

    images: np.ndarray  # (F, H, W, 3) uint8
    state: np.ndarray  # (F, 6) float32
    action: np.ndarray  # (F, 2) float32
    affordance: np.ndarray  # (F, K) float32, UNKNOWN_AFFORDANCE where not measured
    affordance_mask: np.ndarray  # (F, K) bool
    category: np.ndarray  # (F,) int64, UNKNOWN_CATEGORY where not given
    gt_affordance: np.ndarray  # (F, K) float32 in {0, 1}
    gt_category: np.ndarray  # (F,) int64
    object_id: np.ndarray  # (F,) int64
    episode: np.ndarray  # (F,) int64
    properties: dict[str, np.ndarray] = field(default_factory=dict)  # gt.<name> -> (F, ...)
    affordance_names: tuple[str, ...] = ft.AFFORDANCES
    category_names: tuple[str, ...] = ft.CATEGORIES
    fps: float = 4.0

    def __post_init__(self) -> None:
        n = len(self.images)
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray) and len(v) != n:
                raise CapError(f"Frames.{f.name} has {len(v)} rows, images has {n}")
        for name, v in self.properties.items():
            if len(v) != n:
                raise CapError(f"Frames.properties[{name!r}] has {len(v)} rows, images has {n}")

    def __len__(self) -> int:
        return len(self.images)

    @property
    def image_size(self) -> tuple[int, int]:
        return tuple(self.images.shape[1:3])

    @property
    def labelled(self) -> np.ndarray:
        """(F,) bool: frames with at least one affordance outcome or a category label."""
        return self.affordance_mask.any(1) | (self.category >= 0)

    def subset(self, idx) -> Frames:
        """The frames selected by an index array or boolean mask (copies)."""
        idx = np.asarray(idx)
        arrays = {
            f.name: getattr(self, f.name)[idx]
            for f in fields(self)
            if isinstance(getattr(self, f.name), np.ndarray)
        }
        props = {k: v[idx] for k, v in self.properties.items()}
        return replace(self, **arrays, properties=props)

    @staticmethod
    def concat(parts: Sequence[Frames]) -> Frames:
        """Frames of ``parts`` one after the other (names and fps from the first)."""
        if not parts:
            raise CapError("Frames.concat needs at least one part")
        first = parts[0]
        arrays = {
            f.name: np.concatenate([getattr(p, f.name) for p in parts])
            for f in fields(first)
            if isinstance(getattr(first, f.name), np.ndarray)
        }
        props = {k: np.concatenate([p.properties[k] for p in parts]) for k in first.properties}
        return replace(first, **arrays, properties=props)


def split_by_object(frames: Frames, fractions: Sequence[float], seed: int = 0) -> list[Frames]:
    """Split frames into parts of disjoint object instances, sized roughly by ``fractions``.

    Objects are shuffled within each true category and dealt out category by category, so each
    part keeps the category balance; the split depends only on ``seed`` and the object ids.
    """
    fr = np.asarray(fractions, dtype=float)
    if fr.ndim != 1 or len(fr) < 1 or (fr < 0).any() or not np.isclose(fr.sum(), 1.0):
        raise CapError(f"split fractions must be non-negative and sum to 1, got {list(fractions)}")
    rng = np.random.default_rng(seed)
    edges = np.cumsum(fr)[:-1]
    part_of_object: dict[int, int] = {}
    objects = np.unique(frames.object_id)
    obj_cat = {int(o): int(frames.gt_category[frames.object_id == o][0]) for o in objects}
    for c in sorted(set(obj_cat.values())):
        objs = np.array(sorted(o for o, oc in obj_cat.items() if oc == c))
        objs = objs[rng.permutation(len(objs))]
        # systematic sampling: one random offset per category keeps every part's share exact
        # in expectation, even for categories with a single object
        u = (np.arange(len(objs)) + rng.uniform()) / len(objs)
        for o, p in zip(objs, np.searchsorted(edges, u, side="right")):
            part_of_object[int(o)] = int(p)
    part = np.array([part_of_object[int(o)] for o in frames.object_id], dtype=int)
    return [frames.subset(np.flatnonzero(part == p)) for p in range(len(fr))]


def lerobot_features(
    image_size: int, property_features: Mapping[str, Mapping] | None = None
) -> dict[str, dict]:
    """The LeRobot ``features`` dict of a cap_torch dataset (names are part of the API)."""
    k = len(ft.AFFORDANCES)
    feats: dict[str, dict] = {
        ft.IMAGE: {"dtype": "image", "shape": (image_size, image_size, 3), "names": ["height", "width", "channels"]},
        ft.STATE: {"dtype": "float32", "shape": (6,), "names": ["x", "y", "theta", "v", "vy", "omega"]},
        ft.ACTION: {"dtype": "float32", "shape": (2,), "names": ["linear", "angular"]},
        ft.AFFORDANCE: {"dtype": "float32", "shape": (k,), "names": list(ft.AFFORDANCES)},
        ft.AFFORDANCE_MASK: {"dtype": "bool", "shape": (k,), "names": list(ft.AFFORDANCES)},
        ft.CATEGORY: {"dtype": "int64", "shape": (1,), "names": list(ft.CATEGORIES)},
        ft.GT_AFFORDANCE: {"dtype": "float32", "shape": (k,), "names": list(ft.AFFORDANCES)},
        ft.GT_CATEGORY: {"dtype": "int64", "shape": (1,), "names": list(ft.CATEGORIES)},
        ft.GT_OBJECT_ID: {"dtype": "int64", "shape": (1,), "names": None},
    }
    for name, spec in (property_features or {}).items():
        key = name if name.startswith("gt.") else f"gt.{name}"
        feats[key] = {"dtype": spec.get("dtype", "float32"), "shape": tuple(spec.get("shape", (1,))), "names": spec.get("names")}
    return feats


def _image_stats(images: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel statistics in [0, 1], shaped (3, 1, 1) as lerobot expects.

    Computed in float64 over every pixel: lerobot 0.4.4 sums uint8 images in their own dtype.
    """
    # uint8 pixels take 256 values: per-channel histograms give the same numbers as sorting
    # every pixel (np.quantile's linear method included) at a fraction of the cost
    flat = images.reshape(-1, 3)  # (F*H*W, 3) uint8
    hist = np.stack([np.bincount(flat[:, c], minlength=256) for c in range(3)])  # (3, 256)
    levels = np.arange(256, dtype=np.float64) / 255.0  # (256,)
    n = flat.shape[0]
    mean = hist @ levels / n  # (3,)
    cum = np.cumsum(hist, axis=1)  # (3, 256)
    stats = {
        "min": levels[np.argmax(hist > 0, axis=1)],
        "max": levels[255 - np.argmax(hist[:, ::-1] > 0, axis=1)],
        "mean": mean,
        "std": np.sqrt(np.maximum(hist @ levels**2 / n - mean**2, 0.0)),
    }
    for q in (0.01, 0.10, 0.50, 0.90, 0.99):
        pos = q * (n - 1)
        lo, frac = int(np.floor(pos)), pos - np.floor(pos)
        v_lo = levels[[np.searchsorted(cum[c], lo, side="right") for c in range(3)]]
        v_hi = levels[[np.searchsorted(cum[c], min(lo + 1, n - 1), side="right") for c in range(3)]]
        stats[f"q{int(round(q * 100)):02d}"] = v_lo + frac * (v_hi - v_lo)
    out = {k: v.reshape(3, 1, 1) for k, v in stats.items()}
    out["count"] = np.array([len(images)])
    return out


class DatasetWriter:
    """Record episodes into a LeRobot dataset at ``root``, atomically.

    Frames go to ``<root>.partial`` first; :meth:`finalize` closes lerobot's writers, rewrites
    the image statistics, writes the dataset card and renames the folder to ``root``.
    ``overwrite=True`` replaces an existing dataset only at that final rename.
    """

    def __init__(
        self,
        root: str | Path,
        *,
        fps: float,
        image_size: int,
        property_features: Mapping[str, Mapping] | None = None,
        repo_id: str | None = None,
        overwrite: bool = False,
        robot_type: str = "cap_torch_office_robot",
    ) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        _quiet_datasets()
        self.root = Path(root)
        if self.root.exists() and not overwrite:
            raise CapError(
                f"output folder {self.root} already exists; choose another --out, or pass "
                "--overwrite to replace it"
            )
        if not (8 <= image_size <= 512):
            raise CapError(f"image_size={image_size} is outside 8..512")
        self.work = self.root.with_name(f".{self.root.name}.partial")
        if self.work.exists():
            shutil.rmtree(self.work)
        self.work.parent.mkdir(parents=True, exist_ok=True)
        self.repo_id = repo_id or f"cap_torch/{self.root.name}"
        self.image_size = image_size
        self.features = lerobot_features(image_size, property_features)
        self._dataset = LeRobotDataset.create(
            repo_id=self.repo_id,
            fps=int(round(fps)),
            features=self.features,
            root=self.work,
            robot_type=robot_type,
            use_videos=False,
        )
        self._all_images: list[np.ndarray] = []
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
                    self._all_images.append(img)
                    row[key] = img
                else:
                    row[key] = np.asarray(value, dtype=spec["dtype"]).reshape(spec["shape"])
            self._dataset.add_frame(row)
        with warnings.catch_warnings(), lerobot_shim.faster_save_episode(self._all_images[-len(frames) :]):
            # lerobot's histogram of the bool mask casts to uint8 and says so on every episode
            warnings.filterwarnings("ignore", message="Converting input from bool", category=RuntimeWarning)
            self._dataset.save_episode()
        self.n_frames += len(frames)
        self.n_episodes += 1

    def finalize(self, card: str = "", extra_info: Mapping[str, object] | None = None) -> Path:
        """Close the dataset, fix its statistics, write the card, move it into place."""
        from lerobot.datasets.utils import write_stats

        if self.n_episodes == 0:
            raise CapError("no episodes were recorded; nothing to finalize")
        self._dataset.finalize()
        # the PNGs lerobot wrote while recording are embedded in the parquet files by now
        shutil.rmtree(self.work / "images", ignore_errors=True)
        stats = dict(self._dataset.meta.stats or {})
        stats[ft.IMAGE] = _image_stats(np.stack(self._all_images))
        write_stats(stats, self.work)
        info_path = self.work / "meta" / "info.json"
        info = json.loads(info_path.read_text())
        info["cap_torch"] = {
            "affordances": list(ft.AFFORDANCES),
            "categories": list(ft.CATEGORIES),
            **dict(extra_info or {}),
        }
        write_text_atomic(info_path, json.dumps(info, indent=4))
        write_text_atomic(self.work / "README.md", card or default_card(self.repo_id, self.n_episodes, self.n_frames))
        if self.root.exists():
            trash = self.root.with_name(f".{self.root.name}.old")
            if trash.exists():
                shutil.rmtree(trash)
            os.replace(self.root, trash)
            os.replace(self.work, self.root)
            shutil.rmtree(trash)
        else:
            os.replace(self.work, self.root)
        self._all_images.clear()
        return self.root


def _quiet_datasets() -> None:
    import datasets

    datasets.disable_progress_bars()


def default_card(repo_id: str, n_episodes: int, n_frames: int) -> str:
    return (
        f"# {repo_id}\n\nA cap_torch affordance dataset: {n_episodes} episodes, {n_frames} frames.\n\n"
        f"Affordances (index order): {', '.join(ft.AFFORDANCES)}.\n"
        f"Categories (index order): {', '.join(ft.CATEGORIES)}.\n"
    )


def check_dataset_root(root: str | Path) -> Path:
    """Raise a :class:`CapError` unless ``root`` holds a complete cap_torch dataset."""
    root = Path(root)
    if not root.is_dir():
        partial = root.with_name(f".{root.name}.partial")
        hint = f" (an unfinished recording is in {partial})" if partial.exists() else ""
        raise CapError(
            f"no dataset at {root}{hint}; record one with `python -m cap_torch.sim record --out {root}` "
            "or `make dataset`"
        )
    missing = [p for p in _REQUIRED_FILES if not (root / p).is_file()]
    missing += [p for p in _REQUIRED_DIRS if not (root / p).is_dir()]
    if missing:
        raise CapError(
            f"dataset at {root} is incomplete (missing {', '.join(missing)}); it was not finalized. "
            "Record it again with `python -m cap_torch.sim record --overwrite ...`"
        )
    info = json.loads((root / "meta" / "info.json").read_text())
    absent = [k for k in ft.REQUIRED_FEATURES if k not in info.get("features", {})]
    if absent:
        raise CapError(
            f"dataset at {root} has no feature(s) {absent}; it was not recorded by cap_torch.sim "
            "(or by an older version); record it again with `python -m cap_torch.sim record`"
        )
    return root


def load_frames(root: str | Path, repo_id: str | None = None) -> Frames:
    """Read every frame of the dataset at ``root`` with ``LeRobotDataset``, offline."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = check_dataset_root(root)
    _quiet_datasets()
    try:
        ds = LeRobotDataset(repo_id or f"cap_torch/{root.name}", root=root)
    except Exception as exc:  # lerobot raises many types for a damaged dataset
        raise CapError(f"lerobot could not open the dataset at {root}: {exc}") from None
    hf = ds.hf_dataset.with_format("numpy")
    info = ds.meta.info
    cols = {}
    for key in hf.column_names:
        if key == ft.IMAGE:
            continue
        cols[key] = np.asarray(hf[key])
    images = _decode_images(ds.hf_dataset, ft.IMAGE)
    names = info["features"][ft.AFFORDANCE].get("names") or list(ft.AFFORDANCES)
    cat_names = info["features"][ft.CATEGORY].get("names") or list(ft.CATEGORIES)
    props = {
        k[len("gt.") :]: cols[k]
        for k in cols
        if k.startswith("gt.") and k not in (ft.GT_AFFORDANCE, ft.GT_CATEGORY, ft.GT_OBJECT_ID)
    }
    return Frames(
        images=images,
        state=cols[ft.STATE].astype(np.float32),
        action=cols[ft.ACTION].astype(np.float32),
        affordance=cols[ft.AFFORDANCE].astype(np.float32),
        affordance_mask=cols[ft.AFFORDANCE_MASK].astype(bool),
        category=cols[ft.CATEGORY].reshape(-1).astype(np.int64),
        gt_affordance=cols[ft.GT_AFFORDANCE].astype(np.float32),
        gt_category=cols[ft.GT_CATEGORY].reshape(-1).astype(np.int64),
        object_id=cols[ft.GT_OBJECT_ID].reshape(-1).astype(np.int64),
        episode=cols["episode_index"].reshape(-1).astype(np.int64),
        properties=props,
        affordance_names=tuple(names),
        category_names=tuple(cat_names),
        fps=float(info["fps"]),
    )


def _decode_images(hf_dataset, key: str) -> np.ndarray:
    """Decode the PNG column of a datasets.Dataset into (F, H, W, 3) uint8."""
    import io

    from PIL import Image

    raw = hf_dataset.with_format(None).cast_column(key, _image_feature(decode=False))[key]
    out = None
    for i, item in enumerate(raw):
        data = item["bytes"] if item.get("bytes") is not None else Path(item["path"]).read_bytes()
        img = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
        if out is None:
            out = np.empty((len(raw), *img.shape), dtype=np.uint8)
        out[i] = img
    return out if out is not None else np.zeros((0, 1, 1, 3), dtype=np.uint8)


def _image_feature(decode: bool):
    import datasets

    return datasets.Image(decode=decode)
