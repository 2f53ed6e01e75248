"""Controllers for the rig: C, MATLAB/Simulink, ONNX, NumPy and PyTorch exports of a
policy file, and the import of the paper's PyTorch ``state_dict``.

The lab runs the controller outside Python: in a C real-time loop, in a Simulink MATLAB
Function block (QUARC), or through an inference runtime. Every exporter writes the *whole*
deployed controller of the paper's eq. ``eq:control_implemented``, including the output
scale ``s`` and the voltage clip ``V_lim``,

    V = clip(s * (b_m + W_m relu(b_2 + W_2 relu(b_1 + W_1 z))), -V_lim, V_lim)

(in general ``h_0 = z``, ``h_k = a_k(b_k + W_k h_{k-1})``, ``V = clip(s * h_m, -V_lim,
V_lim)`` with ``a_k`` ReLU or the identity), because a target that re-implements the
scale or the clip by hand is where a factor of 10 or a missing saturation slips in.
Weights are written so they parse back to the identical doubles (17 significant digits),
and each generated file says which formula it computes.

One module per format (``FORMATS``), and one for what they share:

- :mod:`~pendulab.export.c_code` (``c``): ``NAME.h`` + ``NAME.c``, C99, weights as
  ``static const`` arrays, one function ``double NAME(const double z[4])``, no allocation,
  no libm;
- :mod:`~pendulab.export.matlab` (``matlab``): ``NAME.m``, ``function V = NAME(z)
  %#codegen`` with fixed-size arrays only;
- :mod:`~pendulab.export.onnx_graph` (``onnx``): ``NAME.onnx`` built with the ``onnx``
  helper API (input ``z`` [N, 4], output ``V`` [N, 1]); needs the ``onnx`` extra;
- :mod:`~pendulab.export.numpy_files` (``numpy``): ``NAME.npz`` (weights, biases,
  activations, scale, limit) and ``NAME.py``, a standalone evaluator that needs only NumPy;
- :mod:`~pendulab.export.torch_io` (``torch``): ``NAME.pt``, the ``state_dict`` of an
  ``nn.Sequential`` of ``Linear``/``ReLU`` modules (needs the ``torch`` extra), and
  :func:`import_torch`, the other way: the paper trained with PyTorch a 4-36-10-2 MLP
  whose output 0 is the mean and output 1 the standard deviation of the action; the
  deployed controller keeps the mean row only;
- :mod:`~pendulab.export.common`: the checks, the formula, the layer summary, the writes;
  :mod:`~pendulab.export.write`: :func:`export_policy` and :func:`export_file`.

Every bad input raises :class:`~pendulab.errors.PendulabError`. Documentation:
``docs/export.md``.

>>> from pendulab.controllers import linear
>>> formula(linear([-7.0, -9.0, -40.0, -5.0]))
'V = clip(b_m + W_m z, -10, 10)'
"""

from pendulab.export.c_code import c_source
from pendulab.export.common import check_exportable, formula, layer_summary
from pendulab.export.matlab import matlab_source
from pendulab.export.numpy_files import numpy_arrays, numpy_evaluator
from pendulab.export.onnx_graph import ONNX_DTYPES, onnx_model
from pendulab.export.torch_io import (
    import_torch,
    load_state_dict,
    policy_from_state_dict,
    torch_sequential,
    torch_state_dict,
)
from pendulab.export.write import FORMATS, ExportReport, export_file, export_policy, parse_formats

__all__ = [
    "FORMATS", "ONNX_DTYPES", "ExportReport", "c_source", "check_exportable", "export_file",
    "export_policy", "formula", "import_torch", "layer_summary", "load_state_dict",
    "matlab_source", "numpy_arrays", "numpy_evaluator", "onnx_model", "parse_formats",
    "policy_from_state_dict", "torch_sequential", "torch_state_dict",
]
