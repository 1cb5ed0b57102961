"""What every kind of growth starts from: the source model folder as read, what the command asks
to grow (:class:`Spec`), the dataset's frames and their split by object, and how candidates are
pooled, scored and chosen."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from cap_torch.data import load_frames, object_split_rows
from cap_torch.errors import CapError
from cap_torch.models import CAPEnsemble, load_pretrained
from cap_torch.models.checkpoint import read_config
from cap_torch.models.ensemble import ENSEMBLE_FILE

#: Train / validation / test fractions of the dataset's objects.
SPLIT = (0.6, 0.2, 0.2)
#: Eq. 68's clip; a category whose estimate is within it of 0 or 1 gets no classifier (6.6.4).
EPS = 0.05
#: The learners a new affordance or category is learned as on a CA-full model, chosen on validation.
CANDIDATES = ("ca_chain", "ca_full")


@dataclass(frozen=True)
class Spec:
    """What the command asks to grow."""

    name: str
    """The affordance, category, appearance condition or continuous quantity, as the dataset names it."""
    dataset: Path
    """The LeRobot dataset folder it is learned from."""
    seed: int = 0
    """Seed of the split of the dataset's objects (and of a draw of training frames)."""
    train_frames: int | None = None
    """Training frames drawn at random, for the kinds that draw them; None: the kind's default."""


@dataclass
class Source:
    """A model folder as read: the model, its members (itself for one fit) and metadata."""

    path: Path
    model: torch.nn.Module
    members: list
    meta: dict

    @property
    def pooled(self) -> bool:
        return self.model is not self.members[0]

    @property
    def continuous(self):
        """The folder's continuous affordances (:mod:`cap_torch.models.continuous`), None without."""
        return getattr(self.model, "continuous", None)

    @property
    def extensions(self) -> list[dict]:
        """What was grown on the model before, oldest first (the folder's metadata)."""
        return [e for e in self.meta.get("extensions", []) if isinstance(e, dict)]


def read_source(path: str | Path) -> Source:
    """The model in folder ``path`` (one fit or a pool), refusing what is not a model folder."""
    path = Path(path)
    model = load_pretrained(path)  # a CapError naming the folder when it is not one
    if (path / ENSEMBLE_FILE).is_file():
        meta = json.loads((path / ENSEMBLE_FILE).read_text())
        members = list(model.members)
    else:
        meta = read_config(path)[1]
        members = [model]
    return Source(path, model.eval(), members, meta)


def read_frames(dataset: str | Path, model):
    """The dataset's frames, refusing another image size than the model's."""
    frames = load_frames(dataset)
    size = model.config.image_size
    if frames.image_size != model.config.input_size:
        h, w = frames.image_size
        mh, mw = model.config.input_size
        views = ", with a second camera (sim.bumper or sim.fovea)" if model.config.second_view else ", with the front camera alone"
        raise CapError(f"the frames of {dataset} are {w}x{h} but the model takes {mw}x{mh}; record the dataset at "
                       f"image_size={size}{views}")
    return frames


@dataclass
class Part:
    """Frames of a split and their rows in the frames they were split from."""

    frames: object
    rows: np.ndarray

    def __len__(self) -> int:
        return len(self.frames)

    def subset(self, idx) -> Part:
        return Part(self.frames.subset(idx), self.rows[idx])


def split_rows(frames, seed: int) -> tuple[Part, Part, Part]:
    """The dataset's objects split 60/20/20 (:data:`SPLIT`, ``seed``), each part with its rows in
    ``frames``; refused when no training frame is left."""
    parts = tuple(Part(frames.subset(rows), rows) for rows in object_split_rows(frames, SPLIT, seed=seed))
    if len(parts[0]) == 0:
        raise CapError(f"the {len(np.unique(frames.object_id))} object(s) left no training frames; record more objects")
    return parts


def split(frames, seed: int):
    """:func:`split_rows` without the rows: training, validation and test frames."""
    return tuple(part.frames for part in split_rows(frames, seed))


def pooled_like(source: Source, members: list):
    """``members`` as the source was: the one model, or a pool with the source pool's
    temperatures and frame correlation (a new affordance's temperature is 1)."""
    if not source.pooled:
        return members[0]
    old = source.model
    ens = CAPEnsemble(members)
    with torch.no_grad():
        ens.category_temperature.copy_(old.category_temperature)
        ens.affordance_temperature[: len(old.affordance_temperature)] = old.affordance_temperature
        ens.track_correlation.copy_(old.track_correlation)
        n, k = old.affordance_prior.shape  # new rows or columns keep the first member's own rates
        ens.affordance_prior.copy_(members[0].affordance_prior)
        ens.affordance_prior[:n, :k] = old.affordance_prior
        ens.affordance_correlation.copy_(old.affordance_correlation)
    return ens.eval()


def outcome_figures(prob: np.ndarray, y: np.ndarray) -> dict:
    """Error of the likelier value and log loss of p(a = 1) ``(F,)`` against outcomes ``y``."""
    if len(y) == 0:
        return {"frames": 0, "error": math.nan, "nll": math.nan}
    p = np.clip(prob, 1e-6, 1 - 1e-6)
    return {"frames": int(len(y)), "error": float(((p > 0.5) != (y > 0.5)).mean()),
            "nll": float(-(y * np.log(p) + (1 - y) * np.log(1 - p)).mean())}


def choose_learner(val: dict[str, dict]) -> str:
    """The kind with the lower validation error, then log loss; CA-chain on a tie or no frames."""
    if len(val) == 1:
        return next(iter(val))
    kinds = [k for k in CANDIDATES if k in val]
    if val["ca_chain"]["frames"] == 0:
        return kinds[0]
    return min(kinds, key=lambda k: (val[k]["error"], val[k]["nll"]))
