"""Both campaign executors conform to the Executor protocol, and run a task the same way."""

from __future__ import annotations

import pytest

from fusionctl.campaign.executors import DaskExecutor, Executor, LocalExecutor, make_executor
from fusionctl.campaign.tasks import Task, TaskResult


def _task(tmp_path, value: int) -> Task:
    return Task(id=f"run/echo-{value}", stage=f"echo-{value}", base=str(tmp_path), func=dict,
                kwargs={"value": value}, key="k", version="v", config_hash="c", inputs={}, outputs=())


def _run_one(exe: Executor, task: Task) -> TaskResult:
    fut = exe.submit(task)
    done: set = set()
    while not done:
        done = exe.wait([fut], timeout=30)
    return exe.result(fut, task)


def test_an_object_without_the_executor_methods_is_not_an_executor():
    class Half:
        name = "half"
        capacity = 1

        def submit(self, task):
            return None

    assert not isinstance(Half(), Executor)


def test_local_executor_is_an_executor_and_runs_a_task(tmp_path):
    exe = make_executor("local", jobs=1)
    try:
        assert isinstance(exe, LocalExecutor) and isinstance(exe, Executor)
        assert exe.capacity == 1
        res = _run_one(exe, _task(tmp_path, 3))
        assert res.status == "computed" and res.result == {"value": 3}
    finally:
        exe.close()


def test_dask_executor_is_an_executor_and_runs_a_task(tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, protocol="tcp", host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        exe = make_executor("dask", scheduler=cluster.scheduler_address)
        try:
            assert isinstance(exe, DaskExecutor) and isinstance(exe, Executor)
            assert exe.capacity == 2
            res = _run_one(exe, _task(tmp_path, 4))
            assert res.status == "computed" and res.result == {"value": 4}
        finally:
            exe.close()
