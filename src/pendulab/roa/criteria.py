"""The paper's region-of-attraction success test (section 4, "Region of Attraction"), as
a reducer of :func:`pendulab.batch.rollout`.

A run of ``N = duration / h`` plant steps from ``z_0`` succeeds when

.. math::

    |x_k| \\le x_{lim} \\quad (k = 0, \\dots, N) \\qquad\\text{and}\\qquad
    |\\alpha_k| < \\alpha_{lim} \\quad (k = N - W, \\dots, N),

with ``x_lim = 0.2`` m (the track: "at no time ... more than 0.2 m away", the initial
state included), ``alpha_lim = 0.05`` rad and ``W = final_window / h`` the plant steps of
the final second. ``alpha`` is not wrapped: the paper's controllers are not periodic in
``alpha``; a swing-up is (it may bring the pendulum up a turn away), and with
``wrap_angle`` the final test reads ``alpha`` wrapped to ``[-pi, pi)``. A diverged (NaN)
trajectory fails both tests (every comparison with NaN is false).

>>> crit = ROACriteria.for_duration(3.0, 0.01)
>>> crit.n_plant_steps, crit.window_steps, crit.window_start
(300, 100, 200)
>>> ROACriteria(300, 100, x_limit=0)
Traceback (most recent call last):
...
pendulab.errors.PendulabError: ROACriteria: x_limit = 0 is out of range: allowed (0, inf) m
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax.numpy as jnp
import numpy as np

from pendulab._internal.validate import check_integer, check_positive, out_of_range
from pendulab.batch import rollout
from pendulab.integrators import State
from pendulab.models import Model, wrap_angle
from pendulab.params import Params
from pendulab.simulation import DEFAULT_H, positive_seconds, whole_steps

__all__ = ["ROACriteria", "roa_labels"]


@dataclass(frozen=True)
class ROACriteria:
    """The success test of the module docstring, as a :class:`~pendulab.batch.Reducer`.

    Parameters
    ----------
    n_plant_steps : int
        ``N``, the plant steps of the run; :func:`~pendulab.batch.rollout` checks that it
        matches ``n_steps * substeps``.
    window_steps : int
        ``W``, the plant steps of the final window (``W <= N``).
    x_limit, alpha_limit : float
        ``x_lim`` [m] and ``alpha_lim`` [rad], both ``> 0``.
    wrap_angle : bool
        Test ``alpha`` wrapped to ``[-pi, pi)`` (a swing-up: upright is any whole turn).

    Notes
    -----
    Build it from seconds with :meth:`for_duration`. ``finalize`` returns
    ``{"success", "cart_ok", "angle_ok"}``, boolean arrays of n.
    """

    n_plant_steps: int
    window_steps: int
    x_limit: float = 0.2
    alpha_limit: float = 0.05
    wrap_angle: bool = False

    def __post_init__(self) -> None:
        for name in ("n_plant_steps", "window_steps"):
            check_integer("ROACriteria", name, getattr(self, name), low=0)
        if self.window_steps > self.n_plant_steps:
            raise out_of_range("ROACriteria", "window_steps", self.window_steps,
                               f"an integer in [0, {self.n_plant_steps}] (at most the run)")
        check_positive("ROACriteria", "x_limit", self.x_limit, "m")
        check_positive("ROACriteria", "alpha_limit", self.alpha_limit, "rad")

    @classmethod
    def for_duration(cls, duration: float = 40.0, h: float = DEFAULT_H, *,
                     final_window: float = 1.0, x_limit: float = 0.2,
                     alpha_limit: float = 0.05, wrap_angle: bool = False) -> ROACriteria:
        """Criteria for a run of ``duration`` seconds with plant step ``h``:
        ``N = duration / h`` and ``W = final_window / h``, both whole."""
        where = "ROACriteria.for_duration"
        n = whole_steps(where, "duration", positive_seconds(where, "duration", duration),
                        positive_seconds(where, "h", h))
        w = whole_steps(where, "final_window",
                        positive_seconds(where, "final_window", final_window), h)
        return cls(n_plant_steps=n, window_steps=w, x_limit=float(x_limit),
                   alpha_limit=float(alpha_limit), wrap_angle=bool(wrap_angle))

    def _angle(self, alpha: Any) -> Any:
        return wrap_angle(alpha) if self.wrap_angle else alpha

    @property
    def window_start(self) -> int:
        """First plant step (0 = initial state) inside the final window, ``N - W``."""
        return self.n_plant_steps - self.window_steps

    def init(self, z0: State) -> tuple[Any, Any]:
        """The tests at ``k = 0``: the cart always, the angle when ``W = N``."""
        cart_ok = jnp.abs(z0[0]) <= self.x_limit
        angle_ok = jnp.abs(self._angle(z0[2])) < self.alpha_limit
        if self.window_start > 0:
            angle_ok = jnp.ones_like(angle_ok)
        return cart_ok, angle_ok

    def update(self, carry: tuple[Any, Any], step: Any, z: State, V: Any) -> tuple[Any, Any]:
        """The tests after plant step ``step`` (the angle only inside the final window)."""
        cart_ok, angle_ok = carry
        cart_ok = cart_ok & (jnp.abs(z[0]) <= self.x_limit)
        upright = jnp.abs(self._angle(z[2])) < self.alpha_limit
        angle_ok = angle_ok & (upright | (step < self.window_start))
        return cart_ok, angle_ok

    def finalize(self, carry: tuple[Any, Any]) -> dict[str, Any]:
        """``{"success": cart_ok & angle_ok, "cart_ok", "angle_ok"}``."""
        cart_ok, angle_ok = carry
        return {"success": cart_ok & angle_ok, "cart_ok": cart_ok, "angle_ok": angle_ok}


def roa_labels(model: str | Model, controller: Any, z0: Any, params: Params | None = None,
               *, duration: float = 40.0, h: float = DEFAULT_H, substeps: int = 1,
               final_window: float = 1.0, x_limit: float = 0.2, alpha_limit: float = 0.05,
               dtype: Any = jnp.float32, wrap_angle: bool = False,
               **kwargs: Any) -> np.ndarray:
    """Region-of-attraction labels (paper, section 4): True where the loop succeeds.

    Parameters
    ----------
    model, controller, z0, params
        As in :func:`pendulab.batch.rollout` (``z0``: (N, 4) initial states).
    duration, h, substeps
        ``duration`` seconds, plant step ``h``, control period ``substeps * h`` (the
        duration a whole number of control periods).
    final_window, x_limit, alpha_limit, wrap_angle
        The criteria of :class:`ROACriteria` (``wrap_angle`` for a swing-up).
    dtype
        float32 by default: the tests show it gives the same labels as float64.
    **kwargs
        Passed to :func:`pendulab.batch.rollout` (``integrator``, ``voltage_limit``,
        ``chunk_size``, ``devices``, ...).

    Returns
    -------
    numpy.ndarray
        Boolean (N,): ``|x_k| <= x_limit`` for all ``k`` and ``|alpha_k| < alpha_limit``
        for all ``k >= N - W``.
    """
    crit = ROACriteria.for_duration(duration, h, final_window=final_window, x_limit=x_limit,
                                    alpha_limit=alpha_limit, wrap_angle=wrap_angle)
    n_periods = crit.n_plant_steps // check_integer("roa_labels", "substeps", substeps, low=1)
    if n_periods * substeps != crit.n_plant_steps:
        raise out_of_range("roa_labels", "duration", duration,
                           f"a multiple of the control period ({substeps * h:g} s)")
    res = rollout(model, controller, z0, n_periods, params, h=h, substeps=substeps,
                  dtype=dtype, reducer=crit, **kwargs)
    return res.reduced["success"]
