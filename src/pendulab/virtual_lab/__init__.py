"""The virtual lab: the true lab plant with the rig's sensors, delay, actuator, watchdog
and the paper's lab protocol.

:mod:`~pendulab.virtual_lab.config` (presets and TOML; the sections in
:mod:`~pendulab.virtual_lab.sections`, their checks in :mod:`~pendulab.virtual_lab.checks`),
:mod:`~pendulab.virtual_lab.sensors` (quantizer, velocity filter, taps, friction),
:mod:`~pendulab.virtual_lab.draws` (each run's random inputs),
:mod:`~pendulab.virtual_lab.taps`, :mod:`~pendulab.virtual_lab.kernel` (the compiled loop),
:mod:`~pendulab.virtual_lab.lab` (:func:`run_lab`, :func:`run_protocol`),
:mod:`~pendulab.virtual_lab.metrics`, :mod:`~pendulab.virtual_lab.sweeps` and
:mod:`~pendulab.virtual_lab.report` (tables and figures).
"""

from pendulab.virtual_lab.config import LabConfig, load_config, parse_taps
from pendulab.virtual_lab.lab import LabRun, run_lab, run_protocol
from pendulab.virtual_lab.sweeps import sweep

__all__ = ["LabConfig", "LabRun", "load_config", "parse_taps", "run_lab", "run_protocol",
           "sweep"]
