r"""Linear stability margins of the loop broken at the plant input (:mod:`.loop`).

With the loop transfer ``L`` in the negative-feedback convention (``L = -K_pol (sI - A)^{-1}
B``; the closed loop is ``A + k B K_pol`` with the voltage scaled by ``k``):

* **gain margins** ``k_low < 1 < k_high``: the closed loop is stable exactly for
  ``k`` in ``(k_low, k_high)``. A boundary eigenvalue at ``s = j w`` (``z = e^{j w T}``)
  means ``1 + k L = 0``, so the candidates are ``k = -1 / L`` where ``L`` is real and
  negative (phase crossovers, ``w = 0`` and the Nyquist frequency included); which of them
  bound the stable interval is decided by the *eigenvalues* of ``A + k B K_pol`` between
  them. That is the point for an open-loop unstable plant (the pendulum): the Nyquist plot
  must encircle -1, the lower margin is real, and python-control's single ``gm`` of
  ``stability_margins`` is then the *lower* factor, not an upper one.
* **phase margin** ``PM = 180 deg + arg L(j w_gc)`` at the gain crossover ``|L| = 1``
  (the smallest over crossovers), the phase lag ``e^{-j phi}`` that puts an eigenvalue on
  the boundary.
* **delay margin** ``tau = min_gc ((arg L + pi) mod 2 pi) / w_gc`` (s; ``tau / T``
  samples in discrete time), the first delay ``e^{-s tau}`` at which a crossover reaches -1.
* **disk margin** (symmetric, skew 0; Seiler, Packard, Gahinet 2020): the largest ``alpha``
  with the loop stable for every gain ``f = (1 + d/2) / (1 - d/2)``, ``|d| < alpha``,

  .. math:: \alpha = \Big(\max_\omega \big|S - \tfrac12\big|\Big)^{-1}
      = \min_\omega \frac{2 |1 + L|}{|1 - L|},

  which guarantees gains in ``[(1 - alpha/2) / (1 + alpha/2), (1 + alpha/2) / (1 - alpha/2)]``
  and phases within ``+/- 2 atan(alpha / 2)``, simultaneously.

Every margin is checked by a second method (``Margins.checks``): the eigenvalues of the
closed loop scaled by the margin (on the boundary to 1e-6, stable just inside, unstable just
outside), with the complex gain ``e^{-j PM}`` or the worst disk perturbation, and for the
delay the closed loop with a Pade delay (continuous) or with whole delay samples (discrete).
python-control's ``stability_margins`` and ``disk_margins`` are run on the same loop and
their values kept (``Margins.control``) for comparison.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import scipy.optimize

from pendulab.robustness.loop import Loop, boundary_distance

__all__ = ["GRID_POINTS", "Margins", "boundary_distance", "frequency_grid", "is_stable",
           "margins"]

#: Frequencies of the search grid (log-spaced; crossings are refined by root finding).
GRID_POINTS = 4000


@dataclass(frozen=True)
class Margins:
    """The margins of one loop (``inf`` where none exists, ``nan`` when unstable).

    ``k_low, k_high`` gain factors and ``w_low, w_high`` their frequencies (rad/s);
    ``pm_deg`` at ``w_gc``; ``delay_s`` (``delay_samples`` in discrete time) at ``w_dm``;
    ``disk_alpha`` at ``w_disk`` with the gain range ``disk_gain`` and phase ``disk_phase_deg``;
    ``checks`` name -> passed; ``control``: python-control's numbers."""

    variant: str
    dt: float | None
    delay: int
    stable: bool
    k_low: float
    k_high: float
    w_low: float
    w_high: float
    pm_deg: float
    w_gc: float
    delay_s: float
    delay_samples: float
    w_dm: float
    disk_alpha: float
    disk_gain: tuple[float, float]
    disk_phase_deg: float
    w_disk: float
    checks: dict[str, bool] = field(default_factory=dict)
    control: dict[str, Any] = field(default_factory=dict)

    @property
    def gm_db(self) -> tuple[float, float]:
        """The gain margins in dB, ``20 log10 k``."""
        return tuple(20 * math.log10(k) if k > 0 else -math.inf
                     for k in (self.k_low, self.k_high))

    def to_dict(self) -> dict[str, Any]:
        """Plain values (lists for tuples)."""
        d = asdict(self)
        d["disk_gain"] = list(self.disk_gain)
        d["gm_db"] = list(self.gm_db)
        return d


def is_stable(loop: Loop, k: complex = 1.0) -> bool:
    """Whether ``A + k B C`` is stable (``k`` may be complex: a phase perturbation)."""
    return boundary_distance(loop.closed(k), loop.dt) < 0


def frequency_grid(loop: Loop, n: int = GRID_POINTS) -> np.ndarray:
    """Log-spaced frequencies (rad/s): six decades around the loop's eigenvalues
    (continuous), or up to the Nyquist frequency ``pi / T`` (discrete)."""
    if loop.dt is not None:
        top = math.pi / loop.dt
        return np.logspace(math.log10(top) - 6, math.log10(top), n)
    mags = np.abs(np.concatenate([np.linalg.eigvals(loop.A),
                                  np.linalg.eigvals(loop.closed(1.0))]))
    mags = mags[mags > 1e-9]
    lo, hi = (mags.min(), mags.max()) if mags.size else (1.0, 1.0)
    return np.logspace(math.log10(lo) - 3, math.log10(hi) + 3, n)


def _roots(fun, w: np.ndarray, vals: np.ndarray) -> list[float]:
    """Refined sign changes of ``fun`` between grid points (brentq)."""
    out = []
    for i in np.flatnonzero(np.sign(vals[:-1]) * np.sign(vals[1:]) < 0):
        out.append(scipy.optimize.brentq(fun, w[i], w[i + 1], xtol=1e-14, rtol=1e-14))
    return out


def _gain_margins(loop: Loop, w: np.ndarray, Lw: np.ndarray) -> tuple[float, ...]:
    """``(k_low, k_high, w_low, w_high)``: candidates ``k = -1/L`` at real negative ``L``,
    the interval around 1 decided by eigenvalues between candidates."""
    cands: list[tuple[float, float]] = [(0.0, 0.0)]
    for wc in _roots(lambda x: loop.response([x])[0].imag, w, Lw.imag):
        L = loop.response([wc])[0]
        if L.real < 0:
            cands.append((-1.0 / L.real, wc))
    for wc in ([math.pi / loop.dt] if loop.dt else []):   # z = -1: L real
        L = loop.response([wc])[0]
        if L.real < 0:
            cands.append((-1.0 / L.real, wc))
    # z = 1 (s = 0): det(A + kBC - I) is affine in k (rank-one update)
    shift = 1.0 if loop.dt else 0.0
    d0 = np.linalg.det(loop.A - shift * np.eye(len(loop.A)))
    d1 = np.linalg.det(loop.closed(1.0) - shift * np.eye(len(loop.A))) - d0
    if d1 != 0 and -d0 / d1 > 0:
        cands.append((-d0 / d1, 0.0))
    ks = sorted(cands)
    lows = [c for c in ks if c[0] < 1.0]
    highs = [c for c in ks if c[0] > 1.0] + [(math.inf, math.nan)]
    lo_i, hi_i = len(lows) - 1, 0
    while lo_i > 0 and is_stable(loop, 0.5 * (lows[lo_i][0] + lows[lo_i - 1][0])):
        lo_i -= 1
    while highs[hi_i][0] < math.inf and is_stable(loop, _beyond(highs, hi_i)):
        hi_i += 1
    return lows[lo_i][0], highs[hi_i][0], lows[lo_i][1], highs[hi_i][1]


def _beyond(highs: list[tuple[float, float]], i: int) -> float:
    """A gain between candidate ``i`` and the next (or twice it past the last)."""
    nxt = highs[i + 1][0]
    return 0.5 * (highs[i][0] + nxt) if math.isfinite(nxt) else 2.0 * highs[i][0]


def _crossovers(loop: Loop, w: np.ndarray, Lw: np.ndarray) -> list[tuple[float, complex]]:
    """Gain crossovers ``|L| = 1``: (frequency, L)."""
    fun = lambda x: math.log(abs(loop.response([x])[0]))  # noqa: E731
    return [(wc, loop.response([wc])[0]) for wc in _roots(fun, w, np.log(np.abs(Lw)))]


def _phase_delay(loop: Loop, w, Lw) -> tuple[float, float, float, float]:
    """``(pm_deg, w_gc, delay_s, w_dm)``: the smallest phase margin and delay margin."""
    cross = _crossovers(loop, w, Lw)
    if not cross:
        return math.inf, math.nan, math.inf, math.nan
    pms = [((math.degrees(np.angle(L)) + 360.0) % 360.0) - 180.0 for _, L in cross]
    pms = [pm + 360.0 if pm <= -180.0 else pm for pm in pms]
    i = int(np.argmin(np.abs(pms)))
    lags = [(np.angle(L) + math.pi) % (2 * math.pi) for _, L in cross]
    taus = [lag / wc for lag, (wc, _) in zip(lags, cross, strict=True)]
    j = int(np.argmin(taus))
    return pms[i], cross[i][0], taus[j], cross[j][0]


def _disk(loop: Loop, w: np.ndarray, Lw: np.ndarray) -> tuple[float, float]:
    """``(alpha, w_disk)``: ``min 2 |1 + L| / |1 - L|`` over the grid, refined."""
    alpha = 2.0 * np.abs(1.0 + Lw) / np.abs(1.0 - Lw)
    i = int(np.argmin(alpha))
    lo, hi = w[max(i - 1, 0)], w[min(i + 1, len(w) - 1)]
    fun = lambda x: float(2 * abs(1 + loop.response([x])[0]) / abs(1 - loop.response([x])[0]))  # noqa: E731
    res = scipy.optimize.minimize_scalar(fun, bounds=(lo, hi), method="bounded",
                                         options={"xatol": 1e-12 * hi})
    best = (float(res.fun), float(res.x)) if res.fun < alpha[i] else (float(alpha[i]),
                                                                         float(w[i]))
    shift = 1.0 if loop.dt else 0.0          # s = 0 / z = 1, off the grid
    if np.linalg.cond(loop.A - shift * np.eye(len(loop.A))) < 1e12:
        L0 = loop.response([0.0])[0].real
        a0 = 2.0 * abs(1.0 + L0) / abs(1.0 - L0) if L0 != 1.0 else math.inf
        best = min(best, (a0, 0.0))
    return best


def _disk_ranges(alpha: float) -> tuple[tuple[float, float], float]:
    """The gains and phase (deg) the symmetric disk of size ``alpha`` guarantees."""
    lo = (1 - alpha / 2) / (1 + alpha / 2) if alpha < 2 else 0.0
    hi = (1 + alpha / 2) / (1 - alpha / 2) if alpha < 2 else math.inf
    return (max(lo, 0.0), hi), math.degrees(2 * math.atan(alpha / 2))


def margins(loop: Loop, *, n: int = GRID_POINTS) -> Margins:
    """All margins of ``loop`` (see the module docstring), each checked a second way.

    Parameters
    ----------
    loop
        The loop broken at the plant input (:func:`~.loop.continuous_loop`,
        :func:`~.loop.discrete_loop`).
    n
        Grid frequencies (crossings are refined by root finding).

    Returns
    -------
    Margins
        ``stable`` False (nominal closed loop unstable): every margin ``nan``.
    """
    nan = math.nan
    if not is_stable(loop):
        return Margins(loop.variant, loop.dt, loop.delay, False, nan, nan, nan, nan, nan,
                       nan, nan, nan, nan, nan, (nan, nan), nan, nan)
    w = frequency_grid(loop, n)
    Lw = loop.response(w)
    k_low, k_high, w_low, w_high = _gain_margins(loop, w, Lw)
    pm, w_gc, tau, w_dm = _phase_delay(loop, w, Lw)
    alpha, w_disk = _disk(loop, w, Lw)
    gains, phase = _disk_ranges(alpha)
    samples = tau / loop.dt if loop.dt else nan
    m = Margins(loop.variant, loop.dt, loop.delay, True, k_low, k_high, w_low, w_high, pm,
                w_gc, tau, samples, w_dm, alpha, gains, phase, w_disk)
    from pendulab.robustness.margins_checks import check_margins, control_margins

    m.checks.update(check_margins(loop, m))
    m.control.update(control_margins(loop, w))
    return m
