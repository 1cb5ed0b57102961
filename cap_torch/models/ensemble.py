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
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from cap_torch.atomic import brief
from cap_torch.errors import CapError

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
    with the inference interface of a single model (``factors``, ``log_p_z``,
    ``out_of_distribution``, ``track_correlation``, ``save_pretrained``)."""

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
        return tuple(self.config.affordances)

    @property
    def n_categories(self) -> int:
        return self.members[0].n_categories

    @property
    def prior(self) -> np.ndarray | None:
        if not self.has_categories:
            return None
        return torch.exp(self.category_head.log_prior()).detach().cpu().numpy().astype(np.float64)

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
            return self.members[0]._batched(images, self.factors_from_pixels, batch_size)
        finally:
            self.train(was_training)

    def log_p_z(self, images, *, batch_size: int = 512) -> torch.Tensor:
        """The mean over members of log p(z) under their category mixtures, ``(B,)``."""
        if not self.has_categories:
            raise CapError("a DP ensemble has no category mixtures, so no log p(z); use a ca_full or ca_chain model")
        return torch.stack([m.log_p_z(images, batch_size=batch_size) for m in self.members]).mean(0)

    def feature_score(self, images, *, batch_size: int = 512) -> torch.Tensor:
        """The mean over members of their :meth:`CAPModel.ood_margin` (score minus threshold),
        ``(B,)``; below 0 = unfamiliar."""
        return torch.stack([m.ood_margin(images, batch_size=batch_size) for m in self.members]).mean(0)

    def out_of_distribution(self, images, *, batch_size: int = 512) -> torch.Tensor:
        """``(B,)`` bool: frames whose mean margin (:meth:`feature_score`) is below 0."""
        return self.feature_score(images, batch_size=batch_size) < 0

    # -- folders ------------------------------------------------------------------------------

    def save_pretrained(self, path: str | Path, *, extra: Mapping | None = None) -> Path:
        """Write ``ensemble.json`` and a model folder per member into ``path``, atomically."""
        from cap_torch.models.checkpoint import config_json, save_model, write_folder_atomic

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
        """Load a folder written by :meth:`save_pretrained` (no pickles are read)."""
        from cap_torch.models.checkpoint import load_model

        path = Path(path)
        file = path / ENSEMBLE_FILE
        try:
            meta = json.loads(file.read_text())
        except FileNotFoundError:
            raise CapError(f"{path} is not an ensemble folder: it has no {ENSEMBLE_FILE}") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise CapError(f"{file} is corrupt ({brief(exc)}); save the ensemble again") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise CapError(f"{file} is not a {FORMAT} file (format={meta.get('format') if isinstance(meta, dict) else None!r})")
        if not isinstance(meta.get("format_version"), int) or meta["format_version"] > FORMAT_VERSION:
            raise CapError(f"{file} has format_version={meta.get('format_version')!r}; this cap_torch reads up to {FORMAT_VERSION}")
        names = meta.get("members")
        if not isinstance(names, list) or not names or not all(isinstance(n, str) and n and "/" not in n and not n.startswith(".")
                                                              for n in names):
            raise CapError(f"{file}: 'members' must list the member folders' names, got {names!r}")
        ens = cls([load_model(path / n, map_location=map_location) for n in names])
        try:
            ens.category_temperature.fill_(float(meta["category_temperature"]))
            ens.affordance_temperature.copy_(torch.as_tensor(meta["affordance_temperature"], dtype=torch.float32))
            ens.track_correlation.fill_(float(meta["track_correlation"]))
            if "affordance_prior" in meta:  # pools saved before the evidence fusion average the logits
                ens.affordance_prior.copy_(torch.as_tensor(meta["affordance_prior"], dtype=torch.float32))
                ens.affordance_correlation.fill_(float(meta["affordance_correlation"]))
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise CapError(f"{file}: the pool's temperatures or track correlation are missing or malformed ({brief(exc)})") from None
        return ens.to(map_location).eval()


def load_pretrained(path: str | Path, *, map_location: str = "cpu"):
    """The model in folder ``path``: a :class:`CAPEnsemble` when it holds ``ensemble.json``,
    else a :class:`~cap_torch.models.CAPModel`."""
    if (Path(path) / ENSEMBLE_FILE).is_file():
        return CAPEnsemble.from_pretrained(path, map_location=map_location)
    from cap_torch.models.checkpoint import load_model

    return load_model(path, map_location=map_location)


@torch.no_grad()
def calibrate(ensemble: CAPEnsemble, vdata, *, batch_size: int = 512) -> None:
    """Fit the pool's temperatures, frame correlation and affordance evidence fusion on validation frames ``vdata`` (a
    ``FrameTensors``), as ``fit.calibrate`` does for one model; nothing to fit without labels."""
    from cap_torch.models.calibration import fit_affordance_fusion, fit_temperature, fit_track_correlation

    if vdata is None or not bool(vdata.mask.any()):
        return
    ensemble.affordance_correlation.fill_(1.0)
    fit_temperature(ensemble, vdata, batch_size=batch_size)
    fit_track_correlation(ensemble, vdata, batch_size=batch_size)
    fit_affordance_fusion(ensemble, vdata, batch_size=batch_size)
