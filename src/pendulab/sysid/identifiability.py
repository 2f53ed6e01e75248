r"""Which parameters the data pin down: the sensitivity matrix, its singular values, the
ties between parameters, and the set that is fitted.

The sensitivity matrix ``J`` holds the derivatives of the weighted residuals with
respect to ``phi = log(p / p0)``. Each segment's initial state is fitted too, so what the
data say about the parameters is what is left of ``J_phi`` after the initial states have
done what they can: per segment, the part of ``J_phi`` outside the span of the segment's
``J_z`` (the Schur complement, computed as a projection so that no precision is lost
squaring ``J``):

.. math::
    \tilde J_s = (I - Q_s Q_s^\top) J_{\phi,s},\qquad J_{z,s} = Q_s R_s .

``\tilde J^\top \tilde J`` is the Fisher information of the parameters. With its columns
scaled to unit length, its singular values say how far from collinear the parameters'
effects are: a structural tie (the model contains ``K_t`` and ``R_m`` only as
``K_t / R_m``) gives a singular value at rounding level, a weak experiment a small one.

Two parameters are *tied* when their two columns alone are collinear: the effect of
``d log p_i`` is ``kappa`` times that of ``d log p_j``, so the data see only
``log p_j + kappa log p_i``, the combination ``p_j p_i^kappa`` (``kappa = -1``: a ratio).
The fitted set is chosen greedily in a preference order (the user's ``--fit`` order, or
:data:`PREFERENCE`): a parameter joins if the columns stay independent; one that does not
is fixed, and each fitted parameter it is tied to is reported as the combination it
really estimates (:func:`select`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["PREFERENCE", "RTOL", "Identifiability", "Selection", "analyse", "combination",
           "reduced_sensitivity", "select"]

#: The order in which ``--fit all`` admits parameters: the least certain first (the paper
#: estimated the dampings numerically; motor data-sheet values next; what a ruler, a
#: scale or the local gravity gives last).
PREFERENCE = ("B_c", "B_p", "J_m", "K_m", "R_m", "K_t", "K_g", "r_mp", "l_p", "m_p", "m_c",
              "g")
#: Relative singular value (of the column-scaled sensitivity) below which columns count
#: as dependent. Structural ties sit at 1e-9 and below; 1e-6 leaves weakly excited but
#: separable parameters in (their intervals then show how weakly).
RTOL = 1e-6


def reduced_sensitivity(j_phi: np.ndarray, j_z: np.ndarray) -> np.ndarray:
    """The parameters' sensitivity with each segment's initial state projected out:
    ``(S L 2, P)`` from ``J_phi`` (S, L, 2, P) and ``J_z`` (S, L, 2, 4)."""
    S, L, _, P = j_phi.shape
    a = j_phi.reshape(S, L * 2, P)
    q, _ = np.linalg.qr(j_z.reshape(S, L * 2, 4))
    return (a - q @ (np.swapaxes(q, 1, 2) @ a)).reshape(S * L * 2, P)


def _scaled_singular_values(cols: np.ndarray) -> np.ndarray:
    norms = np.linalg.norm(cols, axis=0)
    unit = cols / np.where(norms > 0, norms, 1.0)
    return np.linalg.svd(unit, compute_uv=False)


@dataclass(frozen=True)
class Identifiability:
    """The analysis of candidate parameters ``names``.

    ``singular_values``: of the column-scaled sensitivity, largest first, relative to the
    largest. ``rank``: how many exceed :data:`RTOL`. ``null_space``: (P, P - rank) unit
    vectors in ``log p`` that the data cannot see. ``ties``: ``(p_i, p_j, kappa)`` pairs
    whose effects are collinear (the data see ``p_j p_i^kappa``). ``alone``: each
    parameter's relative standard error if it alone were fitted (``1 / |J_i|``)."""

    names: tuple[str, ...]
    singular_values: tuple[float, ...]
    rank: int
    null_space: tuple[tuple[float, ...], ...]
    ties: tuple[tuple[str, str, float], ...]
    alone: tuple[float, ...]


def analyse(reduced: np.ndarray, names: Sequence[str], rtol: float = RTOL) -> Identifiability:
    """Rank, singular values, null space and pairwise ties of ``reduced`` (N, P)."""
    names = tuple(names)
    norms = np.linalg.norm(reduced, axis=0)
    unit = reduced / np.where(norms > 0, norms, 1.0)
    _, s, vt = np.linalg.svd(unit, full_matrices=False)
    rel = s / s[0] if s[0] > 0 else s
    rank = int(np.sum(rel > rtol))
    # back to log p: the unit columns are J_i / |J_i|, so a null vector u of the scaled
    # matrix is u_i / |J_i| in log p
    null = []
    for u in vt[rank:]:
        v = u / np.where(norms > 0, norms, 1.0)
        v = v / np.linalg.norm(v)
        null.append(tuple(float(c) for c in (v if v[np.argmax(np.abs(v))] > 0 else -v)))
    ties = []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            sv = _scaled_singular_values(reduced[:, [i, j]])
            if sv[-1] <= rtol * sv[0]:
                kappa = float(reduced[:, i] @ reduced[:, j] / (reduced[:, j] @ reduced[:, j]))
                ties.append((names[j], names[i], 1.0 / kappa) if abs(kappa) > 1 else
                            (names[i], names[j], kappa))
    alone = tuple(float(1.0 / n) if n > 0 else float("inf") for n in norms)
    return Identifiability(names, tuple(float(v) for v in rel), rank, tuple(null),
                           tuple(ties), alone)


@dataclass(frozen=True)
class Selection:
    """The fitted parameters and, for each parameter left fixed because the data cannot
    separate it, how its effect splits over the fitted ones: ``absorbed[fixed][fitted] =
    kappa`` (a change ``d log p_fixed`` looks like ``kappa d log p_fitted``)."""

    fitted: tuple[str, ...]
    absorbed: dict[str, dict[str, float]]
    unseen: tuple[str, ...]  # candidates the data do not see at all (zero sensitivity)


def select(reduced: np.ndarray, names: Sequence[str], rtol: float = RTOL) -> Selection:
    """Admit ``names`` (in order) while their scaled columns stay independent."""
    names = list(names)
    norms = np.linalg.norm(reduced, axis=0)
    scale = norms.max() if norms.size else 0.0
    chosen: list[int] = []
    absorbed: dict[str, dict[str, float]] = {}
    unseen = []
    for i, name in enumerate(names):
        if not norms[i] > rtol * scale:
            unseen.append(name)
            continue
        sv = _scaled_singular_values(reduced[:, [*chosen, i]])
        if sv[-1] > rtol * sv[0]:
            chosen.append(i)
            continue
        kappa, *_ = np.linalg.lstsq(reduced[:, chosen], reduced[:, i], rcond=None)
        absorbed[name] = {names[c]: float(k) for c, k in zip(chosen, kappa, strict=True)
                          if abs(k) > 1e-3}
    return Selection(tuple(names[c] for c in chosen), absorbed, tuple(unseen))


def _power(name: str, e: float) -> str:
    r = round(e)
    exact = abs(e - r) < 1e-3
    if exact and r == 1:
        return name
    return f"{name}^{r:d}" if exact else f"{name}^{e:.3g}"


def combination(fitted: str, sel: Selection) -> tuple[str, dict[str, float], bool]:
    """What the fitted ``p_f`` estimates: ``p_f prod_u p_u^kappa_u`` over the fixed ``u``
    that it absorbs; ``(text, exponents, exact)``, exact when every exponent is a whole
    number (a structural monomial tie such as ``R_m / K_t``). Otherwise the tie is local
    and linearised (``B_c`` absorbing the back-EMF's ``K_m``), and the text names what the
    estimate is conditional on: ``B_c given K_m, K_g, ...``."""
    exps = {u: k[fitted] for u, k in sel.absorbed.items() if fitted in k}
    if not exps:
        return fitted, {}, True
    exact = all(abs(e - round(e)) < 1e-3 for e in exps.values())
    if not exact:  # a local tie (the exponents are in fit.json): say what it leans on
        return f"{fitted} given {', '.join(exps)}", exps, False
    num = [_power(fitted, 1.0)] + [_power(u, e) for u, e in exps.items() if e > 0]
    den = [_power(u, -e) for u, e in exps.items() if e < 0]
    text = " ".join(num) + (" / " + " ".join(den) if den else "")
    return text, exps, exact
