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
(its seed fixes every draw) and writes what the same job writes in one process. A job on Dask
runs with the torch thread count a local worker of the caller would start with (the caller's
``OMP_NUM_THREADS``, else its torch count): Dask's workers start with ``OMP_NUM_THREADS=1``, and
another thread count sums in another order (the smoke preset's weights differed by up to 9.5e-7).

A scheduler that cannot be used ends the run in one line within seconds: an address that is
empty or malformed at once, one where nothing answers after :data:`CONNECT_TIMEOUT_S`, one with
no worker after :data:`WORKER_WAIT_S`. distributed's INFO lines (about 45 a run: the scheduler,
each worker and client joining and leaving) are lowered to warnings for the run unless Dask's
``logging`` setting asks for them (``DASK_LOGGING__DISTRIBUTED=info``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
import uuid
from collections.abc import Callable, Iterator, Sequence

from cap_torch import process_pool
from cap_torch.errors import CapError, ConfigError

#: The executors :func:`run_jobs` knows.
EXECUTORS = ("local", "dask")

#: Seconds to reach the scheduler at ``DASK_SCHEDULER_ADDRESS`` (Dask's default of 30 s was the
#: wait before a wrong address said anything).
CONNECT_TIMEOUT_S = 5.0

#: Seconds to wait for a first worker of a scheduler that has none (workers started beside it,
#: by the same batch job, may still be joining).
WORKER_WAIT_S = 10.0

_UNSET = "or unset DASK_SCHEDULER_ADDRESS to run on a local cluster started for the run"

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


def _scheduler_address(dask, distributed) -> str | None:
    """``DASK_SCHEDULER_ADDRESS`` (Dask's ``scheduler-address`` setting), checked; None when unset."""
    address = dask.config.get("scheduler-address", None)
    if address is None:
        return None
    text = str(address).strip()
    if not text:
        raise CapError(f"DASK_SCHEDULER_ADDRESS={address!r} is empty; set it to the address `dask scheduler` prints "
                       f"(e.g. tcp://HOST:8786), {_UNSET}")
    try:
        _, port = distributed.comm.get_address_host_port(text)
        if not 0 < int(port) < 65536:
            raise ValueError(f"port {port} is not in 1..65535")
    except Exception as exc:  # noqa: BLE001 - ValueError, TypeError, ... : each backend words it its own way
        raise CapError(f"DASK_SCHEDULER_ADDRESS={address!r} is not a scheduler address ({_brief(exc)}); give the one "
                       f"`dask scheduler` prints, e.g. tcp://HOST:8786, {_UNSET}") from None
    return text


def _brief(exc: BaseException) -> str:
    from cap_torch.atomic import brief

    return brief(exc, 120)


def _remote_client(distributed, address: str):
    """A client of the scheduler at ``address`` that has a worker, else a one-line CapError."""
    try:
        client = distributed.Client(address, timeout=CONNECT_TIMEOUT_S)
    except OSError:  # nothing listening, a host that does not answer (TimeoutError is one)
        raise CapError(f"no Dask scheduler answered at DASK_SCHEDULER_ADDRESS={address!r} within {CONNECT_TIMEOUT_S:g} s; "
                       f"start `dask scheduler` there and `dask worker {address} --nthreads 1` on the machines, fix the "
                       f"address, {_UNSET}") from None
    except Exception as exc:  # noqa: BLE001 - a scheme this client cannot speak (TLS without its settings, ...)
        raise CapError(f"cannot connect to the Dask scheduler at DASK_SCHEDULER_ADDRESS={address!r} ({_brief(exc)}); "
                       f"fix the address or Dask's settings for it, {_UNSET}") from None
    try:
        client.wait_for_workers(1, timeout=WORKER_WAIT_S)
    except (TimeoutError, OSError):
        client.close()
        raise CapError(f"the Dask scheduler at {address} has no worker: none joined within {WORKER_WAIT_S:g} s; start "
                       f"`dask worker {address} --nthreads 1` on the machines (from this folder, which they must share), "
                       f"{_UNSET}") from None
    except BaseException:
        client.close()
        raise
    return client


@contextlib.contextmanager
def _client(processes: int):
    """A client of ``DASK_SCHEDULER_ADDRESS``'s cluster, else of a local cluster started for the run."""
    dask, distributed = _dask()
    address = _scheduler_address(dask, distributed)
    if address is not None:
        with _remote_client(distributed, address) as client:
            yield client
        return
    with distributed.LocalCluster(n_workers=max(1, processes), threads_per_worker=1, processes=True,
                                  dashboard_address=None, silence_logs=logging.ERROR) as cluster, \
            distributed.Client(cluster) as client:
        yield client


@contextlib.contextmanager
def _quiet_logs(dask) -> Iterator[None]:
    """distributed's loggers at WARNING while the block runs (then as they were), unless Dask's
    ``logging`` setting names their levels: distributed sets its logger to INFO, and when the root
    logger already has a handler as distributed is imported (under train.py it has), every line
    of it reaches stderr."""
    asked = any(dask.config.get(key, None) for key in ("logging", "distributed.logging", "logging-file-config",
                                                         "distributed.logging-file-config"))
    logger = logging.getLogger("distributed")
    old = logger.level
    if not asked and logger.getEffectiveLevel() < logging.WARNING:
        logger.setLevel(logging.WARNING)
    try:
        yield
    finally:
        logger.setLevel(old)


def _local_threads() -> int | None:
    """The torch thread count a local worker spawned by this process starts with: the
    ``OMP_NUM_THREADS`` (or ``MKL_NUM_THREADS``) it inherits, else this process's torch count;
    None when neither says (torch not loaded here)."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        value = os.environ.get(var, "").strip()
        if value.isdigit() and int(value) > 0:
            return int(value)
    torch = sys.modules.get("torch")
    return torch.get_num_threads() if torch is not None else None


def _task(target: Callable, initializer: Callable | None, initargs: tuple, job, token: str, queue: str | None,
          label: str, threads: int | None = None):
    """One job on a Dask worker: torch's thread count set to a local worker's (``threads``), the
    run's initializer first (once per worker process), the job's messages into the run's queue."""
    if threads:
        import torch

        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
    if initializer is not None and token not in _ready:
        initializer(*initargs)
        _ready.add(token)
    if queue is not None:
        import distributed

        q = distributed.Queue(queue)
        process_pool.set_sender(lambda m: q.put((label, m)))
    try:
        return target(job)
    finally:
        process_pool.set_sender(None)


def _drain(queue, on_message) -> None:
    """Pass every message waiting in ``queue`` to ``on_message``."""
    n = queue.qsize()
    if n:
        for label, message in queue.get(batch=n):
            on_message(label, message)


def _dask_jobs(target, jobs, processes, initializer, initargs, on_message, describe) -> Iterator[tuple[str, object]]:
    dask, distributed = _dask()
    token = uuid.uuid4().hex
    threads = _local_threads()
    with _quiet_logs(dask), _client(processes) as client:
        shared = client.scatter([initargs], broadcast=True, hash=False)[0]
        queue = distributed.Queue(f"cap_torch-{token}", client=client) if on_message is not None else None
        name = queue.name if queue is not None else None
        futures = {client.submit(_task, target, initializer, shared, job, token, name, label, threads, pure=False,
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
