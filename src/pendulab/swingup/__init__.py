"""Swing-up: from hanging to balancing (issue 29). The energy swing-up that respects the
track (:mod:`pendulab.swingup.energy`) and the bound, the least time from hanging to
upright at the voltage limit inside the track (:mod:`pendulab.swingup.bound`)."""

from pendulab.swingup.bound import SwingupBound, SwingupSettings, min_time_swingup, replay
from pendulab.swingup.energy import EnergySwingUp, energy_swingup, pendulum_energy

__all__ = ["EnergySwingUp", "SwingupBound", "SwingupSettings", "energy_swingup",
           "min_time_swingup", "pendulum_energy", "replay"]
