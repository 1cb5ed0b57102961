"""A PNG contact sheet of a recorded dataset: frames with their outcomes, category and truth."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from cap_torch import schema
from cap_torch.atomic import write_bytes_atomic
from cap_torch.errors import CapError, not_regular

TILE = 128
_SHORT = {"traversable": "T", "movable": "M", "supportive": "S", "magnetic": "g", "lockable": "l", "flammable": "f"}


def _caption(frames, i: int) -> tuple[str, str, bool]:
    """Two caption lines and whether an outcome disagrees with the truth."""
    cat = schema.CATEGORIES[int(frames.gt_category[i])]
    given = "" if frames.category[i] < 0 else "*"
    head = f"ep{int(frames.episode[i])} {cat}{given}"
    parts, wrong = [], False
    for k, a in enumerate(frames.affordance_names):
        if frames.affordance_mask[i, k]:
            v = int(frames.affordance[i, k])
            bad = v != int(frames.gt_affordance[i, k])
            wrong |= bad
            parts.append(f"{_SHORT.get(a, a[0])}{v}{'!' if bad else ''}")
    return head, (" ".join(parts) if parts else "unlabelled"), wrong


def pick(frames, n: int, seed: int) -> np.ndarray:
    """About ``n`` frame indices spread over categories, labelled and unlabelled, sorted."""
    rng = np.random.default_rng(seed)
    labelled = frames.affordance_mask.any(1)
    chosen = []
    cats = np.unique(frames.gt_category)
    per = max(1, n // max(len(cats), 1))
    for c in cats:
        for want_lab, share in ((True, per - per // 4), (False, per // 4)):
            idx = np.flatnonzero((frames.gt_category == c) & (labelled == want_lab))
            if len(idx):
                chosen.extend(rng.choice(idx, size=min(share, len(idx)), replace=False).tolist())
    return np.array(sorted(chosen[:n]), dtype=int)


def sheet_path(dataset: str | Path, out: str | Path | None) -> Path:
    return Path(out) if out else Path(dataset) / "contact_sheet.png"


def check_request(dataset: str | Path, out: str | Path | None, n: int, seed: int) -> None:
    """Refuse, before the dataset is read, a sheet that cannot be drawn or written: fewer than one
    frame, a negative seed, a ``--out`` that is something other than a regular file (a folder, a
    FIFO, a device, a link to nothing: it is neither written into nor replaced)."""
    if n < 1:
        raise CapError(f"--frames={n} must be at least 1 (the frames on the sheet; default 48)")
    if seed < 0:
        raise CapError(f"--seed={seed} must be 0 or more (it picks the frames)")
    path = sheet_path(dataset, out)
    if (kind := not_regular(path)) is not None:
        raise CapError(f"--out {path} is {kind}, not a regular file; choose a file name for the sheet, e.g. sheet.png")


def contact_sheet(dataset: str | Path, out: str | Path | None = None, *, n: int = 48, seed: int = 0) -> Path:
    """Write a grid of ``n`` frames of ``dataset`` with captions to ``out`` (PNG), atomically.

    Caption: episode, true category (``*`` if the category label was given), then each outcome
    as letter and value (T M S traversable movable supportive, g l f magnetic lockable flammable);
    ``!`` marks an outcome that differs from the true affordance, framed in red.
    """
    from PIL import Image, ImageDraw

    from cap_torch.data import load_frames

    check_request(dataset, out, n, seed)
    frames = load_frames(dataset)
    idx = pick(frames, n, seed)
    cols = 8
    rows = -(-len(idx) // cols)
    cap_h = 24
    sheet = Image.new("RGB", (cols * TILE, rows * (TILE + cap_h)), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for j, i in enumerate(idx):
        r, c = divmod(j, cols)
        x, y = c * TILE, r * (TILE + cap_h)
        img = Image.fromarray(frames.images[i]).resize((TILE, TILE), Image.NEAREST)
        sheet.paste(img, (x, y))
        head, body, wrong = _caption(frames, i)
        if wrong:
            draw.rectangle([x, y, x + TILE - 1, y + TILE - 1], outline=(220, 0, 0), width=3)
        draw.text((x + 2, y + TILE), head, fill=(0, 0, 0))
        draw.text((x + 2, y + TILE + 11), body, fill=(0, 0, 160) if body != "unlabelled" else (120, 120, 120))
    png = io.BytesIO()
    sheet.save(png, format="PNG", optimize=True)
    return write_bytes_atomic(sheet_path(dataset, out), png.getvalue())
