"""Frames larger than memory: the images of a dataset decoded once into a file and read from it.

:func:`cap_torch.data.load_frames` holds every decoded image in memory: 12 KiB a frame at 64x64,
3.7 GB for 300k frames. With ``mapped=True`` (the default above :data:`MAPPED_ABOVE` bytes of
images) the images are decoded in blocks of :data:`BLOCK` frames into one file of raw uint8 pixels
under the frame cache (``CAP_TORCH_CACHE``, else ``~/.cache/cap_torch/frames``), named by the
dataset's content fingerprint (:func:`~cap_torch.data.identity.dataset_identity`), and
``Frames.images`` becomes a :class:`MappedImages` over a read-only ``numpy.memmap`` of it. The
labels stay in memory (a few bytes a frame). Training and evaluation index the frames they need
(a batch, an evaluation block), so the memory the process owns stays flat as the dataset grows;
the pages read are the kernel's page cache, reclaimable.

Beside the file, ``<name>.json`` records its shape, dtype, size and a BLAKE2b checksum of its
bytes; :func:`open_cached` serves the file only when it is a regular file (never a link, which it
does not follow), of that size, and its bytes give that checksum. Anything else (a file another
process or a full disk truncated, bytes overwritten, a link planted at the name) is decoded again
by :func:`cap_torch.data.load_frames`, never served and never an error. The check reads the file
once per load: about a second per GB, where decoding the PNGs again costs far more.

Random access is what the training loop needs: its batches are a deterministic function of
(seed, step) over the whole training set. lerobot's ``StreamingLeRobotDataset`` reads the
parquet files in order (with a shuffle buffer), which cannot give those batches, so the frames go
through lerobot's ``LeRobotDataset`` exactly as in memory (same files, same order, same checks)
and only the decoded pixels go to disk. The file is written beside its final name and renamed into
place, so an interrupted decode leaves no file that could be mistaken for a complete one.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
from pathlib import Path

import numpy as np

from cap_torch.errors import CapError

#: Decoded image bytes above which :func:`cap_torch.data.load_frames` maps the images by default (1 GiB).
MAPPED_ABOVE = 1 << 30
#: Frames decoded at a time into the file.
BLOCK = 2048


def cache_dir() -> Path:
    """Where decoded images are kept: ``$CAP_TORCH_CACHE`` or ``~/.cache/cap_torch/frames``."""
    return Path(os.environ.get("CAP_TORCH_CACHE") or Path.home() / ".cache" / "cap_torch" / "frames")


class MappedImages:
    """``(F, H, W, 3)`` uint8 frames read from a memory-mapped file on indexing.

    ``images[key]`` (an int, a slice, an index array or tensor, a boolean mask) returns a NumPy
    array of those frames only; :meth:`take` returns another :class:`MappedImages` of a subset
    without reading it (what :meth:`cap_torch.data.Frames.subset` uses).
    """

    def __init__(self, base: np.ndarray, rows: np.ndarray | None = None) -> None:
        self.base = base  # (F0, H, W, 3) uint8 memmap
        self.rows = None if rows is None else np.asarray(rows, dtype=np.int64)  # (F,) rows of base

    def __len__(self) -> int:
        return len(self.base) if self.rows is None else len(self.rows)

    @property
    def shape(self) -> tuple[int, ...]:
        return (len(self), *self.base.shape[1:])

    @property
    def dtype(self) -> np.dtype:
        return self.base.dtype

    @property
    def ndim(self) -> int:
        return self.base.ndim

    def _rows(self, key) -> np.ndarray | int | slice:
        if hasattr(key, "numpy"):  # a torch tensor
            key = key.cpu().numpy()
        return key if self.rows is None else self.rows[key]

    def __getitem__(self, key) -> np.ndarray:
        return np.array(self.base[self._rows(key)])

    def take(self, idx) -> MappedImages:
        """The frames at ``idx`` (an index array or boolean mask), still on disk."""
        idx = np.asarray(idx)
        if idx.dtype == bool:
            idx = np.flatnonzero(idx)
        return MappedImages(self.base, idx if self.rows is None else self.rows[idx])

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        out = self[slice(None)]
        return out if dtype is None else out.astype(dtype)


def images_file(sha256: str, n: int, shape: tuple[int, ...]) -> Path:
    """The cache file of a dataset's decoded images (content fingerprint, frame count, shape)."""
    return cache_dir() / f"{sha256[:24]}-{n}x{'x'.join(map(str, shape))}.u8"


#: The record beside a cache file is under a hundred bytes; one past this is not a record.
MAX_RECORD_BYTES = 4096
#: Bytes hashed at a time.
_CHUNK = 1 << 22


def record_file(path: Path) -> Path:
    """The record of the cache file ``path`` (shape, dtype, size, checksum): ``<name>.json`` beside it."""
    return path.with_name(path.name + ".json")


def _expected(n: int, shape: tuple[int, ...]) -> dict:
    """What the record of ``n`` decoded frames of ``shape`` must say (the checksum apart)."""
    rows = max(n, 1)  # a file of 0 bytes cannot be mapped: an empty dataset's holds one row of zeros
    return {"format": "cap_torch.decoded_frames", "dtype": "uint8", "shape": [n, *shape], "bytes": rows * int(np.prod(shape))}


def _digest(fd: int, size: int) -> str:
    """BLAKE2b of the first ``size`` bytes of the open file ``fd``."""
    h = hashlib.blake2b(digest_size=16)
    done = 0
    while done < size:
        block = os.pread(fd, min(_CHUNK, size - done), done)
        if not block:
            break
        h.update(block)
        done += len(block)
    return h.hexdigest()


def _open_regular(path: Path, limit: int | None = None) -> tuple[int, os.stat_result] | None:
    """A read-only descriptor on ``path`` and its status when it is a regular file (of at most
    ``limit`` bytes); None for a link (not followed), a FIFO (not waited on), a folder, a device,
    or nothing there."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError:
        return None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or (limit is not None and st.st_size > limit):
        os.close(fd)
        return None
    return fd, st


def _read_record(path: Path) -> dict | None:
    """The record of the cache file ``path``, or None when there is no readable one."""
    opened = _open_regular(record_file(path), MAX_RECORD_BYTES)
    if opened is None:
        return None
    fd, _ = opened
    try:
        data = os.read(fd, MAX_RECORD_BYTES)
    except OSError:
        return None
    finally:
        os.close(fd)
    try:
        meta = json.loads(data)
    except (ValueError, UnicodeDecodeError, RecursionError):
        return None
    return meta if isinstance(meta, dict) else None


def open_cached(path: Path, n: int, shape: tuple[int, ...]) -> MappedImages | None:
    """The decoded images at ``path``, read-only, when they are what :func:`decode_into_file` wrote
    there: a regular file (a link is not followed), of the size of ``n`` frames of ``shape``, whose
    bytes give the checksum its record holds. Otherwise None: decode them again."""
    want = _expected(n, shape)
    meta = _read_record(path)
    if meta is None or {k: meta.get(k) for k in want} != want or not isinstance(meta.get("blake2b"), str):
        return None
    opened = _open_regular(path)
    if opened is None:
        return None
    fd, st = opened
    try:
        if st.st_size != want["bytes"] or _digest(fd, st.st_size) != meta["blake2b"]:
            return None
        return _map(fd, n, shape)
    except OSError:
        return None
    finally:
        os.close(fd)


def _map(fd: int, n: int, shape: tuple[int, ...]) -> MappedImages:
    """The frames of the open file ``fd`` mapped read-only (the mapping outlives ``fd``)."""
    with open(fd, "rb", closefd=False) as f:
        return MappedImages(np.memmap(f, dtype=np.uint8, mode="r", shape=(n, *shape)))


def _clear(path: Path) -> None:
    """Make room for a file at ``path``: a folder there is removed (a link or a file is replaced
    by the rename itself, and a link is never followed)."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)


def decode_into_file(path: Path, n: int, shape: tuple[int, ...], blocks) -> MappedImages:
    """Write the frames of ``blocks`` (an iterator of ``(start, (B, H, W, 3) uint8)``) into ``path``,
    atomically (a partial file is never left under the final name), and its record beside it;
    return them mapped read-only from what was written."""
    from cap_torch.atomic import write_text_atomic

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        out = np.memmap(tmp, dtype=np.uint8, mode="w+", shape=(max(n, 1), *shape))
    except OSError as exc:
        raise CapError(f"cannot write the decoded frames under {path.parent}: {exc.strerror or exc}; "
                       "set CAP_TORCH_CACHE to a folder with room for them") from None
    try:
        done = 0
        for start, block in blocks:
            out[start : start + len(block)] = block
            done += len(block)
        if done != n:
            raise CapError(f"decoded {done} frames into {path}, expected {n}")
        out.flush()
        del out
        fd = os.open(tmp, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
        try:
            record = {**_expected(n, shape), "blake2b": _digest(fd, os.fstat(fd).st_size)}
            images = _map(fd, n, shape)
        finally:
            os.close(fd)
        _clear(path)
        os.replace(tmp, path)
        _clear(record_file(path))
        write_text_atomic(record_file(path), json.dumps(record))
        return images
    except OSError as exc:
        raise CapError(f"cannot write the decoded frames under {path.parent}: {exc.strerror or exc}; "
                       "set CAP_TORCH_CACHE to a folder with room for them") from None
    finally:
        tmp.unlink(missing_ok=True)
