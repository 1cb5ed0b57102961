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
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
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
    todo = list(jobs)
    ctx = mp.get_context("spawn")  # no fork of a process that holds OpenMP or GL state
    workers: list[list] = []  # [process, connection, label held or None]

    def died(w) -> WorkerDied:
        proc, _, label = w
        proc.join(timeout=5)
        if describe is not None:
            text = describe(label, proc.exitcode, proc.pid)
        else:
            what = f"the job {label}" if label is not None else "a worker process starting up"
            text = f"{what} died with {exit_reason(proc.exitcode)} (process {proc.pid})"
        return WorkerDied(text, label, proc.exitcode)

    def assign(w) -> None:
        if not todo:
            return
        label, job = todo.pop(0)
        w[2] = label
        try:
            w[1].send(job)
        except (BrokenPipeError, EOFError, ConnectionResetError):
            raise died(w) from None

    try:
        for _ in range(min(processes, len(todo))):
            parent, child = ctx.Pipe(duplex=True)
            proc = ctx.Process(target=_worker, args=(child, target, initializer), daemon=True)
            proc.start()
            child.close()
            workers.append([proc, parent, None])
        for w in workers:
            try:
                w[1].send(initargs)
            except (BrokenPipeError, EOFError, ConnectionResetError):
                raise died(w) from None
        for w in workers:
            assign(w)
        while any(w[2] is not None for w in workers):
            busy = [w for w in workers if w[2] is not None]
            ready = set(mp_connection.wait([w[1] for w in busy] + [w[0].sentinel for w in busy], timeout=1.0))
            for w in busy:
                proc, conn, label = w
                if conn in ready or conn.poll():
                    try:
                        kind, payload = conn.recv()
                    except (EOFError, OSError):
                        raise died(w) from None
                    if kind == "message":
                        if on_message is not None:
                            on_message(label, payload)
                        continue
                    w[2] = None
                    if kind == "error":
                        raise payload
                    yield label, payload
                    assign(w)
                elif proc.sentinel in ready:
                    raise died(w)
        for w in workers:
            with contextlib.suppress(OSError):
                w[1].send(None)  # the workers exit on their own and release what they hold
        for w in workers:
            w[0].join(timeout=30)
    finally:
        for proc, conn, _ in workers:  # an error, a kill or a consumer that stopped early: stop the others at once
            if proc.is_alive():
                proc.kill()
            proc.join()
            conn.close()
