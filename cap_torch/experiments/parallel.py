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

import multiprocessing as mp
import os
import queue
import warnings
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import replace
from pathlib import Path

from tqdm.auto import tqdm

from cap_torch.data import Frames
from cap_torch.experiments.config import ExperimentsConfig

#: Thread pools a worker limits to one thread: two processes on two cores, not four threads.
_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")

#: One job: ``(cfg, frames, out, protocols, on_unit) -> units computed``.
Work = Callable[[ExperimentsConfig, Frames, str, list[str], Callable[[str], None]], int]

_frames: Frames | None = None
_events = None


def _init(frames: Frames, events, filters) -> None:
    global _frames, _events
    _frames, _events = frames, events
    warnings.filters[:] = filters  # the caller's warning filters (a benchmark silences them)


def _job(work: Work, cfg: ExperimentsConfig, out: str, protocols: list[str]) -> int:
    return work(cfg, _frames, out, protocols, _events.put)


def jobs_of(cfg: ExperimentsConfig, needed: set[tuple[int, str]]) -> list[ExperimentsConfig]:
    """One config per (seed, pipeline) in ``needed``, the learned pipeline's (the longer) first."""
    order = sorted(cfg.pipelines, key=lambda p: p != "learned")
    return [replace(cfg, seeds=(s,), pipelines=(p,), jobs=1, progress=False)
            for p in order for s in cfg.seeds if (s, p) in needed]


def fill_cache(cfg: ExperimentsConfig, frames: Frames, out: Path, protocols: list[str],
               needed: set[tuple[int, str]], *, work: Work, count: Callable[[ExperimentsConfig, list[str]], int]) -> int:
    """Run the (seed, pipeline) jobs in ``needed`` in ``cfg.jobs`` processes; returns the units computed.

    ``work(cfg, frames, out, protocols, on_unit) -> units computed`` is one job (a module-level
    function or a partial of one, so that a spawned process can unpickle it); ``count(cfg,
    protocols)`` its units.
    """
    ctx = mp.get_context("spawn")  # no fork of a process that holds OpenMP or GL state
    events = ctx.Queue()
    saved = {k: os.environ.get(k) for k in _THREAD_VARS}
    os.environ.update({k: "1" for k in _THREAD_VARS})  # read by the children when they start
    jobs = jobs_of(cfg, needed)
    n_units = sum(count(j, protocols) for j in jobs)
    bar = tqdm(total=n_units, desc=f"experiments ({cfg.jobs} processes)", unit="unit", disable=not cfg.progress)
    computed = 0
    try:
        init = (frames, events, list(warnings.filters))
        with ProcessPoolExecutor(min(cfg.jobs, len(jobs)), mp_context=ctx, initializer=_init, initargs=init) as pool:
            pending = {pool.submit(_job, work, job, str(out), protocols) for job in jobs}
            while pending:
                done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                for fut in done:
                    computed += fut.result()  # a job's error is raised here, in the caller
                _drain(events, bar)
        _drain(events, bar, wait_s=0.2)
    finally:
        bar.close()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return computed


def _drain(events, bar, wait_s: float = 0.0) -> None:
    """Move the finished units the workers reported onto the progress bar."""
    while True:
        try:
            label = events.get(timeout=wait_s) if wait_s else events.get_nowait()
        except queue.Empty:
            return
        bar.set_postfix_str(label)
        bar.update(1)
