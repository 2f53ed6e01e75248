"""The rig bridge: a pendulab controller run on a Quanser IP02 from Python, or on the
virtual lab's true plant standing in for it (``docs/rig.md``, ``pendulab rig``).

:mod:`~pendulab.rig.config` (the rig file: channels, encoders, amplifier, limits),
:mod:`~pendulab.rig.backend` (the backend interface and :func:`open_backend`),
:mod:`~pendulab.rig.virtual` (the virtual lab's plant in lockstep),
:mod:`~pendulab.rig.quanser` (Quanser's HIL API, imported only when used),
:mod:`~pendulab.rig.logfile` (the incremental ``pendulab.log/1`` writer),
:mod:`~pendulab.rig.loop` (:func:`run_rig`, the one loop for every backend) and
:mod:`~pendulab.rig.guard` (:func:`motor_guard`, the 0 V on every exit).
"""

from pendulab.rig.backend import Backend, open_backend
from pendulab.rig.config import RigConfig, load_rig
from pendulab.rig.loop import RigResult, motor_guard, run_rig

__all__ = ["Backend", "RigConfig", "RigResult", "load_rig", "motor_guard", "open_backend",
           "run_rig"]
