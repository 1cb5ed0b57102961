"""Filling the results cache with several worker processes (``experiments.jobs``).

The work splits into jobs of one seed and one pipeline. Jobs share no fitted model: a seed fixes
the object split and every draw, and the new-affordance grid of a pipeline reuses only that
pipeline's own large-set models. Each job runs the caller's ``work`` function (the runner's
single-process pass) restricted to its seed and pipeline in a spawned process, with one
BLAS/OpenMP thread, and writes the same
cache entries a single-process run would (cache keys do not depend on which seeds or pipelines a
run lists). The caller then reads every unit back from the cache to write the report, so the
report is the same whatever ``jobs`` is.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from tqdm.auto import tqdm

from cap_torch import executors, process_pool
from cap_torch.data import Frames
from cap_torch.experiments.config import ExperimentsConfig

#: Thread pools a worker limits to one thread: two processes on two cores, not four threads.
_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")

#: One job: ``(cfg, frames, out, protocols, on_unit) -> units computed``.
Work = Callable[[ExperimentsConfig, Frames, str, list[str], Callable[[str], None]], int]

_shared: dict = {}


def _init(frames: Frames, filters, work: Work, out: str, protocols: list[str]) -> None:
    _shared.update(frames=frames, work=work, out=out, protocols=protocols)
    warnings.filters[:] = filters  # the caller's warning filters (a benchmark silences them)


def _job(cfg: ExperimentsConfig) -> int:
    s = _shared
    return s["work"](cfg, s["frames"], s["out"], s["protocols"], process_pool.send)


def job_label(cfg: ExperimentsConfig) -> str:
    """``seed S, pipeline P``: what one job computes."""
    return f"seed {cfg.seeds[0]}, pipeline {cfg.pipelines[0]}"


def jobs_of(cfg: ExperimentsConfig, needed: set[tuple[int, str]]) -> list[ExperimentsConfig]:
    """One config per (seed, pipeline) in ``needed``, the learned pipeline's (the longer) first."""
    order = sorted(cfg.pipelines, key=lambda p: p != "learned")
    return [replace(cfg, seeds=(s,), pipelines=(p,), jobs=1, progress=False)
            for p in order for s in cfg.seeds if (s, p) in needed]


def fill_cache(cfg: ExperimentsConfig, frames: Frames, out: Path, protocols: list[str],
               needed: set[tuple[int, str]], *, work: Work, count: Callable[[ExperimentsConfig, list[str]], int]) -> int:
    """Run the (seed, pipeline) jobs in ``needed`` in ``cfg.jobs`` processes of ``cfg.executor``
    (:mod:`cap_torch.executors`: local processes or a Dask cluster); returns the units computed.

    ``work(cfg, frames, out, protocols, on_unit) -> units computed`` is one job (a module-level
    function or a partial of one, so that a spawned process can unpickle it); ``count(cfg,
    protocols)`` its units. A worker that dies (kill -9, the out-of-memory killer), while it
    starts or while it computes, ends the run at once with one line naming the job and the
    signal (:mod:`cap_torch.process_pool`); the units finished before are in the cache, so the
    same command run again computes only the rest.
    """
    saved = {k: os.environ.get(k) for k in _THREAD_VARS}
    os.environ.update({k: "1" for k in _THREAD_VARS})  # read by the children when they start
    jobs = jobs_of(cfg, needed)
    n_units = sum(count(j, protocols) for j in jobs)
    bar = tqdm(total=n_units, desc=f"experiments ({cfg.jobs} processes)", unit="unit", disable=not cfg.progress)
    computed = 0

    def on_unit(_job_label: str, label: str) -> None:
        bar.set_postfix_str(label)
        bar.update(1)

    def describe(label: str | None, exitcode: int | None, pid: int) -> str:
        what = f"the experiments job {label}" if label is not None else "an experiments worker starting up"
        kept = f"{bar.n} finished unit(s) are in the cache" if bar.n else "no unit had finished"
        how = (f"died with {process_pool.exit_reason(exitcode)} (process {pid}; a kill -9 or the out-of-memory killer)"
               if pid >= 0 else "lost its Dask worker more often than the scheduler retries a task")
        return f"{what} {how}; the other jobs were stopped, {kept}: run the same command again to compute the rest"

    try:
        init = (frames, list(warnings.filters), work, str(out), protocols)
        for _, n in executors.run_jobs(_job, [(job_label(j), j) for j in jobs], min(cfg.jobs, len(jobs)),
                                       executor=cfg.executor, initializer=_init, initargs=init, on_message=on_unit,
                                       describe=describe):
            computed += n  # a job's error is raised in the loop, in the caller
    finally:
        bar.close()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return computed
