"""Fixtures shared by test modules."""

from __future__ import annotations

import pytest

from pendulab._internal.executor import ExecutorSpec, InProcess, UnitExecutor


@pytest.fixture
def here_executor():
    """``here_executor(slots)``: an executor of a non-local kind (so a command takes its
    distributed path: parts, units, stored results) whose units run in this process,
    without worker start-up."""
    def make(slots: int = 2) -> UnitExecutor:
        return UnitExecutor(InProcess(), ExecutorSpec("processes", slots, text=f"here:{slots}"),
                            slots)

    return make
