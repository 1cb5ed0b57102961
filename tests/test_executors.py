"""cap_torch.executors: the Dask executor gives what the local pool gives, a lost worker's task is
run again, and a job that keeps killing its worker ends in one line naming it."""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

import pytest

distributed = pytest.importorskip("distributed")
import cloudpickle  # noqa: E402  (comes with distributed)
import dask  # noqa: E402

from cap_torch import executors, process_pool  # noqa: E402
from cap_torch.errors import CapError, ConfigError  # noqa: E402

cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this test module

_offset: dict = {}


def _init(offset: int) -> None:
    _offset["value"] = offset


def _square_plus(x: int) -> int:
    process_pool.send(f"start {x}")
    return x * x + _offset["value"]


def _die_once(marker: str) -> int:
    path = Path(marker)
    if not path.exists():
        path.write_text("died")
        os.kill(os.getpid(), signal.SIGKILL)
    return 7


def _reciprocal(x: float) -> float:
    return 1 / x


def _die_always(_: object) -> int:
    os.kill(os.getpid(), signal.SIGKILL)
    return 0


@pytest.fixture(scope="module")
def scheduler():
    """One two-worker cluster for the module, reached through Dask's ``scheduler-address`` setting
    (``DASK_SCHEDULER_ADDRESS``), with one retry of a task whose worker died."""
    import logging

    with dask.config.set({"distributed.scheduler.allowed-failures": 1}), \
            distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                     silence_logs=logging.CRITICAL) as cluster, \
            dask.config.set({"scheduler-address": cluster.scheduler_address}):
        yield cluster.scheduler_address


def test_results_initializer_and_messages_as_the_local_pool(scheduler):
    """The local pool's contract (tests/test_faults.py): every job's value, the initializer run
    before a worker's first job, each job's messages passed on with its label."""
    messages = []
    got = dict(executors.run_jobs(_square_plus, [(f"job{x}", x) for x in range(5)], 2, executor="dask",
                                  initializer=_init, initargs=(100,), on_message=lambda label, m: messages.append((label, m))))
    assert got == {f"job{x}": x * x + 100 for x in range(5)}
    assert sorted(messages) == sorted((f"job{x}", f"start {x}") for x in range(5))


def test_a_job_error_is_raised_in_the_caller(scheduler):
    with pytest.raises(ZeroDivisionError):
        list(executors.run_jobs(_reciprocal, [("a", 0)], 1, executor="dask"))


def test_a_killed_worker_is_replaced_and_its_job_run_again(tmp_path, scheduler):
    got = dict(executors.run_jobs(_die_once, [("flaky", str(tmp_path / "marker"))], 1, executor="dask"))
    assert got == {"flaky": 7}
    assert (tmp_path / "marker").read_text() == "died"


def test_a_job_that_always_kills_its_worker_ends_in_one_line(scheduler):
    with pytest.raises(process_pool.WorkerDied) as err:
        list(executors.run_jobs(_die_always, [("doomed", None)], 1, executor="dask"))
    assert "doomed" in str(err.value) and "\n" not in str(err.value)


def test_an_unknown_executor_is_refused():
    with pytest.raises(CapError, match="'ray'"):
        list(executors.run_jobs(abs, [("a", -1)], 1, executor="ray"))
    with pytest.raises(ConfigError, match=r"experiments.executor='ray'.*local or dask"):
        executors.check_executor("experiments", "ray")
