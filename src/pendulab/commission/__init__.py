"""Commissioning: from a rig nobody has seen to a controller that works on it the first
time, or a reason why not before the motor turns (``pendulab commission``,
``docs/commission.md``).

:mod:`~pendulab.commission.config` (the settings), :mod:`~pendulab.commission.scenarios`
(plants drawn from the fit), :mod:`~pendulab.commission.loop` (the rig's loop: the
controller's velocity filter, margins, tap bound, gain tuning),
:mod:`~pendulab.commission.steps` (experiments,
identification, design, certification, deployment), :mod:`~pendulab.commission.report`
(``commission.html``) and :mod:`~pendulab.commission.run` (:func:`commission`, the steps in
order, resumable).
"""

from pendulab.commission.config import CommissionConfig
from pendulab.commission.run import commission

__all__ = ["CommissionConfig", "commission"]
