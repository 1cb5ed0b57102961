"""Reading a safetensors weights file without trusting it.

The header is parsed and checked against the file's size before any tensor is read; the
tensors' names and shapes must be exactly the model's, the affordance and category names the
file records (in the order of the weights' rows) must be the config's, and every value must be
finite and in its range. Each refusal is one :class:`CapError` line naming the file.
"""

from __future__ import annotations

import json
import math
import stat
import struct
from collections.abc import Mapping
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file

from cap_torch.atomic import brief
from cap_torch.errors import CapError
from cap_torch.models.config import ModelConfig

#: The one key of a weights file's safetensors metadata (``checkpoint.weights_metadata``).
METADATA_KEY = "cap_torch"

_DTYPE_BYTES = {"F64": 8, "F32": 4, "F16": 2, "BF16": 2, "I64": 8, "I32": 4, "I16": 2, "I8": 1, "U8": 1, "BOOL": 1}
#: A header past this size is not one this code wrote (a model's header is a few KB).
MAX_HEADER_BYTES = 16 * 1024 * 1024


def read_header(file: str | Path) -> dict[str, tuple[int, ...]]:
    """The tensor shapes a safetensors file declares, checked against the file's size.

    Reads only the header: a damaged or hostile file is refused before any tensor is read.
    """
    return _parse_header(file)[0]


def read_metadata(file: str | Path) -> dict[str, str]:
    """The ``__metadata__`` table of a safetensors file's header (empty when it has none)."""
    return _parse_header(file)[1]


def _parse_header(file: str | Path) -> tuple[dict[str, tuple[int, ...]], dict[str, str]]:
    file = Path(file)

    def bad(why: str) -> CapError:
        return CapError(f"{file} is corrupt or truncated ({why}); restore it or train again")

    try:
        st = file.stat()
        if not stat.S_ISREG(st.st_mode):
            raise bad("not a regular file")
        size = st.st_size
        with open(file, "rb") as f:
            head = f.read(8)
            if len(head) < 8:
                raise bad(f"{size} bytes, too short for a safetensors header")
            (n,) = struct.unpack("<Q", head)
            if n > min(MAX_HEADER_BYTES, size - 8):
                raise bad(f"header claims {n} bytes in a {size}-byte file")
            raw = f.read(n)
    except OSError as exc:
        raise CapError(f"cannot read {file}: {exc.strerror or brief(exc)}") from None
    try:
        header = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise bad("the header is not JSON") from None
    if not isinstance(header, dict):
        raise bad("the header is not a table")
    data_bytes = size - 8 - n
    shapes: dict[str, tuple[int, ...]] = {}
    metadata = header.get("__metadata__") or {}
    if not isinstance(metadata, dict) or not all(isinstance(v, str) for v in metadata.values()):
        raise bad("the header's metadata is not a table of strings")
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        try:
            dtype, shape, (begin, end) = entry["dtype"], entry["shape"], entry["data_offsets"]
            if not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in (*shape, begin, end)):
                raise TypeError
            want = math.prod(shape) * _DTYPE_BYTES[dtype]
        except (KeyError, TypeError, ValueError):
            raise bad(f"tensor {name!r} has a malformed entry") from None
        if not begin <= end <= data_bytes or end - begin != want:
            raise bad(f"tensor {name!r} of shape {shape} does not fit bytes {begin}..{end} of {data_bytes}")
        shapes[name] = tuple(shape)
    return shapes, metadata


def check_names(file: Path, cfg: ModelConfig, cfg_path: Path) -> None:
    """Refuse ``file`` when the affordance or category names its metadata records (in the order
    of the weights' rows) differ from ``cfg``'s: reordered names would swap the predictions."""
    meta = read_metadata(file)
    if METADATA_KEY not in meta:
        return  # written before the names were recorded: nothing to compare with
    try:
        stored = json.loads(meta[METADATA_KEY])
    except (json.JSONDecodeError, RecursionError):
        stored = None
    if not isinstance(stored, dict):
        raise CapError(f"{file} is corrupt (its metadata {METADATA_KEY!r} is not a JSON table); restore it or train again")
    for key in ("affordances", "categories"):
        if key in stored and stored[key] != list(getattr(cfg, key)):
            raise CapError(f"{cfg_path}: model.{key}={list(getattr(cfg, key))} but {file.name} holds the weights of "
                           f"{stored[key]!r} in that order; the names do not match the weights: restore config.json or train again")


#: Buffers that may be -inf or NaN: a threshold not fitted (-inf, or NaN once the weight average
#: of training has averaged two -inf), which ``CAPModel.ood_margin`` treats as no threshold.
_UNFITTED_OK = ("ood_threshold", "ood_feature_threshold")
#: Buffers with a range: ``name -> (low, high, low_open)``.
_RANGES = {"category_temperature": (0.0, math.inf, True), "affordance_temperature": (0.0, math.inf, True),
           "track_correlation": (0.0, 1.0, False)}


def check_values(file: Path, tensors: Mapping[str, torch.Tensor], model: torch.nn.Module) -> None:
    """Refuse weights stored as integers or booleans where the model has floating point ones,
    any NaN or infinite weight (an unfitted threshold may be -inf or NaN), and temperatures or
    a frame correlation out of their range, naming the file, the tensor and the value."""
    want = model.state_dict()
    for name, t in tensors.items():
        if name not in want:
            continue
        if want[name].is_floating_point() and not t.is_floating_point():
            raise CapError(f"{file}: tensor {name!r} is stored as {str(t.dtype).removeprefix('torch.')}, but weights are "
                           "floating point; the file is damaged or not a cap_torch model: restore it or train again")
        if not t.is_floating_point():
            continue
        ok = torch.isfinite(t)
        if name.rsplit(".", 1)[-1] in _UNFITTED_OK:
            ok |= (t == -math.inf) | torch.isnan(t)
        if not bool(ok.all()):
            bad = t[~ok]
            raise CapError(f"{file}: tensor {name!r} holds {bad.numel()} non-finite value(s) (first {float(bad[0])}); "
                           "predictions from it would be NaN: restore the file or train again")
        limits = _RANGES.get(name.rsplit(".", 1)[-1])
        if limits is not None and t.numel():
            low, high, low_open = limits
            bad = t[(t <= low if low_open else t < low) | (t > high)]
            if bad.numel():
                interval = f"{'(' if low_open else '['}{low:g}, {high:g}]"
                raise CapError(f"{file}: tensor {name!r} holds {float(bad[0])!r}, outside {interval}; the file is damaged: "
                               "restore it or train again")


def check_shapes(file: Path, expected: Mapping[str, tuple[int, ...]]) -> None:
    """Refuse ``file`` unless its header declares exactly the tensors ``expected`` names."""
    found = read_header(file)
    missing = sorted(set(expected) - set(found))
    extra = sorted(set(found) - set(expected))
    reshaped = sorted(k for k in set(found) & set(expected) if tuple(found[k]) != tuple(expected[k]))
    if missing or extra or reshaped:
        detail = "; ".join(
            f"{label}: {keys[:4]}" for label, keys in (("missing", missing), ("unexpected", extra), ("other shape", reshaped)) if keys
        )
        raise CapError(
            f"{file} does not match its config.json (a checkpoint from another config?): {detail}. "
            "Load it with the config it was saved with"
        )


def load_tensors(file: Path, map_location: str) -> dict[str, torch.Tensor]:
    try:
        return load_file(str(file), device=map_location)
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise CapError(f"{file} is corrupt or truncated ({brief(exc)}); restore it or train again") from None


def load_weights(file: Path, model: torch.nn.Module, map_location: str = "cpu") -> None:
    """Load a safetensors file into ``model``, refusing missing, extra or reshaped tensors
    (checked from the header, before the tensors are read)."""
    check_shapes(file, {k: tuple(v.shape) for k, v in model.state_dict().items()})
    tensors = load_tensors(file, map_location)
    check_values(file, tensors, model)
    model.load_state_dict(tensors)


