"""The reusable training loop: :func:`fit`, one :func:`update`, :func:`evaluate`.

:func:`fit` is a few named steps: :func:`training_data` (the frames as checked tensors),
:func:`start` (the seeded model, AdamW, the weight average and a resumed state), per step
:func:`train_step` (learning rate, batch, :func:`update`) and :func:`evaluate_and_save` (the
evaluation and checkpoint cadence), and :func:`finish` (the selected weights, calibrated).
The frames live in :mod:`cap_torch.models.frames`, the state a resume restores in
:mod:`cap_torch.models.run_state`.

Batches are a deterministic function of ``(seed, step)`` (epoch permutations and augmentation
draws come from generators seeded per epoch and per step), so a run resumed from
``checkpoints/last`` continues exactly where an uninterrupted one would be.
"""

from __future__ import annotations

import copy
import dataclasses
import enum
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from cap_torch import metrics
from cap_torch.config import to_dict
from cap_torch.errors import CapError
from cap_torch.models import distributed, likelihood, ood
from cap_torch.models.batches import batch_indices, make_batch, make_shard
from cap_torch.models.calibration import fit_affordance_fusion, fit_temperature, fit_track_correlation, fusion
from cap_torch.models.cap_model import CAPModel
from cap_torch.models.config import ModelConfig, TrainConfig
from cap_torch.models.distributed import World, select_device
from cap_torch.models.frames import FrameTensors, frame_tensors
from cap_torch.models.run_state import RunState, make_ema, restore_everywhere, save_state, selected_model
from cap_torch.models.tensorboard import log_evaluation


class NonFiniteLoss(CapError):
    """The training loss became NaN or infinite (raised by :func:`update` before the step)."""


def learning_rate(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up, then cosine decay to ``lr * min_lr_ratio``."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    t = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(t, 1.0))))


def update(model: CAPModel, batch, optimizer: torch.optim.Optimizer, cfg: TrainConfig, *,
           value_weight: torch.Tensor | None = None) -> dict[str, float]:
    """One optimizer step on ``batch``; returns every loss term as a float."""
    model.train()
    loss, info = model(batch, value_weight=value_weight)
    if not torch.isfinite(loss):
        raise NonFiniteLoss(f"the loss is {float(loss.detach())}")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if cfg.grad_clip > 0:
        info["grad_norm"] = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    optimizer.step()
    out = {}
    for k, v in info.items():
        if k == "nll":
            out.update({f"nll/{a}": float(x) for a, x in zip(model.config.affordances, v)})
        else:
            out[k] = float(v)
    return out


def resolve_input(model_cfg: ModelConfig, images) -> ModelConfig:
    """``model_cfg`` with the frames' size where it says 0 (match the dataset), and the second
    view set from them: frames ``(F, H, 2H, 3)`` hold the second camera's view beside the front one's."""
    if model_cfg.image_size == 0:
        model_cfg = dataclasses.replace(model_cfg, image_size=int(images.shape[1]))
    return dataclasses.replace(model_cfg, second_view=tuple(images.shape[1:3]) == (model_cfg.image_size, 2 * model_cfg.image_size))


def evaluate(model: CAPModel, data: FrameTensors, *, truth: str = "gt", batch_size: int = 512) -> metrics.Evaluation:
    """Section 6.2's figures through :func:`cap_torch.metrics.evaluate`.

    ``truth="gt"`` scores against the true affordances (validation / test); ``truth="labels"``
    against the observed training labels (the training error of section 6.2).
    """
    log_post, logits = model.factors(data.images, batch_size=batch_size)
    t, m = (data.gt_affordance, data.gt_mask) if truth == "gt" else (data.affordance, data.mask)
    return metrics.evaluate(
        log_post, logits, t.numpy(), m.numpy(),
        true_category=data.gt_category.numpy() if model.has_categories else None,
        n_categories=model.config.n_categories,
    )


def score(model: CAPModel, data: FrameTensors, *, batch_size: int = 512) -> dict[str, float]:
    """Every figure of ``model`` on held-out frames against the truth: frame-level errors
    (``error/...``: eqs. 60, 62), object-level errors of each track's fused prediction
    (``object/error/...``: :func:`cap_torch.inference.fuse_tracks` with the model's frame
    correlation) and the 10-bin calibration error of p(a | x) (``ece``)."""
    log_post, logits = model.factors(data.images, batch_size=batch_size)
    names = list(model.config.affordances)
    truth, known = data.gt_affordance.numpy(), data.gt_mask.numpy()
    kw = dict(true_category=data.gt_category.numpy() if model.has_categories else None, n_categories=model.config.n_categories)
    out = metrics.evaluate(log_post, logits, truth, known, **kw).as_dict(names)
    obj = metrics.evaluate_tracks(log_post, logits, data.track.numpy(), truth, known, **fusion(model), **kw)
    out.update({f"object/{k}": v for k, v in obj.as_dict(names).items()})
    from cap_torch import inference

    out["ece"] = metrics.calibration_error(inference.marginal(log_post, logits), truth, known)
    return out


class SelectBy(enum.StrEnum):
    """Which evaluated model :func:`fit` keeps (``TrainConfig.select_by``)."""

    VAL = "val"  # least validation average error
    TRAIN = "train"  # least training average error (section 6.2's post-training selection)
    LAST = "last"  # the last evaluated model

    def score(self, record: dict) -> float:
        """Lower is better; ties keep the earlier (fewer steps) model."""
        if self is SelectBy.VAL:
            return record.get("val/error/average", math.inf)
        if self is SelectBy.TRAIN:
            return record["train/error/average"]
        return -record["step"]


def evaluate_and_select(model: CAPModel, data: FrameTensors, vdata: FrameTensors | None, run: RunState,
                        select_by: SelectBy, running: dict[str, list[float]], elapsed: float, eval_batch_size: int):
    """One history record at ``run.step``: mean loss terms since the last one, training and
    validation errors; keeps the weights in ``run.best_state`` when they score best so far."""
    names = list(model.config.affordances)
    record = {"step": run.step, "time": elapsed}
    record.update({f"train/{k}": float(np.nanmean(v)) for k, v in running.items()})
    tr = evaluate(model, data, truth="labels", batch_size=eval_batch_size)
    record.update({f"train/{k}": v for k, v in tr.as_dict(names).items()})
    ev = evaluate(model, vdata, batch_size=eval_batch_size) if vdata is not None else None
    if ev is not None:
        record.update({f"val/{k}": v for k, v in ev.as_dict(names).items()})
    score = select_by.score(record)
    if score < run.best_score:  # strict: ties keep the earlier (fewer steps) model
        run.best_score, run.best_state = score, copy.deepcopy(model.state_dict())
        record["best"] = True
    run.history.append(record)
    return record, ev


def check_finite(model: CAPModel, step: int, last: Path | None) -> None:
    """Stop a run whose weights went non-finite before anything is saved from it."""
    bad = [n for n, p in model.named_parameters() if not torch.isfinite(p).all()]
    if bad:
        kept = f"; the last good checkpoint is kept in {last}" if last is not None and last.exists() else ""
        raise CapError(f"training diverged at step {step}: {bad[0]} holds NaN or infinite weights (lower --fit.lr){kept}")


def calibrate(model: CAPModel, data: FrameTensors, vdata: FrameTensors | None, model_cfg: ModelConfig,
              train_cfg: TrainConfig) -> None:
    """Post-training calibration of the selected model: the out-of-distribution threshold on
    log p(z) of the training frames and, with ``fit.calibrate``, temperatures fitted on the
    observed validation outcomes (:func:`fit_temperature`), the frame correlation of object
    tracks (:func:`fit_track_correlation`) and how their frames' affordance evidence adds up
    (:func:`fit_affordance_fusion`)."""
    ood.fit_feature_density(model, data.images, quantile=model_cfg.ood_quantile, batch_size=train_cfg.eval_batch_size)
    if train_cfg.calibrate and vdata is not None and bool(vdata.mask.any()):
        model.affordance_correlation.fill_(1.0)  # the frame correlation is chosen on averaged logits
        fit_temperature(model, vdata, batch_size=train_cfg.eval_batch_size)
        fit_track_correlation(model, vdata, batch_size=train_cfg.eval_batch_size)
        fit_affordance_fusion(model, vdata, batch_size=train_cfg.eval_batch_size)


@dataclass
class TrainingData:
    """The tensors of one fit: what it trains on and what it is measured on."""

    data: FrameTensors  # the training frames
    used: torch.Tensor  # (U,) long: the training frames with a label, which the batches draw from
    tdata: FrameTensors  # the frames the training error is measured on
    vdata: FrameTensors | None  # the validation frames
    value_weight: torch.Tensor | None  # (N, K, 2) fit.balance's weights (likelihood.balance_weights)


def training_data(train, val, model_cfg: ModelConfig, train_cfg: TrainConfig, device, world: World) -> TrainingData:
    """``train`` and ``val`` (:class:`~cap_torch.data.Frames`) as checked tensors, the labelled
    frames the batches draw from, the training-error subset and the value weights."""
    data = frame_tensors(train, model_cfg)
    used = torch.nonzero(data.mask.any(1) | (data.category >= 0)).flatten()
    if len(used) < 2:
        raise CapError(f"the training set has {len(used)} labelled frame(s); at least 2 are needed")
    if len(used) < train_cfg.batch_size:  # batch_indices takes them all
        distributed.check_batch(len(used), world, frames=len(used))
    vdata = frame_tensors(val, model_cfg) if val is not None and len(val) else None
    tdata = data
    if 0 < train_cfg.train_eval_frames < len(used):
        pick = torch.randperm(len(used), generator=torch.Generator().manual_seed(train_cfg.seed))[: train_cfg.train_eval_frames]
        tdata = data.subset(used[pick.sort().values])
    value_weight = None
    if train_cfg.balance > 0 and model_cfg.learner != "dp":  # a rate within a category: DP has none
        value_weight = likelihood.balance_weights(data.affordance, data.mask, data.category, model_cfg.n_categories,
                                                  train_cfg.balance).to(device)  # (N, K, 2)
    return TrainingData(data, used, tdata, vdata, value_weight)


@dataclass
class Training:
    """A fit under way: the model, its optimizer and weight average, the run state and its checkpoint."""

    model: CAPModel
    optimizer: torch.optim.Optimizer
    ema: torch.nn.Module | None  # torch.optim.swa_utils.AveragedModel
    run: RunState
    last: Path | None  # checkpoints/last, written every checkpoint_every steps
    extra: dict  # what checkpoints/last stores beside the state: the settings and the run's identity
    world: World  # the processes training this fit together
    stepped: torch.nn.Module  # what update() steps: the model, or the model in DataParallel
    t0: float = 0.0  # time.perf_counter() at step 0 (earlier by the time spent before a resume)


def start(model_cfg: ModelConfig, train_cfg: TrainConfig, last: Path | None, *, resume: bool, identity: Mapping | None,
          device, world: World) -> Training:
    """The model seeded by ``fit.seed``, AdamW, the weight average, and the state of ``last``
    when ``resume`` and there is one (:func:`~cap_torch.models.run_state.restore_everywhere`).
    With several ranks the BatchNorm statistics are the whole batch's and rank 0 reads ``last``
    for all."""
    torch.manual_seed(train_cfg.seed)
    model = CAPModel(model_cfg).to(device)
    if world.size > 1:
        distributed.sync_batchnorm(model, device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
    ema = make_ema(model, train_cfg.ema_decay)
    run = restore_everywhere(last if resume else None, model, optimizer, ema, model_cfg, train_cfg, identity, device, world)
    extra = {"fit": to_dict(train_cfg), "identity": dict(identity or {})}
    stepped = distributed.data_parallel(model, device, world)
    return Training(model, optimizer, ema, run, last, extra, world, stepped, t0=time.perf_counter() - run.elapsed)


def train_step(t: Training, frames: TrainingData, model_cfg: ModelConfig, train_cfg: TrainConfig, device) -> dict[str, float]:
    """Step ``t.run.step``: its learning rate, its batch (this rank's share of it), one
    :func:`update` and the weight average; returns the whole batch's loss terms. A non-finite
    loss stops the run in one line."""
    for group in t.optimizer.param_groups:
        group["lr"] = learning_rate(t.run.step, train_cfg)
    idx = frames.used[batch_indices(t.run.step, len(frames.used), train_cfg.batch_size, train_cfg.seed)]
    if t.world.size == 1:
        batch = make_batch(frames.data, idx, model_cfg, t.run.step, train_cfg.seed, device)
    else:
        batch = make_shard(frames.data, idx, model_cfg, t.run.step, train_cfg.seed, device, t.world)
    try:
        terms = update(t.stepped, batch, t.optimizer, train_cfg, value_weight=frames.value_weight)
    except NonFiniteLoss as exc:
        check_finite(t.model, t.run.step, t.last)  # names the weights when they went first
        kept = f"; the last good checkpoint is kept in {t.last}" if t.last is not None and t.last.exists() else ""
        raise CapError(f"training diverged at step {t.run.step + 1}: {exc} (lower --fit.lr){kept}") from None
    if t.ema is not None:
        t.ema.update_parameters(t.model)
    t.run.step += 1
    return distributed.reduce_terms(terms, batch["affordance_mask"], t.world)  # the whole batch's


class Progress:
    """What a fit shows while it runs: a progress bar, TensorBoard scalars (the loss terms every
    10 steps, the figures of every evaluation) and the loss terms since the last evaluation."""

    def __init__(self, model_cfg: ModelConfig, train_cfg: TrainConfig, step: int, *, log_dir, show: bool, keep: bool = True) -> None:
        self.model_cfg, self.running, self.keep = model_cfg, {}, keep  # keep: the loss terms go into the history
        self.writer = None
        if log_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(log_dir), purge_step=step or None)
        self.bar = tqdm(total=train_cfg.steps, initial=step, disable=not show, desc=model_cfg.learner, unit="step", leave=False)

    def stepped(self, terms: dict[str, float], step: int, lr: float) -> None:
        self.bar.update(1)
        if self.keep:
            for k, v in terms.items():
                self.running.setdefault(k, []).append(v)
        if self.writer is not None and step % 10 == 0:
            for k, v in terms.items():
                self.writer.add_scalar(f"train/{k}", v, step)
            self.writer.add_scalar("train/lr", lr, step)

    def evaluated(self, record: dict, ev, step: int) -> None:
        self.running = {}
        self.bar.set_postfix({"loss": f"{record.get('train/loss', float('nan')):.3f}", "val": f"{record.get('val/error/average', float('nan')):.3f}"})
        if self.writer is not None:
            log_evaluation(self.writer, record, ev, step, self.model_cfg)

    def close(self) -> None:
        self.bar.close()
        if self.writer is not None:
            self.writer.close()


def evaluate_and_save(t: Training, frames: TrainingData, shown: Progress, select_by: SelectBy, train_cfg: TrainConfig) -> None:
    """The cadence after a step: evaluate and select every ``eval_every`` steps, write
    ``checkpoints/last`` every ``checkpoint_every`` steps, both at the last step; weights that
    went non-finite are never evaluated or saved. Rank 0 alone evaluates and writes; the other
    ranks wait for it in the next step's collectives."""
    at_end = t.run.step == train_cfg.steps
    if t.run.step % train_cfg.eval_every == 0 or at_end:
        check_finite(t.model, t.run.step, t.last)
        if t.world.is_main:
            record, ev = evaluate_and_select(selected_model(t.model, t.ema), frames.tdata, frames.vdata, t.run, select_by,
                                             shown.running, time.perf_counter() - t.t0, train_cfg.eval_batch_size)
            shown.evaluated(record, ev, t.run.step)
    if t.run.step % train_cfg.checkpoint_every == 0 or at_end:
        check_finite(t.model, t.run.step, t.last)
        t.run.elapsed = time.perf_counter() - t.t0
        if t.world.is_main:
            save_state(t.last, t.model, t.optimizer, t.ema, t.run, t.extra)


def finish(t: Training, frames: TrainingData, model_cfg: ModelConfig, train_cfg: TrainConfig) -> tuple[CAPModel, list[dict]]:
    """The selected weights back in the model, calibrated (:func:`calibrate`), in eval mode,
    with plain BatchNorm again. Ranks other than 0 return their last weights, uncalibrated, and
    no history: rank 0's model is the fit's."""
    if t.world.size > 1:
        distributed.plain_batchnorm(t.model)
    if t.world.is_main:
        t.model.load_state_dict(t.run.best_state)
        calibrate(t.model, frames.data, frames.vdata, model_cfg, train_cfg)
    return t.model.eval(), t.run.history


def fit(
    train,
    val,
    model_cfg: ModelConfig,
    train_cfg: TrainConfig,
    *,
    log_dir: str | Path | None = None,
    progress: bool = True,
    checkpoint_dir: str | Path | None = None,
    resume: bool = True,
    identity: Mapping | None = None,
) -> tuple[CAPModel, list[dict]]:
    """Train a model on ``train`` (a :class:`~cap_torch.data.Frames`), select it on ``val``.

    With ``checkpoint_dir``, ``checkpoint_dir/last`` is written every ``checkpoint_every``
    steps and at the end, and (``resume=True``) a run continues from it when the checkpoint
    has the same settings and the same ``identity`` (what the caller says makes a run the same
    one: the dataset's fingerprint, the split, ...); otherwise it is refused, naming the keys.
    Returns the selected model in eval mode and the history: one dict per evaluation with the
    step, the elapsed seconds, the mean training loss terms since the last evaluation, and
    ``train/...`` and ``val/...`` errors.

    In a ``torch.distributed`` process group of several ranks (``torchrun``, ``accelerate
    launch``: :mod:`cap_torch.models.distributed`) the fit is data-parallel: ``fit.batch_size``
    frames per step over all ranks, each rank training on its share; rank 0 alone reads and
    writes ``checkpoint_dir`` and ``log_dir``, evaluates and shows progress, and its returned
    model is the fit's (the others return their last weights and no history).
    """
    world = distributed.current()
    distributed.check_batch(train_cfg.batch_size, world)
    if train_cfg.num_threads:
        torch.set_num_threads(train_cfg.num_threads)
    device = select_device(train_cfg.device, world)
    model_cfg = resolve_input(model_cfg, train.images)
    frames = training_data(train, val, model_cfg, train_cfg, device, world)
    select_by = SelectBy(train_cfg.select_by if frames.vdata is not None or train_cfg.select_by != "val" else "train")
    last = Path(checkpoint_dir) / "last" if checkpoint_dir is not None else None
    t = start(model_cfg, train_cfg, last, resume=resume, identity=identity, device=device, world=world)
    shown = Progress(model_cfg, train_cfg, t.run.step, log_dir=log_dir if world.is_main else None,
                     show=progress and world.is_main, keep=world.is_main)
    while t.run.step < train_cfg.steps:
        shown.stepped(train_step(t, frames, model_cfg, train_cfg, device), t.run.step, t.optimizer.param_groups[0]["lr"])
        evaluate_and_save(t, frames, shown, select_by, train_cfg)
    shown.close()
    return finish(t, frames, model_cfg, train_cfg)
