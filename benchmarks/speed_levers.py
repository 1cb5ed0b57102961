"""The levers of ``benchmarks/bench_speed.py``: the preset's training step (``training.train_step``,
unchanged) timed beside the same step with one thing changed, each on a fit of its own started
from the same seed (``training.start``), so every lever steps the same batches.

A lever changes the step only from outside the library: once on the fresh fit (the model's memory
format, ``torch.compile`` of what ``update`` steps, a bfloat16 autocast wrapper) and around each of
its steps (a module switch, ``training.make_batch`` swapped for a variant, the thread count). The
levers are timed in turn (A B C ... A B C ...), ``per_round`` steps at a time, in one process; the
figure is the median step. Whether a lever changes the numbers: the largest difference of the loss
from the preset's over the first ``WARMUP`` steps (untimed; a compile happens in the first).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import statistics
import tempfile
import time
from collections.abc import Callable

import torch
from torch import nn

from cap_torch.models import cap_model, encoder, training
from cap_torch.models.batches import make_batch
from cap_torch.models.distributed import World
from cap_torch.models.encoder import apply_augment, augment_draws, split_views

#: A lever is kept (joins the "after" column) from this ratio to the preset on, per core used...
KEEP_RATIO = 1.10
#: ... with the loss within this of the preset's over the first WARMUP steps.
LOSS_TOLERANCE = 1e-3
#: Untimed steps of each lever before the rounds; their losses are compared.
WARMUP = 5


def new_training(model_cfg, fit_cfg) -> training.Training:
    """A fit as ``train.py`` starts it (seeded model, AdamW, weight average), one process, CPU."""
    return training.start(model_cfg, fit_cfg, None, resume=False, identity=None, device=torch.device("cpu"), world=World())


@contextlib.contextmanager
def patched(owner, name: str, value):
    """``owner.name`` set to ``value`` for the block (a module switch or a function swapped)."""
    old = getattr(owner, name)
    setattr(owner, name, value)
    try:
        yield
    finally:
        setattr(owner, name, old)


#: The commit whose step the "previous" lever times: the augmentation and the batch check as they were.
PREVIOUS = "cbdcd1a"


@contextlib.contextmanager
def previous_step():
    """The step's augmentation and batch check as of :data:`PREVIOUS`, written out step by step in
    ``tests/augment_reference.py``, which the tests hold the preset's to."""
    from augment_reference import each_element_finite, one_change_after_another

    with patched(encoder, "apply_augment", one_change_after_another), patched(cap_model, "all_finite", each_element_finite):
        yield


@contextlib.contextmanager
def threads(n: int):
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


class Autocast(nn.Module):
    """What ``update`` steps, its forward (the loss included) under a CPU bfloat16 autocast."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model, self.config = model, model.config

    def forward(self, batch, **kwargs):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return self.model(batch, **kwargs)


def channels_last_batch(*args) -> dict[str, torch.Tensor]:
    batch = make_batch(*args)
    return {**batch, "pixels": batch["pixels"].contiguous(memory_format=torch.channels_last)}


def flip_shift(x: torch.Tensor, cfg, draws: dict[str, torch.Tensor]) -> torch.Tensor:
    """``apply_augment``'s flips and shifts of one view ``(B, 3, H, W)``, of any dtype."""
    b, _, h, w = x.shape
    if cfg.flip:
        x = torch.where(draws["flip"][:, None, None, None], x.flip(-1), x)
    if cfg.shift > 0:
        s = cfg.shift
        padded = nn.functional.pad(x, (s, s, s, s), mode="replicate")
        rows = (draws["dy"][:, None] + torch.arange(h)[None]).view(b, 1, h, 1).expand(b, 3, h, w + 2 * s)
        cols = (draws["dx"][:, None] + torch.arange(w)[None]).view(b, 1, 1, w).expand(b, 3, h, w)
        x = padded.gather(2, rows).gather(3, cols)
    return x


def uint8_batch(data, idx, cfg, step: int, seed: int, device) -> dict[str, torch.Tensor]:
    """``make_batch``'s batch with the flips and shifts done on the uint8 frames, before they
    become float pixels (4x fewer bytes moved); the colour changes after, on floats. The draws are
    make_batch's (its generator's seed; checked equal to make_batch's pixels by ``check_uint8``)."""
    draws = augment_draws(len(idx), cfg.augment, torch.Generator().manual_seed(seed * 7_919 + step + 1))
    frames = torch.as_tensor(data.images[idx]).permute(0, 3, 1, 2)  # (B, 3, H, W) uint8
    moved = torch.cat([flip_shift(v, cfg.augment, draws) for v in split_views(frames, cfg.n_views)], dim=3)
    colour = dataclasses.replace(cfg.augment, flip=False, shift=0)
    return {"pixels": apply_augment(moved.float().div_(255.0), colour, draws, cfg.n_views), "affordance": data.affordance[idx],
            "affordance_mask": data.mask[idx], "category": data.category[idx]}


def check_uint8(frames, model_cfg, fit_cfg) -> float:
    """Largest pixel difference of ``uint8_batch`` from ``make_batch`` over the first steps' batches."""
    worst = 0.0
    for step in range(WARMUP):
        idx = frames.used[training.batch_indices(step, len(frames.used), fit_cfg.batch_size, fit_cfg.seed)]
        a = make_batch(frames.data, idx, model_cfg, step, fit_cfg.seed, "cpu")["pixels"]
        b = uint8_batch(frames.data, idx, model_cfg, step, fit_cfg.seed, "cpu")["pixels"]
        worst = max(worst, float((a - b).abs().max()))
    return worst


_CACHE: list[str] = []  # this process's Inductor cache: the first compile is a cold one


def compiled(t: training.Training) -> None:
    if not _CACHE:
        _CACHE.append(tempfile.mkdtemp(prefix="bench_speed_inductor_"))
        os.environ["TORCHINDUCTOR_CACHE_DIR"] = _CACHE[0]
    t.stepped = torch.compile(t.stepped)  # inductor, its CPU backend (C++/OpenMP kernels)


@dataclasses.dataclass
class Lever:
    name: str
    setup: Callable = lambda t: None  # once, on the lever's fresh fit
    context: Callable = contextlib.nullcontext  # around each of its steps
    cores: int = 1  # threads against the preset's: a doubled thread count is compared per core
    note: str = ""
    previous: bool = False  # the step as it was before the preset's: the "before" column, never kept


def levers(threads_: int, batch: int, bf16_note: str) -> list[Lever]:
    """The preset and each lever, in the order their set-ups compose (a compile comes last)."""
    more = 2 * threads_ if 2 * threads_ <= (os.cpu_count() or 1) else 0
    out = [Lever("preset as it is (activations channels-last in the encoder, weights contiguous)"),
           Lever(f"the step before the one-pass augmentation and finiteness check (commit {PREVIOUS}): the colour changes one "
                 "after another, the flip, pad and shift as three passes, `isfinite` element by element", context=previous_step,
                 previous=True),
           Lever("contiguous activations (`encoder.CHANNELS_LAST` off)", context=lambda: patched(encoder, "CHANNELS_LAST", False)),
           Lever("channels_last model weights and batch", setup=lambda t: t.model.to(memory_format=torch.channels_last),
                 context=lambda: patched(training, "make_batch", channels_last_batch)),
           Lever("augmentation's flips and shifts on uint8 frames", context=lambda: patched(training, "make_batch", uint8_batch))]
    if more:
        out.append(Lever(f"{more} threads on the batch ({batch // more} frames per thread)", context=lambda: threads(more), cores=more // threads_))
    out += [Lever("bfloat16 autocast (forward and loss)", setup=lambda t: setattr(t, "stepped", Autocast(t.stepped)), note=bf16_note),
            Lever("torch.compile (Inductor, CPU backend) of what `update` steps", setup=compiled)]
    return out


@dataclasses.dataclass
class Run:
    lever: Lever
    t: training.Training | None = None
    losses: list[float] = dataclasses.field(default_factory=list)
    times: list[float] = dataclasses.field(default_factory=list)
    first_s: float = 0.0  # the first step (a compile's included)
    error: str = ""

    @property
    def median(self) -> float:
        return statistics.median(self.times)


def warm(lever: Lever, model_cfg, fit_cfg, frames) -> Run:
    """A fresh fit with the lever set up, stepped ``WARMUP`` times; a failure is the row's reason."""
    run = Run(lever, new_training(model_cfg, fit_cfg))
    try:
        lever.setup(run.t)
        with lever.context():
            for i in range(WARMUP):
                t0 = time.perf_counter()
                run.losses.append(training.train_step(run.t, frames, model_cfg, fit_cfg, "cpu")["loss"])
                if i == 0:
                    run.first_s = time.perf_counter() - t0
    except Exception as exc:  # a lever that cannot run here (no C++ compiler for Inductor, ...): its row says why
        run.error = f"{type(exc).__name__}: {(str(exc).strip().splitlines() or [''])[0][:200]}"
        run.t = None
    return run


def time_levers(chosen: list[Lever], model_cfg, fit_cfg, frames, rounds: int, per_round: int, say=print) -> list[Run]:
    """Each lever warmed, then timed in turn, ``per_round`` steps a turn, ``rounds`` turns."""
    runs = []
    for lever in chosen:
        t0 = time.perf_counter()
        runs.append(warm(lever, model_cfg, fit_cfg, frames))
        say(f"  warmed {lever.name}: {time.perf_counter() - t0:.1f} s{' (' + runs[-1].error + ')' if runs[-1].error else ''}")
    for _ in range(rounds):
        for run in runs:
            if run.error:
                continue
            with run.lever.context():
                for _ in range(per_round):
                    t0 = time.perf_counter()
                    training.train_step(run.t, frames, model_cfg, fit_cfg, "cpu")
                    run.times.append(time.perf_counter() - t0)
    for run in runs:
        run.t = None  # the fits' memory back
    return runs


def loss_gap(run: Run, base: Run) -> float:
    return max(abs(a - b) for a, b in zip(run.losses, base.losses, strict=True))


def kept(runs: list[Run]) -> list[Run]:
    """The levers that pass: per core used, ``KEEP_RATIO`` or more, the loss within ``LOSS_TOLERANCE``."""
    base = runs[0]
    return [r for r in runs[1:] if not r.error and not r.lever.previous and base.median / r.median / r.lever.cores >= KEEP_RATIO
            and loss_gap(r, base) <= LOSS_TOLERANCE]


def combined(chosen: list[Run]) -> Lever:
    """The kept levers together: their set-ups in order, their contexts nested."""
    parts = [r.lever for r in chosen]

    def setup(t):
        for p in parts:
            p.setup(t)

    def context():
        stack = contextlib.ExitStack()
        for p in parts:
            stack.enter_context(p.context())
        return stack

    return Lever(" + ".join(p.name for p in parts), setup=setup, context=context)


def cleanup() -> None:
    import shutil

    for d in _CACHE:
        shutil.rmtree(d, ignore_errors=True)
