"""Data-parallel training of one fit over the processes of a distributed launch.

``torchrun --nproc_per_node N train.py ...`` and ``accelerate launch --multi_gpu --num_processes N
train.py ...`` (``--multi_gpu`` on CPUs too: without it accelerate starts one process when no GPU
is visible) start N processes and give each ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR`` and
``MASTER_PORT``; :func:`launched` joins them in a ``torch.distributed`` process group (gloo for
CPU fits, NCCL for CUDA ones). :func:`cap_torch.models.training.fit` trains data-parallel
whenever a group of more than one process is initialised, and its result is the one process's
up to the order of floating-point sums:

- step s trains on the batch one process would draw (``training.batch_indices``); rank r takes
  its contiguous share of ``B / N`` frames, changed by the augmentation drawn for the whole batch;
- :class:`DataParallel` (``DistributedDataParallel``) averages the gradients over the ranks,
  which ``training.update`` steps as it steps a model. The objective's and the direct term's
  frame sums are divided by the whole batch's counts of contributing frames over N
  (``cap_model.loss_frames``), so the average is the whole batch's mean although shares hold
  different numbers of labelled frames (a mean over each share's own would not be); the value
  weights of ``fit.balance`` are per frame; gradient clipping and weight decay act on the
  averaged gradient and the same weights on every rank. A loss term added to ``update`` must be
  a mean over the batch's frames (equal shares make the ranks' mean the whole batch's), a term
  of the weights, or divided by the whole batch's counts likewise;
- BatchNorm statistics are the whole batch's (:func:`sync_batchnorm`): ``SyncBatchNorm`` on
  CUDA, :class:`GlobalBatchNorm2d` elsewhere (gloo has no ``SyncBatchNorm``);
- rank 0 alone reads and writes files (checkpoints, TensorBoard logs, models, reports), evaluates
  and prints; the others take its restored state (:meth:`World.first`) and wait for it in the next
  collective.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from cap_torch.errors import CapError, ConfigError
from cap_torch.models import likelihood

T = TypeVar("T")


@dataclass(frozen=True)
class World:
    """The processes that train one fit together: this one's ``rank`` of ``size``, and its
    ``local_rank`` of the ``local_size`` processes on its machine."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0
    local_size: int = 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the process that reads and writes files, evaluates and prints."""
        return self.rank == 0

    def share(self, n: int) -> slice:
        """This rank's contiguous share of a batch of ``n`` frames (a multiple of ``size``)."""
        per = n // self.size
        return slice(self.rank * per, (self.rank + 1) * per)

    def barrier(self) -> None:
        """Wait until every rank is here."""
        if self.size > 1:
            dist.barrier()

    def agree(self, value, what: str) -> None:
        """Refuse, on every rank, ranks that hold different ``value``s (``what`` says of what)."""
        if self.size == 1:
            return
        values: list = [None] * self.size
        dist.all_gather_object(values, value)
        other = next((r for r, v in enumerate(values) if v != values[0]), None)
        if other is not None:
            raise CapError(f"rank {other} has another {what} than rank 0 ({values[other]!r}, not {values[0]!r}); "
                           "give every machine of the launch the same copy")

    def agree_settings(self, settings: Mapping[str, object]) -> None:
        """Refuse, on every rank, a launch whose processes were started with other settings
        (``settings``: dotted key -> value): it would train a model that matches no command line,
        or fail later in a collective after rank 0 wrote files."""
        if self.size == 1:
            return
        values: list = [None] * self.size
        dist.all_gather_object(values, dict(settings))
        for r, v in enumerate(values):
            diff = sorted(k for k in set(v) | set(values[0]) if v.get(k) != values[0].get(k))
            if diff:
                k = diff[0]
                raise CapError(f"rank {r} was started with {k}={v.get(k)!r} where rank 0 has {values[0].get(k)!r}"
                               + (f" (and {len(diff) - 1} more settings)" if len(diff) > 1 else "")
                               + "; start every process of the launch with the same command line")

    def first(self, fn: Callable[[], T]) -> T:
        """``fn()`` run on rank 0 alone and its (picklable) result on every rank; a
        :class:`CapError` there is raised on every rank, so all end with its line."""
        if self.size == 1:
            return fn()
        box: list = [None]
        if self.is_main:
            try:
                box = [(None, fn())]
            except CapError as exc:
                box = [(exc, None)]
        dist.broadcast_object_list(box, src=0)
        exc, value = box[0]
        if exc is not None:
            raise exc
        return value


def current() -> World:
    """The world of the initialised process group, else this process alone."""
    if not (dist.is_available() and dist.is_initialized()):
        return World()
    rank, size = dist.get_rank(), dist.get_world_size()
    return World(rank, size, _env_int("LOCAL_RANK", rank), _env_int("LOCAL_WORLD_SIZE", size))


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None or value == "":
        return default
    if not value.strip().isdigit():
        raise CapError(f"environment variable {name}={value!r} is not a whole number; start the processes with torchrun "
                       "or accelerate launch, which set it")
    return int(value)


#: The world sizes MPI launchers give each process (those accelerate reads too): ``mpirun``
#: starts processes that this project does not join, so each would train alone.
_MPI_SIZES = ("OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "MV2_COMM_WORLD_SIZE")


def _launcher_argv() -> list[str]:
    """The command line of the process that started this one (from ``/proc``; none elsewhere)."""
    try:
        raw = Path(f"/proc/{os.getppid()}/cmdline").read_bytes()
    except OSError:
        return []
    return [a.decode(errors="replace") for a in raw.split(b"\0") if a]


def _asked_processes(argv: list[str]) -> int | None:
    """``N`` of ``--num_processes N`` (``--num-processes``, ``=N``) on an accelerate command line."""
    for i, arg in enumerate(argv):
        for flag in ("--num_processes", "--num-processes"):
            if arg == flag and i + 1 < len(argv):
                value = argv[i + 1]
            elif arg.startswith(flag + "="):
                value = arg.split("=", 1)[1]
            else:
                continue
            return int(value) if value.isdigit() else None
    return None


def check_not_alone(environ: Mapping[str, str]) -> None:
    """Refuse a process started without ``WORLD_SIZE`` by a launcher that was asked for several:
    ``accelerate launch --num_processes N`` without ``--multi_gpu`` (``--cpu`` rules it out)
    starts the script once, with ``MASTER_ADDR`` and ``MASTER_PORT`` but no ``WORLD_SIZE``, so it
    would train alone in one process where N were asked for; ``mpirun -n N`` starts N that
    would each train alone."""
    if "WORLD_SIZE" in environ:
        return
    for var in _MPI_SIZES:
        n = environ.get(var, "").strip()
        if n.isdigit() and int(n) > 1:
            raise CapError(f"{var}={n}: this process is one of {n} started by mpirun, which this project does not join "
                           "(each would train alone); start them with torchrun or accelerate launch --multi_gpu "
                           "(README, Scaling out)")
    by_accelerate = "ACCELERATE_MIXED_PRECISION" in environ or "ACCELERATE_USE_CPU" in environ
    if not (by_accelerate and environ.get("MASTER_ADDR")):
        return  # accelerate sets MASTER_ADDR only when asked for more than one process (or machine)
    asked = _asked_processes(_launcher_argv())
    if asked == 1:
        return  # one asked for (a MASTER_ADDR of the caller's own)
    n = str(asked) if asked else "N"
    cpu = environ.get("ACCELERATE_USE_CPU", "").lower() == "true"
    raise CapError(f"accelerate launch was asked for {f'{asked} processes' if asked else 'several processes'} but started "
                   "this one alone (WORLD_SIZE is not set): without --multi_gpu it runs the script once"
                   + (", and --cpu rules --multi_gpu out" if cpu else "")
                   + f"; launch `accelerate launch --multi_gpu --num_processes {n} train.py ...` (on CPUs too, with "
                   f"--fit.device=cpu) or `torchrun --standalone --nproc_per_node {n} train.py ...`, or leave out "
                   "--num_processes to train in one process")


def launched_world() -> World:
    """The world a launcher describes in the environment (``WORLD_SIZE`` unset: one process,
    unless the launcher was asked for more: :func:`check_not_alone`)."""
    check_not_alone(os.environ)
    size = _env_int("WORLD_SIZE", 1)
    rank = _env_int("RANK", 0)
    local_rank = _env_int("LOCAL_RANK", rank)
    world = World(rank, size, local_rank, _env_int("LOCAL_WORLD_SIZE", size))
    if size < 1 or rank >= size or local_rank >= world.local_size:
        raise CapError(f"RANK={rank}, LOCAL_RANK={local_rank} do not fit WORLD_SIZE={size}, LOCAL_WORLD_SIZE={world.local_size}; "
                       "start the processes with torchrun or accelerate launch")
    return world


@contextlib.contextmanager
def launched(device: str) -> Iterator[World]:
    """This process's world while the block runs. Under a launch of several processes
    (``WORLD_SIZE`` > 1) a process group over them, gloo for a CPU ``fit.device`` and NCCL for a
    GPU one (each process on the GPU of its ``LOCAL_RANK``), destroyed at the end; otherwise this
    process alone, and nothing is set up."""
    world = launched_world()
    if world.size == 1 or dist.is_initialized():
        yield current()
        return
    missing = [k for k in ("MASTER_ADDR", "MASTER_PORT") if not os.environ.get(k)]
    if missing:
        raise CapError(f"WORLD_SIZE={world.size} but {' and '.join(missing)} not set; start the processes with torchrun "
                       "or accelerate launch (README, Scaling out)")
    device_ = select_device(device, world)
    if device_.type == "cuda":
        torch.cuda.set_device(device_)
    dist.init_process_group("nccl" if device_.type == "cuda" else "gloo", rank=world.rank, world_size=world.size)
    try:
        yield current()
    finally:
        dist.destroy_process_group()


def select_device(name: str, world: World | None = None) -> torch.device:
    """``fit.device`` as a device: ``auto`` is a GPU when one is visible, else the CPU; with
    several processes on a machine, ``cuda`` is the GPU of the process's local rank."""
    world = current() if world is None else world
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise CapError(f"device={name!r} but no GPU is visible; pass --fit.device=cpu")
    if name.startswith("cuda") and world.local_size > 1:
        if name != "cuda":
            raise CapError(f"fit.device={name} would put the {world.local_size} processes of this machine on one GPU; "
                           "pass --fit.device=cuda (each process takes cuda:LOCAL_RANK)")
        if world.local_rank >= torch.cuda.device_count():
            raise CapError(f"LOCAL_RANK={world.local_rank} but {torch.cuda.device_count()} GPU(s) are visible; start at most "
                           f"{torch.cuda.device_count()} processes per machine, or pass --fit.device=cpu")
        name = f"cuda:{world.local_rank}"
    return torch.device(name)


def check_batch(batch: int, world: World, *, frames: int | None = None) -> None:
    """Refuse a batch of ``batch`` frames that does not split into equal shares over the
    world (``frames``: the training frames, when there are fewer than ``fit.batch_size``)."""
    if batch % world.size == 0:
        return
    lower = batch - batch % world.size
    fix = f"pass --fit.batch_size={lower or world.size}" + (f" or {lower + world.size}" if frames is None else "")
    what = f"fit.batch_size={batch}" if frames is None else f"the batch of all {frames} labelled training frames"
    raise ConfigError(f"{what} does not split over the {world.size} processes of this launch (WORLD_SIZE={world.size}); "
                      f"{fix}, a multiple of {world.size}, or launch a number of processes that divides {batch}")


class GlobalBatchNorm2d(nn.BatchNorm2d):
    """``BatchNorm2d`` whose training-mode statistics are those of the whole batch over the
    ranks, for process groups without ``SyncBatchNorm`` (gloo). The per-channel count, sum and
    sum of squares of each rank's share are added up by the differentiable
    ``torch.distributed.nn.functional.all_reduce`` (in float64, so the variance does not lose
    digits to the mean), which also carries their gradient back to every share. Running
    statistics follow ``BatchNorm2d``'s update (momentum, unbiased variance); parameters, buffers
    and state-dict keys are ``BatchNorm2d``'s, and outside training it is ``BatchNorm2d``."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        from torch.distributed.nn.functional import all_reduce

        self._check_input_dim(x)
        dims = (0, 2, 3)
        local = torch.cat([x.new_full((1,), x.numel() // x.shape[1], dtype=torch.float64),
                           x.sum(dims, dtype=torch.float64), x.square().sum(dims, dtype=torch.float64)])  # (1 + 2C,)
        total = all_reduce(local)  # (1 + 2C,) over every rank, differentiable
        n, (s1, s2) = total[0], total[1:].view(2, -1)
        mean = s1 / n  # (C,)
        var = (s2 / n - mean.square()).clamp_min(0)  # (C,) biased, as BatchNorm normalises with
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                self.running_mean.mul_(1 - m).add_(m * mean.to(self.running_mean.dtype))
                self.running_var.mul_(1 - m).add_(m * (var * n / (n - 1)).to(self.running_var.dtype))  # unbiased
        shape = (1, -1, 1, 1)
        y = (x - mean.to(x.dtype).view(shape)) * torch.rsqrt(var.to(x.dtype) + self.eps).view(shape)  # (B, C, H, W)
        return y * self.weight.view(shape) + self.bias.view(shape) if self.affine else y


def _swap(module: nn.Module, kinds, cls) -> nn.Module:
    """``module`` with each submodule of ``kinds`` replaced by a ``cls`` on the same tensors."""
    for name, child in module.named_children():
        if isinstance(child, kinds) and type(child) is not cls:
            new = cls(child.num_features, child.eps, child.momentum, child.affine, child.track_running_stats)
            if child.affine:
                new.weight, new.bias = child.weight, child.bias
            if child.track_running_stats:
                new.running_mean, new.running_var = child.running_mean, child.running_var
                new.num_batches_tracked = child.num_batches_tracked
            new.train(child.training)
            setattr(module, name, new)
        else:
            _swap(child, kinds, cls)
    return module


def sync_batchnorm(model: nn.Module, device: torch.device) -> nn.Module:
    """``model`` with every ``BatchNorm2d`` normalising by the whole batch's statistics over the
    ranks: ``SyncBatchNorm`` on CUDA, :class:`GlobalBatchNorm2d` elsewhere, on the same
    parameters and buffers (the state dict keeps its keys)."""
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(model)
    return _swap(model, nn.BatchNorm2d, GlobalBatchNorm2d)


def plain_batchnorm(model: nn.Module) -> nn.Module:
    """``model`` with plain ``BatchNorm2d`` again (what :func:`sync_batchnorm` replaced)."""
    return _swap(model, (GlobalBatchNorm2d, nn.SyncBatchNorm), nn.BatchNorm2d)


class DataParallel(DistributedDataParallel):
    """``DistributedDataParallel`` for :func:`cap_torch.models.training.update`: the model's
    attributes read through (``model.config``), and a loss that is not finite on one rank is
    not finite on all, so every rank stops at the same step instead of waiting for the others
    in the gradient all-reduce."""

    def __getattr__(self, name: str):
        try:
            return super().__getattr__(name)
        except AttributeError:
            if name == "module":  # not set yet (or gone): no model to read through
                raise
            return getattr(self.module, name)

    def forward(self, *args, **kwargs):
        loss, info = super().forward(*args, **kwargs)
        finite = torch.isfinite(loss.detach()).to(torch.float32)
        dist.all_reduce(finite, op=dist.ReduceOp.MIN)
        return (loss if bool(finite) else loss * float("nan")), info


def data_parallel(model: nn.Module, device: torch.device, world: World) -> nn.Module:
    """What ``update`` steps: ``model`` itself in one process, else ``model`` in
    :class:`DataParallel` (its buffers are not broadcast: the whole batch's BatchNorm
    statistics keep them equal on every rank)."""
    if world.size == 1:
        return model
    return DataParallel(model, device_ids=[device] if device.type == "cuda" else None, broadcast_buffers=False)


def reduce_terms(terms: dict[str, float], mask: torch.Tensor, world: World) -> dict[str, float]:
    """The whole batch's loss terms from every rank's share (``mask (b, K)``: the share's
    observed affordances): sums (:data:`~cap_torch.models.likelihood.SUMMED_TERMS`) added up,
    ``nll/<a>`` (a mean over the frames where a is observed) weighted by those frames, and the
    other terms, which are means over the whole batch's counts or equal on every rank, averaged."""
    if world.size == 1:
        return terms
    observed = mask.sum(0).double().tolist()  # (K,)
    rows, j = [], 0
    for key, value in terms.items():
        if key.startswith("nll/"):
            n = observed[j]
            j += 1
            rows.append((value * n if n else 0.0, n))
        else:
            rows.append((value, 1.0 / world.size if key in likelihood.SUMMED_TERMS else 1.0))
    total = torch.tensor(rows, dtype=torch.float64, device=mask.device)  # (T, 2)
    dist.all_reduce(total)
    return {key: float(num / den) if den > 0 else float("nan") for key, (num, den) in zip(terms, total.tolist())}
