"""A stage that reads no other stage's result runs beside the others, in a second process.

The study's stages leave much of a second core idle (the quick study measured 122 % CPU
on two cores, 2026-12-24), and the ``transfer`` stage, a comparison of training recipes
and the longest stage of the quick study, reads nothing the others write (its
``needs`` are empty). :class:`Background` starts such a stage at the study's start in a
spawned process; the pipeline collects it (:meth:`Background.join`) where it would have
run it, logs its lines there and records it exactly as if it had run in place: the same
inputs, code and key, so the same result (the test compares it with an executor's run).

Only on a machine with two or more cores and without an executor (there the executor's
workers hold the parallel work). A failure in the child is raised where the stage would
have run (a :class:`~pendulab.errors.PendulabError` as its one line); a study that stops
early (an error in another stage, Ctrl-C) terminates the child, and the stage resumes
from its folder on the next run as any interrupted stage does; a study killed outright
(SIGKILL, SIGTERM) takes its stage process with it within a second. ``PENDULAB_BACKGROUND=0``
turns it off.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import pickle
import signal
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pendulab.errors import PendulabError
from pendulab.study.stage import Stage, StageContext, json_default

if TYPE_CHECKING:  # annotations only: the study's settings are not the stage's code
    from pendulab.study.config import StudyConfig

__all__ = ["Background", "enabled", "ended_without_result"]


def enabled(executor: Any) -> bool:
    """Whether stages may run in the background here: two cores or more, no executor,
    and not turned off by ``PENDULAB_BACKGROUND=0``."""
    return (executor is None and (os.cpu_count() or 1) >= 2
            and os.environ.get("PENDULAB_BACKGROUND", "1") != "0")


def _exit_with(parent: int, every: float = 1.0) -> None:
    """End this process within ``every`` seconds of its parent's end, however that came
    (a study killed outright runs no clean-up that could stop it)."""
    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(every)
        os._exit(1)

    threading.Thread(target=watch, name="pendulab-parent-watch", daemon=True).start()


def _child(stage: Stage, d: Path, run: Path, cfg: StudyConfig, conn: Any) -> None:
    """Run ``stage`` (no earlier results: it needs none) and send back ``(status, result
    or exception, log lines, wall seconds)``."""
    # Ctrl-C is the study's: the parent stops this process (SIGTERM), no traceback here
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _exit_with(os.getppid())
    lines: list[str] = []
    t0 = time.perf_counter()
    try:
        ctx = StageContext(dir=d, run_dir=run, config=cfg, results={}, progress=False,
                           log=lines.append)
        result = json.loads(json.dumps(stage.run(ctx), default=json_default))
        conn.send(("done", result, lines, time.perf_counter() - t0))
    except BaseException as err:  # every failure, Ctrl-C too, goes to the parent
        try:
            pickle.dumps(err)
        except Exception:
            err = PendulabError(f"reproduce: stage {stage.name}: {type(err).__name__}: "
                                f"{err}")
        with contextlib.suppress(OSError):      # the parent gone: nobody to tell
            conn.send(("error", err, lines, time.perf_counter() - t0))
    finally:
        conn.close()


def ended_without_result(stage: str, exitcode: int | None) -> str:
    """Why a stage's process ended before it reported, in one line, from its exit code: a
    signal (negative: the system's out-of-memory killer sends SIGKILL) or an exit of its
    own before the stage ran (a spawned process first imports the script that started the
    study: its traceback, if any, is on standard error above)."""
    if exitcode is not None and exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        why = f"killed by {name}" + (": out of memory, or killed" if name == "SIGKILL"
                                     else "")
    else:
        why = (f"exit code {exitcode}: it stopped before the stage reported; its error, "
               "if any, is on standard error above (a script that runs a study needs "
               "`if __name__ == \"__main__\":`, since the stage's process imports it again)")
    return (f"reproduce: the {stage} stage's process ended without a result ({why}); "
            "rerun to resume it")


class Background:
    """Stage ``stage`` running in a spawned process into ``d`` (already created); the
    stage travels by reference (its functions are a module's), its result as JSON."""

    def __init__(self, stage: Stage, d: Path, run: Path, cfg: StudyConfig) -> None:
        self.stage = stage
        mp = multiprocessing.get_context("spawn")   # JAX's threads do not survive a fork
        self._conn, child = mp.Pipe(duplex=False)
        self._proc = mp.Process(target=_child, args=(stage, d, run, cfg, child),
                                name=f"pendulab-{stage.name}", daemon=True)
        self._proc.start()
        child.close()

    def join(self) -> tuple[dict[str, Any], float, list[str]]:
        """Wait for the stage: its result, wall time (s) and log lines; its failure is
        raised here."""
        try:
            status, payload, lines, wall = self._conn.recv()
        except EOFError:
            self._proc.join()
            raise PendulabError(ended_without_result(self.stage.name,
                                                     self._proc.exitcode)) from None
        finally:
            self._conn.close()
        self._proc.join()
        if status == "error":
            raise payload
        return payload, wall, lines

    def stop(self) -> None:
        """Terminate the stage's process if it still runs."""
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(5)
        self._conn.close()
