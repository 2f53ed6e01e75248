"""The virtual lab: the true lab plant with the rig's sensors, delay, actuator, watchdog
and the paper's lab protocol (:mod:`~pendulab.virtual_lab.config` presets and TOML,
:mod:`~pendulab.virtual_lab.sensors`, :mod:`~pendulab.virtual_lab.lab` the compiled runs,
:mod:`~pendulab.virtual_lab.report` tables and figures)."""

from pendulab.virtual_lab.config import LabConfig, load_config, parse_taps
from pendulab.virtual_lab.lab import LabRun, run_lab, run_protocol, sweep

__all__ = ["LabConfig", "LabRun", "load_config", "parse_taps", "run_lab", "run_protocol",
           "sweep"]
