"""Swing-up: from hanging to balancing (issue 29). The energy swing-up that respects the
track (:mod:`pendulab.swingup.energy`), its certified catch region (a sublevel set of the
balance law's Lyapunov function, certified with the region-of-attraction machinery:
:mod:`pendulab.swingup.catch`) and the bound, the least time from hanging to upright at
the voltage limit inside the track (:mod:`pendulab.swingup.bound`)."""

from pendulab.swingup.bound import SwingupBound, SwingupSettings, min_time_swingup, replay
from pendulab.swingup.catch import CatchRegion, certified_catch, lyapunov_matrix
from pendulab.swingup.energy import EnergySwingUp, energy_swingup, pendulum_energy

__all__ = ["CatchRegion", "EnergySwingUp", "SwingupBound", "SwingupSettings",
           "certified_catch", "energy_swingup", "lyapunov_matrix", "min_time_swingup",
           "pendulum_energy", "replay"]
