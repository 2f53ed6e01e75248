"""Robustness: how much of each model mismatch a controller tolerates, and which one
breaks it (issue 13).

* :mod:`pendulab.robustness.margins`: linear stability margins of the closed loop at
  upright, broken at the plant input (gain, phase, delay and disk margins), in
  continuous time and at the control period with the rig's delay and velocity filter;
* :mod:`pendulab.robustness.atlas`: the mismatch atlas, the smallest change of each
  parameter and rig imperfection at which a controller's success falls below a level.

This ``__init__`` imports nothing, so a stage that uses one module does not run the
other (stage keys hash the import closure).
"""

__all__: list[str] = []
