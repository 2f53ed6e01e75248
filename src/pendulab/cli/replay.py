"""``pendulab replay LOG``: a recorded run in the live view, or as a GIF or MP4
(docs/telemetry.md).

Reads any ``pendulab.log/1`` file (:func:`pendulab.runlog.read_log`: the rig's
``rig.csv``, the virtual lab's run CSVs, an identification experiment), turns it into the
viewer's rows (:func:`pendulab.telemetry.log_rows`) and streams them with
:func:`pendulab.telemetry.stream_rows`; ``--gif``/``--mp4`` draw it with the environment's
renderer (:func:`pendulab.study.report.animation.log_frames`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from pendulab._internal.optional import check_package
from pendulab.cli.common import LiveToOption
from pendulab.errors import PendulabError

__all__ = ["replay_cmd"]


def _video_path(path: Path | None, flag: str, suffix: str) -> Path | None:
    """``--gif``/``--mp4`` checked: the suffix, an existing folder, not a folder or a
    special file."""
    if path is None:
        return None
    if path.suffix.lower() != suffix:
        raise PendulabError(f"{flag} {path}: allowed a file name ending in {suffix}")
    if path.exists() and not path.is_file():
        raise PendulabError(f"{flag} {path}: exists and is not a regular file")
    if not path.parent.is_dir():
        raise PendulabError(f"{flag} {path}: the folder {path.parent} does not exist")
    return path


def _check_numbers(speed: float, fps: int, seconds: float | None) -> None:
    if not (math.isfinite(speed) and 0.0 <= speed <= 1000.0):
        raise PendulabError(f"--speed = {speed} is out of range: allowed 0 to 1000")
    if not 1 <= fps <= 60:
        raise PendulabError(f"--fps = {fps} is out of range: allowed 1 to 60")
    if seconds is not None and not (math.isfinite(seconds) and seconds > 0):
        raise PendulabError(f"--seconds = {seconds} is out of range: allowed > 0")


def replay_cmd(
    log: Annotated[Path, typer.Argument(help="A recorded run (pendulab.log/1 CSV).")],
    live_to: LiveToOption = "spawn",
    speed: Annotated[float, typer.Option(
        "--speed", help="Times real time in the viewer (0: as fast as it goes).")] = 1.0,
    gif: Annotated[Path | None, typer.Option("--gif", help="Write the run as a GIF.")] = None,
    mp4: Annotated[Path | None, typer.Option(
        "--mp4", help="Write the run as an MP4 (H.264; the live extra).")] = None,
    fps: Annotated[int, typer.Option("--fps", help="Frames per second of the video, "
                                                   "1 to 60.")] = 25,
    seconds: Annotated[float | None, typer.Option(
        "--seconds", help="The video's first SECONDS of the run (default: all).")] = None,
    live: Annotated[bool | None, typer.Option(
        "--live/--no-live", help="Stream to the viewer (default: unless --gif or --mp4 "
                                 "is given).")] = None,
    rig: Annotated[Path | None, typer.Option(
        "--rig", help="Rig file whose watchdog limits the view marks (default: the IP02 "
                      "of docs/rig.md).")] = None,
) -> None:
    """Play a recorded run in the live view (Rerun), or write it as a GIF or MP4."""
    from pendulab.rig.config import load_rig
    from pendulab.runlog import read_log
    from pendulab.telemetry import parse_sink, require_rerun

    _check_numbers(speed, fps, seconds)
    gif, mp4 = _video_path(gif, "--gif", ".gif"), _video_path(mp4, "--mp4", ".mp4")
    if live is None:
        live = gif is None and mp4 is None
    if not live and gif is None and mp4 is None:
        raise PendulabError("replay: nothing to do: give --live, --gif or --mp4")
    if live:
        require_rerun("--live")
    if mp4 is not None:
        check_package("imageio_ffmpeg", "--mp4", "the imageio-ffmpeg package",
                      "pip install 'pendulab[live]'")
    sink = parse_sink(live_to) if live else None
    run = read_log(log)
    if len(run.t) < 2:
        raise PendulabError(f"{log}: has {len(run.t)} sample(s): nothing to replay")
    cfg = load_rig(rig)
    if gif is not None or mp4 is not None:
        from pendulab.study.report.animation import log_frames, write_video

        frames = log_frames(run, fps=fps, seconds=seconds, x_limit=cfg.x_limit,
                            alpha_limit=cfg.alpha_limit,
                            title=f"{log.parent.name}/{log.name}")
        for path in (gif, mp4):
            if path is not None:
                write_video(frames, path, fps)
                typer.echo(f"wrote {path} ({len(frames)} frames at {fps} fps)")
    if sink is not None:
        from pendulab.telemetry import log_rows, stream_rows, view_limits

        n = stream_rows(log_rows(run), sink, f"pendulab replay {log.name}",
                        view_limits(cfg.x_limit, cfg.alpha_limit, run.mounting == "hanging"),
                        speed=speed)
        typer.echo(f"streamed {n} samples of {log} to {sink}")
