"""Region of attraction (paper, section 4.3): Monte Carlo estimates with intervals.

The question: from which initial states ``z0 = (x, x_dot, alpha, alpha_dot)`` in the box

    D = [-0.2, 0.2] m x [-10, 10] m/s x [-0.2, 0.2] rad x [-10, 10] rad/s

does a controlled system succeed? A run (40 s, semi-implicit Euler, ``h`` = 0.01 s,
control period ``h``, +/-10 V) succeeds when ``|x| <= 0.2`` m at every plant step,
``t = 0`` included, and ``|alpha| < 0.05`` rad at every step of the final second. A
*system* is any (controller, model) pair; the paper's are (a) the LTI-trained controller
on the LTI model, (b) the LTI-trained controller on the lab model and (c) the
lab-trained controller on the lab model. See docs/roa.md.

The modules, in the order they build on each other:

* :mod:`~pendulab.roa.config`: :class:`System`, :class:`ROAConfig`,
  :class:`AdaptiveSettings`, :func:`fingerprint`, the size bounds (``MAX_*``) and
  :class:`ROAWarning`;
* :mod:`~pendulab.roa.criteria`: the success test (:class:`ROACriteria`,
  :func:`roa_labels`);
* :mod:`~pendulab.roa.sampling`: seeded streams and the uniform, Sobol' and adaptive
  samplers;
* :mod:`~pendulab.roa.labels`: labels with the early exit, one chunk (:func:`run_chunk`);
* :mod:`~pendulab.roa.estimates`: fractions, intervals, paired differences;
* :mod:`~pendulab.roa.result`: :class:`ROAResult` and its ``summary.json``;
* :mod:`~pendulab.roa.plot`: the pairplot; :mod:`~pendulab.roa.outputs`: the files;
* :mod:`~pendulab.roa.resources`: memory, disk and time, estimated before a run;
* :mod:`~pendulab.roa.run`: :func:`run_study` (chunks, resume).
"""

from pendulab.roa.config import (
    FORMAT,
    MAX_CHUNK_SIZE,
    MAX_CHUNKS,
    MAX_PLANT_STEPS,
    MAX_SAMPLES,
    METHODS,
    PAPER_ADAPTIVE,
    PAPER_BOX,
    AdaptiveSettings,
    ROAConfig,
    ROAWarning,
    System,
    fingerprint,
)
from pendulab.roa.criteria import ROACriteria, roa_labels
from pendulab.roa.estimates import (
    PairedDifference,
    SystemEstimate,
    paired_difference,
    paired_differences,
    system_estimates,
)
from pendulab.roa.labels import evaluate_samples, plain_labels, run_chunk
from pendulab.roa.outputs import write_outputs
from pendulab.roa.plot import plot_pairplot
from pendulab.roa.resources import check_resources, estimated_seconds
from pendulab.roa.result import ROAResult, StudyProgress
from pendulab.roa.run import run_study
from pendulab.roa.sampling import adaptive_round_samples, chunk_samples, seeded_rng

__all__ = [
    "FORMAT",
    "MAX_CHUNKS",
    "MAX_CHUNK_SIZE",
    "MAX_PLANT_STEPS",
    "MAX_SAMPLES",
    "METHODS",
    "PAPER_ADAPTIVE",
    "PAPER_BOX",
    "AdaptiveSettings",
    "PairedDifference",
    "ROAConfig",
    "ROACriteria",
    "ROAResult",
    "ROAWarning",
    "StudyProgress",
    "System",
    "SystemEstimate",
    "adaptive_round_samples",
    "check_resources",
    "chunk_samples",
    "estimated_seconds",
    "evaluate_samples",
    "fingerprint",
    "paired_difference",
    "paired_differences",
    "plain_labels",
    "plot_pairplot",
    "roa_labels",
    "run_chunk",
    "run_study",
    "seeded_rng",
    "system_estimates",
    "write_outputs",
]
