"""Derivative-based global sensitivity (DGSM) of the closed loop, and its validation: the
public API of the global analysis, in one place.

The paper's section 4.2 ("Connection with Global Sensitivity"). The 12 parameters are
independent and uniform in a box ``p_k ~ U[a_k, b_k]`` around their nominal values
(:class:`ParameterBox`, default +/-10 %, :mod:`~pendulab.sensitivity.box`). For a scalar
quantity of interest ``Y(p)`` the derivative-based measure of parameter ``k`` is

    nu_k = E[(dY/dp_k)^2],

and Sobol & Kucherenko (2009, Theorem 2; Kucherenko & Iooss 2016) bound the total Sobol
index of a uniform input by it:

    S_k^tot <= (b_k - a_k)^2 nu_k / (pi^2 Var[Y])          (the "bound" below).

The estimator (:func:`dgsm`, with a bootstrap of the bound itself) is in
:mod:`~pendulab.sensitivity.estimator`. The quantities of interest, one per state, are
the L2 norms over time of the closed loop's trajectory from a fixed initial condition
(the paper's "l2 cost"), with exact derivatives by forward-mode AD on a scrambled Sobol
sample of the box (:func:`closed_loop`, :func:`global_sensitivity`,
:mod:`~pendulab.sensitivity.closed_loop`).

Validation (:func:`sobol_total`, :mod:`~pendulab.sensitivity.sobol`): total Sobol
indices by SALib's Saltelli/Sobol estimator on the same quantities; the bound must lie
above them up to the estimator's noise.

Scale-out: ``global_sensitivity``, :func:`global_sensitivities` (several systems, their
runs interleaved) and ``sobol_total`` take an ``executor``
(:mod:`pendulab._internal.executor`); the runs become units of
:data:`~pendulab.sensitivity.closed_loop.CHUNK` points of the one sample, and the
results are the in-process ones bit for bit.

Rankings (:func:`rank`, :mod:`~pendulab.sensitivity.ranking`): parameters ordered by the
bound averaged over the four states (or one state); two parameters tie when their
bootstrap intervals overlap, or when they enter the model only as a product or ratio
(``K_t/R_m`` and ``K_g/r_mp`` in every model): then ``p_k dY/dp_k = +/- p_l dY/dp_l`` at
every sample, which :func:`structural_ties` detects. Ties print as the positions they
share, ``"3/4"``, like the paper's Table ``tab:sensitivity_rankings``.
:func:`write_outputs` (:mod:`~pendulab.sensitivity.outputs`) writes the tables and the
figure.

The steps, for the uncontrolled loop (``global_sensitivity`` then runs 1024 simulations
with their 12 tangents, ``sobol_total`` 256 x 14):

>>> from pendulab import zero
>>> box = ParameterBox.around(relative=0.1, overrides=parse_box_overrides(["B_c=0.3"]))
>>> system = closed_loop("lab", zero(), (0.0, 0.0, 0.1, 0.0), horizon=1.0)
>>> # result = global_sensitivity(system, box, samples=1024, label="V = 0")
>>> # rank(result).order, write_outputs("dgsm-out", [result], [sobol_total(system, box)])
>>> [round(v, 2) for v in box.as_dict()["B_c"]]
[3.78, 7.02]
"""

from pendulab.sensitivity.box import DEFAULT_RELATIVE, ParameterBox, parse_box_overrides
from pendulab.sensitivity.closed_loop import (
    ClosedLoop,
    GlobalSensitivity,
    closed_loop,
    global_sensitivities,
    global_sensitivity,
)
from pendulab.sensitivity.estimator import CONFIDENCE, DGSM, dgsm, structural_ties
from pendulab.sensitivity.outputs import measures_csv, plot_bounds, ranking_csv, write_outputs
from pendulab.sensitivity.ranking import Ranking, rank, ranking_table
from pendulab.sensitivity.sobol import SobolTotal, sobol_total, sobol_total_indices

__all__ = [
    "CONFIDENCE", "DEFAULT_RELATIVE", "DGSM", "ClosedLoop", "GlobalSensitivity",
    "ParameterBox", "Ranking", "SobolTotal", "closed_loop", "dgsm", "global_sensitivities",
    "global_sensitivity",
    "measures_csv", "parse_box_overrides", "plot_bounds", "rank", "ranking_csv",
    "ranking_table", "sobol_total", "sobol_total_indices", "structural_ties",
    "write_outputs",
]
