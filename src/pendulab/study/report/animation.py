"""The GIF of a virtual-lab run, drawn by the environment's renderer.

A module of its own because the ``lab`` stage draws the GIFs: the lab stage's key hashes
the import closure of this module only, not the rest of the report.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.io import atomic_write_bytes
from pendulab.envs.render import CartPoleRenderer

__all__ = ["gif_bytes", "lab_animation"]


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
