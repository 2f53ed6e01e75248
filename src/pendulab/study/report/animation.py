"""The GIF of a virtual-lab run, and the GIF or MP4 of any recorded run
(``pendulab replay LOG --gif/--mp4``), drawn by the environment's renderer.

A module of its own because the ``lab`` stage draws the GIFs: the lab stage's key hashes
the import closure of this module only, not the rest of the report.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.io import atomic_write_bytes
from pendulab.envs.render import CartPoleRenderer
from pendulab.errors import PendulabError

__all__ = ["gif_bytes", "lab_animation", "log_frames", "write_video"]


def gif_bytes(frames: list[Any], fps: int) -> bytes:
    """An endless GIF of PIL ``frames`` at ``fps``, with one palette for all of them."""
    from PIL import Image  # only when a GIF is drawn (gif = false skips it)

    width, height = frames[0].size
    # one palette for the whole animation, from a strip of sample frames (the red of a
    # fallen rod included), so colours do not flicker between frames
    picks = [frames[i] for i in np.linspace(0, len(frames) - 1, 8).astype(int)]
    strip = Image.new("RGB", (width, height * len(picks)))
    for i, f in enumerate(picks):
        strip.paste(f, (0, height * i))
    palette = strip.quantize(colors=96, method=Image.Quantize.MEDIANCUT)
    pal = [f.quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
    buf = io.BytesIO()
    pal[0].save(buf, format="GIF", save_all=True, append_images=pal[1:],
                duration=round(1000 / fps), loop=0, optimize=True)
    return buf.getvalue()


def lab_animation(res: Any, run: int, path: str | Path, *, fps: int = 25,
                  seconds: float | None = 20.0, width: int = 480, height: int = 320) -> None:
    """A GIF of one virtual-lab run (true state) drawn by the env's renderer, captioned
    with the controller, the time and, once the watchdog stopped the run, why.

    Parameters
    ----------
    res : pendulab.virtual_lab.lab.LabRun
        The runs of one controller; ``run`` picks one.
    path : str or Path
        The GIF, written atomically.
    fps : int
        Frames per second of the GIF (the run is subsampled to it); the last frame is
        held for one second.
    seconds : float or None
        Draw the first ``seconds`` of the run (``None``: all of it).
    """
    from PIL import Image, ImageDraw  # only when a GIF is drawn (gif = false skips it)

    t, z = np.asarray(res.t), np.asarray(res.z[run])
    n = res.rows(run)
    end = n if seconds is None else min(n, int(np.searchsorted(t, seconds)) + 1)
    step = max(1, round(1.0 / (fps * (t[1] - t[0]))))
    sa = res.config.safety
    r = CartPoleRenderer(width=width, height=height, x_threshold=sa.x_limit,
                         alpha_threshold=sa.alpha_limit)
    m = res.metrics[run]
    frames = []
    for k in [*range(0, end, step), end - 1]:
        img = Image.fromarray(r.render(z[k]))
        draw = ImageDraw.Draw(img)
        draw.text((10, 8), f"{res.name}   run {run + 1}   t = {t[k]:5.2f} s", fill=(30, 30, 30))
        if not m.survived and k == end - 1 and end == n:
            draw.text((10, 24), f"stopped: {m.reason} at {m.fail_time:.2f} s",
                      fill=(200, 40, 40))
        frames.append(img)
    frames += [frames[-1]] * fps  # hold the last frame for a second
    atomic_write_bytes(path, gif_bytes(frames, fps))


def log_frames(log: Any, *, fps: int = 25, seconds: float | None = None,
               width: int = 480, height: int = 320, x_limit: float = 0.3,
               alpha_limit: float = 0.349, title: str = "") -> list[Any]:
    """PIL frames of a recorded run (:class:`~pendulab.runlog.RunLog`) at ``fps``: the
    true state where the log has it (the virtual lab, revealed), else the measured one,
    captioned with ``title``, the time and the watchdog's trip where the log records one.

    Parameters
    ----------
    seconds : float or None
        Draw the first ``seconds`` of the run (``None``: all of it).
    x_limit, alpha_limit : float
        The watchdog's limits the renderer marks [m, rad].
    """
    from PIL import Image, ImageDraw

    t = np.asarray(log.t, dtype=float)
    ex = log.extra
    true = all(f"true_{c}" in ex for c in ("x", "alpha"))
    x = ex["true_x"] if true else log.x
    alpha = ex["true_alpha"] if true else log.alpha
    end = len(t) if seconds is None else min(len(t), int(np.searchsorted(t, seconds)) + 1)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0 / fps
    step = max(1, round(1.0 / (fps * dt)))
    r = CartPoleRenderer(width=width, height=height, x_threshold=x_limit,
                         alpha_threshold=alpha_limit)
    trip = ex.get("watchdog")
    tripped = None if trip is None else np.flatnonzero(np.asarray(trip) != 0)
    frames = []
    for k in [*range(0, end, step), end - 1] if end else []:
        img = Image.fromarray(r.render(np.array([x[k], 0.0, alpha[k], 0.0])))
        draw = ImageDraw.Draw(img)
        draw.text((10, 8), f"{title}   t = {t[k]:5.2f} s".strip(), fill=(30, 30, 30))
        if tripped is not None and len(tripped) and k >= tripped[0]:
            draw.text((10, 24), f"watchdog at {t[tripped[0]]:.2f} s", fill=(200, 40, 40))
        frames.append(img)
    return frames


def write_video(frames: list[Any], path: str | Path, fps: int) -> Path:
    """``frames`` as a GIF (``.gif``) or an H.264 MP4 (``.mp4``, imageio-ffmpeg: the
    ``live`` extra), written atomically (the last frame held for a second).

    The MP4 is read back (its frame count, by ffmpeg) before it replaces ``path``:
    imageio-ffmpeg does not report an ffmpeg that dies after the last frame (a full disk
    while it writes the index), and a truncated video must not pass for a written one. A
    failure is one line naming ``path``; a file already there is left as it was."""
    path = Path(path)
    frames = [*frames, *[frames[-1]] * fps]
    if path.suffix.lower() == ".gif":
        atomic_write_bytes(path, gif_bytes(frames, fps))
        return path
    import imageio_ffmpeg  # the live extra; checked by the caller

    w, h = frames[0].size
    tmp = path.with_name(f".{path.name}.{os.getpid()}.part.mp4")
    try:
        writer = imageio_ffmpeg.write_frames(str(tmp), (w, h), fps=fps, codec="libx264",
                                             pix_fmt_out="yuv420p", macro_block_size=2,
                                             ffmpeg_log_level="error")
        writer.send(None)
        for f in frames:
            writer.send(np.ascontiguousarray(np.asarray(f.convert("RGB"))))
        writer.close()
        written = imageio_ffmpeg.count_frames_and_secs(str(tmp))[0]
        if written != len(frames):
            raise PendulabError(f"{path}: the MP4 came back with {written} of "
                                f"{len(frames)} frames (a full disk?); nothing written")
        os.replace(tmp, path)
    except (OSError, RuntimeError) as err:
        if isinstance(err, OSError) and err.errno is not None:
            raise OSError(err.errno, err.strerror, str(path)) from None
        # imageio-ffmpeg's message runs on with ffmpeg's command line: its first line
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise PendulabError(f"{path}: writing the MP4 failed ({first}); nothing "
                            "written") from None
    finally:
        tmp.unlink(missing_ok=True)
    return path
