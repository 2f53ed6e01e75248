r"""Second methods for every margin of :func:`pendulab.robustness.margins.margins`, and
python-control's numbers on the same loop.

The checks use the closed loop's eigenvalues, not the frequency response the margins were
found on:

* gain: ``A + k B C`` at ``k = k_low, k_high`` has an eigenvalue on the boundary (``Re = 0``
  or ``|z| = 1``, to :data:`TOL`), is stable just inside and unstable just outside;
* phase: ``A + e^{-j PM} B C`` (a pure phase lag) has an eigenvalue at ``j w_gc``
  (``e^{j w_gc T}``);
* delay: continuous, the loop with a Pade approximation of ``e^{-s tau}`` (order 10) is stable
  at ``0.999 tau`` and unstable at ``1.001 tau``; discrete, whole samples below the margin
  are stable and the next one is not;
* disk: the worst perturbation ``f* = -1 / L(j w_disk)`` is in the disk's boundary
  (``|2 (f* - 1) / (f* + 1)| = alpha``) and puts an eigenvalue of ``A + f* B C`` at
  ``j w_disk``; the guaranteed ranges lie inside the gain and phase margins.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from pendulab.robustness.loop import MAX_DELAY, Loop, boundary_distance

if TYPE_CHECKING:
    from pendulab.robustness.margins import Margins

__all__ = ["PADE_ORDER", "TOL", "check_margins", "control_margins"]

#: Distance of an eigenvalue from the boundary (or the frequency) that counts as on it.
TOL = 1e-6
#: Order of the Pade approximation of the continuous delay in the delay check.
PADE_ORDER = 10
_EPS = 1e-3


def _distance(loop: Loop, k: complex) -> float:
    return boundary_distance(loop.closed(k), loop.dt)


def _has_eigenvalue_at(loop: Loop, k: complex, w: float) -> bool:
    """An eigenvalue of ``A + k B C`` at ``j w`` (``e^{j w T}``), to :data:`TOL` relative."""
    target = 1j * w if loop.dt is None else np.exp(1j * w * loop.dt)
    ev = np.linalg.eigvals(loop.closed(k))
    return bool(np.min(np.abs(ev - target)) <= TOL * max(1.0, abs(target)))


def _gain_checks(loop: Loop, m: Margins) -> dict[str, bool]:
    out = {}
    for name, k, inside, outside in (("low", m.k_low, 1 + _EPS, 1 - _EPS),
                                     ("high", m.k_high, 1 - _EPS, 1 + _EPS)):
        if not (math.isfinite(k) and k > 0):
            continue
        out[f"gain_{name}_on_boundary"] = abs(_distance(loop, k)) <= TOL
        out[f"gain_{name}_inside_stable"] = _distance(loop, k * inside) < 0
        out[f"gain_{name}_outside_unstable"] = _distance(loop, k * outside) > 0
    return out


def _pade_closed(loop: Loop, tau: float) -> np.ndarray:
    """The continuous closed loop with ``e^{-s tau}`` (Pade) at the plant input."""
    import control

    num, den = control.pade(tau, PADE_ORDER)
    d = control.ss(control.tf(num, den))
    Ad, Bd, Cd, Dd = (np.asarray(a, float) for a in (d.A, d.B, d.C, d.D))
    A, B, C = loop.A, loop.B, loop.C
    top = np.hstack([A + B @ Dd @ C, B @ Cd])
    bottom = np.hstack([Bd @ C, Ad])
    return np.vstack([top, bottom])


def _delay_checks(loop: Loop, m: Margins) -> dict[str, bool]:
    if not math.isfinite(m.delay_s):
        return {}
    if loop.dt is None:
        return {"delay_pade_below_stable":
                boundary_distance(_pade_closed(loop, m.delay_s * (1 - _EPS)), None) < 0,
                "delay_pade_above_unstable":
                boundary_distance(_pade_closed(loop, m.delay_s * (1 + _EPS)), None) > 0}
    n = math.floor(m.delay_samples)
    if n + 1 > MAX_DELAY:
        return {}
    out = {"delay_samples_below_stable":
           boundary_distance(loop.with_delay(n).closed(), loop.dt) < 0}
    if n + 1 > m.delay_samples:
        out["delay_samples_above_unstable"] = boundary_distance(
            loop.with_delay(n + 1).closed(), loop.dt) > 0
    return out


def check_margins(loop: Loop, m: Margins) -> dict[str, bool]:
    """Every check named in the module docstring: name -> passed."""
    out = _gain_checks(loop, m)
    if math.isfinite(m.pm_deg):
        out["phase_eigenvalue_at_crossover"] = _has_eigenvalue_at(
            loop, np.exp(-1j * math.radians(m.pm_deg)), m.w_gc)
    out.update(_delay_checks(loop, m))
    L = loop.response([m.w_disk])[0]
    f = -1.0 / L
    delta = 2 * (f - 1) / (f + 1)
    out["disk_worst_on_disk"] = bool(abs(abs(delta) - m.disk_alpha)
                                     <= TOL * max(1, m.disk_alpha))
    out["disk_worst_eigenvalue"] = _has_eigenvalue_at(loop, f, m.w_disk)
    lo, hi = m.disk_gain
    tol = 1e-6                  # the disk minimum is found on a refined grid
    out["disk_gains_within_margins"] = bool(lo >= m.k_low * (1 - tol)
                                            and hi <= m.k_high * (1 + tol))
    if math.isfinite(m.pm_deg):
        out["disk_phase_within_margin"] = m.disk_phase_deg <= abs(m.pm_deg) + tol
    return out


def control_margins(loop: Loop, omega: np.ndarray) -> dict[str, Any]:
    """python-control on the same loop: ``stability_margins`` (the single values and all
    crossings) and ``disk_margins`` (skew 0) on the grid ``omega``; an ``error`` entry if
    it fails."""
    import warnings

    import control

    sys = control.ss(loop.A, loop.B, -loop.C, 0, loop.dt if loop.dt else 0)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            gm, pm, _, wpc, wgc, _ = control.stability_margins(sys)
            gms, pms, _, wpcs, wgcs, _ = control.stability_margins(sys, returnall=True)
            dm, dgm, dpm = control.disk_margins(sys, omega, skew=0.0)
    except Exception as err:  # python-control's failure is a finding, not ours
        return {"error": f"{type(err).__name__}: {err}"}
    def plain(a):
        return [float(x) for x in np.atleast_1d(a)]

    return {"gm": float(gm), "pm_deg": float(pm), "w_pc": float(wpc), "w_gc": float(wgc),
            "gm_all": plain(gms), "w_pc_all": plain(wpcs), "pm_all": plain(pms),
            "w_gc_all": plain(wgcs), "disk_alpha": float(dm), "disk_gm_db": float(dgm),
            "disk_pm_deg": float(dpm)}
