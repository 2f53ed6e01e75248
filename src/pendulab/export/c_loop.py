r"""``--format c-loop``: the whole rig loop as deployable C, one function per period.

For the rigs that run QUARC/Simulink or a microcontroller rather than ``pendulab rig``:
``NAME_loop.h`` and ``NAME_loop.c`` (C99, no allocation, no libm, no globals) hold what
one period of :func:`pendulab.rig.loop.run_rig` computes from the encoder counts,

1. the **calibration** (:func:`pendulab.rig.config.calibration`: signs, resolutions, the
   pendulum counted from upright on the encoder's grid);
2. the **velocity filter** (:func:`pendulab.sensing.velocity_filter` of the rig file's
   cutoff and damping at its rate, started at rest on the first sample, written out as
   :func:`pendulab.sensing.filter_step`);
3. the **engage logic** (0 V until :math:`|\alpha|` is within the engage angle plus half a
   count; 0 V for good once the engage timeout passes without it);
4. the **watchdog** (the cart's and the pendulum's limits, and a non-finite controller
   output), latched: every later period writes 0 V;
5. the **policy** (:func:`pendulab.export.c_code.policy_definitions`) and the **clamp** to
   the rig file's voltage limit,

with the rate and every limit as ``#define`` s in the header. The caller owns the clock:
it calls ``NAME_loop_period`` once per sample with the counts and writes what it returns;
what a late period does is the caller's rule (``pendulab rig``'s: ``max_hold``, in the
header as ``NAME_LOOP_MAX_HOLD``), for only the caller knows the time.

``NAME_loop_sfun.c`` wraps it as a Level-2 C MEX S-function for Simulink (QUARC):
input the two counts, outputs the volts and ``(x, x_dot, alpha, alpha_dot, u, status)``,
sample time the rig's period; build it with ``mex NAME_loop_sfun.c NAME_loop.c``.

The arithmetic is written in the Python loop's order, so a compiler that keeps IEEE
semantics (no ``-ffast-math``; ``-ffp-contract=off``, the default of GCC's ``-std=c99``
and of Clang) gives the Python loop's voltages to the last bits: ``tests/test_export_loop.py``
compiles it with ``-Wall -Wextra -Werror`` and checks it on a recorded 40 s run with taps,
sample for sample.
"""

from __future__ import annotations

import math

from pendulab.controllers import Policy
from pendulab.export.c_code import policy_definitions
from pendulab.export.common import check_exportable, check_name, formula, literal
from pendulab.rig.config import RigConfig, calibration
from pendulab.sensing import filter_rest_state, velocity_filter

__all__ = ["STATUS", "c_loop_source"]

#: ``status`` of the exported loop: the rig log's watchdog codes, and the engage timeout.
STATUS = {"running": 0, "watchdog-x": 1, "watchdog-alpha": 2, "non-finite-voltage": 3,
          "not-engaged": 5}


def _defines(P: str, rig: RigConfig, engage: float) -> list[str]:
    """The header's constants: rate, period, limits, resolutions."""
    values = [("RATE_HZ", rig.rate, "the sample rate the filter was discretised for (Hz)"),
              ("PERIOD", 1.0 / rig.rate, "1 / RATE_HZ (s)"),
              ("VOLTAGE_LIMIT", rig.voltage_limit, "the clamp (motor V)"),
              ("X_LIMIT", rig.x_limit, "cart watchdog (m)"),
              ("ALPHA_LIMIT", rig.alpha_limit, "pendulum watchdog (rad)"),
              ("ENGAGE", engage, "engage when |alpha| <= this (rad)"),
              ("ENGAGE_TIMEOUT", rig.engage_timeout, "0 V for good after this (s)"),
              ("X_RESOLUTION", rig.x_resolution, "m per cart count"),
              ("ALPHA_RESOLUTION", rig.alpha_resolution, "rad per pendulum count"),
              ("AMPLIFIER_GAIN", rig.gain, "motor V per DAC V: write volts / gain")]
    out = [f"#define {P}_{key} {literal(v)}  /* {doc} */" for key, v, doc in values]
    out.append(f"#define {P}_MAX_HOLD {rig.max_hold}  /* late periods the caller may hold "
               "a voltage (pendulab rig's rule) */")
    out += [f"#define {P}_STATUS_{key.upper().replace('-', '_')} {code}"
            for key, code in STATUS.items()]
    return out


def _header(name: str, rig: RigConfig, engage: float, comment: str) -> str:
    P = name.upper()
    return "\n".join([
        comment + f"#ifndef {P}_LOOP_H", f"#define {P}_LOOP_H", "",
        "#ifdef __cplusplus", 'extern "C" {', "#endif", "",
        *_defines(f"{P}_LOOP", rig, engage), "",
        "/* The loop's state: zero it with " + f"{name}_loop_init before the first sample. */",
        "typedef struct {",
        "    double w[2][2];   /* velocity filter states [channel][state] */",
        "    double y[2];      /* calibrated positions x (m), alpha (rad, 0 upright) */",
        "    double v[2];      /* velocity estimates x_dot (m/s), alpha_dot (rad/s) */",
        "    double u;         /* the policy's output before the clamp (V) */",
        "    double volts;     /* the voltage returned (V) */",
        "    long k;           /* samples so far */",
        "    long k_engaged;   /* the sample the controller engaged at; -1: not yet */",
        f"    int status;       /* {P}_LOOP_STATUS_*: 0 running, else latched 0 V */",
        f"}} {name}_loop_state;", "",
        f"void {name}_loop_init({name}_loop_state *s);", "",
        "/* One period: the encoder counts (cart, pendulum; zeroed with the cart centred and",
        " * the pendulum hanging) in, the motor voltage to write out. Re-entrant: all state",
        " * in s. */",
        f"double {name}_loop_period({name}_loop_state *s, double cart_counts,",
        "                          double pendulum_counts);", "",
        "#ifdef __cplusplus", "}", "#endif", "", f"#endif /* {P}_LOOP_H */", ""])


def _period(name: str, rig: RigConfig) -> list[str]:
    """The body of ``NAME_loop_period``: the Python loop's arithmetic in its order."""
    cal = calibration(rig, (rig.x_resolution, rig.alpha_resolution))
    (sx, sa), h = cal.scale, cal.half_turn
    P = f"{name.upper()}_LOOP"
    if h is None:
        y = [f"    y[0] = {literal(sx)} * cart_counts + 0.0;",
             f"    y[1] = {literal(sa)} * pendulum_counts + {literal(math.pi)};"]
    else:
        y = [f"    y[0] = {literal(abs(sx))} * ({literal(math.copysign(1.0, sx))} * "
             "cart_counts + 0.0);",
             f"    y[1] = {literal(abs(sa))} * ({literal(math.copysign(1.0, sa))} * "
             f"pendulum_counts + {literal(h)});"]
    return [
        f"double {name}_loop_period({name}_loop_state *s, double cart_counts,",
        "                          double pendulum_counts)", "{",
        "    double y[2], z[4], u, volts;", "    int c, trip;", "",
        "    /* 1. calibration: one rounding each, the angle on the encoder's grid */", *y,
        "    /* 2. velocity filter, at rest on the first sample */",
        "    if (s->k == 0) {", "        for (c = 0; c < 2; ++c) {",
        "            s->w[c][0] = y[c] * REST[0];", "            s->w[c][1] = y[c] * REST[1];",
        "        }", "    }",
        "    for (c = 0; c < 2; ++c) {",
        "        double w0 = s->w[c][0], w1 = s->w[c][1];",
        "        s->v[c] = (w0 * FC[0] + w1 * FC[1]) + FD * y[c];",
        "        s->w[c][0] = (w0 * FA[0][0] + w1 * FA[0][1]) + y[c] * FB[0];",
        "        s->w[c][1] = (w0 * FA[1][0] + w1 * FA[1][1]) + y[c] * FB[1];",
        "        s->y[c] = y[c];", "    }",
        "    s->k += 1;", "    s->u = 0.0;", "    s->volts = 0.0;",
        "    if (s->status != 0) {", "        return 0.0;", "    }",
        "    /* 3. engage */",
        "    if (s->k_engaged < 0) {",
        f"        if (absolute(y[1]) <= {P}_ENGAGE) {{",
        "            s->k_engaged = s->k - 1;",
        f"        }} else if ((double)(s->k - 1) * {P}_PERIOD >= {P}_ENGAGE_TIMEOUT) {{",
        f"            s->status = {P}_STATUS_NOT_ENGAGED;", "            return 0.0;",
        "        } else {", "            return 0.0;", "        }", "    }",
        "    /* 4. watchdog, 5. policy and clamp */",
        f"    trip = absolute(y[0]) > {P}_X_LIMIT ? {P}_STATUS_WATCHDOG_X"
        f" : absolute(y[1]) > {P}_ALPHA_LIMIT ? {P}_STATUS_WATCHDOG_ALPHA : 0;",
        "    z[0] = y[0];", "    z[1] = s->v[0];", "    z[2] = y[1];", "    z[3] = s->v[1];",
        f"    u = {name}_policy(z);",
        "    if (trip == 0 && !(u - u == 0.0)) {  /* NaN or inf: no libm isfinite */",
        f"        trip = {P}_STATUS_NON_FINITE_VOLTAGE;", "    }",
        f"    volts = u > {P}_VOLTAGE_LIMIT ? {P}_VOLTAGE_LIMIT"
        f" : u < -{P}_VOLTAGE_LIMIT ? -{P}_VOLTAGE_LIMIT : u;",
        "    s->u = (u - u == 0.0) ? u : 0.0;",
        "    if (trip != 0) {", "        s->status = trip;", "        return 0.0;", "    }",
        "    s->volts = volts;", "    return volts;", "}"]


def _source(policy: Policy, name: str, rig: RigConfig, comment: str) -> str:
    filt = velocity_filter(2 * math.pi * rig.cutoff_hz, rig.damping, 1.0 / rig.rate)
    A, B, C, D = (list(map(float, a.ravel())) for a in filt.arrays())
    rest = [float(v) for v in filter_rest_state(filt, 1.0).ravel()]
    arrays = [
        f"static const double FA[2][2] = {{{{{literal(A[0])}, {literal(A[1])}}}, "
        f"{{{literal(A[2])}, {literal(A[3])}}}}};",
        f"static const double FB[2] = {{{literal(B[0])}, {literal(B[1])}}};",
        f"static const double FC[2] = {{{literal(C[0])}, {literal(C[1])}}};",
        f"static const double FD = {literal(D[0])};",
        "/* the filter's state at rest with input 1: w = (I - A)^-1 B */",
        f"static const double REST[2] = {{{literal(rest[0])}, {literal(rest[1])}}};"]
    init = [f"void {name}_loop_init({name}_loop_state *s)", "{", "    int c;",
            "    for (c = 0; c < 2; ++c) {",
            "        s->w[c][0] = s->w[c][1] = s->y[c] = s->v[c] = 0.0;", "    }",
            "    s->u = s->volts = 0.0;", "    s->k = 0;", "    s->k_engaged = -1;",
            "    s->status = 0;", "}"]
    absolute = ["static double absolute(double a)", "{",
                "    return a < 0.0 ? -a : a;", "}"]
    return "\n".join([comment + f'#include "{name}_loop.h"', "",
                      "/* the velocity filter: w' = A w + B y, v = C w + D y */", *arrays,
                      "", policy_definitions(policy, f"{name}_policy", static=True),
                      *absolute, "", *init, "", *_period(name, rig), ""])


#: The S-function's source: ``@NAME@`` the export's name, ``@P@`` its macros' prefix.
_SFUNCTION = """/* Generated by pendulab: a Level-2 C MEX S-function around @NAME@_loop_period.
 * Build in MATLAB: mex @NAME@_loop_sfun.c @NAME@_loop.c
 * Input 1 (width 2): encoder counts (cart, pendulum). Output 1: motor volts (divide by
 * @P@_AMPLIFIER_GAIN for the DAC). Output 2 (width 6): x, x_dot, alpha, alpha_dot, u,
 * status. Sample time @P@_PERIOD s: the block must run at the rate the filter was made
 * for. Not compiled by pendulab's CI (it needs MATLAB's simstruc.h).
 */
#define S_FUNCTION_NAME @NAME@_loop_sfun
#define S_FUNCTION_LEVEL 2

#include <stdlib.h>
#include "simstruc.h"
#include "@NAME@_loop.h"

static void mdlInitializeSizes(SimStruct *S)
{
    ssSetNumSFcnParams(S, 0);
    if (ssGetNumSFcnParams(S) != ssGetSFcnParamsCount(S)) {
        return;
    }
    if (!ssSetNumInputPorts(S, 1)) {
        return;
    }
    ssSetInputPortWidth(S, 0, 2);
    ssSetInputPortDirectFeedThrough(S, 0, 1);
    if (!ssSetNumOutputPorts(S, 2)) {
        return;
    }
    ssSetOutputPortWidth(S, 0, 1);
    ssSetOutputPortWidth(S, 1, 6);
    ssSetNumSampleTimes(S, 1);
    ssSetNumPWork(S, 1);
    ssSetOptions(S, SS_OPTION_EXCEPTION_FREE_CODE);
}

static void mdlInitializeSampleTimes(SimStruct *S)
{
    ssSetSampleTime(S, 0, @P@_PERIOD);
    ssSetOffsetTime(S, 0, 0.0);
}

#define MDL_START
static void mdlStart(SimStruct *S)
{
    /* the one allocation, before the first sample */
    @NAME@_loop_state *s = (@NAME@_loop_state *)malloc(sizeof(@NAME@_loop_state));
    if (s == NULL) {
        ssSetErrorStatus(S, "@NAME@_loop_sfun: out of memory");
        return;
    }
    @NAME@_loop_init(s);
    ssGetPWork(S)[0] = s;
}

static void mdlOutputs(SimStruct *S, int_T tid)
{
    InputRealPtrsType in = ssGetInputPortRealSignalPtrs(S, 0);
    real_T *volts = ssGetOutputPortRealSignal(S, 0);
    real_T *info = ssGetOutputPortRealSignal(S, 1);
    @NAME@_loop_state *s = (@NAME@_loop_state *)ssGetPWork(S)[0];
    (void)tid;
    volts[0] = @NAME@_loop_period(s, *in[0], *in[1]);
    info[0] = s->y[0];
    info[1] = s->v[0];
    info[2] = s->y[1];
    info[3] = s->v[1];
    info[4] = s->u;
    info[5] = (real_T)s->status;
}

static void mdlTerminate(SimStruct *S)
{
    free(ssGetPWork(S)[0]);
}

#ifdef MATLAB_MEX_FILE
#include "simulink.c"
#else
#include "cg_sfun.h"
#endif
"""


def _sfunction(name: str) -> str:
    return _SFUNCTION.replace("@NAME@", name).replace("@P@", f"{name.upper()}_LOOP")


def c_loop_source(policy: Policy, rig: RigConfig | None = None, name: str = "pendulab",
                  *, source: str = "") -> dict[str, str]:
    """``{file name: text}`` of the exported loop (module docstring): ``NAME_loop.h``,
    ``NAME_loop.c`` and ``NAME_loop_sfun.c``, for ``policy`` on ``rig`` (default: the
    rig file's defaults, :mod:`pendulab.rig.config`)."""
    check_exportable(policy, "c-loop")
    name = check_name(name)
    rig = RigConfig().validated() if rig is None else rig
    engage = calibration(rig, (rig.x_resolution, rig.alpha_resolution)).engage
    comment = ("/*\n * Generated by pendulab from " + (source or "a policy") + " and "
               + rig.source + "; do not edit.\n * The rig loop's period (pendulab.rig.loop):"
               " calibration, velocity filter, engage,\n * watchdog, policy, clamp. Policy:"
               f"\n *     {formula(policy)}\n * Compile without -ffast-math and with "
               "-ffp-contract=off for the Python loop's bits.\n */\n")
    return {f"{name}_loop.h": _header(name, rig, engage, comment),
            f"{name}_loop.c": _source(policy, name, rig, comment),
            f"{name}_loop_sfun.c": _sfunction(name)}
