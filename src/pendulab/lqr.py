"""LQR baseline on a model's linearization at the upright equilibrium.

``K = lqr(A, B, Q, R)`` minimises ``int z'Qz + R V^2 dt`` for ``z' = A z + B V`` with
``V = -K z`` (python-control's convention), through SciPy's continuous algebraic Riccati
solver. :func:`design` linearizes a pendulab model first and returns a :class:`Policy`;
:func:`coulomb_compensated` adds the cart's Coulomb friction back in the voltage (what
``pendulab commission --compensation`` designs), and :func:`linear_part` takes it off again
for a linear analysis.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import scipy.linalg

from pendulab._internal.jsonfile import real_array
from pendulab._internal.validate import check_number, out_of_range
from pendulab.controllers import Policy, linear
from pendulab.errors import PendulabError
from pendulab.models import Model, get_model, linearize
from pendulab.params import Params

__all__ = ["DEFAULT_Q", "DEFAULT_R", "SPAN", "coulomb_compensated", "design", "linear_part",
           "lqr"]

#: Quanser-style weights in pendulab's state order (x, x_dot, alpha, alpha_dot).
DEFAULT_Q: tuple[float, float, float, float] = (35.0, 0.1, 350.0, 0.1)
DEFAULT_R: float = 0.02


def lqr(A: Any, B: Any, Q: Any, R: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous-time LQR: returns (K, S, E), gain, Riccati solution, closed-loop poles.

    ``K = R^-1 B' S`` with ``S`` the stabilising solution of
    ``A'S + SA - S B R^-1 B' S + Q = 0``; ``E`` the eigenvalues of ``A - B K``.
    """
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    n = A.shape[0]
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        # e.g. a parameter file with l_p = 1e300: the linearization overflows
        raise out_of_range("lqr", "A, B", "not finite", "finite matrices (check the "
                           "parameters the model was linearized with)")
    Q = np.diag(np.asarray(Q, dtype=float)) if np.ndim(Q) == 1 else np.asarray(Q, float)
    R = np.atleast_2d(np.asarray(R, dtype=float))
    if Q.shape != (n, n):
        raise out_of_range("lqr", "Q.shape", Q.shape, f"({n},) weights or ({n}, {n})")
    # finiteness first: NaN passes an eigenvalue test (every comparison with NaN is False)
    if R.shape != (B.shape[1], B.shape[1]) or not np.all(np.isfinite(R)) or np.any(
            np.linalg.eigvalsh(R) <= 0):
        raise out_of_range("lqr", "R", R.tolist(),
                           f"a finite positive definite {B.shape[1]}x{B.shape[1]} matrix")
    if not np.all(np.isfinite(Q)) or np.any(np.linalg.eigvalsh((Q + Q.T) / 2) < 0):
        raise out_of_range("lqr", "Q", Q.tolist(), "finite and positive semi-definite")
    try:
        S = scipy.linalg.solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as err:
        raise PendulabError(f"lqr: no stabilising Riccati solution for this linearization and "
                            f"these Q, R "
                            f"({' '.join(str(err).split())})") from None
    K = np.linalg.solve(R, B.T @ S)
    E = np.linalg.eigvals(A - B @ K)
    if not (np.all(np.isfinite(K)) and np.all(E.real < 0)):
        raise PendulabError("lqr: the design is not finite and stabilising; scale Q and R "
                            "to moderate values")
    return K, S, E


def design(model: str | Model = "lab", params: Params | None = None,
           Q: Any = DEFAULT_Q, R: Any = DEFAULT_R, *, voltage_limit: float = 10.0) -> Policy:
    """LQR policy ``V = -K z`` for ``model`` linearized at the upright equilibrium.

    Parameters
    ----------
    model : str or Model
        Linearized at ``z = 0, V = 0`` with :func:`~pendulab.models.linearize`.
    params : Params, optional
        Default: the paper's table.
    Q : 4 weights or a 4x4 matrix
        State weights in the order ``x, x_dot, alpha, alpha_dot``.
    R : float
        Voltage weight (> 0).
    voltage_limit : float
        The policy's saturation (V).

    Returns
    -------
    Policy
        One linear layer ``-K``; ``metadata`` holds ``K``, ``Q``, ``R`` and the
        closed-loop poles.

    Examples
    --------
    >>> policy = design("lab")
    >>> [round(k, 2) for k in policy.metadata["K"]]
    [-41.83, -47.93, 190.44, 28.49]
    """
    f = get_model(model)
    A, B = linearize(f, 0.0, 0.0, params)
    K, _, E = lqr(np.asarray(A), np.asarray(B), Q, R)
    meta = {"kind": "lqr", "model": f.name, "Q": np.asarray(Q, float).tolist(),
            "R": np.asarray(R, float).tolist(), "K": K.ravel().tolist(),
            "closed_loop_poles": [str(complex(e)) for e in E]}
    return linear(K, voltage_limit=voltage_limit, metadata=meta)


#: The hidden units' offset (V) in :func:`coulomb_compensated`: a linear term passes a
#: ReLU pair exactly while ``|K z| < SPAN`` and saturates the output beyond it, so the
#: policy equals its formula at every state (and has no kink at the origin).
SPAN = 100.0


def coulomb_compensated(K: Any, volts: float, velocity: float, *,
                        voltage_limit: float = 10.0,
                        metadata: Mapping[str, Any] | None = None) -> Policy:
    r"""Linear state feedback plus a Coulomb-friction compensation, as one ReLU network:

    .. math:: V = \operatorname{clip}\big(-K z + V_c \operatorname{clip}(\dot x / v_0,
              -1, 1),\ \pm V_{lim}\big)

    ``volts`` :math:`V_c` (>= 0) is the voltage whose motor force equals the cart's
    Coulomb friction (:func:`pendulab.models.force_voltage` of the fitted ``F_c``), and
    ``velocity`` :math:`v_0` (m/s) the speed from which it is compensated in full: the
    motor pushes with the cart's motion as the friction pushes against it. Hidden units
    ``relu(-K z + S)``, ``relu(K z + S)`` (``S`` = :data:`SPAN`), ``relu(x_dot / v_0 + 1)``
    and ``relu(x_dot / v_0 - 1)``; the output is half the first pair's difference plus
    :math:`V_c` times the second pair's difference, less :math:`V_c`. A Policy, so every
    loop, file and export runs it; ``metadata`` keeps ``K`` and the compensation
    (:func:`linear_part`)."""
    K = real_array("coulomb_compensated", "K", K).reshape(-1)
    if K.shape != (4,):
        raise out_of_range("coulomb_compensated", "K shape", K.shape, "(4,) or (1, 4)")
    volts = check_number("coulomb_compensated", "volts", volts, low=0.0, high=SPAN / 10,
                         unit="V")
    velocity = check_number("coulomb_compensated", "velocity", velocity, low=0.0,
                            high=10.0, low_open=True, unit="m/s")
    e = np.array([0.0, 1.0 / velocity, 0.0, 0.0])
    W1 = np.stack([-K, K, e, e])
    b1 = np.array([SPAN, SPAN, 1.0, -1.0])
    W2 = np.array([[0.5, -0.5, volts, -volts]])
    return Policy([W1, W2], [b1, np.array([-volts])], ["relu", "none"], output_scale=1.0,
                  voltage_limit=voltage_limit,
                  metadata={**(metadata or {}), "kind": "coulomb_compensated",
                            "K": K.tolist(),
                            "compensation": {"volts": volts, "velocity": velocity}})


def linear_part(policy: Policy) -> Policy:
    """The linear state feedback of a :func:`coulomb_compensated` policy (``policy`` itself
    otherwise): what a linear loop analysis (margins) should see, as the compensation
    cancels a friction that the linear plant does not have."""
    meta = policy.metadata
    if meta.get("kind") != "coulomb_compensated":
        return policy
    return linear(np.asarray(meta["K"], dtype=float), voltage_limit=policy.voltage_limit,
                  metadata={k: v for k, v in meta.items()
                            if k not in ("kind", "compensation")})
