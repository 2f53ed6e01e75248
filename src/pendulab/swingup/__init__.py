"""Swing-up: from hanging to balancing (issue 29). So far the bound: the least time from
hanging to upright at the voltage limit inside the track (:mod:`pendulab.swingup.bound`)."""

from pendulab.swingup.bound import SwingupBound, SwingupSettings, min_time_swingup, replay

__all__ = ["SwingupBound", "SwingupSettings", "min_time_swingup", "replay"]
