"""Several fits of one learner as one predictor: a log-linear pool of their two factors.

M models trained on the same frames from different random starts (initial weights, batch
order, augmentation) err on different new objects. The pool keeps the two-factor form that
:mod:`cap_torch.inference` needs, so eqs. 60-62, the track fusion and the ONNX export apply
unchanged:

- category: p(c | x) ∝ prod_m p_m(c | x)^(1/M), the normalised geometric mean of the members'
  posteriors (eq. 49 each): ``log_post = log_softmax(mean_m log_post_m / T_c)``;
- affordance k within category c: the mean of the members' logits, logit = (1/M) sum_m
  logit p_m(a^k = 1 | c, x), i.e. the geometric mean of their odds, divided by ``T_k``.

Both are the members' log-probabilities averaged, so a frame on which the members agree gets
their shared answer and one on which they disagree gets a flatter one. The pool's own
temperatures ``T_c``, ``T_k`` and frame correlation of tracks are fitted on validation frames
after pooling (:func:`calibrate`), as a single model's are (the members keep theirs). The
out-of-distribution flag is the mean of the members' margins to their own thresholds (each
member's score minus its threshold, so members whose scores have other scales weigh alike).

A folder written by :meth:`CAPEnsemble.save_pretrained` holds ``ensemble.json`` (the pool's
buffers and the member folders' names) and one ordinary model folder per member;
:func:`load_pretrained` reads either kind of folder.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import stat
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from cap_torch.atomic import brief
from cap_torch.config import to_dict
from cap_torch.errors import CapError
from cap_torch.models.calibration import LIMIT, fit_affordance_fusion, fit_temperature, fit_track_correlation
from cap_torch.models.cap_model import CAPModel
from cap_torch.models.checkpoint import (
    CONFIG_FILE,
    WEIGHTS_FILE,
    config_json,
    save_model,
    write_folder_atomic,
)

FORMAT = "cap_torch.CAPEnsemble"
FORMAT_VERSION = 1
ENSEMBLE_FILE = "ensemble.json"


class _PooledPrior(nn.Module):
    """The category head's one method the pool needs: log P(C), the normalised geometric mean of
    the members' priors (the track fusion divides it out of every frame but one)."""

    def __init__(self, members: Sequence[nn.Module]) -> None:
        super().__init__()
        self._members = list(members)

    def log_prior(self) -> torch.Tensor:
        return torch.log_softmax(torch.stack([m.category_head.log_prior() for m in self._members]).mean(0), dim=0)


class CAPEnsemble(nn.Module):
    """A log-linear pool of fitted :class:`~cap_torch.models.CAPModel` members of one learner,
    with the inference interface of a single model (``factors``, ``log_p_z``, ``ood_margin``,
    ``out_of_distribution``, ``track_correlation``, ``save_pretrained``) and the fitted-model
    interface (:class:`cap_torch.interface.FittedModel`)."""

    def __init__(self, members: Sequence[nn.Module]) -> None:
        super().__init__()
        if len(members) < 1:
            raise CapError("an ensemble needs at least one member model")
        first = members[0].config
        for i, m in enumerate(members[1:], 1):
            if m.config != first:
                diff = [f.name for f in dataclasses.fields(first) if getattr(first, f.name) != getattr(m.config, f.name)]
                raise CapError(f"ensemble member {i} differs from member 0 in {diff}; pool fits of one learner on one config")
        self.members = nn.ModuleList(members)
        self.config = first
        k = first.n_affordances
        self.register_buffer("category_temperature", torch.tensor(1.0))
        self.register_buffer("affordance_temperature", torch.ones(k))
        self.register_buffer("track_correlation", torch.tensor(float(np.mean([float(m.track_correlation) for m in members]))))
        # the pool's own affordance evidence fusion (cap_torch.inference.fuse_tracks), fitted by calibrate
        self.register_buffer("affordance_prior", torch.zeros(members[0].affordance_prior.shape))
        self.register_buffer("affordance_correlation", torch.tensor(1.0))
        if self.has_categories:
            self.category_head = _PooledPrior(members)

    @property
    def has_categories(self) -> bool:
        return self.config.learner != "dp"

    @property
    def affordances(self) -> tuple[str, ...]:
        """The K affordances, in the order of the last axis of ``logits``."""
        return tuple(self.config.affordances)

    @property
    def n_categories(self) -> int:
        """N, the width of ``log_post`` (1 for DP)."""
        return self.members[0].n_categories

    @property
    def prior(self) -> np.ndarray | None:
        """P(C) ``(N,)`` as float64, the normalised geometric mean of the members' priors; None for DP."""
        if not self.has_categories:
            return None
        return torch.exp(self.category_head.log_prior()).detach().cpu().numpy().astype(np.float64)

    @property
    def chain_probability(self) -> np.ndarray | None:
        """P(a^k = 1 | c) ``(N, K)`` as float64 for CA-chain (eq. 18), pooled as the frames' logits
        are (the members' calibrated logits averaged, over the pool's temperature); None otherwise."""
        if self.config.learner != "ca_chain":
            return None
        with torch.no_grad():
            z0 = torch.zeros(1, self.config.embed_dim)  # the chain's logits do not depend on z
            parts = [m.factors_from_z(z0) for m in self.members]
            _, logits = self.pool(torch.stack([p[0] for p in parts]), torch.stack([p[1] for p in parts]))
            return torch.sigmoid(logits)[0].cpu().numpy().astype(np.float64)  # (N, K)

    # -- tensors in, tensors out --------------------------------------------------------------

    def pool(self, log_posts: torch.Tensor, logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The pooled factors from the members' stacked ones, ``(M, B, N)`` and ``(M, B, N, K)``."""
        log_post = torch.log_softmax(log_posts.mean(0) / self.category_temperature, dim=-1)  # (B, N)
        return log_post, logits.mean(0) / self.affordance_temperature  # (B, N, K)

    def factors_from_pixels(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(log_post (B, N), logits (B, N, K))`` from float frames ``(B, 3, H, W)``."""
        parts = [m.factors_from_pixels(pixels) for m in self.members]
        return self.pool(torch.stack([p[0] for p in parts]), torch.stack([p[1] for p in parts]))

    # -- arrays in, CPU tensors out (the inference API of CAPModel) -----------------------------

    def factors(self, images, *, batch_size: int = 512) -> tuple[torch.Tensor, torch.Tensor]:
        """As :meth:`CAPModel.factors`, pooled; each member runs on every chunk of frames."""
        was_training = self.training
        self.eval()
        try:
            return self.members[0].batched(images, self.factors_from_pixels, batch_size)
        finally:
            self.train(was_training)

    def log_p_z(self, images, *, batch_size: int = 512) -> torch.Tensor:
        """The mean over members of log p(z) under their category mixtures, ``(B,)``."""
        if not self.has_categories:
            raise CapError("a DP ensemble has no category mixtures, so no log p(z); use a ca_full or ca_chain model")
        return torch.stack([m.log_p_z(images, batch_size=batch_size) for m in self.members]).mean(0)

    def ood_margin(self, images, *, batch_size: int = 512) -> torch.Tensor:
        """The mean over members of their :meth:`CAPModel.ood_margin` (score minus threshold),
        ``(B,)``; below 0 = unfamiliar."""
        return torch.stack([m.ood_margin(images, batch_size=batch_size) for m in self.members]).mean(0)

    def out_of_distribution(self, images, *, batch_size: int = 512) -> torch.Tensor:
        """``(B,)`` bool: frames whose mean margin (:meth:`ood_margin`) is below 0."""
        return self.ood_margin(images, batch_size=batch_size) < 0

    # -- folders ------------------------------------------------------------------------------

    def save_pretrained(self, path: str | Path, *, extra: Mapping | None = None) -> Path:
        """Write ``ensemble.json`` and a model folder per member into ``path``, atomically."""
        meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "members": [f"member{i}" for i in range(len(self.members))],
                "category_temperature": float(self.category_temperature),
                "affordance_temperature": self.affordance_temperature.tolist(),
                "track_correlation": float(self.track_correlation),
                "affordance_prior": self.affordance_prior.tolist(),
                "affordance_correlation": float(self.affordance_correlation),
                "model": config_json(self)["model"], **dict(extra or {})}

        def write(tmp: Path) -> None:
            for name, member in zip(meta["members"], self.members):
                save_model(member, tmp / name)
            (tmp / ENSEMBLE_FILE).write_text(json.dumps(meta, indent=2))

        return write_folder_atomic(path, write, then="nothing was replaced; free some space and run the command again")

    @classmethod
    def from_pretrained(cls, path: str | Path, *, map_location: str = "cpu") -> CAPEnsemble:
        """Load a folder written by :meth:`save_pretrained` (no pickles are read).

        Everything ``ensemble.json`` claims is checked before it is used: at most
        :data:`MAX_MEMBERS` distinct member folders, each a real folder inside ``path`` (a link
        to another run's model is refused), the config they share, temperatures finite and
        within the range calibration fits, one per affordance, and the frame correlation in [0, 1].
        """
        path = Path(path)
        file = path / ENSEMBLE_FILE
        meta = _read_meta(file)
        names = _member_names(file, meta.get("members"))
        # the numbers first, before any member is read: a damaged file is refused at once
        t_c = _number(file, "category_temperature", meta.get("category_temperature"), *TEMPERATURE_RANGE)
        t_a = meta.get("affordance_temperature")
        if not isinstance(t_a, list) or not 1 <= len(t_a) <= MAX_AFFORDANCES:
            raise CapError(f"{file}: 'affordance_temperature' must list one number per affordance, got {_show(t_a)}")
        t_a = [_number(file, f"affordance_temperature[{i}]", v, *TEMPERATURE_RANGE) for i, v in enumerate(t_a)]
        rho = _number(file, "track_correlation", meta.get("track_correlation"), 0.0, 1.0)
        members = [_member_folder(path, n) for n in names]
        ens = cls([CAPModel.from_pretrained(m, map_location=map_location) for m in members])
        stored = meta.get("model")
        if stored is not None:
            mine = to_dict(ens.config)
            if isinstance(stored, dict):  # a setting added since the pool was saved reads as its default
                defaults = {f.name: f.default for f in dataclasses.fields(ens.config) if f.default is not dataclasses.MISSING}
                stored = {**{k: v for k, v in mine.items() if k not in stored and k in defaults and v == defaults[k]}, **stored}
            if not isinstance(stored, dict) or stored != mine:
                keys = sorted(k for k in mine if not isinstance(stored, dict) or stored.get(k) != mine[k]) or ["model"]
                k = keys[0]
                raise CapError(f"{file}: 'model.{k}' is {stored.get(k) if isinstance(stored, dict) else stored!r} but the members' "
                               f"config.json say {mine.get(k)!r}; the pool's files do not belong together, save it again")
        if len(t_a) != ens.config.n_affordances:
            raise CapError(f"{file}: 'affordance_temperature' must list {ens.config.n_affordances} numbers (one per affordance "
                           f"{list(ens.affordances)}), got {len(t_a)}")
        ens.category_temperature.fill_(t_c)
        ens.affordance_temperature.copy_(torch.tensor(t_a, dtype=torch.float32))
        ens.track_correlation.fill_(rho)
        if "affordance_prior" in meta:  # pools saved before the evidence fusion average the logits
            prior = meta["affordance_prior"]
            shape = tuple(ens.affordance_prior.shape)
            if (not isinstance(prior, list) or len(prior) != shape[0]
                    or not all(isinstance(row, list) and len(row) == shape[1] for row in prior)):
                raise CapError(f"{file}: 'affordance_prior' must be {shape[0]} rows of {shape[1]} logits (categories x affordances), "
                               f"got {_show(prior)}")
            values = [_number(file, f"affordance_prior[{i}][{j}]", v, -RATE_LOGIT, RATE_LOGIT)
                      for i, row in enumerate(prior) for j, v in enumerate(row)]
            ens.affordance_prior.copy_(torch.tensor(values, dtype=torch.float32).view(shape))
            ens.affordance_correlation.fill_(_number(file, "affordance_correlation", meta.get("affordance_correlation"), 0.0, 1.0))
        return ens.to(map_location).eval()


#: The most member folders a pool may name (a pool of a few fits is the use; past this the file
#: is damaged or hostile, and loading it would take minutes and gigabytes).
MAX_MEMBERS = 64
#: The most affordances a model has (as :data:`cap_torch.models.cap_model.MAX_MODULE_COUNTS`).
MAX_AFFORDANCES = 64
#: ``ensemble.json`` holds the pool's numbers, names and settings: a few kilobytes.
MAX_META_BYTES = 1 << 20
#: Temperatures as calibration fits them (:data:`cap_torch.models.calibration.LIMIT`), with
#: float32 rounding; 0, negative, NaN or infinite ones would give NaN or constant probabilities.
TEMPERATURE_RANGE = (1 / LIMIT * (1 - 1e-6), LIMIT * (1 + 1e-6))
#: The largest affordance prior logit calibration writes (rates clipped to [1e-3, 1 - 1e-3]), with rounding.
RATE_LOGIT = 7.0


def _show(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _read_meta(file: Path) -> dict:
    try:
        st = os.stat(file, follow_symlinks=False)
    except FileNotFoundError:
        raise CapError(f"{file.parent} is not an ensemble folder: it has no {ENSEMBLE_FILE}") from None
    except OSError as exc:
        raise CapError(f"cannot read {file}: {exc.strerror or brief(exc)}") from None
    if stat.S_ISLNK(st.st_mode):
        raise CapError(f"{file} is a link; a pool's files are its own, so it is refused: save the ensemble again")
    if not stat.S_ISREG(st.st_mode):
        raise CapError(f"{file} is not a regular file; save the ensemble again")
    if st.st_size > MAX_META_BYTES:
        raise CapError(f"{file} is {st.st_size} bytes, past the {MAX_META_BYTES} a pool's description takes; it is damaged")
    try:
        meta = json.loads(file.read_bytes())
    except OSError as exc:
        raise CapError(f"cannot read {file}: {exc.strerror or brief(exc)}") from None
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise CapError(f"{file} is corrupt ({brief(exc)}); save the ensemble again") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CapError(f"{file} is not a {FORMAT} file (format={_show(meta.get('format')) if isinstance(meta, dict) else None})")
    version = meta.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool) or not 1 <= version <= FORMAT_VERSION:
        raise CapError(f"{file} has format_version={_show(version)}; this cap_torch reads 1..{FORMAT_VERSION}")
    return meta


def _member_names(file: Path, names) -> list[str]:
    if not isinstance(names, list) or not names:
        raise CapError(f"{file}: 'members' must list the member folders' names, got {_show(names)}")
    if len(names) > MAX_MEMBERS:
        raise CapError(f"{file}: 'members' lists {len(names)} folders; a pool has at most {MAX_MEMBERS}, so the file is damaged")
    for n in names:
        if not isinstance(n, str) or not n or "/" in n or "\\" in n or "\0" in n or n.startswith(".") or len(n) > 128:
            raise CapError(f"{file}: 'members' must list the member folders' names, got {_show(n)} among them")
    seen = set()
    for n in names:
        if n in seen:
            raise CapError(f"{file}: 'members' names {n!r} twice; each fit is pooled once")
        seen.add(n)
    return names


def _member_folder(path: Path, name: str) -> Path:
    """``path / name``, refused unless it and its files are the pool's own (no links)."""
    folder = path / name
    if folder.is_symlink():
        raise CapError(f"{folder} is a link (to {folder.readlink()}); a pool's members are its own folders, "
                       "so a linked one is refused: copy the model there or save the pool again")
    for f in (CONFIG_FILE, WEIGHTS_FILE):
        if (folder / f).is_symlink():
            raise CapError(f"{folder / f} is a link; a pool member's files are its own, so it is refused: save the pool again")
    return folder


def _number(file: Path, key: str, value, low: float, high: float) -> float:
    """``value`` as a float in ``[low, high]``, else one line naming the file, key and value."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or not low <= value <= high:
        raise CapError(f"{file}: {key} is missing or malformed ({_show(value)}): it must be a finite number in [{low:.4g}, {high:.4g}]; "
                       "the file is damaged, save the ensemble again")
    return float(value)


def load_pretrained(path: str | Path, *, map_location: str = "cpu"):
    """The model in folder ``path``: a :class:`CAPEnsemble` when it holds ``ensemble.json``,
    else a :class:`~cap_torch.models.CAPModel`; ``model.continuous`` holds its continuous
    affordances (:mod:`cap_torch.models.continuous`), None when the folder has none."""
    from cap_torch.models.continuous import read_continuous

    if (Path(path) / ENSEMBLE_FILE).exists() or (Path(path) / ENSEMBLE_FILE).is_symlink():
        model = CAPEnsemble.from_pretrained(path, map_location=map_location)
    else:
        model = CAPModel.from_pretrained(path, map_location=map_location)
    model.continuous = read_continuous(path, model)
    return model


@torch.no_grad()
def calibrate(ensemble: CAPEnsemble, vdata, *, batch_size: int = 512) -> None:
    """Fit the pool's temperatures, frame correlation and affordance evidence fusion on validation frames ``vdata`` (a
    ``FrameTensors``), as ``fit.calibrate`` does for one model; nothing to fit without labels."""
    if vdata is None or not bool(vdata.mask.any()):
        return
    ensemble.affordance_correlation.fill_(1.0)
    fit_temperature(ensemble, vdata, batch_size=batch_size)
    fit_track_correlation(ensemble, vdata, batch_size=batch_size)
    fit_affordance_fusion(ensemble, vdata, batch_size=batch_size)
