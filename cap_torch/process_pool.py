"""Jobs in spawned worker processes that know which job each process holds.

``multiprocessing.Pool`` replaces a worker killed with -9 (or by the out-of-memory killer) and
waits for ever for the job it held; ``ProcessPoolExecutor`` raises a bare ``BrokenProcessPool``
that names neither the job nor the signal, and can hang when a worker dies while it is still
being handed its work. Here every worker has its own pipe: the parent sends it the shared
start-up data, then one job at a time, and waits on the pipes and on the processes' sentinels
together. A worker that ends while it holds a job (or while it starts) raises
:class:`WorkerDied` at once, naming the job and the signal; the other workers are killed. A
job may send messages to the parent while it runs (progress); its return value or its
exception comes back when it ends, the exception raised again in the parent as it would be
in-process.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import pickle
import signal
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from multiprocessing import connection as mp_connection

from cap_torch.errors import CapError


class WorkerDied(CapError):
    """A worker process ended while it held a job or while it started."""

    def __init__(self, message: str, label: str | None, exitcode: int | None) -> None:
        super().__init__(message)
        self.label, self.exitcode = label, exitcode


def exit_reason(exitcode: int | None) -> str:
    """``signal SIGKILL`` for an exit code of -9, else ``exit status N``."""
    if exitcode is not None and exitcode < 0:
        try:
            return f"signal {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"signal {-exitcode}"
    return f"exit status {exitcode}"


_send: Callable[[object], None] | None = None


def send(message: object) -> None:
    """From inside a job: pass ``message`` to the parent's ``on_message`` (a no-op elsewhere)."""
    if _send is not None:
        _send(message)


def set_sender(sender: Callable[[object], None] | None) -> None:
    """Where :func:`send` passes messages in this process (None: nowhere); another executor's
    worker (:mod:`cap_torch.executors`) sets its own."""
    global _send
    _send = sender


def _portable(exc: Exception) -> Exception:
    """``exc`` if the parent can unpickle it, else one of the same kind (a :class:`CapError`
    stays one) with its text: an exception whose ``__init__`` takes other arguments than its
    ``args`` would fail to unpickle in the parent, as a traceback."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001
        return CapError(str(exc)) if isinstance(exc, CapError) else RuntimeError(f"{type(exc).__name__}: {exc}")


def _worker(conn, target, initializer) -> None:
    global _send
    _send = lambda m: conn.send(("message", m))  # noqa: E731
    failed = None
    try:
        initargs = conn.recv()
        if initializer is not None:
            initializer(*initargs)
    except (EOFError, OSError):
        return
    except Exception as exc:  # noqa: BLE001 - the answer to every job, raised in the parent
        failed = exc
    while True:
        try:
            order = conn.recv()
        except (EOFError, OSError):
            return
        if order is None:  # the parent's "exit"; a job comes as ("job", job), so a job of None is a job
            return
        _, job = order
        try:
            if failed is not None:
                raise failed
            reply = ("done", target(job))
        except Exception as exc:  # noqa: BLE001 - raised again in the parent
            reply = ("error", _portable(exc))
        try:
            conn.send(reply)
        except Exception:  # noqa: BLE001 - a result or an exception that does not pickle: its text
            conn.send(("error", RuntimeError(f"{type(reply[1]).__name__}: {reply[1]}")))


def run_jobs(target: Callable, jobs: Sequence[tuple[str, object]], processes: int, *, initializer: Callable | None = None,
             initargs: tuple = (), on_message: Callable[[str, object], None] | None = None,
             describe: Callable[[str | None, int | None, int], str] | None = None) -> Iterator[tuple[str, object]]:
    """``(label, target(job))`` for every ``(label, job)`` of ``jobs``, in the order they finish,
    from ``min(processes, len(jobs))`` spawned workers that first run ``initializer(*initargs)``.

    ``target`` and ``initializer`` must be module-level functions (a spawned process imports
    them). ``on_message(label, message)`` receives what a job passes to :func:`send`.
    ``describe(label, exitcode, pid)`` words the :class:`WorkerDied` message (``label`` is None
    for a worker that died before it was given a job). Closing the iterator early kills the
    workers.
    """
    pool = _Pool(list(jobs), describe)
    try:
        pool.start(target, initializer, initargs, min(processes, len(pool.todo)))
        yield from pool.results(on_message)
        pool.finish()
    finally:
        pool.kill()  # an error, a kill or a consumer that stopped early: stop the others at once


@dataclass
class _Worker:
    proc: mp.process.BaseProcess
    conn: mp_connection.Connection
    label: str | None = None  # the job it holds


@dataclass
class _Pool:
    """The workers of one :func:`run_jobs` call and the jobs not handed out yet."""

    todo: list[tuple[str, object]]
    describe: Callable[[str | None, int | None, int], str] | None
    workers: list[_Worker] = field(default_factory=list)

    def start(self, target: Callable, initializer: Callable | None, initargs: tuple, n: int) -> None:
        """Spawn ``n`` workers, send each the start-up data, then a first job."""
        ctx = mp.get_context("spawn")  # no fork of a process that holds OpenMP or GL state
        for _ in range(n):
            parent, child = ctx.Pipe(duplex=True)
            proc = ctx.Process(target=_worker, args=(child, target, initializer), daemon=True)
            proc.start()
            child.close()
            self.workers.append(_Worker(proc, parent))
        for w in self.workers:
            try:
                w.conn.send(initargs)
            except (BrokenPipeError, EOFError, ConnectionResetError):
                raise self.died(w) from None
        for w in self.workers:
            self.assign(w)

    def died(self, w: _Worker) -> WorkerDied:
        w.proc.join(timeout=5)
        if self.describe is not None:
            text = self.describe(w.label, w.proc.exitcode, w.proc.pid)
        else:
            what = f"the job {w.label}" if w.label is not None else "a worker process starting up"
            text = f"{what} died with {exit_reason(w.proc.exitcode)} (process {w.proc.pid})"
        return WorkerDied(text, w.label, w.proc.exitcode)

    def assign(self, w: _Worker) -> None:
        """Hand ``w`` the next job, if any is left."""
        if not self.todo:
            return
        w.label, job = self.todo.pop(0)
        try:
            w.conn.send(("job", job))
        except (BrokenPipeError, EOFError, ConnectionResetError):
            raise self.died(w) from None

    def results(self, on_message: Callable[[str, object], None] | None) -> Iterator[tuple[str, object]]:
        """Wait on the busy workers' pipes and sentinels together until every job is done."""
        while any(w.label is not None for w in self.workers):
            busy = [w for w in self.workers if w.label is not None]
            ready = set(mp_connection.wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=1.0))
            for w in busy:
                if w.conn in ready or w.conn.poll():
                    try:
                        kind, payload = w.conn.recv()
                    except (EOFError, OSError):
                        raise self.died(w) from None
                    if kind == "message":
                        if on_message is not None:
                            on_message(w.label, payload)
                        continue
                    label, w.label = w.label, None
                    if kind == "error":
                        raise payload
                    yield label, payload
                    self.assign(w)
                elif w.proc.sentinel in ready:
                    raise self.died(w)

    def finish(self) -> None:
        """Tell every worker to exit, so it releases what it holds, and wait for it."""
        for w in self.workers:
            with contextlib.suppress(OSError):
                w.conn.send(None)
        for w in self.workers:
            w.proc.join(timeout=30)

    def kill(self) -> None:
        for w in self.workers:
            if w.proc.is_alive():
                w.proc.kill()
            w.proc.join()
            w.conn.close()
