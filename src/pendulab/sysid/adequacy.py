r"""Does the model explain the data? The fit's residuals and its validation logs judged,
and the intervals widened where it does not.

A fit's Fisher intervals assume that the residuals are the sensors' independent noise.
On a rig with effects the model does not have (stiction, a dead zone, a cable, encoder
play) they are not: they are the model's error, smooth and correlated over hundreds of
samples, and the intervals come out tens of times too narrow (measured on a hidden rig:
estimates 17-51 % from the truth inside intervals of +/-1-3 %; ``docs/sysid.md``).

Two checks, each a plain warning when it fails:

* **whiteness**: the lag-1 autocorrelation ``rho`` of each log's residuals in each
  channel. The sensors' noise gives ``|rho|`` well under :data:`WHITE_LAG1` (measured on a
  virtual rig of the model's own family: 0.00 in x, 0.14 in alpha); a model error gives
  0.9 and more;
* **validation**: the NRMSE of the prediction of a log the fit did not see, with the
  fitted parameters (:func:`pendulab.sysid.run.prediction_error`), against
  :data:`FAR_NRMSE`.

The intervals widen by the factor of an AR(1) error's effective sample size,

.. math:: \sigma_{\mathrm{widened}} = \sigma \sqrt{\frac{1 + \rho}{1 - \rho}},
    \qquad \rho = \max(0, \max_{\log, c} \rho_{\log, c}),

(the variance of a mean of ``n`` AR(1) errors is ``(1 + rho) / (1 - rho)`` times that of
independent ones; for a regressor that is smooth over the correlation time the same
factor applies to a least-squares estimate), at most :data:`MAX_INFLATION`, and further by
the validation NRMSE over the fit's own where a validation log is worse predicted than the
fitted ones. This is a first-order honesty, not a model of the error: where a warning is
raised, the widened interval says how little the fit knows, not where the truth is.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = ["FAR_NRMSE", "MAX_INFLATION", "WHITE_LAG1", "Adequacy", "judge"]

#: Lag-1 autocorrelation of the residuals above which they are not the sensors' noise.
WHITE_LAG1 = 0.5
#: NRMSE of a validation log's prediction above which the model is far off.
FAR_NRMSE = 0.1
#: The largest widening of the intervals (``rho`` = 0.9992).
MAX_INFLATION = 50.0


@dataclass(frozen=True)
class Adequacy:
    """The checks' numbers, the factor on every standard error, and the warnings (none:
    the model explains the data as far as these checks see)."""

    lag1: float
    lag1_where: str
    nrmse_fit: float
    nrmse_validation: float | None
    inflation: float
    warnings: tuple[str, ...]

    @property
    def adequate(self) -> bool:
        return not self.warnings


def judge(residuals: Sequence, validation: Sequence[dict]) -> Adequacy:
    """The checks (module docstring) on a fit's per-log, per-channel residual statistics
    (:class:`~pendulab.sysid.run.ChannelStats`) and its validation rows."""
    worst = max(residuals, key=lambda s: s.lag1)
    rho = min(max(worst.lag1, 0.0), 1.0)
    where = f"{worst.channel} of {worst.log or 'a log'}"
    fit_nrmse = max(s.nrmse for s in residuals)
    inflation = min(math.sqrt((1 + rho) / max(1 - rho, 1e-12)), MAX_INFLATION)
    warnings = []
    if rho > WHITE_LAG1:
        warnings.append(f"the residuals are not white (lag-1 autocorrelation {rho:.3f} in "
                        f"{where}, above {WHITE_LAG1:g}): the model does not explain the "
                        f"data; the intervals are widened {inflation:.3g}x")
    val = None
    if validation:
        val = max(row[f"nrmse_{c}_fitted"] for row in validation for c in ("x", "alpha"))
        if val > fit_nrmse > 0:
            inflation = min(inflation * val / fit_nrmse, MAX_INFLATION)
        if val > FAR_NRMSE:
            warnings.append(f"a validation log is predicted with an NRMSE of {val:.3g} "
                            f"(above {FAR_NRMSE:g}): the fitted model is far off")
    return Adequacy(rho, where, fit_nrmse, val, inflation, tuple(warnings))
