"""Region of attraction by Monte Carlo (uniform, Sobol, the paper's adaptive scheme), with
binomial intervals and paired differences; the pairplot in :mod:`~pendulab.roa.plot`."""

from pendulab.roa.core import (
    PAPER_ADAPTIVE,
    PAPER_BOX,
    AdaptiveSettings,
    ROAConfig,
    ROAResult,
    System,
    run_chunk,
    run_study,
)

__all__ = ["PAPER_ADAPTIVE", "PAPER_BOX", "AdaptiveSettings", "ROAConfig", "ROAResult",
           "System", "run_chunk", "run_study"]
