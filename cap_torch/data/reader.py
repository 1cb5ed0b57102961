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
from cap_torch.data.identity import dataset_identity
from cap_torch.data.labels import continuous_problem, flag_problem, label_problem
from cap_torch.data.mapped import (
    BLOCK,
    MAPPED_ABOVE,
    MappedImages,
    decode_into_file,
    images_file,
    open_cached,
)
from cap_torch.data.offline import datasets_cache, quiet_datasets
from cap_torch.data.root import check_dataset_root, record_command, regular_files
from cap_torch.errors import CapError


def read_parquet(path: Path, fix: str, columns: Sequence[str] | None = None):
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path, columns=list(columns) if columns is not None else None)
        table.column_names  # noqa: B018 - a damaged schema fails here, with the file still known
        return table
    except (pa.ArrowException, OSError, ValueError, UnicodeDecodeError) as exc:
        raise CapError(f"{path} is damaged or truncated ({brief(exc, 120)}); {fix}") from None


def parquet_column(table, key: str, spec: Mapping, n: int, where: str, fix: str = "record the dataset again") -> np.ndarray:
    """Column ``key`` as a NumPy array ``(n, *shape)`` of the feature's dtype; a ``bool`` one must
    store 0 or 1 (a 0.25 is refused, not read as true)."""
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
        stored = np.asarray(col.to_numpy(zero_copy_only=False))
        values = stored.astype(spec["dtype"])
    except (pa.ArrowException, TypeError, ValueError) as exc:
        raise CapError(f"{where}: column {key!r} cannot be read as {spec['dtype']} ({brief(exc)})") from None
    size = int(np.prod(shape))
    if values.size != n * size:
        raise CapError(f"{where}: column {key!r} holds {values.size} values, {n} frames of shape {list(shape)} need {n * size}")
    problem = flag_problem(stored.reshape(n, size)) if spec["dtype"] == "bool" else None
    if problem:
        raise CapError(f"{where}: column {key!r} {problem}; {fix}")
    return values.reshape(n, *shape)


def load_frames(root: str | Path, repo_id: str | None = None, *, mapped: bool | None = None) -> Frames:
    """Read every frame of the dataset at ``root`` with ``LeRobotDataset``, offline, into
    :class:`Frames`.

    The files are checked first (:func:`_check_files`), so a damaged one ends in a
    :class:`CapError` that names it; whatever lerobot still refuses ends in one that names
    ``root``. ``repo_id`` is the id lerobot is given (``cap_torch/<folder name>`` by default).
    ``mapped``: the images decoded once into a file and read from it on indexing
    (:mod:`cap_torch.data.mapped`) instead of held in memory; None (the default) maps them when
    they would take more than :data:`~cap_torch.data.mapped.MAPPED_ABOVE` bytes. The frames are
    the same either way.
    """
    root = check_dataset_root(root)
    info = json.loads((root / "meta" / "info.json").read_bytes())
    feats = info["features"]
    keys = _check_files(root, info)
    shape = input_shape(feats)
    n = int(info["total_frames"])
    if mapped is None:
        mapped = n * int(np.prod(shape)) > MAPPED_ABOVE
    target = images_file(dataset_identity(root)["sha256"], n, shape) if mapped else None
    # mapped: decode into the file once; once it is there and checks out, lerobot reads the other columns only
    cached = open_cached(target, n, shape) if target is not None else None
    into = "memory" if target is None else "skip" if cached is not None else target
    cols, images = _read_with_lerobot(root, repo_id or f"cap_torch/{root.name}", keys, feats, images=into)
    if cached is not None:
        images = cached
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
        **_continuous(cols, feats, n),
        affordance_names=tuple(_names(feats[schema.AFFORDANCE], schema.AFFORDANCES, f"dataset at {root}")),
        category_names=tuple(_names(feats[schema.CATEGORY], schema.CATEGORIES, f"dataset at {root}")),
        fps=float(info["fps"]),
    )


def _continuous(cols: Mapping[str, np.ndarray], feats: Mapping, n: int) -> dict:
    """The optional continuous-affordance fields of :class:`Frames` (none in older recordings)."""
    if schema.CONTINUOUS_VALUE not in cols:
        return {}
    value = cols[schema.CONTINUOUS_VALUE].reshape(n, -1).astype(np.float32)
    names = tuple(_names(feats[schema.CONTINUOUS_VALUE], schema.CONTINUOUS, "continuous"))
    out = {"continuous": value, "continuous_names": names}
    for key, field_name in ((schema.CONTINUOUS_MASK, "continuous_mask"), (schema.CONTINUOUS_CENSORED, "continuous_censored")):
        out[field_name] = (cols[key].reshape(n, -1).astype(bool) if key in cols else np.zeros(value.shape, bool))
    return out  # the values and flags were checked with the files (cap_torch.data.labels)


def check_dataset(root: str | Path, fix: str | None = None) -> dict:
    """Check the dataset at ``root`` as :func:`load_frames` does before reading it (every file,
    column and label; the images not decoded); return its ``meta/info.json``. ``fix`` replaces
    the errors' advice (record the dataset again)."""
    root = check_dataset_root(root)
    info = json.loads((root / "meta" / "info.json").read_bytes())
    _check_files(root, info, fix)
    return info


def _check_files(root: Path, info: dict, again: str | None = None) -> list[str]:
    """Check the parquet files of a dataset that passed :func:`check_dataset_root`; return the
    feature keys stored in ``data/``.

    Every file is read with pyarrow and every listed column is checked (present, no missing
    values, of its dtype and shape), so a damaged file is named here rather than somewhere
    inside lerobot. The images are only checked to be embedded; they are decoded once, from
    what lerobot reads.
    """
    import pyarrow as pa

    again = again or f"record the dataset again with `{record_command(root)} --overwrite`"
    feats = info["features"]
    for meta_file in regular_files([root / "meta" / "tasks.parquet", *sorted((root / "meta" / "episodes").glob("*/*.parquet"))], again):
        read_parquet(meta_file, again)
    paths = regular_files(sorted((root / "data").glob("*/*.parquet")), again)
    if not paths:
        raise CapError(f"dataset at {root} has no parquet files under data/; {again}")
    keys = [k for k, spec in feats.items() if spec["dtype"] != "video"]
    numeric = [k for k in keys if feats[k]["dtype"] != "image"]
    where = f"dataset at {root}"
    parts = _check_data_files(paths, keys, numeric, where, again)
    n = sum(t.num_rows for t in parts)
    if n != info["total_frames"]:
        raise CapError(f"{root / 'meta' / 'info.json'} says {info['total_frames']} frames but data/ holds {n}; {again}")
    if n == 0:
        raise CapError(f"{where} holds no frames (meta/info.json: total_frames=0): nothing to read; {again}")
    table = pa.concat_tables(parts)
    cols = {k: parquet_column(table, k, feats[k], n, where, again) for k in numeric}
    names = _names(feats[schema.AFFORDANCE], schema.AFFORDANCES, where)
    categories = _names(feats[schema.CATEGORY], schema.CATEGORIES, where)
    for key in (schema.AFFORDANCE, schema.AFFORDANCE_MASK, schema.GT_AFFORDANCE):
        if cols[key].shape[1:] != (len(names),):
            raise CapError(f"{where}: {key} has shape {list(cols[key].shape[1:])} but {len(names)} affordance names; {again}")
    for key in (schema.CATEGORY, schema.GT_CATEGORY, schema.GT_OBJECT_ID, "episode_index"):
        if key not in cols or cols[key].size != n:
            raise CapError(f"{where}: {key} must hold one value per frame; {again}")
    problem = label_problem(cols, names, categories) or continuous_problem(
        cols, _names(feats[schema.CONTINUOUS_VALUE], schema.CONTINUOUS, where) if schema.CONTINUOUS_VALUE in cols else ())
    if problem:
        raise CapError(f"{where}: {problem}; {again}")
    return keys


def _check_data_files(paths: Sequence[Path], keys: Sequence[str], numeric: Sequence[str], where: str, again: str) -> list:
    """The ``numeric`` columns of each parquet file under ``data/`` (pyarrow tables), after checking
    every file holds the columns ``keys``, one schema, and an embedded image per row."""
    import pyarrow as pa

    parts, first = [], None
    n = 0
    for p in paths:  # one file at a time, its images block by block: memory does not grow with the dataset
        file = _open_parquet(p, again)  # its footer read once for the schema, the columns and the blocks
        lost = [k for k in keys if k not in file.schema_arrow.names]
        if lost:
            raise CapError(f"{p} has no column(s) {lost} although meta/info.json lists them; {again}")
        t = _parquet_columns(file, p, again, numeric)
        rows = t.num_rows
        t_schema = t.schema
        for key in (k for k in schema.CAMERAS if k in keys):
            image_schema, rows = _check_image_blocks(file, p, where, again, first=n, key=key)
            t_schema = pa.schema([*t_schema, *image_schema])
        if first is None:
            first = t_schema
        elif not t_schema.equals(first):
            raise CapError(f"the parquet files under {p.parent.parent} do not share one schema ({p.name} differs from "
                           f"{paths[0].name}); {again}")
        if rows != t.num_rows:
            raise CapError(f"{p} holds {t.num_rows} rows of numbers but {rows} images; {again}")
        parts.append(t)
        n += t.num_rows
    return parts


def _open_parquet(path: Path, fix: str):
    """The parquet file ``path`` opened (its footer read) with pyarrow."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return pq.ParquetFile(path)
    except (pa.ArrowException, OSError, ValueError, UnicodeDecodeError) as exc:
        raise CapError(f"{path} is damaged or truncated ({brief(exc, 120)}); {fix}") from None


def _parquet_columns(file, path: Path, fix: str, columns: Sequence[str]):
    """The ``columns`` of the opened parquet ``file`` (read from ``path``) as one table."""
    import pyarrow as pa

    try:
        return file.read(columns=list(columns))
    except (pa.ArrowException, OSError, ValueError, UnicodeDecodeError) as exc:
        raise CapError(f"{path} is damaged or truncated ({brief(exc, 120)}); {fix}") from None


def _check_image_blocks(file, path: Path, where: str, fix: str, first: int, key: str = schema.IMAGE) -> tuple[list, int]:
    """Read the image column ``key`` of the opened parquet ``file`` (read from ``path``)
    :data:`~cap_torch.data.mapped.BLOCK` rows at a time and check every frame's PNG is embedded
    (:func:`_embedded_images`); return the column's field and the row count. The images are not
    decoded here."""
    import pyarrow as pa

    rows = 0
    try:
        for batch in file.iter_batches(batch_size=BLOCK, columns=[key]):
            _embedded_images(pa.chunked_array([batch.column(0)]), where, first=first + rows, key=key)
            rows += batch.num_rows
    except (pa.ArrowException, OSError, ValueError, UnicodeDecodeError) as exc:
        raise CapError(f"{path} is damaged or truncated ({brief(exc, 120)}); {fix}") from None
    return [file.schema_arrow.field(key)], rows


def _read_with_lerobot(root: Path, repo_id: str, keys: Sequence[str], feats: Mapping, *,
                       images: str | Path = "memory") -> tuple[dict[str, np.ndarray], np.ndarray | MappedImages | None]:
    """The columns ``keys`` of the dataset at ``root`` as ``LeRobotDataset`` reads them: the
    numeric ones as ``(F, *shape)`` arrays of their dtype, and the images: ``"memory"`` decoded
    to (F, H, W, 3) uint8; a path: decoded block by block into that file, and returned mapped from
    it; ``"skip"``: not read (None is returned for them).

    lerobot copies the parquet files into the ``datasets`` cache; that copy goes to a temporary
    folder, removed afterwards, so loading leaves nothing in the home folder.
    """
    import tempfile

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    import datasets

    quiet_datasets()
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
            if images == "skip":
                return cols, None
            cams = [k for k in schema.CAMERAS if k in feats]
            raw = hf.select_columns(cams)
            for key in cams:
                raw = raw.cast_column(key, datasets.Image(decode=False))
            raw = raw.with_format(None)

            def decode(lo: int, hi: int) -> np.ndarray:  # the cameras' frames lo..hi side by side (F, H, W * cameras, 3)
                part = raw[lo:hi]
                views = [_decode_pngs(_png_bytes(part[k]), tuple(feats[k]["shape"]), where, first=lo) for k in cams]
                return views[0] if len(views) == 1 else np.concatenate(views, axis=2)

            if images != "memory":
                return cols, decode_into_file(Path(images), n, input_shape(feats), ((i, decode(i, i + BLOCK)) for i in range(0, n, BLOCK)))
            decoded = decode(0, n)
    except CapError:
        raise
    except Exception as exc:  # noqa: BLE001 - lerobot raises many types for a dataset it cannot open
        raise CapError(f"lerobot could not open the dataset at {root}: {brief(exc, 200)}") from None
    finally:
        datasets.logging.set_verbosity(verbosity)
    return cols, decoded


def input_shape(feats: Mapping) -> tuple[int, int, int]:
    """``(H, W, 3)`` of a frame as the model takes it: the front image, and beside it (along the
    width) the rig's second camera's, when the dataset has one (:data:`schema.CAMERAS`)."""
    shapes = [tuple(feats[k]["shape"]) for k in schema.CAMERAS if k in feats]
    if any(s != shapes[0] for s in shapes):
        raise CapError(f"the dataset's cameras {[k for k in schema.CAMERAS if k in feats]} have images of shapes {shapes}; "
                       "they must be of one size: record it again")
    h, w, c = shapes[0]
    return h, w * len(shapes), c


def _png_bytes(items) -> list[bytes | None]:
    return [item["bytes"] if isinstance(item, dict) else None for item in items]


def _names(spec: Mapping, default: Sequence[str], where: str) -> list[str]:
    names = spec.get("names") or list(default)
    if not isinstance(names, list) or not all(isinstance(x, str) for x in names) or len(set(names)) != len(names):
        raise CapError(f"{where}: meta/info.json has bad feature names {names!r}")
    return names


def _embedded_images(column, where: str, first: int = 0, key: str = schema.IMAGE):
    """The ``bytes`` field of a parquet column of PNG structs (``{bytes, path}``), every frame's
    present (errors count frames from ``first``)."""
    import pyarrow as pa

    col = column.combine_chunks()
    if not pa.types.is_struct(col.type) or col.type.get_field_index("bytes") < 0:
        raise CapError(f"{where}: column {key!r} is {col.type}, not embedded images")
    data = col.field("bytes")
    if data.null_count or col.null_count:
        i = int(np.flatnonzero(np.asarray(data.is_null().to_numpy(zero_copy_only=False)) | np.asarray(col.is_null().to_numpy(zero_copy_only=False)))[0])
        raise CapError(f"{where}: frame {first + i} has no embedded image (recorded by another tool?)")
    return data


def decode_images(column, shape: tuple[int, ...], where: str) -> np.ndarray:
    """Decode a parquet column of PNG structs (``{bytes, path}``) into (F, H, W, 3) uint8."""
    return _decode_pngs(_embedded_images(column, where).to_pylist(), shape, where)


def _decode_pngs(pngs: Sequence[bytes | None], shape: tuple[int, ...], where: str, first: int = 0) -> np.ndarray:
    """Decode one PNG per frame into (F, H, W, 3) uint8; each must have ``shape`` (errors count
    frames from ``first``)."""
    import io

    from PIL import Image, UnidentifiedImageError

    out = None  # allocated once the first image has shown the shape is true
    for i, data in enumerate(pngs):
        if data is None:
            raise CapError(f"{where}: frame {first + i} has no embedded image (recorded by another tool?)")
        try:
            img = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
        except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
            raise CapError(f"{where}: the image of frame {first + i} is damaged ({brief(exc)})") from None
        if img.shape != shape:
            raise CapError(f"{where}: the image of frame {first + i} is {img.shape}, meta/info.json says {list(shape)}")
        if out is None:
            out = np.empty((len(pngs), *shape), dtype=np.uint8)
        out[i] = img
    return out if out is not None else np.zeros((0, *shape), dtype=np.uint8)
