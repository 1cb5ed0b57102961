"""The reusable training loop: :func:`fit`, one :func:`update`, :func:`evaluate`.

Batches are a deterministic function of ``(seed, step)`` (epoch permutations and augmentation
draws come from generators seeded per epoch and per step), so a run resumed from
``checkpoints/last`` continues exactly where an uninterrupted one would be.
"""

from __future__ import annotations

import copy
import dataclasses
import enum
import json
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from cap_torch import metrics
from cap_torch.config import to_dict
from cap_torch.errors import CapError
from cap_torch.models import bags, calibration, likelihood, ood
from cap_torch.models import checkpoint as ckpt
from cap_torch.models.calibration import fit_affordance_fusion, fit_temperature, fit_track_correlation, fusion
from cap_torch.models.cap_model import CAPModel
from cap_torch.models.config import ModelConfig, TrainConfig
from cap_torch.models.encoder import augment
from cap_torch.models.tensorboard import log_evaluation

#: TrainConfig keys that may differ between a run and its resumption.
_RESUME_FREE = ("device", "num_threads", "eval_batch_size")


class NonFiniteLoss(CapError):
    """The training loss became NaN or infinite (raised by :func:`update` before the step)."""


@dataclass
class FrameTensors:
    """What the model needs from :class:`cap_torch.data.Frames`, columns in model order."""

    images: torch.Tensor  # (F, H, W, 3) uint8
    affordance: torch.Tensor  # (F, K) float, observed outcomes
    mask: torch.Tensor  # (F, K) bool
    category: torch.Tensor  # (F,) long, model category index or -1
    gt_affordance: torch.Tensor  # (F, K) float
    gt_mask: torch.Tensor  # (F, K) bool, where the truth is known
    gt_category: torch.Tensor  # (F,) long, -1 where the true category is not a model slot
    track: torch.Tensor  # (F,) long, the episode: the frames of one object's track

    def __len__(self) -> int:
        return len(self.images)

    def subset(self, idx: torch.Tensor) -> FrameTensors:
        """The frames at indices ``idx``."""
        return FrameTensors(**{f.name: getattr(self, f.name)[idx] for f in dataclasses.fields(self)})


def _category_map(names, model_names) -> np.ndarray:
    """Dataset category index -> model slot (-1 when the model has no slot of that name)."""
    return np.array([model_names.index(n) if n in model_names else -1 for n in names] + [-1], dtype=np.int64)


def _check_labels(frames, cols, aff, mask, gt) -> None:
    """Labels in their domains, one line naming the column and the value otherwise: measured
    outcomes 0 or 1, categories -1 (not given) .. N-1, true outcomes finite."""
    names = list(frames.affordance_names)
    bad = mask & (aff != 0) & (aff != 1)
    if bad.any():
        i, k = np.argwhere(bad)[0]
        raise CapError(f"dataset column 'affordance' ({names[cols[k]]!r}) holds {float(aff[i, k])!r} at frame {i}, but a "
                       "measured outcome is 0 or 1; record it again")
    if not np.isfinite(gt).all():
        i, k = np.argwhere(~np.isfinite(gt))[0]
        raise CapError(f"dataset column 'gt.affordance' ({names[cols[k]]!r}) holds {float(gt[i, k])!r} at frame {i}; "
                       "true outcomes are finite (0 or 1); record it again")
    n = len(frames.category_names)
    for key, values in (("category", frames.category), ("gt.category", frames.gt_category)):
        c = np.asarray(values, dtype=np.int64)
        out = (c < -1) | (c >= n)
        if out.any():
            i = int(np.flatnonzero(out)[0])
            raise CapError(f"dataset column {key!r} holds {int(c[i])} at frame {i}, outside -1..{n - 1} ({n} categories); "
                           "record it again")


def frame_tensors(frames, cfg: ModelConfig) -> FrameTensors:
    """Pick the model's affordance columns and category slots out of ``frames``, checked."""
    imgs = np.asarray(frames.images)
    if imgs.ndim != 4 or imgs.shape[1:] != (cfg.image_size, cfg.image_size, 3) or imgs.dtype != np.uint8:
        raise CapError(
            f"dataset images are {imgs.dtype} {tuple(imgs.shape[1:])} but the model takes uint8 "
            f"({cfg.image_size}, {cfg.image_size}, 3); pass --model.image_size={imgs.shape[1] if imgs.ndim == 4 else '?'} "
            "or record the dataset at that size"
        )
    names = list(frames.affordance_names)
    missing = [a for a in cfg.affordances if a not in names]
    if missing:
        raise CapError(f"dataset has no affordance(s) {missing} (it has {names}); set --model.affordances to a subset of those")
    cols = [names.index(a) for a in cfg.affordances]
    cmap = _category_map(list(frames.category_names), list(cfg.categories))
    aff = np.asarray(frames.affordance, dtype=np.float32)[:, cols]
    mask = np.asarray(frames.affordance_mask, dtype=bool)[:, cols]
    gt = np.asarray(frames.gt_affordance, dtype=np.float32)[:, cols]
    if not np.isfinite(np.where(mask, aff, 0)).all():
        raise CapError("dataset has NaN or infinite observed affordance values; record it again")
    _check_labels(frames, cols, aff, mask, gt)
    return FrameTensors(
        images=torch.from_numpy(np.ascontiguousarray(imgs)),
        affordance=torch.from_numpy(np.where(mask, aff, 0.0).astype(np.float32)),
        mask=torch.from_numpy(mask),
        category=torch.from_numpy(cmap[np.asarray(frames.category, dtype=np.int64)]),
        gt_affordance=torch.from_numpy(np.clip(gt, 0, 1)),
        gt_mask=torch.from_numpy(np.isfinite(gt) & (gt >= 0)),
        gt_category=torch.from_numpy(cmap[np.asarray(frames.gt_category, dtype=np.int64)]),
        track=torch.from_numpy(np.asarray(frames.episode, dtype=np.int64)),
    )


def select_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise CapError(f"device={name!r} but no GPU is visible; pass --fit.device=cpu")
    return torch.device(name)


def learning_rate(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up, then cosine decay to ``lr * min_lr_ratio``."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    t = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(t, 1.0))))


def batch_indices(step: int, n: int, batch_size: int, seed: int) -> torch.Tensor:
    """Frame indices of batch ``step``: a fresh permutation per epoch, seeded by ``(seed, epoch)``."""
    b = min(batch_size, n)
    per_epoch = n // b
    epoch, j = divmod(step, per_epoch)
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed * 1_000_003 + epoch))
    return perm[j * b : (j + 1) * b]


def training_indices(step: int, used: torch.Tensor, groups: list[torch.Tensor] | None, cfg: TrainConfig) -> torch.Tensor:
    """Frame indices of batch ``step``: ``cfg.batch_size`` of the frames ``used`` (:func:`batch_indices`),
    or with ``fit.bag_frames`` whole bags from the tracks ``groups`` (:func:`cap_torch.models.bags.bag_indices`)."""
    if not cfg.bag_frames:
        return used[batch_indices(step, len(used), cfg.batch_size, cfg.seed)]
    return bags.bag_indices(step, groups, bag_frames=cfg.bag_frames, batch_size=cfg.batch_size, seed=cfg.seed)


def make_batch(data: FrameTensors, idx: torch.Tensor, cfg: ModelConfig, step: int, seed: int, device) -> dict[str, torch.Tensor]:
    """The augmented batch for ``step`` (augmentation drawn from a generator seeded per step)."""
    g = torch.Generator().manual_seed(seed * 7_919 + step + 1)
    pixels = data.images[idx].to(device).permute(0, 3, 1, 2).float().div_(255.0)  # (B, 3, H, W)
    return {
        "pixels": augment(pixels, cfg.augment, g),
        "affordance": data.affordance[idx].to(device),
        "affordance_mask": data.mask[idx].to(device),
        "category": data.category[idx].to(device),
    }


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
    att = calibration.track_attention(model, data.images, batch_size=batch_size)  # None without bag attention
    obj = metrics.evaluate_tracks(log_post, logits, data.track.numpy(), truth, known, **fusion(model, attention=att), **kw)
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


def _resume_mismatch(meta: dict, model_cfg: ModelConfig, train_cfg: TrainConfig, identity: Mapping | None) -> str | None:
    want = {"model": to_dict(model_cfg), "fit": {k: v for k, v in to_dict(train_cfg).items() if k not in _RESUME_FREE},
            "identity": json.loads(json.dumps(dict(identity or {}), default=str))}
    have = {"model": meta.get("model", {}), "fit": {k: v for k, v in meta.get("fit", {}).items() if k not in _RESUME_FREE},
            "identity": meta.get("identity", {})}
    diffs = []
    for section in want:
        for key in sorted(set(want[section]) | set(have[section])):
            if want[section].get(key) != have[section].get(key):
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
        return RunState(best_state=copy.deepcopy(_selected(model, ema).state_dict()))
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


def _selected(model: CAPModel, ema) -> CAPModel:
    """The model that is evaluated, selected and saved: the weight average when there is one."""
    return model if ema is None else ema.module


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


def save_state(last: Path | None, model: CAPModel, optimizer, ema, run: RunState, extra: Mapping) -> None:
    """Write ``checkpoints/last`` (atomically: a kill leaves the previous one)."""
    if last is not None:
        ckpt.save_checkpoint(last, model, best_state=run.best_state, training_state=run.as_training_state(optimizer, ema), extra=extra)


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
    """
    if train_cfg.num_threads:
        torch.set_num_threads(train_cfg.num_threads)
    device = select_device(train_cfg.device)
    if model_cfg.image_size == 0:
        model_cfg = dataclasses.replace(model_cfg, image_size=int(np.asarray(train.images).shape[1]))
    data = frame_tensors(train, model_cfg)
    used = torch.nonzero(data.mask.any(1) | (data.category >= 0)).flatten()
    if len(used) < 2:
        raise CapError(f"the training set has {len(used)} labelled frame(s); at least 2 are needed")
    if model_cfg.bag_weight > 0 and not train_cfg.bag_frames:
        raise CapError(f"model.bag_weight={model_cfg.bag_weight!r} trains on bags of a track's frames; pass --fit.bag_frames=8 "
                       "(or another divisor of fit.batch_size), or --model.bag_weight=0")
    groups = bags.track_groups(data.track, used) if train_cfg.bag_frames else None  # the training tracks' frames
    vdata = frame_tensors(val, model_cfg) if val is not None and len(val) else None
    select_by = SelectBy(train_cfg.select_by if vdata is not None or train_cfg.select_by != "val" else "train")
    tdata = data  # the frames the training error is measured on
    if 0 < train_cfg.train_eval_frames < len(used):
        pick = torch.randperm(len(used), generator=torch.Generator().manual_seed(train_cfg.seed))[: train_cfg.train_eval_frames]
        tdata = data.subset(used[pick.sort().values])

    value_weight = None
    if train_cfg.balance > 0 and model_cfg.learner != "dp":  # a rate within a category: DP has none
        value_weight = likelihood.balance_weights(data.affordance, data.mask, data.category, model_cfg.n_categories,
                                                  train_cfg.balance).to(device)  # (N, K, 2)

    torch.manual_seed(train_cfg.seed)
    model = CAPModel(model_cfg).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
    ema = make_ema(model, train_cfg.ema_decay)
    last = Path(checkpoint_dir) / "last" if checkpoint_dir is not None else None
    run = restore(last if resume else None, model, optimizer, ema, model_cfg, train_cfg, identity=identity, device=device)
    extra = {"fit": to_dict(train_cfg), "identity": dict(identity or {})}

    writer = None
    if log_dir is not None:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(log_dir), purge_step=run.step or None)
    t0 = time.perf_counter() - run.elapsed
    running: dict[str, list[float]] = {}
    bar = tqdm(total=train_cfg.steps, initial=run.step, disable=not progress, desc=model_cfg.learner, unit="step", leave=False)
    while run.step < train_cfg.steps:
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(run.step, train_cfg)
        idx = training_indices(run.step, used, groups, train_cfg)
        batch = make_batch(data, idx, model_cfg, run.step, train_cfg.seed, device)
        if train_cfg.bag_frames:
            batch["bag_frames"] = torch.tensor(train_cfg.bag_frames)
        try:
            terms = update(model, batch, optimizer, train_cfg, value_weight=value_weight)
        except NonFiniteLoss as exc:
            check_finite(model, run.step, last)  # names the weights when they went first
            kept = f"; the last good checkpoint is kept in {last}" if last is not None and last.exists() else ""
            raise CapError(f"training diverged at step {run.step + 1}: {exc} (lower --fit.lr){kept}") from None
        if ema is not None:
            ema.update_parameters(model)
        run.step += 1
        bar.update(1)
        for k, v in terms.items():
            running.setdefault(k, []).append(v)
        if writer is not None and run.step % 10 == 0:
            for k, v in terms.items():
                writer.add_scalar(f"train/{k}", v, run.step)
            writer.add_scalar("train/lr", optimizer.param_groups[0]["lr"], run.step)
        at_end = run.step == train_cfg.steps
        if run.step % train_cfg.eval_every == 0 or at_end:
            check_finite(model, run.step, last)
            record, ev = evaluate_and_select(_selected(model, ema), tdata, vdata, run, select_by, running,
                                             time.perf_counter() - t0, train_cfg.eval_batch_size)
            running = {}
            bar.set_postfix({"loss": f"{record.get('train/loss', float('nan')):.3f}", "val": f"{record.get('val/error/average', float('nan')):.3f}"})
            if writer is not None:
                log_evaluation(writer, record, ev, run.step, model_cfg)
        if run.step % train_cfg.checkpoint_every == 0 or at_end:
            check_finite(model, run.step, last)
            run.elapsed = time.perf_counter() - t0
            save_state(last, model, optimizer, ema, run, extra)
    bar.close()
    if writer is not None:
        writer.close()
    model.load_state_dict(run.best_state)
    calibrate(model, data, vdata, model_cfg, train_cfg)
    return model.eval(), run.history
