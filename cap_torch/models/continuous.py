"""A model's continuous affordances (section 8.2.2, eq. 87) as stored beside it in its folder.

:class:`ContinuousAffordances` holds, for each member of a pool (one for a single fit), the
category-indexed regressions of :mod:`cap_torch.models.regression` for C quantities, and the
scale each quantity was divided by to train them. A pool predicts the mean of its members'
predictions, each member on its own embedding and category posterior; a DP model has one
category with posterior 1, so its regression is the plain one on its encoder's embedding.

On disk: ``continuous.json`` (names, units, scales, shapes) and ``continuous.safetensors``
(``weight`` (M, N, C, D), ``bias`` (M, N, C)) in the model folder; :func:`read_continuous`
checks both before anything is used and returns None for a folder without them (every model
saved before them). The ONNX export carries the binary affordances only.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from cap_torch.errors import CapError
from cap_torch.models import conditions
from cap_torch.models.regression import mixture_prediction, regression_values

CONFIG_FILE = "continuous.json"
WEIGHTS_FILE = "continuous.safetensors"
FORMAT = "cap_torch.continuous"
MAX_BYTES = 1 << 20  # the json is a few hundred bytes; past this it is damaged


def members_of(model) -> list:
    """The fits a model is made of: a pool's members, or the model itself."""
    return list(model.members) if hasattr(model, "members") else [model]


def embed_width(member) -> int:
    """D of the embedding the regressions read (DP with separate encoders: theirs side by side)."""
    d = int(member.config.embed_dim)
    return d * len(member.encoders) if getattr(member, "separate", False) else d


@dataclass
class ContinuousAffordances:
    """C continuous affordances of a model of M members and N categories (DP: N = 1)."""

    names: tuple[str, ...]
    units: tuple[str, ...]
    scale: tuple[float, ...]  # (C,) a prediction is scale * the scaled regression's value
    weight: torch.Tensor  # (M, N, C, D)
    bias: torch.Tensor  # (M, N, C)
    records: list[dict] = field(default_factory=list)  # what was learned from what (model card)

    def __post_init__(self) -> None:
        c = len(self.names)
        if not (len(self.units) == len(self.scale) == c == self.weight.shape[2] == self.bias.shape[2]):
            raise CapError(f"continuous affordances: {c} names, {len(self.units)} units, {len(self.scale)} scales, "
                           f"weights for {self.weight.shape[2]}; they must agree")
        if len(set(self.names)) != c:
            raise CapError(f"continuous affordance names repeat: {list(self.names)}")

    def check_fits(self, model, where: str) -> None:
        """Refuse weights whose shape does not fit ``model`` (members, categories, embedding)."""
        members = members_of(model)
        n, d = members[0].n_categories, embed_width(members[0])
        want = (len(members), n, len(self.names), d)
        if tuple(self.weight.shape) != want or tuple(self.bias.shape) != want[:3]:
            raise CapError(f"{where}: continuous weights of shape {list(self.weight.shape)} do not fit this model "
                           f"({want[0]} member(s), {n} categories, embedding {d}); learn them again with "
                           "`python -m cap_torch.extend MODEL --continuous NAME`")

    def predict_from_pixels(self, model, pixels: torch.Tensor) -> torch.Tensor:
        """``(B, C)`` predictions in the quantities' units from float frames ``(B, 3, H, W)``."""
        preds = []
        for m, member in enumerate(members_of(model)):
            z, (log_post, _) = conditions.z_and_factors(member, pixels)  # z (B, D), (B, K, D) for DP with separate encoders
            values = regression_values(z.flatten(1), self.weight[m].to(z), self.bias[m].to(z))  # (B, N, C)
            preds.append(mixture_prediction(log_post=log_post, values=values))  # (B, C) eq. 87's prediction
        return torch.stack(preds).mean(0) * torch.tensor(self.scale, dtype=preds[0].dtype, device=preds[0].device)

    def predict(self, model, images, *, batch_size: int = 512) -> np.ndarray:
        """``(B, C)`` float64 predictions in the quantities' units for uint8 frames ``images``."""
        out = members_of(model)[0].batched(images, lambda px: self.predict_from_pixels(model, px), batch_size)
        return out.numpy().astype(np.float64)

    def with_quantity(self, name: str, unit: str, scale: float, weight: torch.Tensor, bias: torch.Tensor,
                      record: dict) -> ContinuousAffordances:
        """These quantities plus (or with a new fit of) ``name``: ``weight (M, N, D)``, ``bias (M, N)``."""
        keep = [i for i, q in enumerate(self.names) if q != name]
        return ContinuousAffordances(
            names=tuple(self.names[i] for i in keep) + (name,), units=tuple(self.units[i] for i in keep) + (unit,),
            scale=tuple(self.scale[i] for i in keep) + (float(scale),),
            weight=torch.cat([self.weight[:, :, keep], weight[:, :, None]], 2),
            bias=torch.cat([self.bias[:, :, keep], bias[:, :, None]], 2),
            records=[r for r in self.records if r.get("name") != name] + [record])

    @classmethod
    def empty(cls, model) -> ContinuousAffordances:
        members = members_of(model)
        n, d = members[0].n_categories, embed_width(members[0])
        return cls((), (), (), torch.zeros(len(members), n, 0, d), torch.zeros(len(members), n, 0))

    def write(self, folder: Path) -> None:
        """Write the two files into ``folder`` (a folder being filled before its atomic rename)."""
        from safetensors.torch import save_file

        save_file({"weight": self.weight.contiguous().float(), "bias": self.bias.contiguous().float()}, str(folder / WEIGHTS_FILE))
        meta = {"format": FORMAT, "format_version": 1, "names": list(self.names), "units": list(self.units),
                "scale": list(self.scale), "shape": list(self.weight.shape), "records": self.records}
        (folder / CONFIG_FILE).write_text(json.dumps(meta, indent=2, allow_nan=False))


def _regular(path: Path, what: str) -> Path:
    if path.is_symlink() or not path.is_file():
        raise CapError(f"{path} must be a regular file ({what}); restore the model folder or learn the continuous "
                       "affordances again")
    return path


def read_continuous(folder: str | Path, model) -> ContinuousAffordances | None:
    """The continuous affordances stored in model folder ``folder`` for ``model``, or None when
    it has none. Everything is checked: regular files, names, units, finite positive scales,
    shapes that fit ``model``, finite weights."""
    folder = Path(folder)
    cfg, wts = folder / CONFIG_FILE, folder / WEIGHTS_FILE
    if not (cfg.exists() or cfg.is_symlink() or wts.exists() or wts.is_symlink()):
        return None
    _regular(cfg, "the continuous affordances' names and scales")
    _regular(wts, "the continuous affordances' weights")
    if cfg.stat().st_size > MAX_BYTES:
        raise CapError(f"{cfg} is {cfg.stat().st_size} bytes, more than a continuous affordance file holds; restore it")
    try:
        meta = json.loads(cfg.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CapError(f"{cfg} is not valid JSON ({exc}); restore the model folder") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CapError(f"{cfg} is not a cap_torch continuous affordance file (format {FORMAT!r})")
    names, units, scale = meta.get("names"), meta.get("units"), meta.get("scale")
    ok = (isinstance(names, list) and isinstance(units, list) and isinstance(scale, list)
          and all(isinstance(x, str) and x for x in names + units)
          and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0 for x in scale))
    if not ok:
        raise CapError(f"{cfg}: 'names' and 'units' must list strings and 'scale' positive finite numbers, got "
                       f"{names!r}, {units!r}, {scale!r}; restore the model folder")
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        tensors = load_file(str(wts))
    except (SafetensorError, OSError, ValueError) as exc:
        raise CapError(f"{wts} cannot be read as safetensors ({exc}); restore the model folder") from None
    if set(tensors) != {"weight", "bias"}:
        raise CapError(f"{wts} must hold the tensors 'weight' and 'bias', it holds {sorted(tensors)}")
    weight, bias = tensors["weight"].float(), tensors["bias"].float()
    if weight.ndim != 4 or bias.ndim != 3 or not (torch.isfinite(weight).all() and torch.isfinite(bias).all()):
        raise CapError(f"{wts}: weight (M, N, C, D) and bias (M, N, C) must be finite, got shapes "
                       f"{list(weight.shape)} and {list(bias.shape)}")
    heads = ContinuousAffordances(tuple(names), tuple(units), tuple(float(s) for s in scale), weight, bias,
                                  [r for r in meta.get("records", []) if isinstance(r, dict)])
    heads.check_fits(model, str(folder))
    return heads
