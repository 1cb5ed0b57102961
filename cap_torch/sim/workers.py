"""Simulation worker processes: episodes run in parallel and come back in order, as NumPy arrays.

Workers do physics and rendering only; the parent process writes what they return. Each is a
fresh ``python -m cap_torch.sim.workers`` that imports NumPy, MuJoCo and ``cap_torch.sim`` and
never lerobot, datasets or torch (seconds of imports per process), nor the caller's
``__main__``, so ``record(workers=2)`` also works from a script without a ``__main__`` guard.
Nothing is forked from a parent that may hold a GL context, lerobot's threads or torch.

Writing is the slower half and runs in one process, so the parent must never wait and never
lose its core to its own helpers: workers run at a lower priority (``nice`` +10) and take the
next episode only once idle, and whenever the episode the parent needs next has not been given
to a worker yet (while the workers start, or when other programs leave them little CPU), the
parent simulates it itself. Episode ``i`` depends only on ``(seed, i)``, so who simulates it
does not change the data.

Protocol: the parent writes pickled requests to a worker's stdin, ``(cfg, seed)`` first, then
``("episode", i)`` or ``("modules",)``; the worker answers the first with ``("ok", None)`` once
its GL context is up, and each request with a pickled ``("ok", value)`` or ``("error",
traceback)`` on a private copy of its stdout (its own fd 1 goes to stderr, so stray prints from
MuJoCo or GL never corrupt the stream). Closing stdin stops it.
"""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from cap_torch.errors import CapError
from cap_torch.sim.config import SimConfig

#: Modules a worker must not import (checked by ``tests/test_sim_record.py``).
HEAVY_MODULES = ("lerobot", "datasets", "torch", "pyarrow", "pandas")
WORKER_NICE = 10  # workers yield the CPU to the writing parent when both want it


def heavy_modules() -> list[str]:
    """The modules of :data:`HEAVY_MODULES` this process has imported."""
    return sorted(m for m in HEAVY_MODULES if m in sys.modules)


class _Worker:
    """One worker process; its requests in flight; the thread that reads its answers."""

    def __init__(self, number: int, cfg: SimConfig, seed: int, on_answer) -> None:
        root = str(Path(__file__).resolve().parents[2])  # the folder holding cap_torch/
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "cap_torch.sim.workers"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env
        )
        self.outstanding: deque = deque()  # keys of the requests sent and not answered, oldest first
        self.ready = False
        self.finishing = False
        self.send((cfg, int(seed)), ("ready", number))
        self._reader = threading.Thread(target=self._read, args=(on_answer,), daemon=True)
        self._reader.start()

    def describe_exit(self) -> str:
        try:
            status = self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            status = None
        return f"simulation worker process {self.proc.pid} exited (status {status}); its error, if any, is above"

    def send(self, request, key) -> None:
        """Send ``request``; its answer will be reported under ``key`` (caller holds the lock)."""
        try:
            pickle.dump(request, self.proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            self.proc.stdin.flush()
        except (BrokenPipeError, ValueError, OSError):
            raise CapError(self.describe_exit()) from None
        self.outstanding.append(key)

    def _read(self, on_answer) -> None:
        while True:
            try:
                answer = pickle.load(self.proc.stdout)
            except (EOFError, OSError, pickle.UnpicklingError):
                on_answer(self, None)
                return
            on_answer(self, answer)

    def finish(self, kill: bool = False) -> None:
        """Tell the worker to exit (closing its stdin), or kill it."""
        self.finishing = True
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        if kill and self.proc.poll() is None:
            self.proc.kill()

    def wait(self) -> None:
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._reader.join(timeout=10)


class EpisodeStream:
    """Episodes simulated by ``workers`` processes (and the caller), handed out in order.

    An idle, started worker gets the next episode nobody has taken, as long as it lies fewer
    than ``ahead`` episodes past the one the caller waits for, so memory stays bounded however
    slowly the caller writes. ``waited`` sums the seconds the caller spent blocked on workers,
    ``here`` counts the episodes the caller simulated itself.
    """

    def __init__(self, cfg: SimConfig, seed: int, workers: int, ahead: int | None = None) -> None:
        if workers < 1:
            raise CapError(f"--workers={workers} must be at least 1")
        self.cfg, self.seed, self.n_workers = cfg, int(seed), workers
        self.ahead = ahead or 2 * workers + 2
        self.waited, self.here = 0.0, 0
        self._workers: list[_Worker] = []
        self._cond = threading.Condition()
        self._answers: dict = {}
        self._queue: deque = deque()  # episodes nobody has taken yet, in order
        self._limit = -1  # position past which episodes are not handed out yet
        self._position: dict[int, int] = {}
        self._failure: str | None = None
        self._running = False

    def __enter__(self) -> EpisodeStream:
        try:
            with self._cond:
                for number in range(self.n_workers):
                    self._workers.append(_Worker(number, self.cfg, self.seed, self._on_answer))
        except BaseException:
            self.__exit__(*sys.exc_info())
            raise
        return self

    def __exit__(self, exc_type, *exc) -> None:
        for w in self._workers:  # on errors and Ctrl-C nothing is left running
            w.finish(kill=exc_type is not None)
        for w in self._workers:
            w.wait()
        self._workers = []

    # with self._cond held ----------------------------------------------------------------
    def _feed(self, w: _Worker) -> None:
        """Give an idle worker the next episode, or tell it to exit once there are none left."""
        if not w.ready or w.outstanding or w.finishing:
            return
        if self._queue and self._position[self._queue[0]] <= self._limit:
            index = self._queue[0]
            try:
                w.send(("episode", index), ("episode", index))
            except CapError as exc:
                self._failure = self._failure or str(exc)
                return
            self._queue.popleft()
        elif self._running and not self._queue:
            w.finish()

    def _on_answer(self, w: _Worker, answer) -> None:
        with self._cond:
            if answer is None:  # the process is gone
                if not w.finishing and self._failure is None:
                    self._failure = w.describe_exit()
                w.outstanding.clear()
            else:
                key = w.outstanding.popleft()
                if key[0] == "ready":
                    w.ready = answer[0] == "ok"
                    if not w.ready and self._failure is None:
                        self._failure = f"a simulation worker could not start: {answer[1]}"
                else:
                    self._answers[key] = answer
                self._feed(w)
            self._cond.notify_all()

    # caller side -------------------------------------------------------------------------
    def _take(self, key):
        t0 = time.perf_counter()
        with self._cond:
            self._cond.wait_for(lambda: key in self._answers or self._failure is not None)
            if key not in self._answers:
                raise CapError(self._failure)
            status, value = self._answers.pop(key)
        self.waited += time.perf_counter() - t0
        if status != "ok":
            raise CapError(f"a simulation worker failed: {value}")
        return value

    def run(self, indices: Iterable[int], here: Callable[[int], object] | None = None) -> Iterator:
        """The episodes ``indices`` (:class:`~cap_torch.sim.episodes.Episode`) in that order.

        ``here(i)`` simulates episode ``i`` in this process; without it the caller waits for
        the workers. Idle workers get their first episodes at once, before the iterator is
        first advanced. A stream serves one ``run``: once the workers have nothing left to
        take they are told to exit, and shut down while the caller writes.
        """
        order = list(indices)
        with self._cond:
            if self._failure is not None:
                raise CapError(self._failure)
            self._queue = deque(order)
            self._position = {index: k for k, index in enumerate(order)}
            self._limit = self.ahead - 1
            self._running = True
            for w in self._workers:
                self._feed(w)

        def deliver() -> Iterator:
            for k, index in enumerate(order):
                with self._cond:
                    if self._failure is not None:
                        raise CapError(self._failure)
                    self._limit = k + self.ahead - 1
                    for w in self._workers:
                        self._feed(w)
                    mine = here is not None and bool(self._queue) and self._queue[0] == index
                    if mine:
                        self._queue.popleft()
                        for w in self._workers:
                            self._feed(w)
                if mine:
                    self.here += 1
                    episode = here(index)
                else:
                    episode = self._take(("episode", index))
                yield episode

        return deliver()

    def worker_modules(self) -> list[list[str]]:
        """:func:`heavy_modules` of every worker (for checks of the worker environment)."""
        keys = [("modules", i) for i in range(len(self._workers))]
        with self._cond:
            for key, w in zip(keys, self._workers):
                w.send(("modules",), key)
        return [self._take(key) for key in keys]


def _serve() -> None:
    """Worker side: answer requests from stdin until it closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle; it closes us
    os.nice(WORKER_NICE)
    out = os.fdopen(os.dup(1), "wb")  # answers go here; fd 1 now goes to stderr
    os.dup2(2, 1)
    requests = sys.stdin.buffer

    def answer(value) -> None:
        pickle.dump(value, out, protocol=pickle.HIGHEST_PROTOCOL)
        out.flush()

    cfg, seed = pickle.load(requests)
    try:
        from cap_torch.sim.episodes import run_episode
        from cap_torch.sim.gl import OffscreenRenderer

        renderer = OffscreenRenderer(cfg.image_size, cfg.image_size)
    except Exception:
        answer(("error", traceback.format_exc()))
        return
    answer(("ok", None))
    while True:
        try:
            request = pickle.load(requests)
        except EOFError:
            return
        try:
            if request[0] == "episode":
                answer(("ok", run_episode(request[1], seed, cfg, renderer)))
            elif request[0] == "modules":
                answer(("ok", heavy_modules()))
            else:
                answer(("error", f"unknown request {request!r}"))
        except Exception:
            answer(("error", traceback.format_exc()))


if __name__ == "__main__":
    _serve()
