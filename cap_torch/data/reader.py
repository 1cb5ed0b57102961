"""cap_torch datasets on disk: LeRobot datasets written and read offline.

:class:`DatasetWriter` records episodes through lerobot's own ``LeRobotDataset.create`` /
``add_frame`` / ``save_episode`` / ``finalize`` into a hidden work folder, fixes the image
statistics, writes the dataset card and only then moves the folder into place, so a killed run
never leaves a folder that loads as if complete; a failed write (a full disk) removes the work
folder, keeps whatever was at the destination and ends in one line naming the free space.
:func:`load_frames` reads one back into NumPy arrays (:class:`Frames`) through lerobot's own
``LeRobotDataset``, offline. It first checks the files cheaply with pyarrow (``meta/info.json``,
``meta/stats.json``, the parquet files under ``meta/`` and ``data/``, every listed column, the
frame count, the feature names and shapes; the images are not decoded there), so every damaged
file is reported by name; whatever lerobot still refuses ends in one error naming the dataset.
The copy lerobot makes in the ``datasets`` cache goes to a temporary folder, removed
afterwards, never to the home folder; ``tests/test_data.py`` compares the arrays with what
``LeRobotDataset`` returns frame by frame. :func:`dataset_identity` fingerprints a dataset
for resuming.

Writing goes through lerobot's own ``save_episode``, with three of its per-frame steps replaced,
only while :meth:`DatasetWriter.add_episode` saves an episode and only for the lerobot and
datasets versions they were checked against (:mod:`cap_torch.lerobot_shim`); the files written
are byte for byte those of lerobot's own code.
"""

from __future__ import annotations

import contextlib
import hashlib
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
from cap_torch.atomic import brief, os_error_in, remove_tree, write_error, write_text_atomic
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
        self.overwrite = overwrite
        self.work = self.root.with_name(f".{self.root.name}.partial")
        self.repo_id = repo_id or f"cap_torch/{self.root.name}"
        self.image_size = image_size
        self.features = lerobot_features(image_size, property_features)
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
        with self._writing(), warnings.catch_warnings(), lerobot_shim.faster_save_episode(self._all_images[-len(frames) :]):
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
        move_into_place(self.work, self.root, overwrite=self.overwrite)


def recover_swap(root: str | Path) -> None:
    """Finish what a process killed inside :func:`move_into_place` left: put ``.<root>.old``
    back when ``root`` is missing, else remove it."""
    root = Path(root)
    trash = root.with_name(f".{root.name}.old")
    if trash.exists():
        if root.exists():
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(trash, root)


def move_into_place(work: Path, root: Path, *, overwrite: bool) -> None:
    """Rename the finished folder ``work`` to ``root`` (replacing it only with ``overwrite``).

    ``root`` is checked again here, at the very end: a folder that appeared there while this
    one was written is never replaced without ``overwrite``.
    """
    if root.exists() and not overwrite:
        remove_tree(work)
        raise CapError(
            f"{root} appeared while this recording ran (another writer?) and was kept; this recording "
            "was discarded. Choose another --out, or pass --overwrite to replace it"
        )
    if root.exists():
        trash = root.with_name(f".{root.name}.old")
        if trash.exists():
            shutil.rmtree(trash)
        os.replace(root, trash)
        os.replace(work, root)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(work, root)


def _quiet_datasets() -> None:
    import datasets

    datasets.disable_progress_bars()


def default_card(repo_id: str, n_episodes: int, n_frames: int) -> str:
    return (
        f"# {repo_id}\n\nA cap_torch affordance dataset: {n_episodes} episodes, {n_frames} frames.\n\n"
        f"Affordances (index order): {', '.join(ft.AFFORDANCES)}.\n"
        f"Categories (index order): {', '.join(ft.CATEGORIES)}.\n"
    )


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
    absent = [k for k in ft.REQUIRED_FEATURES if k not in info["features"]]
    if absent:
        raise CapError(
            f"dataset at {root} has no feature(s) {absent}; it was not recorded by cap_torch.sim "
            "(or by an older version); record it again with `python -m cap_torch.sim record`"
        )
    return root


def _read_parquet(path: Path, fix: str, columns: Sequence[str] | None = None):
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path, columns=list(columns) if columns is not None else None)
        table.column_names  # noqa: B018 - a damaged schema fails here, with the file still known
        return table
    except (pa.ArrowException, OSError, ValueError, UnicodeDecodeError) as exc:
        raise CapError(f"{path} is damaged or truncated ({brief(exc, 120)}); {fix}") from None


def _column(table, key: str, spec: Mapping, n: int, where: str) -> np.ndarray:
    """Column ``key`` as a NumPy array ``(n, *shape)`` of the feature's dtype."""
    import pyarrow as pa

    shape = tuple(spec["shape"])
    if key not in table.column_names:
        raise CapError(f"{where} has no column {key!r} although meta/info.json lists it")
    col = table.column(key).combine_chunks()
    if col.null_count:
        raise CapError(f"{where}: column {key!r} has {col.null_count} missing value(s)")
    while pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
        col = col.flatten()
        if col.null_count:
            raise CapError(f"{where}: column {key!r} has missing values")
    try:
        values = np.asarray(col.to_numpy(zero_copy_only=False)).astype(spec["dtype"])
    except (pa.ArrowException, TypeError, ValueError) as exc:
        raise CapError(f"{where}: column {key!r} cannot be read as {spec['dtype']} ({brief(exc)})") from None
    size = int(np.prod(shape))
    if values.size != n * size:
        raise CapError(f"{where}: column {key!r} holds {values.size} values, {n} frames of shape {list(shape)} need {n * size}")
    return values.reshape(n, *shape)


def load_frames(root: str | Path, repo_id: str | None = None) -> Frames:
    """Read every frame of the dataset at ``root`` with ``LeRobotDataset``, offline, into
    :class:`Frames`.

    The files are checked first (:func:`_check_files`), so a damaged one ends in a
    :class:`CapError` that names it; whatever lerobot still refuses ends in one that names
    ``root``. ``repo_id`` is the id lerobot is given (``cap_torch/<folder name>`` by default).
    """
    root = check_dataset_root(root)
    info = json.loads((root / "meta" / "info.json").read_bytes())
    feats = info["features"]
    keys = _check_files(root, info)
    cols, images = _read_with_lerobot(root, repo_id or f"cap_torch/{root.name}", keys, feats)
    n = len(images)
    props = {
        k[len("gt.") :]: cols[k]
        for k in cols
        if k.startswith("gt.") and k not in (ft.GT_AFFORDANCE, ft.GT_CATEGORY, ft.GT_OBJECT_ID)
    }
    return Frames(
        images=images,
        state=cols[ft.STATE].astype(np.float32),
        action=cols[ft.ACTION].astype(np.float32),
        affordance=cols[ft.AFFORDANCE].reshape(n, -1).astype(np.float32),
        affordance_mask=cols[ft.AFFORDANCE_MASK].reshape(n, -1).astype(bool),
        category=cols[ft.CATEGORY].reshape(-1).astype(np.int64),
        gt_affordance=cols[ft.GT_AFFORDANCE].reshape(n, -1).astype(np.float32),
        gt_category=cols[ft.GT_CATEGORY].reshape(-1).astype(np.int64),
        object_id=cols[ft.GT_OBJECT_ID].reshape(-1).astype(np.int64),
        episode=cols["episode_index"].reshape(-1).astype(np.int64),
        properties=props,
        affordance_names=tuple(_names(feats[ft.AFFORDANCE], ft.AFFORDANCES, f"dataset at {root}")),
        category_names=tuple(_names(feats[ft.CATEGORY], ft.CATEGORIES, f"dataset at {root}")),
        fps=float(info["fps"]),
    )


def _check_files(root: Path, info: dict) -> list[str]:
    """Check the parquet files of a dataset that passed :func:`check_dataset_root`; return the
    feature keys stored in ``data/``.

    Every file is read with pyarrow and every listed column is checked (present, no missing
    values, of its dtype and shape), so a damaged file is named here rather than somewhere
    inside lerobot. The images are only checked to be embedded; they are decoded once, from
    what lerobot reads.
    """
    import pyarrow as pa

    again = f"record the dataset again with `{record_command(root)} --overwrite`"
    feats = info["features"]
    for meta_file in _regular_files([root / "meta" / "tasks.parquet", *sorted((root / "meta" / "episodes").glob("*/*.parquet"))], again):
        _read_parquet(meta_file, again)
    paths = _regular_files(sorted((root / "data").glob("*/*.parquet")), again)
    if not paths:
        raise CapError(f"dataset at {root} has no parquet files under data/; {again}")
    keys = [k for k, spec in feats.items() if spec["dtype"] != "video"]
    tables = [_read_parquet(p, again) for p in paths]
    for p, t in zip(paths, tables):
        lost = [k for k in keys if k not in t.column_names]
        if lost:
            raise CapError(f"{p} has no column(s) {lost} although meta/info.json lists them; {again}")
    try:
        table = pa.concat_tables([t.select(keys) for t in tables], promote_options="none")
    except (pa.ArrowException, ValueError) as exc:
        raise CapError(f"the parquet files under {root / 'data'} do not share one schema ({brief(exc, 120)}); {again}") from None
    n = table.num_rows
    if n != info["total_frames"]:
        raise CapError(f"{root / 'meta' / 'info.json'} says {info['total_frames']} frames but data/ holds {n}; {again}")
    where = f"dataset at {root}"
    cols = {k: _column(table, k, feats[k], n, where) for k in keys if feats[k]["dtype"] != "image"}
    _embedded_images(table.column(ft.IMAGE), where)
    names = _names(feats[ft.AFFORDANCE], ft.AFFORDANCES, where)
    categories = _names(feats[ft.CATEGORY], ft.CATEGORIES, where)
    for key in (ft.AFFORDANCE, ft.AFFORDANCE_MASK, ft.GT_AFFORDANCE):
        if cols[key].shape[1:] != (len(names),):
            raise CapError(f"{where}: {key} has shape {list(cols[key].shape[1:])} but {len(names)} affordance names; {again}")
    for key in (ft.CATEGORY, ft.GT_CATEGORY, ft.GT_OBJECT_ID, "episode_index"):
        if key not in cols or cols[key].size != n:
            raise CapError(f"{where}: {key} must hold one value per frame; {again}")
    problem = label_problem(cols, names, categories)
    if problem:
        raise CapError(f"{where}: {problem}; {again}")
    return keys


def label_problem(cols: Mapping[str, np.ndarray], names: Sequence[str], categories: Sequence[str]) -> str | None:
    """What is wrong with the label columns ``cols`` (by feature key), or None: a measured
    affordance outcome not 0 or 1, a category outside ``-1..N-1`` (-1: not given), a true
    category outside ``0..N-1``, a true affordance not 0 or 1 (a NaN one included)."""
    aff = np.asarray(cols[ft.AFFORDANCE], dtype=np.float64).reshape(len(cols[ft.AFFORDANCE]), -1)
    mask = np.asarray(cols[ft.AFFORDANCE_MASK]).reshape(aff.shape)
    gt = np.asarray(cols[ft.GT_AFFORDANCE], dtype=np.float64).reshape(aff.shape)
    checks = [
        (ft.AFFORDANCE_MASK, (mask != 0) & (mask != 1), mask, "a measured flag is 0 or 1"),
        (ft.AFFORDANCE, (mask != 0) & (aff != 0) & (aff != 1), aff, "a measured outcome is 0 or 1"),
        (ft.GT_AFFORDANCE, (gt != 0) & (gt != 1), gt, "a true outcome is 0 or 1"),
    ]
    for key, bad, values, rule in checks:
        if bad.any():
            i, k = np.argwhere(bad)[0]
            return f"column {key!r} ({names[k]!r}) holds {float(values[i, k])!r} at frame {i}, but {rule}"
    n = len(categories)
    for key, low in ((ft.CATEGORY, -1), (ft.GT_CATEGORY, 0)):
        c = np.asarray(cols[key]).reshape(-1)
        bad = (c < low) | (c >= n)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            return f"column {key!r} holds {int(c[i])} at frame {i}, outside {low}..{n - 1} ({n} categories)"
    return None


def _regular_files(paths: Sequence[Path], fix: str) -> list[Path]:
    """``paths``, refused unless each is a regular file (after links): a FIFO or a device such
    as /dev/zero would block a reader, or feed a hash for ever."""
    for p in paths:
        if not p.is_file():
            raise CapError(f"{p} is not a regular file (a FIFO, a device, or a link to one); {fix}")
    return list(paths)


def _read_with_lerobot(root: Path, repo_id: str, keys: Sequence[str], feats: Mapping) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The columns ``keys`` of the dataset at ``root`` as ``LeRobotDataset`` reads them: the
    numeric ones as ``(F, *shape)`` arrays of their dtype, the images decoded to (F, H, W, 3) uint8.

    lerobot copies the parquet files into the ``datasets`` cache; that copy goes to a temporary
    folder, removed afterwards, so loading leaves nothing in the home folder.
    """
    import tempfile

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    import datasets

    _quiet_datasets()
    where = f"dataset at {root}"
    numeric = [k for k in keys if feats[k]["dtype"] != "image"]
    verbosity = datasets.logging.get_verbosity()
    # a file datasets cannot cast is logged before it raises; the CapError below says it once
    datasets.logging.set_verbosity(datasets.logging.CRITICAL)
    try:
        with datasets_cache(Path(tempfile.mkdtemp(prefix="cap_torch-datasets-"))):
            hf = LeRobotDataset(repo_id, root=root).hf_dataset
            n = len(hf)
            table = hf.with_format("numpy", columns=numeric)[:]
            cols = {k: np.asarray(table[k]).astype(feats[k]["dtype"]).reshape(n, *feats[k]["shape"]) for k in numeric}
            raw = hf.select_columns([ft.IMAGE]).cast_column(ft.IMAGE, datasets.Image(decode=False)).with_format(None)[:][ft.IMAGE]
            pngs = [item["bytes"] if isinstance(item, dict) else None for item in raw]
    except Exception as exc:  # noqa: BLE001 - lerobot raises many types for a dataset it cannot open
        raise CapError(f"lerobot could not open the dataset at {root}: {brief(exc, 200)}") from None
    finally:
        datasets.logging.set_verbosity(verbosity)
    return cols, _decode_pngs(pngs, tuple(feats[ft.IMAGE]["shape"]), where)


def _names(spec: Mapping, default: Sequence[str], where: str) -> list[str]:
    names = spec.get("names") or list(default)
    if not isinstance(names, list) or not all(isinstance(x, str) for x in names) or len(set(names)) != len(names):
        raise CapError(f"{where}: meta/info.json has bad feature names {names!r}")
    return names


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
    for path in _regular_files([root / "meta" / "stats.json", *sorted((root / "data").glob("*/*.parquet"))], again):
        h.update(path.relative_to(root).as_posix().encode())
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return {
        "path": str(root.resolve()),
        "frames": int(info["total_frames"]),
        "episodes": int(info["total_episodes"]),
        "sha256": h.hexdigest(),
    }


#: Features whose episode buffer lerobot keeps as one value per frame (not ``(F, 1)``).
_FLAT_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def exact_stats(root: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """``meta/stats.json`` of the dataset at ``root`` as one uninterrupted recording writes it.

    lerobot's ``aggregate_datasets`` averages the chunks' statistics: quantiles come out
    approximate and ``index`` / ``episode_index`` keep each chunk's own numbering. This
    recomputes every episode's statistics as ``save_episode`` does and aggregates them in the
    same order, and the image statistics over every pixel, so the file does not depend on how
    the recording was chunked.
    """
    import pyarrow as pa
    from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats

    root = check_dataset_root(root)
    again = f"record the dataset again with `{record_command(root)} --overwrite`"
    info = json.loads((root / "meta" / "info.json").read_bytes())
    feats = info["features"]
    paths = sorted((root / "data").glob("*/*.parquet"))
    table = pa.concat_tables([_read_parquet(p, again) for p in paths])
    n = table.num_rows
    numeric = {k: v for k, v in feats.items() if v["dtype"] not in ("image", "video", "string")}
    cols = {}
    for k, spec in numeric.items():
        col = _column(table, k, spec, n, f"dataset at {root}")
        cols[k] = col.reshape(n) if k in _FLAT_FEATURES else col
    # lerobot's add_frame computes the timestamp as frame_index / fps in float64 and takes the
    # statistics of that, before the parquet file rounds it to float32
    cols["timestamp"] = cols["frame_index"] / info["fps"]
    episode = cols["episode_index"]
    stats = None
    with warnings.catch_warnings():
        # lerobot's histogram of the bool mask casts to uint8 and says so on every episode
        warnings.filterwarnings("ignore", message="Converting input from bool", category=RuntimeWarning)
        for e in np.unique(episode):  # in episode order, as they were saved
            sel = episode == e
            ep_stats = compute_episode_stats({k: v[sel] for k, v in cols.items()}, numeric)
            stats = aggregate_stats([stats, ep_stats]) if stats is not None else ep_stats
    stats = dict(stats or {})
    stats[ft.IMAGE] = _image_stats(_decode_images(table.column(ft.IMAGE), tuple(feats[ft.IMAGE]["shape"]), f"dataset at {root}"))
    return stats


@contextlib.contextmanager
def datasets_cache(folder: Path):
    """Point the ``datasets`` library's cache at ``folder`` (removed afterwards) instead of the
    home folder, where every new dataset path would add a copy of the dataset."""
    import datasets

    before = datasets.config.HF_DATASETS_CACHE
    datasets.config.HF_DATASETS_CACHE = Path(folder)
    try:
        yield
    finally:
        datasets.config.HF_DATASETS_CACHE = before
        shutil.rmtree(folder, ignore_errors=True)


def _embedded_images(column, where: str):
    """The ``bytes`` field of a parquet column of PNG structs (``{bytes, path}``), every frame's present."""
    import pyarrow as pa

    col = column.combine_chunks()
    if not pa.types.is_struct(col.type) or col.type.get_field_index("bytes") < 0:
        raise CapError(f"{where}: column {ft.IMAGE!r} is {col.type}, not embedded images")
    data = col.field("bytes")
    if data.null_count or col.null_count:
        i = int(np.flatnonzero(np.asarray(data.is_null().to_numpy(zero_copy_only=False)) | np.asarray(col.is_null().to_numpy(zero_copy_only=False)))[0])
        raise CapError(f"{where}: frame {i} has no embedded image (recorded by another tool?)")
    return data


def _decode_images(column, shape: tuple[int, ...], where: str) -> np.ndarray:
    """Decode a parquet column of PNG structs (``{bytes, path}``) into (F, H, W, 3) uint8."""
    return _decode_pngs(_embedded_images(column, where).to_pylist(), shape, where)


def _decode_pngs(pngs: Sequence[bytes | None], shape: tuple[int, ...], where: str) -> np.ndarray:
    """Decode one PNG per frame into (F, H, W, 3) uint8; each must have ``shape``."""
    import io

    from PIL import Image, UnidentifiedImageError

    out = None  # allocated once the first image has shown the shape is true
    for i, data in enumerate(pngs):
        if data is None:
            raise CapError(f"{where}: frame {i} has no embedded image (recorded by another tool?)")
        try:
            img = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
        except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
            raise CapError(f"{where}: the image of frame {i} is damaged ({brief(exc)})") from None
        if img.shape != shape:
            raise CapError(f"{where}: the image of frame {i} is {img.shape}, meta/info.json says {list(shape)}")
        if out is None:
            out = np.empty((len(pngs), *shape), dtype=np.uint8)
        out[i] = img
    return out if out is not None else np.zeros((0, *shape), dtype=np.uint8)
