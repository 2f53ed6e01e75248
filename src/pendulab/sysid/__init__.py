"""System identification from recorded runs (issue 15): the log format so far
(:mod:`pendulab.runlog`, docs/log-format.md)."""

from pendulab.runlog import FORMAT, RunLog, read_log, write_log

__all__ = ["FORMAT", "RunLog", "read_log", "write_log"]
