"""The learners of one ``train.py`` job, trained one after another or at once in worker processes
(``JobConfig.jobs``), each one model or an ensemble of several fits (``JobConfig.members``).

Each fit is seeded by ``fit.seed`` alone (member m of an ensemble by ``fit.seed + 1000 m``: other
initial weights, batches and augmentations on the same training frames) and writes only its own
folder (checkpoints, model, TensorBoard logs), so the models do not depend on ``jobs`` beyond
the order of floating-point sums that the thread count changes. A worker is a spawned process
(no fork of a process holding OpenMP state) that runs with ``fit.num_threads`` threads:
single-threaded fits side by side finish sooner than two-threaded ones in a row, because the
small convolutions gain little from a second thread, and on two cores two at a time beat four
at once (``benchmarks/bench_learners.py``).

Under a distributed launch (``torchrun``, ``accelerate launch``) every fit is data-parallel over
all processes (:mod:`cap_torch.models.distributed`), so the fits run one after another and
``jobs`` must be 1; rank 0 writes the folders and pools the members, and the results come to it
alone.

Folders of a learner with one fit: ``<learner dir>/{checkpoints, model}``. With M > 1 members,
member m fits in ``<learner dir>/members/member<m>/{checkpoints, model}`` and
``<learner dir>/model`` holds their pool (:class:`~cap_torch.models.ensemble.CAPEnsemble`,
its temperatures and frame correlation fitted on the validation frames) and its ONNX export.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator
from pathlib import Path

from tqdm.auto import tqdm

from cap_torch import executors, process_pool
from cap_torch.config import to_dict
from cap_torch.errors import CapError
from cap_torch.models.checkpoint import recover_folder
from cap_torch.models.config import JobConfig, ModelConfig
from cap_torch.models.distributed import current as current_world
from cap_torch.models.ensemble import CAPEnsemble, load_pretrained
from cap_torch.models.ensemble import calibrate as calibrate_pool
from cap_torch.models.export import export_onnx
from cap_torch.models.frames import frame_tensors
from cap_torch.models.training import fit

#: Member m of an ensemble is fitted with ``fit.seed + MEMBER_SEED_STRIDE * m``.
MEMBER_SEED_STRIDE = 1000


@dataclasses.dataclass
class LearnerResult:
    """One learner of a job: its model (one fit or their pool), every fit's history and clock."""

    learner: str
    model: object
    histories: list[list[dict]]
    seconds: list[float]
    model_dir: Path


def learner_dir(run_dir: Path, cfg: JobConfig, learner: str) -> Path:
    """The first learner's run folder is the run's own; the others get a subfolder."""
    return run_dir if learner == cfg.learners[0] else run_dir / learner


def member_dir(run_dir: Path, cfg: JobConfig, learner: str, member: int) -> Path:
    """Where fit ``member`` of ``learner`` writes its checkpoints and model."""
    out = learner_dir(run_dir, cfg, learner)
    return out if cfg.n_members(learner) == 1 else out / "members" / f"member{member}"


def train_learner(cfg: JobConfig, learner: str, train, val, run_dir: Path, identity: dict, *, member: int = 0, progress: bool = True):
    """Fit one learner's fit ``member`` (resuming when possible), save its selected model with its
    ONNX export; returns ``(model, history, seconds, model_dir)``. Under a distributed launch
    every rank trains and rank 0 alone writes."""
    model_cfg: ModelConfig = dataclasses.replace(cfg.model, learner=learner)
    fit_cfg = dataclasses.replace(cfg.fit, seed=cfg.fit.seed + MEMBER_SEED_STRIDE * member)
    out = member_dir(run_dir, cfg, learner, member)
    main = current_world().is_main
    for folder in (out / "checkpoints" / "last", out / "model"):
        if main:
            recover_folder(folder)  # what a writer killed mid-swap left
    t0 = time.perf_counter()
    model, history = fit(
        train, val, model_cfg, fit_cfg,
        log_dir=run_dir / "tb" / (learner if cfg.n_members(learner) == 1 else f"{learner}-member{member}"),
        checkpoint_dir=out / "checkpoints",
        resume=cfg.resume,
        identity=identity,
        progress=progress,
    )
    seconds = time.perf_counter() - t0
    if history and "time" in history[-1]:
        seconds = history[-1]["time"]  # the fit's own clock: it runs on across a resume
    if not main:
        return model, history, seconds, out / "model"
    best = next((h for h in reversed(history) if h.get("best")), history[-1] if history else {})
    model.save_pretrained(out / "model", extra={"fit": to_dict(fit_cfg), "dataset": str(cfg.dataset), "identity": identity,
                                                "selected_step": best.get("step")})
    export_onnx(model, out / "model" / "model.onnx")  # checked against PyTorch with onnxruntime
    return model, history, seconds, out / "model"


class FitWorkerDied(CapError):
    """A worker process ended while it held a fit (kill -9, the out-of-memory killer, a crash):
    the job stops at once; the fits finished before are kept and a rerun resumes the others."""


class _ProgressToParent:
    """The ``tqdm`` that :func:`~cap_torch.models.training.fit` draws in a worker process: it
    passes the step count and the last evaluation's errors to the parent, which draws one bar
    per running fit, instead of drawing into the terminal the processes share."""

    every_s = 0.5

    def __init__(self, total=None, initial=0, **_) -> None:
        self.total, self.n, self.postfix, self._sent = total, initial, {}, 0.0
        self._send(force=True)

    def _send(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._sent >= self.every_s:
            self._sent = now
            process_pool.send((self.n, self.total, dict(self.postfix)))

    def update(self, n: int = 1) -> None:
        self.n += n
        self._send()

    def set_postfix(self, postfix=None, **kw) -> None:
        self.postfix = {**dict(postfix or {}), **kw}
        self._send(force=True)

    def close(self) -> None:
        self._send(force=True)


_shared: dict = {}


def _init_worker(cfg: JobConfig, train, val, run_dir: Path, identity: dict) -> None:
    from cap_torch.models import training

    _shared.update(cfg=cfg, train=train, val=val, run_dir=run_dir, identity=identity)
    training.tqdm = _ProgressToParent  # this process's fits report to the parent (see the class)


def _train_in_worker(unit: tuple[str, int]) -> tuple[str, int, list, float, Path]:
    s = _shared
    learner, member = unit
    _, history, seconds, model_dir = train_learner(s["cfg"], learner, s["train"], s["val"], s["run_dir"], s["identity"], member=member)
    return learner, member, history, seconds, model_dir  # the model is read back from model_dir: no tensors through the pipe


def _fits(cfg: JobConfig, train, val, run_dir: Path, identity: dict) -> Iterator[tuple[str, int, list, float, Path]]:
    """``(learner, member, history, seconds, model_dir)`` of every fit, in the order they finish."""
    units = [(learner, m) for learner in cfg.learners for m in range(cfg.n_members(learner))]
    world = current_world()
    if world.size > 1 and (cfg.jobs > 1 or cfg.executor != "local"):
        raise CapError(f"jobs={cfg.jobs} worker processes do not combine with a distributed launch of {world.size} processes, "
                       "which trains each fit with all of them; pass --jobs=1 --executor=local")
    if cfg.executor == "local" and (cfg.jobs == 1 or len(units) == 1):
        for learner, m in units:
            _, history, seconds, model_dir = train_learner(cfg, learner, train, val, run_dir, identity, member=m)
            yield learner, m, history, seconds, model_dir
        return
    n = min(cfg.jobs, len(units))
    label = {u: u[0] if cfg.n_members(u[0]) == 1 else f"{u[0]} member {u[1]}" for u in units}
    # shown from the first fit's end (delay): a cluster that cannot be reached is then one line, with no bar above it
    total = tqdm(total=len(units), desc=f"fits ({n} processes)" if cfg.executor == "local" else f"fits ({cfg.executor})", unit="fit",
                 delay=1)
    bars: dict[str, tqdm] = {}
    finished: list[str] = []

    def progress(fit: str, message) -> None:  # one bar per running fit: its steps, loss and validation error
        step, steps, postfix = message
        if fit not in bars:
            bars[fit] = tqdm(total=steps, initial=step, desc=fit, unit="step", leave=False)
        bars[fit].n = step
        bars[fit].set_postfix(postfix, refresh=True)

    def describe(fit: str | None, exitcode: int | None, pid: int) -> str:
        what = f"the fit {fit}" if fit is not None else "a fit worker starting up"
        kept = f"the finished fit(s) {', '.join(finished)} are kept" if finished else "no fit had finished yet"
        return (f"{what} died with {process_pool.exit_reason(exitcode)} (process {pid}; a kill -9 or the out-of-memory "
                f"killer); the other fits were stopped, {kept}, and a rerun with --resume=true continues the rest "
                "from their last checkpoints")

    # a worker inherits the environment, so train.py's OMP_WAIT_POLICY, read when torch loads, holds there too
    jobs = [(label[u], u) for u in units]
    try:
        for fit_label, result in executors.run_jobs(_train_in_worker, jobs, n, executor=cfg.executor, initializer=_init_worker,
                                                    initargs=(cfg, train, val, run_dir, identity),
                                                    on_message=progress, describe=describe):
            if fit_label in bars:
                bars.pop(fit_label).close()
            finished.append(fit_label)
            total.update(1)
            yield result
    except process_pool.WorkerDied as exc:
        raise FitWorkerDied(str(exc)) from None
    finally:
        for bar in bars.values():
            bar.close()
        total.close()


def pool_members(cfg: JobConfig, learner: str, member_dirs: list[Path], val, run_dir: Path, identity: dict) -> tuple[CAPEnsemble, Path]:
    """The pool of a learner's fitted members, calibrated on ``val``, saved with its ONNX export
    in ``<learner dir>/model``."""
    ens = CAPEnsemble([load_pretrained(d) for d in member_dirs]).eval()
    calibrate_pool(ens, frame_tensors(val, ens.config) if val is not None and len(val) else None,
                   batch_size=cfg.fit.eval_batch_size)
    out = learner_dir(run_dir, cfg, learner) / "model"
    recover_folder(out)
    ens.save_pretrained(out, extra={"fit": to_dict(cfg.fit), "dataset": str(cfg.dataset), "identity": identity,
                                    "member_seeds": [cfg.fit.seed + MEMBER_SEED_STRIDE * m for m in range(len(member_dirs))]})
    export_onnx(ens, out / "model.onnx")
    return ens, out


def train_learners(cfg: JobConfig, train, val, run_dir: Path, identity: dict) -> Iterator[LearnerResult]:
    """A :class:`LearnerResult` for every learner of ``cfg`` once all its fits are done, in the
    order they finish: in this process, in order, when ``cfg.jobs`` is 1; otherwise the fits
    (every learner's members) in ``min(jobs, fits)`` worker processes. An error in one worker
    is raised here, as it would be in-process, and stops the others at once (what they wrote is
    kept: a rerun resumes from their last checkpoints); a worker that dies raises
    :class:`FitWorkerDied` naming the fit and the signal. Under a distributed launch only rank 0
    gets results (the other ranks train every fit with it and get none)."""
    done: dict[str, dict[int, tuple[list, float, Path]]] = {}
    main = current_world().is_main
    for learner, m, history, seconds, model_dir in _fits(cfg, train, val, run_dir, identity):
        if not main:
            continue
        done.setdefault(learner, {})[m] = (history, seconds, model_dir)
        if len(done[learner]) < cfg.n_members(learner):
            continue
        parts = [done[learner][i] for i in range(cfg.n_members(learner))]
        if len(parts) == 1:
            model, out = load_pretrained(model_dir), model_dir
        else:
            model, out = pool_members(cfg, learner, [p[2] for p in parts], val, run_dir, identity)
        yield LearnerResult(learner, model, [p[0] for p in parts], [p[1] for p in parts], out)
