"""Where independent jobs run: local worker processes or a Dask cluster, one contract.

:func:`run_jobs` yields ``(label, target(job))`` for every ``(label, job)`` in the order the jobs
finish, whatever the executor:

- ``local``: :func:`cap_torch.process_pool.run_jobs`, spawned processes on this machine;
- ``dask``: the tasks of a ``dask.distributed`` cluster. With ``DASK_SCHEDULER_ADDRESS`` set
  (Dask's own configuration variable, e.g. ``tcp://head:8786`` of a ``dask scheduler`` with
  ``dask worker`` processes on other machines) the jobs go to that cluster; without it a local
  cluster of ``processes`` one-thread worker processes is started for the run. The shared
  start-up data (``initargs``, e.g. the frames) is sent once to every worker, and
  ``initializer`` runs once per worker before its first job, as in the local pool. Messages a job
  sends with :func:`cap_torch.process_pool.send` (progress) reach ``on_message`` through a Dask
  queue. The workers must see the paths the jobs write to (one machine, or a shared file system).

Dask rather than Ray: it is pure Python on the package index, needs no separate runtime or
object store, runs the same code on a laptop's local cluster and on a scheduler with workers on
other machines (``dask scheduler`` / ``dask worker`` on the command line, or a batch system's
launcher), and it replaces a killed worker and runs its task again (up to
``distributed.scheduler.allowed-failures`` times) before it gives up, which a long grid on
shared machines needs.

Jobs compute the same results wherever they run: each job is a pure function of its argument
(its seed fixes every draw) and writes what the same job writes in one process.
"""

from __future__ import annotations

import contextlib
import logging
import time
import uuid
from collections.abc import Callable, Iterator, Sequence

from cap_torch import process_pool
from cap_torch.errors import CapError, ConfigError

#: The executors :func:`run_jobs` knows.
EXECUTORS = ("local", "dask")

#: Run tokens whose ``initializer`` has run in this (worker) process.
_ready: set[str] = set()


def check_executor(section: str, value: str) -> None:
    """A :class:`~cap_torch.errors.ConfigError` naming ``section.executor`` unless ``value`` is known."""
    if value not in EXECUTORS:
        key = f"{section}.executor" if section else "executor"
        raise ConfigError(f"{key}={value!r} is not an executor; choose {' or '.join(EXECUTORS)}")


def run_jobs(target: Callable, jobs: Sequence[tuple[str, object]], processes: int, *, executor: str = "local",
             initializer: Callable | None = None, initargs: tuple = (),
             on_message: Callable[[str, object], None] | None = None,
             describe: Callable[[str | None, int | None, int], str] | None = None) -> Iterator[tuple[str, object]]:
    """``(label, target(job))`` for every ``(label, job)``, in the order they finish, on ``executor``.

    ``target`` and ``initializer`` are module-level functions (they are sent to other processes by
    reference). A job's exception is raised in the caller as it would be in-process; a worker that
    dies is a :class:`cap_torch.process_pool.WorkerDied` naming the job (``describe(label,
    exitcode, pid)`` words it; for Dask, after the scheduler's retries, with exit code and pid
    unknown: None and -1)."""
    if executor == "local":
        yield from process_pool.run_jobs(target, jobs, processes, initializer=initializer, initargs=initargs,
                                         on_message=on_message, describe=describe)
    elif executor == "dask":
        yield from _dask_jobs(target, jobs, processes, initializer, initargs, on_message, describe)
    else:
        raise CapError(f"executor {executor!r} is not one of {', '.join(EXECUTORS)}")


def _dask():
    try:
        import dask
        import distributed
    except ImportError:
        raise CapError("the dask executor needs Dask's distributed scheduler, which is not installed: "
                       "pip install 'dask[distributed]' (or pip install -e '.[cluster]'), or use the local executor") from None
    return dask, distributed


@contextlib.contextmanager
def _client(processes: int):
    """A client of ``DASK_SCHEDULER_ADDRESS``'s cluster, else of a local cluster started for the run."""
    dask, distributed = _dask()
    address = dask.config.get("scheduler-address", None)
    if address:
        with distributed.Client(address) as client:
            yield client
        return
    with distributed.LocalCluster(n_workers=max(1, processes), threads_per_worker=1, processes=True,
                                  dashboard_address=None, silence_logs=logging.ERROR) as cluster, \
            distributed.Client(cluster) as client:
        yield client


def _task(target: Callable, initializer: Callable | None, initargs: tuple, job, token: str, queue: str | None,
          label: str):
    """One job on a Dask worker: the run's initializer first (once per worker process), the
    job's messages into the run's queue."""
    if initializer is not None and token not in _ready:
        initializer(*initargs)
        _ready.add(token)
    if queue is not None:
        import distributed

        q = distributed.Queue(queue)
        process_pool._send = lambda m: q.put((label, m))
    try:
        return target(job)
    finally:
        process_pool._send = None


def _drain(queue, on_message) -> None:
    """Pass every message waiting in ``queue`` to ``on_message``."""
    n = queue.qsize()
    if n:
        for label, message in queue.get(batch=n):
            on_message(label, message)


def _dask_jobs(target, jobs, processes, initializer, initargs, on_message, describe) -> Iterator[tuple[str, object]]:
    _, distributed = _dask()
    token = uuid.uuid4().hex
    with _client(processes) as client:
        shared = client.scatter([initargs], broadcast=True, hash=False)[0]
        queue = distributed.Queue(f"cap_torch-{token}", client=client) if on_message is not None else None
        name = queue.name if queue is not None else None
        futures = {client.submit(_task, target, initializer, shared, job, token, name, label, pure=False,
                                 key=f"{label} ({token[:8]})"): label for label, job in jobs}
        pending = set(futures)
        try:
            while pending:
                done = {fut for fut in pending if fut.done()}
                if queue is not None:
                    _drain(queue, on_message)
                if not done:
                    time.sleep(0.2)
                    continue
                pending -= done
                for fut in done:
                    yield futures[fut], _result(fut, futures[fut], describe)
            if queue is not None:
                time.sleep(0.1)  # the last put of a finished job
                _drain(queue, on_message)
        finally:
            for fut in pending:  # an error, or a consumer that stopped early
                fut.cancel()


def _result(fut, label: str, describe):
    """The job's value; its exception raised here; a lost worker as :class:`WorkerDied`."""
    from distributed import KilledWorker
    from distributed.client import FutureCancelledError

    try:
        return fut.result()
    except (KilledWorker, FutureCancelledError):
        # KilledWorker: the workers died more often than the scheduler retries a task;
        # cancelled: every worker that held the shared start-up data died with it
        text = (describe(label, None, -1) if describe is not None else
                f"the job {label} lost its Dask worker more often than the scheduler retries a task")
        raise process_pool.WorkerDied(text, label, None) from None
