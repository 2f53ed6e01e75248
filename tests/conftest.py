"""Fixtures shared by test modules."""

from __future__ import annotations

import concurrent.futures as cf

import pytest

from pendulab._internal.executor import ExecutorSpec, UnitExecutor


class _Here(cf.Executor):
    """Runs each unit when it is submitted, in this process (monkeypatches reach it)."""

    def submit(self, fn, /, *args, **kwargs):
        future = cf.Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as err:
            future.set_exception(err)
        return future


@pytest.fixture
def here_executor():
    """``here_executor(slots)``: an executor of a non-local kind (so a command takes its
    distributed path: parts, units, stored results) whose units run in this process,
    without worker start-up."""
    def make(slots: int = 2) -> UnitExecutor:
        return UnitExecutor(_Here(), ExecutorSpec("processes", slots, text=f"here:{slots}"),
                            slots)

    return make
