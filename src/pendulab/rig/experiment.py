"""An identification experiment on a board: the experiment planned as ``pendulab lab
--excite`` plans it (:func:`pendulab.virtual_lab.excite.plan_experiment`) and the backend
that runs it (``pendulab rig --excite``, ``pendulab commission``'s first step). On a
virtual board its start is the plant's, so the rig's log equals the lab's.
"""

from __future__ import annotations

from typing import Any

from pendulab.errors import PendulabError
from pendulab.rig.backend import VIRTUAL, Backend, open_backend, parse_board
from pendulab.rig.config import RigConfig
from pendulab.rig.loop import Excitation

__all__ = ["RELEASE_HINT", "open_experiment"]

#: What the operator does for a hanging free swing on a real board.
RELEASE_HINT = ("hold the pendulum about 20 deg from hanging, and let it go when the run "
                "starts")


def open_experiment(board: str, rig: RigConfig, signal: str, *, mounting: str = "hanging",
                    amplitude: float | None = None, duration: float | None = None,
                    seed: int = 0, params: Any = None, controller: Any = None,
                    realtime: Any = ()) -> tuple[Backend, Any, float, Excitation]:
    """``(backend, controller, duration, excitation)`` of experiment ``signal`` on
    ``board`` (not yet opened); ``controller``: upright, the balancing one (hanging:
    ignored, the position loop runs). The hanging amplitude is at most half the rig
    file's ``x_limit``."""
    from pendulab.virtual_lab.config import load_config
    from pendulab.virtual_lab.excite import plan_experiment

    kind, rest = parse_board(board)
    base = (load_config(rest, "--board virtual:PRESET", "rig") if kind in VIRTUAL
            else load_config("quanser-ip02").replace("rig file", loop={"rate": rig.rate}))
    if mounting == "hanging" and amplitude is not None and signal != "free-swing" \
            and amplitude > rig.x_limit / 2:
        raise PendulabError(f"--amplitude = {amplitude!r} is out of range: allowed (0, "
                            f"{rig.x_limit / 2:g}] m (half the rig file's x_limit, "
                            "inside the cart's watchdog)")
    try:
        plan = plan_experiment(signal, base, params, mounting=mounting, amplitude=amplitude,
                               duration=duration, seed=seed, runs=1,
                               controller=None if mounting == "hanging" else controller)
    except PendulabError as err:
        text = "--" + str(err).removeprefix("run_experiment: ")
        raise PendulabError(text.replace("--signal =", "--excite =", 1)) from None
    cfg = plan.config
    backend = open_backend(board, rig, duration=cfg.protocol.duration, seed=seed,
                           params=params, preset=cfg if kind in VIRTUAL else None,
                           z0=plan.z0[0], realtime=realtime)
    return (backend, plan.controller, cfg.protocol.duration,
            Excitation(plan.volts[0], mounting, f"experiment: {plan.description}"))
