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

Random access is what the training loop needs: its batches are a deterministic function of
(seed, step) over the whole training set. lerobot's ``StreamingLeRobotDataset`` reads the
parquet files in order (with a shuffle buffer), which cannot give those batches, so the frames go
through lerobot's ``LeRobotDataset`` exactly as in memory (same files, same order, same checks)
and only the decoded pixels go to disk. The file is written beside its final name and renamed into
place, so an interrupted decode leaves no file that could be mistaken for a complete one.
"""

from __future__ import annotations

import os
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


def open_images(path: Path, n: int, shape: tuple[int, ...]) -> MappedImages:
    """The decoded images at ``path`` (written by :func:`decode_into_file`), read-only."""
    return MappedImages(np.memmap(path, dtype=np.uint8, mode="r", shape=(n, *shape)))


def decode_into_file(path: Path, n: int, shape: tuple[int, ...], blocks) -> None:
    """Write the frames of ``blocks`` (an iterator of ``(start, (B, H, W, 3) uint8)``) into ``path``,
    atomically: a partial file is never left under the final name."""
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
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
