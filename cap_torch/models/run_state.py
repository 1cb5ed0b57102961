"""What a resumable fit keeps besides its weights (:class:`RunState`), and its checkpoint:
:func:`restore` loads ``checkpoints/last`` (refusing one of another run; with several ranks,
:func:`restore_everywhere`) and :func:`save_state` writes it atomically."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch

from cap_torch.config import to_dict
from cap_torch.errors import CapError
from cap_torch.models import checkpoint as ckpt
from cap_torch.models.cap_model import CAPModel
from cap_torch.models.config import ModelConfig, TrainConfig
from cap_torch.models.distributed import World

#: TrainConfig keys that may differ between a run and its resumption.
_RESUME_FREE = ("device", "num_threads", "eval_batch_size")


@dataclass
class RunState:
    """Everything of a run that a resume must restore besides the weights and the optimizer."""

    step: int = 0
    history: list = field(default_factory=list)
    best_score: float = math.inf
    best_state: dict | None = None
    elapsed: float = 0.0

    def as_training_state(self, optimizer, ema) -> dict:
        state = {"step": self.step, "optimizer": optimizer.state_dict(), "history": self.history,
                 "best_score": self.best_score, "elapsed": self.elapsed}
        if ema is not None:
            state["ema"] = ema.state_dict()
        return state


def _defaults(cls) -> dict:
    """The JSON values of the fields of config class ``cls`` that have a plain default."""
    return json.loads(json.dumps({f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING},
                                 default=list))


def _resume_mismatch(meta: dict, model_cfg: ModelConfig, train_cfg: TrainConfig, identity: Mapping | None) -> str | None:
    want = {"model": to_dict(model_cfg), "fit": {k: v for k, v in to_dict(train_cfg).items() if k not in _RESUME_FREE},
            "identity": json.loads(json.dumps(dict(identity or {}), default=str))}
    have = {"model": meta.get("model", {}), "fit": {k: v for k, v in meta.get("fit", {}).items() if k not in _RESUME_FREE},
            "identity": meta.get("identity", {})}
    # a field added after the checkpoint was written reads as its default (what the run had)
    default = {"model": _defaults(ModelConfig), "fit": _defaults(TrainConfig), "identity": {}}
    diffs = []
    for section in want:
        for key in sorted(set(want[section]) | set(have[section])):
            if want[section].get(key) != have[section].get(key, default[section].get(key)):
                diffs.append(f"{section}.{key}: checkpoint has {have[section].get(key)!r}, this run {want[section].get(key)!r}")
    return "; ".join(diffs) or None


def make_ema(model: CAPModel, decay: float):
    """An exponential moving average of the weights (and BatchNorm statistics), or ``None``."""
    if decay <= 0:
        return None
    from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

    return AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=True)


def restore(last: Path | None, model: CAPModel, optimizer, ema, model_cfg: ModelConfig, train_cfg: TrainConfig, *,
            identity: Mapping | None, device) -> RunState:
    """The state of ``last`` (a ``checkpoints/last`` folder) loaded into ``model``, ``optimizer``
    and ``ema``, or a fresh state when there is none. A checkpoint of another run is refused."""
    if last is None or not (last / ckpt.CONFIG_FILE).exists():
        return RunState(best_state=copy.deepcopy(selected_model(model, ema).state_dict()))
    _, meta = ckpt.read_config(last)
    why = _resume_mismatch(meta, model_cfg, train_cfg, identity)
    if why:
        raise CapError(f"checkpoint {last} was written by another config or data ({why}); pass --resume=false with a new --name, or restore the settings")
    best_state, state, _ = ckpt.load_checkpoint(last, model, map_location=str(device))
    optimizer.load_state_dict(state["optimizer"])
    if ema is not None:
        if "ema" not in state:
            raise CapError(f"checkpoint {last} holds no weight average although fit.ema_decay > 0; start a new run (--resume=false)")
        ema.load_state_dict(state["ema"])
    return RunState(step=int(state["step"]), history=list(state["history"]), best_score=float(state["best_score"]),
                    best_state=best_state, elapsed=float(state.get("elapsed", 0.0)))


def selected_model(model: CAPModel, ema) -> CAPModel:
    """The model that is evaluated, selected and saved: the weight average when there is one."""
    return model if ema is None else ema.module


def save_state(last: Path | None, model: CAPModel, optimizer, ema, run: RunState, extra: Mapping) -> None:
    """Write ``checkpoints/last`` (atomically: a kill leaves the previous one)."""
    if last is not None:
        ckpt.save_checkpoint(last, model, best_state=run.best_state, training_state=run.as_training_state(optimizer, ema), extra=extra)


def _on_cpu(obj):
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _on_cpu(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(_on_cpu(v) for v in obj)
    return obj


def restore_everywhere(last: Path | None, model: CAPModel, optimizer, ema, model_cfg: ModelConfig, train_cfg: TrainConfig,
                       identity: Mapping | None, device, world: World) -> RunState:
    """:func:`~cap_torch.models.run_state.restore` on rank 0, and its weights, optimizer and
    weight average sent to the other ranks (which need no copy of the checkpoint); they get the
    step and clock of the run state, without its best weights (rank 0 alone selects)."""
    if world.size == 1:
        return restore(last, model, optimizer, ema, model_cfg, train_cfg, identity=identity, device=device)

    def on_main():
        run = restore(last, model, optimizer, ema, model_cfg, train_cfg, identity=identity, device=device)
        state = {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "ema": None if ema is None else ema.state_dict()}
        return run, _on_cpu(state), dataclasses.replace(run, best_state=None)

    run, state, light = world.first(on_main)
    if world.is_main:
        return run
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    if ema is not None:
        ema.load_state_dict(state["ema"])
    return light
