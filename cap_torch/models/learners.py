"""The learners of one ``train.py`` job, trained one after another or at once in worker processes
(``JobConfig.jobs``).

Each learner's fit is seeded by ``fit.seed`` alone and writes only its own folder (checkpoints,
model, TensorBoard logs), so the models do not depend on ``jobs`` beyond the order of
floating-point sums that the thread count changes. A worker is a spawned process (no fork of a
process holding OpenMP state) that runs with ``fit.num_threads`` threads: three single-threaded
learners on two cores finish sooner than three two-threaded ones in a row, because the small
convolutions gain little from a second thread (``benchmarks/bench_learners.py``: 1.5 times).
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import time
from collections.abc import Iterator
from pathlib import Path

from tqdm.auto import tqdm

from cap_torch.config import to_dict
from cap_torch.models.cap_model import CAPModel
from cap_torch.models.checkpoint import recover_folder
from cap_torch.models.config import JobConfig, ModelConfig
from cap_torch.models.export import export_onnx
from cap_torch.models.training import fit


def learner_dir(run_dir: Path, cfg: JobConfig, learner: str) -> Path:
    """The first learner's run folder is the run's own; the others get a subfolder."""
    return run_dir if learner == cfg.learners[0] else run_dir / learner


def train_learner(cfg: JobConfig, learner: str, train, val, run_dir: Path, identity: dict, *, progress: bool = True):
    """Fit one learner (resuming when possible), save its selected model with its ONNX export;
    returns ``(model, history, seconds, model_dir)``."""
    model_cfg: ModelConfig = dataclasses.replace(cfg.model, learner=learner)
    out = learner_dir(run_dir, cfg, learner)
    for folder in (out / "checkpoints" / "last", out / "model"):
        recover_folder(folder)  # what a writer killed mid-swap left
    t0 = time.perf_counter()
    model, history = fit(
        train, val, model_cfg, cfg.fit,
        log_dir=run_dir / "tb" / learner,
        checkpoint_dir=out / "checkpoints",
        resume=cfg.resume,
        identity=identity,
        progress=progress,
    )
    seconds = time.perf_counter() - t0
    if history and "time" in history[-1]:
        seconds = history[-1]["time"]  # the fit's own clock: it runs on across a resume
    best = next((h for h in reversed(history) if h.get("best")), history[-1] if history else {})
    model.save_pretrained(out / "model", extra={"fit": to_dict(cfg.fit), "dataset": str(cfg.dataset), "identity": identity,
                                                "selected_step": best.get("step")})
    export_onnx(model, out / "model" / "model.onnx")  # checked against PyTorch with onnxruntime
    return model, history, seconds, out / "model"


def _train_in_worker(job: tuple) -> tuple[str, list, float, Path]:
    cfg, learner, train, val, run_dir, identity = job
    _, history, seconds, model_dir = train_learner(cfg, learner, train, val, run_dir, identity, progress=False)
    return learner, history, seconds, model_dir  # the model is read back from model_dir: no tensors through the pipe


def train_learners(cfg: JobConfig, train, val, run_dir: Path, identity: dict) -> Iterator[tuple[str, CAPModel, list, float, Path]]:
    """``(learner, model, history, seconds, model_dir)`` for every learner of ``cfg``, in the
    order they finish: in this process, in order, when ``cfg.jobs`` is 1; otherwise in
    ``min(jobs, learners)`` worker processes. An error in one worker is raised here, as it
    would be in-process, and stops the others at once (what they wrote is kept: a rerun
    resumes from their last checkpoints)."""
    if cfg.jobs == 1 or len(cfg.learners) == 1:
        for learner in cfg.learners:
            yield (learner, *train_learner(cfg, learner, train, val, run_dir, identity))
        return
    n = min(cfg.jobs, len(cfg.learners))
    jobs = [(cfg, learner, train, val, run_dir, identity) for learner in cfg.learners]
    bar = tqdm(total=len(jobs), desc=f"learners ({n} processes)", unit="learner")
    # spawned, not forked (no copy of a process holding OpenMP state); a worker inherits the
    # environment, so train.py's OMP_WAIT_POLICY, read when torch loads, holds there too
    pool = mp.get_context("spawn").Pool(n)
    try:
        for learner, history, seconds, model_dir in pool.imap_unordered(_train_in_worker, jobs):
            bar.update(1)
            yield learner, CAPModel.from_pretrained(model_dir), history, seconds, model_dir
        pool.close()
    finally:
        pool.terminate()
        pool.join()
        bar.close()
