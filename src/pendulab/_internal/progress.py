"""The one progress display of pendulab's long runs (training, region of attraction,
global sensitivity): rich rows on stderr, one per task, each with a label, a bar,
``done/total``, a free text field and the elapsed (and remaining) time.

``enabled=False`` turns every method into a no-op, so callers need no ``if``. Progress
goes to stderr: stdout stays the command's result.

>>> with ProgressRows(enabled=False) as rows:
...     task = rows.add("samples", total=10)
...     rows.update(task, 5, "1,000 samples/s")
...     rows.advance(task, 2)
"""

from __future__ import annotations

from typing import Any

__all__ = ["ProgressRows"]


class ProgressRows:
    """Rows of progress bars; a context manager.

    Parameters
    ----------
    enabled
        False: show nothing (every method returns at once).
    label_width, bar_width
        Columns of the label and of the bar.
    remaining
        Also show the estimated time remaining (runs whose rate is steady).
    transient
        Clear the rows when the run ends (for a step inside a longer command).
    """

    def __init__(self, enabled: bool = True, *, label_width: int = 18, bar_width: int = 20,
                 remaining: bool = True, transient: bool = False) -> None:
        self._progress: Any = None
        if not enabled:
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        columns = [TextColumn(f"{{task.description:<{label_width}}}"),
                   BarColumn(bar_width=bar_width), MofNCompleteColumn(),
                   TextColumn("{task.fields[info]}"), TimeElapsedColumn()]
        if remaining:
            columns.append(TimeRemainingColumn())
        self._progress = Progress(*columns, console=Console(stderr=True),
                                  transient=transient)

    def __enter__(self) -> ProgressRows:
        if self._progress is not None:
            self._progress.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._progress is not None:
            self._progress.__exit__(*exc)

    def add(self, label: str, total: int, info: str = "") -> int:
        """A new row; returns its id for :meth:`update`."""
        if self._progress is None:
            return -1
        return self._progress.add_task(label, total=total, info=info)

    def update(self, task: int, completed: int, info: str | None = None) -> None:
        """Set a row's count of finished units (and its text)."""
        if self._progress is None:
            return
        fields = {} if info is None else {"info": info}
        self._progress.update(task, completed=completed, **fields)

    def advance(self, task: int, units: int = 1) -> None:
        """Count ``units`` more finished units on a row."""
        if self._progress is not None:
            self._progress.advance(task, units)
