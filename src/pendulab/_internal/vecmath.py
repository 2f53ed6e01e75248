"""Vectorizable sin and cos, and an array namespace that uses them.

XLA:CPU calls scalar libm for ``sin``/``cos``, which in the batched closed-loop kernels
costs more than the whole controller network; these polynomials vectorize (measured in
``benchmarks/bench_batch.py``). Tested against libm to 1.5 ulp in float32 and float64.
The batched rollout (:mod:`pendulab.batch`) and the REINFORCE kernel
(:mod:`pendulab.train.reinforce`) pass :data:`vector_math` as the physics' ``xp``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import jax.numpy as jnp

__all__ = ["VectorMath", "sincos", "vector_math"]


# Cephes (S. Moshier) sin.c / sinf.c: minimax polynomials on [-pi/4, pi/4]; the pi/2 of
# the Cody-Waite reduction is split in three parts (Cephes' DP1..3 for pi/4, doubled:
# exact), so k * part is exact for the k that occur.
_PIO2_64 = (1.57079625129699707031, 7.54978941586159635335e-8, 5.39030285815811905290e-15)
_SIN_64 = (1.58962301576546568060e-10, -2.50507477628578072866e-8, 2.75573136213857245213e-6,
           -1.98412698295895385996e-4, 8.33333333332211858878e-3, -1.66666666666666307295e-1)
_COS_64 = (-1.13585365213876817300e-11, 2.08757008419747316778e-9,
           -2.75573141792967388112e-7, 2.48015872888517045348e-5,
           -1.38888888888730564116e-3, 4.16666666666665929218e-2)
_PIO2_32 = (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8)
_SIN_32 = (-1.9515295891e-4, 8.3321608736e-3, -1.6666654611e-1)
_COS_32 = (2.443315711809948e-5, -1.388731625493765e-3, 4.166664568298827e-2)


def _horner(coefs: Sequence[float], u: Any) -> Any:
    acc = coefs[0]
    for c in coefs[1:]:
        acc = acc * u + c
    return acc


def sincos(x: Any) -> tuple[Any, Any]:
    """(sin x, cos x) by plain arithmetic: reduce by pi/2, two polynomials, quadrant."""
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        return jnp.sin(x), jnp.cos(x)  # complex (complex step) or integer: the exact path
    single = x.dtype == jnp.float32
    pio2, sin_c, cos_c = (_PIO2_32, _SIN_32, _COS_32) if single else (
        _PIO2_64, _SIN_64, _COS_64)
    k = jnp.round(x * (2.0 / math.pi))
    r = ((x - k * pio2[0]) - k * pio2[1]) - k * pio2[2]
    rr = r * r
    s = r + r * rr * _horner(sin_c, rr)
    c = 1.0 - 0.5 * rr + rr * rr * _horner(cos_c, rr)
    q = k - 4.0 * jnp.floor(0.25 * k)  # quadrant 0..3
    odd = (q == 1.0) | (q == 3.0)
    sin_x = jnp.where(odd, c, s)
    cos_x = jnp.where(odd, s, c)
    sin_x = jnp.where(q >= 2.0, -sin_x, sin_x)
    cos_x = jnp.where((q == 1.0) | (q == 2.0), -cos_x, cos_x)
    return sin_x, cos_x


class VectorMath:
    """``jax.numpy`` with :func:`sin`/:func:`cos` replaced by vectorizable polynomials.

    Passed as the ``xp`` namespace of the core's model and integrator functions, so the
    physics code is the same; only how sin and cos are evaluated changes.
    """

    def __getattr__(self, name: str) -> Any:
        return getattr(jnp, name)

    @staticmethod
    def sin(x: Any) -> Any:
        return sincos(x)[0]

    @staticmethod
    def cos(x: Any) -> Any:
        return sincos(x)[1]

    def __repr__(self) -> str:
        return "pendulab._internal.vecmath.vector_math"


#: The array namespace the kernel uses with ``vector_trig=True``.
vector_math = VectorMath()
