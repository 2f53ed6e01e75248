"""System identification from recorded runs (issue 15): the log format so far
(:mod:`pendulab.sysid.log`, docs/log-format.md)."""

from pendulab.sysid.log import FORMAT, RunLog, read_log, write_log

__all__ = ["FORMAT", "RunLog", "read_log", "write_log"]
