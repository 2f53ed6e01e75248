r"""``--format c-filter``: the policy behind the safety filter, as C99 for the rig's loop.

``NAME_filter.h`` and ``NAME_filter.c`` (no allocation, no libm, no globals written) hold
the policy (:func:`pendulab.export.c_code.policy_definitions`) and the safety filter of
:mod:`pendulab.safety` designed for the loop it runs in (the rig file's rate and watchdog,
the nominal plant of ``--params``): the predictions ``M_k z + b_k u`` of the cart, the
angle and the backup's voltage over the horizon, their limits, the backup LQR ``K`` and
the guarded tap's travel ``D_k`` as ``static const`` arrays, and

* ``double NAME_filter(const double z[4], double u_p)``: the voltage the filter lets
  through for the controller's ``u_p`` (:meth:`pendulab.safety.SafetyFilter.bounds`: the
  interval after which the backup keeps every prediction inside its limits, narrowed by
  the largest share of the guarded tap that can still be kept survivable; ``clip(u_p,
  lo, hi)``, or the backup's ``clip(-K z)`` where no voltage is safe);
* ``double NAME_filtered(const double z[4])``: ``NAME_filter(z, NAME(z))``, the
  controller and its filter in one call, what ``pendulab rig --safety-filter`` runs.

The arithmetic follows :class:`~pendulab.safety.SafetyFilter` operation for operation;
``tests/test_export.py`` compiles it with ``-Wall -Wextra -Werror`` and checks it against
the Python filter on states of a tapped lab run and random ones (to 1e-9 V; the only
difference is the summation order of the 4-term dot products).
"""

from __future__ import annotations

import numpy as np

from pendulab.export.c_code import policy_definitions
from pendulab.export.common import check_exportable, check_name, chunks, formula, literal
from pendulab.safety import GUARD_LEVELS, SafetyFilter

__all__ = ["c_filter_source"]


def _nested(values: np.ndarray, indent: str) -> str:
    """A C initializer with one brace level per dimension (``-Wmissing-braces``)."""
    if values.ndim == 1:
        rows = chunks([literal(float(v)) for v in values])
        if len(rows) == 1:
            return "{" + ", ".join(rows[0]) + "}"
        inner = indent + "    "
        return "{\n" + ",\n".join(inner + ", ".join(r) for r in rows) + "\n" + indent + "}"
    inner = indent + "    "
    return ("{\n" + ",\n".join(inner + _nested(v, inner) for v in values) + "\n"
            + indent + "}")


def _array(name: str, values: np.ndarray) -> str:
    """``static const double name[...] = {...};`` of any shape."""
    dims = "".join(f"[{d}]" for d in values.shape)
    return f"static const double {name}{dims} = {_nested(values, '')};\n"


def _interval(name: str) -> str:
    """The interval of one prediction set (:meth:`SafetyFilter.interval`), ``rows``
    channels of every step, the cart's shifted by ``shift * D_k``."""
    return f"""
/* [*lo, *hi]: the u with -lim_r <= a_kr + s D_k [r == 0] + b_kr u <= lim_r for every step k
 * and channel r < rows (b_kr = 0: no bound). */
static void {name}_interval(double a[{name.upper()}_N][3], double s, int rows,
                           double *lo, double *hi)
{{
    double l = -{name.upper()}_INF, h = {name.upper()}_INF;
    int k, r;
    for (k = 0; k < {name.upper()}_N; ++k) {{
        for (r = 0; r < rows; ++r) {{
            double ak = a[k][r] + ((r == 0) ? s * {name}_D[k] : 0.0);
            double bk = {name}_b[k][r], lim = {name}_limits[r];
            double up, down;
            if (bk == 0.0) {{
                continue;
            }}
            up = (lim - ak) / bk;
            down = (-lim - ak) / bk;
            if (bk > 0.0) {{
                if (down > l) l = down;
                if (up < h) h = up;
            }} else {{
                if (up > l) l = up;
                if (down < h) h = down;
            }}
        }}
    }}
    *lo = l;
    *hi = h;
}}
"""


def _filter(name: str, limit: float) -> str:
    lim = literal(limit)
    levels = ", ".join(literal(v) for v in GUARD_LEVELS[::-1])
    n_levels = len(GUARD_LEVELS)
    return f"""
double {name}_filter(const double z[4], double u_p)
{{
    static const double levels[{n_levels}] = {{{levels}}};
    double a[{name.upper()}_N][3];
    double lo, hi, out_lo, out_hi, u;
    int k, r, j, i;
    for (k = 0; k < {name.upper()}_N; ++k) {{
        for (r = 0; r < 3; ++r) {{
            double acc = 0.0;
            for (j = 0; j < 4; ++j) {{
                acc += {name}_M[k][r][j] * z[j];
            }}
            a[k][r] = acc;
        }}
    }}
    {name}_interval(a, 0.0, 3, &lo, &hi);
    out_lo = lo;
    out_hi = hi;
    for (i = 0; i < {n_levels}; ++i) {{          /* the largest feasible share wins */
        double lo_p, hi_p, lo_m, hi_m, lo_r, hi_r;
        {name}_interval(a, levels[i], 1, &lo_p, &hi_p);
        {name}_interval(a, -levels[i], 1, &lo_m, &hi_m);
        lo_r = (lo_p > lo_m) ? lo_p : lo_m;
        if (lo > lo_r) lo_r = lo;
        hi_r = (hi_p < hi_m) ? hi_p : hi_m;
        if (hi < hi_r) hi_r = hi;
        if (lo_r <= hi_r) {{
            out_lo = lo_r;
            out_hi = hi_r;
        }}
    }}
    if (out_lo <= out_hi) {{
        u = u_p;
        if (u < out_lo) u = out_lo;
        if (u > out_hi) u = out_hi;
    }} else {{                     /* no voltage is safe: the backup's, clamped below */
        u = -(z[0] * {name}_K[0] + z[1] * {name}_K[1] + z[2] * {name}_K[2]
              + z[3] * {name}_K[3]);
    }}
    if (u > {lim}) u = {lim};
    else if (u < -{lim}) u = -{lim};
    return u;
}}

double {name}_filtered(const double z[4])
{{
    return {name}_filter(z, {name}(z));
}}
"""


def c_filter_source(flt: SafetyFilter, name: str, *, source: str = "",
                    loop: str = "") -> dict[str, str]:
    """``{file name: text}`` of ``NAME_filter.h`` and ``NAME_filter.c`` (module
    docstring) for ``flt`` around a :class:`~pendulab.controllers.Policy`; ``loop``
    describes the loop it was designed for (rate, limits), for the generated comment."""
    check_exportable(flt.controller, "c-filter")
    name = check_name(name)
    M, b = np.asarray(flt.M, float), np.asarray(flt.b, float)
    N = M.shape[0]
    P = name.upper()
    comment = ("/*\n * Generated by pendulab from " + (source or "a policy") + "; do not edit."
               "\n *\n * The policy " + formula(flt.controller) + "\n * behind the safety "
               "filter of pendulab.safety (docs/mpc.md), designed for " + (loop or "its loop")
               + ":\n * " + f"{N} steps of prediction, guarding a tap of the cart's travel "
               f"{float(np.max(flt.D)):.3g} m.\n */\n")
    header = (f"{comment}#ifndef {P}_FILTER_H\n#define {P}_FILTER_H\n\n"
              f"#ifdef __cplusplus\nextern \"C\" {{\n#endif\n\n"
              f"#define {P}_FILTER_STEPS {N}\n"
              f"#define {P}_FILTER_VOLTAGE_LIMIT {literal(flt.voltage_limit)}\n\n"
              "/* The voltage the filter lets through for the controller's u_p at state z\n"
              " * = (x, x_dot, alpha, alpha_dot), SI units, alpha = 0 upright. */\n"
              f"double {name}_filter(const double z[4], double u_p);\n"
              f"/* {name}_filter(z, the policy's voltage at z). */\n"
              f"double {name}_filtered(const double z[4]);\n\n"
              f"#ifdef __cplusplus\n}}\n#endif\n\n#endif /* {P}_FILTER_H */\n")
    body = [comment, f"#include \"{name}_filter.h\"\n",
            f"#define {P}_N {N}\n#define {P}_INF 1e308\n",
            policy_definitions(flt.controller, name, static=True),
            _array(f"{name}_M", M), _array(f"{name}_b", b),
            _array(f"{name}_limits", np.asarray(flt.limits, float)),
            _array(f"{name}_K", np.asarray(flt.K, float)),
            _array(f"{name}_D", np.asarray(flt.D, float)),
            _interval(name), _filter(name, flt.voltage_limit)]
    return {f"{name}_filter.h": header, f"{name}_filter.c": "\n".join(body)}
