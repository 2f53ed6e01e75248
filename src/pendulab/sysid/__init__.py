"""System identification: fit the model's parameters to recorded runs (docs/sysid.md).

:mod:`~pendulab.sysid.problem` (logs cut into shooting segments, the prediction and its
exact Jacobian), :mod:`~pendulab.sysid.identifiability` (rank, ties, the fitted set),
:mod:`~pendulab.sysid.fit` (least squares, noise scales, Fisher covariance),
:mod:`~pendulab.sysid.run` (:func:`identify`, the whole procedure) and
:mod:`~pendulab.sysid.report` (params.toml, fit.json, fit.md, figures). The recorded-run
format lives in the core, :mod:`pendulab.runlog` (docs/log-format.md): the virtual lab
and the rig write it, this package reads it.
"""

from pendulab.runlog import FORMAT, RunLog, read_log, write_log
from pendulab.sysid.report import write_fit
from pendulab.sysid.run import FitResult, identify

__all__ = ["FORMAT", "FitResult", "RunLog", "identify", "read_log", "write_fit", "write_log"]
