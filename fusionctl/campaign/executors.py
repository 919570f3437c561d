"""Where tasks run: local worker processes, or a Dask distributed cluster.

Both conform to :class:`Executor` and take the same picklable
``fusionctl.campaign.tasks.execute`` and ``Task``; the campaign's graph runner submits
the tasks whose inputs are ready and waits for any to finish. Local workers are spawned (not forked: polars and Pinocchio hold threads)
and die with the campaign process (Linux ``PR_SET_PDEATHSIG``), so a killed campaign
leaves no worker writing behind its back. Dask needs the campaign root on a file
system the workers share.
"""

from __future__ import annotations

import concurrent.futures as cf
import ctypes
import multiprocessing
import os
import signal
import sys
from collections.abc import Iterable
from typing import Any, Protocol, runtime_checkable

from fusionctl.campaign.tasks import Task, TaskResult, execute
from fusionctl.errors import ConfigError, unknown_choice

EXECUTORS = ("local", "dask")


@runtime_checkable
class Executor(Protocol):
    """Where the graph runner's tasks run.

    ``submit`` starts a task and returns a future (opaque to the runner); ``wait`` returns
    the futures among ``futures`` that finished within ``timeout`` seconds (None: wait for
    one), possibly none; ``result`` never raises: a lost worker is a failed ``TaskResult``.
    ``capacity`` is how many tasks may run at once (the runner keeps no more in flight).
    """

    name: str

    @property
    def capacity(self) -> int: ...

    def submit(self, task: Task) -> Any: ...

    def wait(self, futures: Iterable[Any], timeout: float | None = None) -> set[Any]: ...

    def result(self, future: Any, task: Task) -> TaskResult: ...

    def close(self) -> None: ...


def default_jobs() -> int:
    """The machine's cores available to this process."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def _worker_init(parent_pid: int, threads: int) -> None:
    """Runs in each local worker before any task: die with the parent, share the cores fairly."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL("libc.so.6", use_errno=True)
            libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except OSError:
            pass
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)
    # Not the BLAS thread count: it changes the summation order of long dot products (the
    # clock fit), hence the last bits, and --jobs must not change outputs (tests/hardening/test_determinism.py).
    for var in ("POLARS_MAX_THREADS",):
        os.environ.setdefault(var, str(threads))


def _task_failed(task: Task, message: str) -> TaskResult:
    return TaskResult(task.id, "failed", 0.0, error=message, error_type="WorkerError")


class LocalExecutor:
    """``jobs`` worker processes on this machine (concurrent.futures.ProcessPoolExecutor)."""

    name = "local"

    def __init__(self, jobs: int | None = None) -> None:
        self.jobs = jobs or default_jobs()
        if self.jobs < 1:
            raise ConfigError(f"--jobs must be at least 1, got {self.jobs}", key="jobs")
        self._pool: cf.ProcessPoolExecutor | None = None

    @property
    def capacity(self) -> int:
        return self.jobs

    def _ensure(self) -> cf.ProcessPoolExecutor:
        if self._pool is None:  # started only when something has to run
            threads = max(1, default_jobs() // self.jobs)
            self._pool = cf.ProcessPoolExecutor(
                max_workers=self.jobs, mp_context=multiprocessing.get_context("spawn"),
                initializer=_worker_init, initargs=(os.getpid(), threads))
        return self._pool

    def submit(self, task: Task) -> Any:
        return self._ensure().submit(execute, task)

    def wait(self, futures: Iterable[Any], timeout: float | None = None) -> set[Any]:
        done, _ = cf.wait(list(futures), timeout=timeout, return_when=cf.FIRST_COMPLETED)
        return done

    def result(self, future: Any, task: Task) -> TaskResult:
        try:
            res = future.result()
        except cf.process.BrokenProcessPool:
            # A worker died (killed, out of memory, a crash in native code): the pool is
            # unusable; a new one is started for the remaining tasks.
            self._pool = None
            return _task_failed(task, "the worker process running this stage died (killed or crashed)")
        except Exception as exc:  # noqa: BLE001 - e.g. the task could not be pickled
            return _task_failed(task, f"{type(exc).__name__}: {exc}")
        if res.error_type == "EstimatorTimeout" and self._pool is not None:
            # The abandoned plugin may still run in a thread of that worker (holding numba's or
            # Pinocchio's state): new tasks go to a new pool; the old one finishes what it
            # runs, and its processes, the abandoned thread with them, end.
            self._pool.shutdown(wait=False, cancel_futures=False)
            self._pool = None
        return res

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


class DaskExecutor:
    """Tasks submitted to an existing Dask distributed scheduler at ``address``."""

    name = "dask"

    def __init__(self, address: str, *, timeout_s: float = 10.0) -> None:
        if not address:
            raise ConfigError("--executor dask needs --scheduler ADDRESS (e.g. tcp://10.0.0.5:8786)",
                              key="scheduler")
        try:
            from distributed import Client
        except ImportError as exc:  # a dependency of fusionctl; a broken install
            raise ConfigError(f"dask.distributed cannot be imported ({exc})", key="executor") from None
        try:
            self.client = Client(address, timeout=timeout_s, set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise ConfigError(f"cannot connect to the Dask scheduler at {address} ({exc})",
                              key="scheduler") from None
        self._counter = 0

    @property
    def capacity(self) -> int:
        threads = sum(self.client.nthreads().values())
        return max(1, threads)

    def submit(self, task: Task) -> Any:
        self._counter += 1
        # A unique key: the same stage may run again in a later campaign on the same cluster.
        return self.client.submit(execute, task, pure=False, key=f"fusionctl-{task.id}-{os.getpid()}-{self._counter}")

    def wait(self, futures: Iterable[Any], timeout: float | None = None) -> set[Any]:
        from distributed import wait

        futures = list(futures)
        try:
            with self.client.as_current():
                done, _ = wait(futures, timeout=timeout, return_when="FIRST_COMPLETED")
        except TimeoutError:
            return set()
        return set(done)

    def result(self, future: Any, task: Task) -> TaskResult:
        try:
            return future.result()
        except Exception as exc:  # noqa: BLE001 - e.g. a worker lost while running the task
            return _task_failed(task, f"the Dask worker running this stage failed ({type(exc).__name__}: {exc})")

    def close(self) -> None:
        self.client.close()


def make_executor(name: str, *, jobs: int | None = None, scheduler: str | None = None) -> Executor:
    """``local`` (``jobs`` processes) or ``dask`` (the scheduler at ``scheduler``)."""
    if name == "local":
        if scheduler:
            raise ConfigError("--scheduler is only used with --executor dask", key="scheduler")
        return LocalExecutor(jobs)
    if name == "dask":
        return DaskExecutor(scheduler or "")
    raise unknown_choice("executor", name, EXECUTORS, key="executor")
