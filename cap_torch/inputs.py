"""The frames a model takes, from what a user has: image files (a photo of the camera's view at any
size at least the camera's; both cameras' images for a two-camera model), LeRobot dataset folders,
uint8 arrays or :class:`cap_torch.data.Frames` (:func:`load_inputs`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from cap_torch.errors import CapError


def _check_views(shape: tuple[int, int], size: tuple[int, int], source) -> None:
    """Refuse frames whose cameras are not the model's: a two-camera model takes the front and the
    second camera's images side by side (twice as wide as high), any other model one square image."""
    (h, w), (mh, mw) = shape, size
    if (w == 2 * h) != (mw == 2 * mh):
        wanted = "the front and the second camera's images side by side" if mw == 2 * mh else "one square front image"
        raise CapError(f"{source} holds {w}x{h} frames but the model takes {mw}x{mh} ({wanted}); "
                       "record the frames with the model's cameras (sim.bumper) or use a model trained on such frames")


def read_image(path: str | Path, size: int | tuple[int, int], *, resize: bool = False) -> np.ndarray:
    """An image file as uint8 RGB ``(H, W, 3)`` of the model's ``size`` (a side or ``(H, W)``).

    A one-camera model takes a photo of any size at least its camera's: a larger one is cropped to
    the centre square and scaled down (the camera's view at a higher resolution); a smaller one
    only with ``resize``. A two-camera model takes ``FRONT,SECOND`` (two files, comma-separated,
    each read so) or one file of both views side by side.
    """
    from cap_torch.models.frames import frame_hw

    h, w = frame_hw(size)
    parts = str(path).split(",")
    if w == 2 * h and len(parts) == 2 and not Path(path).exists():
        return np.concatenate([_read_view(p, h, resize=resize) for p in parts], axis=1)
    if len(parts) > 1 and not Path(path).exists():
        want = "two files, FRONT,SECOND" if w == 2 * h else "one image file"
        raise CapError(f"{path} names {len(parts)} files but the model takes {want}")
    img = _read_rgb(path)
    if w == 2 * h and img.shape[:2] != (h, w) and img.shape[0] == img.shape[1]:
        raise CapError(f"{path} is one camera's image but the model takes two cameras' (front and second); "
                       "pass both as FRONT.png,SECOND.png")
    if w == 2 * h:
        return img if img.shape[:2] == (h, w) else _scaled(img, (h, w), path, resize=resize)
    return _read_view(path, h, resize=resize, img=img)


def _read_rgb(path) -> np.ndarray:
    import cv2

    if not Path(path).is_file():
        raise CapError(f"cannot read an image from {path} (missing, or not a regular file)")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise CapError(f"cannot read an image from {path} (missing, or not a PNG/JPEG/...)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _read_view(path, side: int, *, resize: bool, img: np.ndarray | None = None) -> np.ndarray:
    """One camera's square ``(side, side, 3)`` view from a photo of at least that size (the
    centre square, scaled down), or of any size with ``resize``."""
    img = _read_rgb(path) if img is None else img
    if img.shape[:2] == (side, side):
        return img
    if min(img.shape[:2]) < side and not resize:
        raise CapError(f"{path} is {img.shape[1]}x{img.shape[0]} but the model takes {side}x{side}; "
                       "pass a photo at least that large, or --resize to scale it up")
    top, left = (img.shape[0] - min(img.shape[:2])) // 2, (img.shape[1] - min(img.shape[:2])) // 2
    square = img[top:top + min(img.shape[:2]), left:left + min(img.shape[:2])]
    return _scaled(square, (side, side), path, resize=True)


def _scaled(img: np.ndarray, hw: tuple[int, int], path, *, resize: bool) -> np.ndarray:
    import cv2

    if not resize:
        raise CapError(f"{path} is {img.shape[1]}x{img.shape[0]} but the model takes {hw[1]}x{hw[0]}; pass --resize to rescale it")
    _check_views(img.shape[:2], hw, path)
    interp = cv2.INTER_AREA if img.shape[0] >= hw[0] else cv2.INTER_LINEAR
    return cv2.resize(img, (hw[1], hw[0]), interpolation=interp)


def fit_size(images: np.ndarray, size: int | tuple[int, int], *, resize: bool, source) -> np.ndarray:
    """A dataset's frames ``(B, H, W, 3)`` at the model's ``size`` (a side or ``(H, W)``): as
    they are, rescaled with ``resize`` (as :func:`read_image` rescales a file), else an error
    saying so."""
    import cv2

    from cap_torch.models.frames import frame_hw

    h, w = frame_hw(size)
    if images.shape[1:3] == (h, w):
        return images
    _check_views(tuple(images.shape[1:3]), (h, w), source)
    if not resize:
        raise CapError(f"{source} holds {images.shape[2]}x{images.shape[1]} frames but the model takes {w}x{h}; "
                       "pass --resize to rescale them")
    return np.stack([cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA) for img in images]) if len(images) else \
        np.zeros((0, h, w, 3), np.uint8)


def load_inputs(inputs, size: int | tuple[int, int], *, resize: bool = False, limit: int = 0) -> tuple[np.ndarray, list[str]]:
    """Frames ``(B, size, size, 3)`` uint8 and a name per frame from arrays, Frames, files or dataset folders."""
    from cap_torch.data import Frames, load_frames

    if isinstance(inputs, (np.ndarray, torch.Tensor)):
        arr = np.asarray(inputs)
        arr = arr[None] if arr.ndim == 3 else arr
        if not len(arr):
            raise CapError("no input frames: the array holds none; pass at least one (H, W, 3) uint8 frame")
        return arr, [f"[{i}]" for i in range(len(arr))]
    if isinstance(inputs, Frames):
        if not len(inputs):
            raise CapError("no input frames: the Frames hold none; pass a recording with frames")
        return inputs.images, [f"frame {i}" for i in range(len(inputs))]
    images, names = [], []
    for item in [inputs] if isinstance(inputs, (str, Path)) else inputs:
        p = Path(item)
        if p.is_dir():
            frames = load_frames(p)
            n = len(frames) if not limit else min(limit, len(frames))
            images.extend(fit_size(frames.images[:n], size, resize=resize, source=p))
            names.extend(f"{p}#{i}" for i in range(n))
        else:
            images.append(read_image(p, size, resize=resize))
            names.append(str(p))
    if not images:
        raise CapError("no input frames; pass image files or a dataset folder")
    return np.stack(images), names
