"""``--format numpy``: ``NAME.npz`` (the arrays) and ``NAME.py``, a standalone evaluator
that needs only NumPy: the rig's PC may have neither pendulab nor JAX."""

from __future__ import annotations

import numpy as np

from pendulab._internal.io import npz_bytes as _npz_bytes
from pendulab.controllers import Policy
from pendulab.export.common import (
    DEFAULT_NAME,
    check_exportable,
    check_name,
    float_arrays,
    formula,
    layer_summary,
)
from pendulab.models import STATE_NAMES

__all__ = ["NUMPY_EVALUATOR", "npz_bytes", "numpy_arrays", "numpy_evaluator"]


def numpy_arrays(policy: Policy) -> dict[str, np.ndarray]:
    """The ``.npz`` contents: ``weight_k``, ``bias_k``, ``activations``, scale, limit.

    Plain arrays (strings as fixed-width unicode) so ``np.load`` needs no pickle.

    Parameters
    ----------
    policy : Policy
        One controller (see :func:`~pendulab.export.common.check_exportable`).

    Returns
    -------
    dict of str to numpy.ndarray
        ``weight_k`` (out, in) and ``bias_k`` (out,) for ``k = 0 .. m-1``,
        ``activations``, ``output_scale`` ``s``, ``voltage_limit`` ``V_lim``,
        ``state_order``, ``features`` and ``formula``: ``V = clip(s * h_m, -V_lim,
        V_lim)`` with ``h_k = a_k(W_k h_{k-1} + b_k)``, ``h_0 = z`` (``features =
        "sincos"``: ``h_0 = (x, x_dot, sin alpha, cos alpha, alpha_dot)``).

    Examples
    --------
    >>> from pendulab.controllers import linear
    >>> data = numpy_arrays(linear([-7.0, -9.0, -40.0, -5.0]))
    >>> data["weight_0"].shape, str(data["formula"])
    ((1, 4), 'V = clip(b_m + W_m z, -10, 10)')
    """
    check_exportable(policy, "numpy", ("state", "sincos"))
    data: dict[str, np.ndarray] = {}
    for k, (W, b, _a) in enumerate(float_arrays(policy)):
        data[f"weight_{k}"] = W
        data[f"bias_{k}"] = b
    data["activations"] = np.array(policy.activations, dtype=str)
    data["output_scale"] = np.array(policy.output_scale)
    data["voltage_limit"] = np.array(policy.voltage_limit)
    data["state_order"] = np.array(STATE_NAMES, dtype=str)
    data["features"] = np.array(policy.features)
    data["formula"] = np.array(formula(policy))
    return data


def npz_bytes(policy: Policy) -> bytes:
    """The ``NAME.npz`` file's bytes (:func:`numpy_arrays`, saved uncompressed)."""
    return _npz_bytes(**numpy_arrays(policy))


NUMPY_EVALUATOR = '''\
"""Standalone evaluator of a pendulab policy exported with --format numpy. Needs only NumPy.

    {formula}

    layers {layers}

Usage, on any computer with NumPy (no pendulab, no JAX):

    from {name} import load
    policy = load()                      # reads {name}.npz next to this file
    V = policy([x, x_dot, alpha, alpha_dot])        # volts, float
    V = policy(Z)                        # Z of shape (N, 4) -> V of shape (N,)

or from a shell: python {name}.py x x_dot alpha alpha_dot
ReLU and the clip keep NaN (a NaN state gives a NaN voltage), as in pendulab.
"""

from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


class NpzPolicy:
    """V = clip(output_scale * net(z), -voltage_limit, voltage_limit)."""

    def __init__(self, path=HERE / "{name}.npz"):
        with np.load(path, allow_pickle=False) as data:
            self.activations = [str(a) for a in data["activations"]]
            self.weights = [data[f"weight_{{k}}"] for k in range(len(self.activations))]
            self.biases = [data[f"bias_{{k}}"] for k in range(len(self.activations))]
            self.output_scale = float(data["output_scale"])
            self.voltage_limit = float(data["voltage_limit"])
            # "sincos": the network reads (x, x_dot, sin alpha, cos alpha, alpha_dot)
            self.features = str(data["features"]) if "features" in data.files else "state"

    def __call__(self, z):
        z = np.asarray(z, dtype=np.float64)
        h = z
        if self.features == "sincos":
            h = np.stack([z[..., 0], z[..., 1], np.sin(z[..., 2]), np.cos(z[..., 2]),
                          z[..., 3]], axis=-1)
        for W, b, act in zip(self.weights, self.biases, self.activations):
            h = h @ W.T + b
            if act == "relu":
                h = np.where(h > 0, h, 0.0 * h)
        v = self.output_scale * h[..., 0]
        lim = self.voltage_limit
        v = np.where(v > lim, lim, np.where(v < -lim, -lim, v))
        return float(v) if z.ndim == 1 else v


def load(path=HERE / "{name}.npz"):
    return NpzPolicy(path)


if __name__ == "__main__":
    import sys

    print(repr(load()([float(a) for a in sys.argv[1:5]])))
'''


def numpy_evaluator(policy: Policy, name: str = DEFAULT_NAME) -> str:
    """The standalone ``NAME.py`` next to ``NAME.npz``: the rig's PC may lack JAX.

    It evaluates ``V = clip(s * h_m, -V_lim, V_lim)``, ``h_k = a_k(W_k h_{k-1} + b_k)``,
    ``h_0 = z`` with NumPy only, for one state or a batch of shape (N, 4).

    Parameters
    ----------
    policy : Policy
        The controller; its formula and layers go into the module docstring.
    name : str
        The module name; it loads ``NAME.npz`` from its own folder.

    Returns
    -------
    str
        The module's source (imports only ``numpy``, ``pathlib`` and ``sys``).
    """
    return NUMPY_EVALUATOR.format(formula=formula(policy), layers=layer_summary(policy),
                                  name=check_name(name))
