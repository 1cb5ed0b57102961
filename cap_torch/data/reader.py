"""Reading cap_torch datasets: every file checked first, then read through lerobot, offline.

:func:`load_frames` reads a dataset into NumPy arrays (:class:`~cap_torch.data.frames.Frames`)
through lerobot's own ``LeRobotDataset``, offline. It first checks the files cheaply with pyarrow
(``meta/info.json``, ``meta/stats.json``, the parquet files under ``meta/`` and ``data/``, every
listed column, the frame count, the feature names and shapes; the images are not decoded there),
so every damaged file is reported by name; whatever lerobot still refuses ends in one error
naming the dataset. The copy lerobot makes in the ``datasets`` cache goes to a temporary folder,
removed afterwards, never to the home folder; ``tests/test_data.py`` compares the arrays with what
``LeRobotDataset`` returns frame by frame. :func:`check_dataset_root` is the cheap first check,
and :func:`record_command` the command its errors suggest.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from cap_torch import schema
from cap_torch.atomic import brief
from cap_torch.data.frames import Frames
from cap_torch.data.offline import _quiet_datasets, datasets_cache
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
        if k.startswith("gt.") and k not in (schema.GT_AFFORDANCE, schema.GT_CATEGORY, schema.GT_OBJECT_ID)
    }
    return Frames(
        images=images,
        state=cols[schema.STATE].astype(np.float32),
        action=cols[schema.ACTION].astype(np.float32),
        affordance=cols[schema.AFFORDANCE].reshape(n, -1).astype(np.float32),
        affordance_mask=cols[schema.AFFORDANCE_MASK].reshape(n, -1).astype(bool),
        category=cols[schema.CATEGORY].reshape(-1).astype(np.int64),
        gt_affordance=cols[schema.GT_AFFORDANCE].reshape(n, -1).astype(np.float32),
        gt_category=cols[schema.GT_CATEGORY].reshape(-1).astype(np.int64),
        object_id=cols[schema.GT_OBJECT_ID].reshape(-1).astype(np.int64),
        episode=cols["episode_index"].reshape(-1).astype(np.int64),
        properties=props,
        affordance_names=tuple(_names(feats[schema.AFFORDANCE], schema.AFFORDANCES, f"dataset at {root}")),
        category_names=tuple(_names(feats[schema.CATEGORY], schema.CATEGORIES, f"dataset at {root}")),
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
    _embedded_images(table.column(schema.IMAGE), where)
    names = _names(feats[schema.AFFORDANCE], schema.AFFORDANCES, where)
    categories = _names(feats[schema.CATEGORY], schema.CATEGORIES, where)
    for key in (schema.AFFORDANCE, schema.AFFORDANCE_MASK, schema.GT_AFFORDANCE):
        if cols[key].shape[1:] != (len(names),):
            raise CapError(f"{where}: {key} has shape {list(cols[key].shape[1:])} but {len(names)} affordance names; {again}")
    for key in (schema.CATEGORY, schema.GT_CATEGORY, schema.GT_OBJECT_ID, "episode_index"):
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
    aff = np.asarray(cols[schema.AFFORDANCE], dtype=np.float64).reshape(len(cols[schema.AFFORDANCE]), -1)
    mask = np.asarray(cols[schema.AFFORDANCE_MASK]).reshape(aff.shape)
    gt = np.asarray(cols[schema.GT_AFFORDANCE], dtype=np.float64).reshape(aff.shape)
    checks = [
        (schema.AFFORDANCE_MASK, (mask != 0) & (mask != 1), mask, "a measured flag is 0 or 1"),
        (schema.AFFORDANCE, (mask != 0) & (aff != 0) & (aff != 1), aff, "a measured outcome is 0 or 1"),
        (schema.GT_AFFORDANCE, (gt != 0) & (gt != 1), gt, "a true outcome is 0 or 1"),
    ]
    for key, bad, values, rule in checks:
        if bad.any():
            i, k = np.argwhere(bad)[0]
            return f"column {key!r} ({names[k]!r}) holds {float(values[i, k])!r} at frame {i}, but {rule}"
    n = len(categories)
    for key, low in ((schema.CATEGORY, -1), (schema.GT_CATEGORY, 0)):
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
            raw = hf.select_columns([schema.IMAGE]).cast_column(schema.IMAGE, datasets.Image(decode=False)).with_format(None)[:][schema.IMAGE]
            pngs = [item["bytes"] if isinstance(item, dict) else None for item in raw]
    except Exception as exc:  # noqa: BLE001 - lerobot raises many types for a dataset it cannot open
        raise CapError(f"lerobot could not open the dataset at {root}: {brief(exc, 200)}") from None
    finally:
        datasets.logging.set_verbosity(verbosity)
    return cols, _decode_pngs(pngs, tuple(feats[schema.IMAGE]["shape"]), where)


def _names(spec: Mapping, default: Sequence[str], where: str) -> list[str]:
    names = spec.get("names") or list(default)
    if not isinstance(names, list) or not all(isinstance(x, str) for x in names) or len(set(names)) != len(names):
        raise CapError(f"{where}: meta/info.json has bad feature names {names!r}")
    return names


def _embedded_images(column, where: str):
    """The ``bytes`` field of a parquet column of PNG structs (``{bytes, path}``), every frame's present."""
    import pyarrow as pa

    col = column.combine_chunks()
    if not pa.types.is_struct(col.type) or col.type.get_field_index("bytes") < 0:
        raise CapError(f"{where}: column {schema.IMAGE!r} is {col.type}, not embedded images")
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
