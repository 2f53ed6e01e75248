"""``--format onnx``: ``NAME.onnx``, input ``z`` [N, 4] -> output ``V`` [N, 1].

Named ``onnx_graph`` rather than ``onnx`` so that ``import onnx`` always finds the package.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pendulab._internal.validate import check_choice
from pendulab.controllers import Policy
from pendulab.export.common import (
    WHERE,
    check_exportable,
    float_arrays,
    formula,
    layer_labels,
    layer_summary,
    require,
)
from pendulab.models import STATE_NAMES

__all__ = ["ONNX_DTYPES", "ONNX_IR_VERSION", "ONNX_OPSET", "check_onnx_dtype", "onnx_model"]

ONNX_DTYPES = ("float64", "float32")
ONNX_OPSET = 17
ONNX_IR_VERSION = 8  # the IR of opset 17; newer IRs are refused by older runtimes


def check_onnx_dtype(dtype: str) -> str:
    """``float64`` or ``float32``."""
    return check_choice(WHERE, "--onnx-dtype", dtype, ONNX_DTYPES)


def _nodes(policy: Policy, np_dtype: type, helper: Any, numpy_helper: Any
           ) -> tuple[list[Any], list[Any]]:
    """``(initializers, nodes)``: ``Gemm`` (+ ``Relu``) per layer, then ``Mul`` and ``Clip``."""
    inits, nodes = [], []
    prev = "z"
    labels = layer_labels(len(policy.weights))
    for label, (W, b, act) in zip(labels, float_arrays(policy), strict=True):
        inits += [numpy_helper.from_array(W.astype(np_dtype), f"W_{label}"),
                  numpy_helper.from_array(b.astype(np_dtype), f"b_{label}")]
        nodes.append(helper.make_node("Gemm", [prev, f"W_{label}", f"b_{label}"],
                                      [f"a_{label}"], transB=1, name=f"gemm_{label}"))
        prev = f"a_{label}"
        if act == "relu":
            nodes.append(helper.make_node("Relu", [prev], [f"h_{label}"],
                                          name=f"relu_{label}"))
            prev = f"h_{label}"
    lim = policy.voltage_limit
    inits += [numpy_helper.from_array(np.array(policy.output_scale, np_dtype), "scale"),
              numpy_helper.from_array(np.array(-lim, np_dtype), "v_min"),
              numpy_helper.from_array(np.array(lim, np_dtype), "v_max")]
    nodes.append(helper.make_node("Mul", [prev, "scale"], ["v_raw"], name="scale"))
    nodes.append(helper.make_node("Clip", ["v_raw", "v_min", "v_max"], ["V"], name="clip"))
    return inits, nodes


def onnx_model(policy: Policy, dtype: str = "float64", *, source: str = "") -> Any:
    """An ONNX ``ModelProto`` of the whole policy, scale and clip included.

    The graph computes, row by row of ``z`` [N, 4],

        h_0 = z,  h_k = a_k(h_{k-1} W_k^T + b_k),  V = clip(s * h_m, -V_lim, V_lim),

    from ``Gemm`` (``transB = 1``: the file format's ``out x in`` layout), ``Relu``,
    ``Mul`` and ``Clip``, built with the ``onnx`` helper API, so no deep-learning
    framework is needed to produce it.

    Parameters
    ----------
    policy : Policy
        One controller (see :func:`~pendulab.export.common.check_exportable`).
    dtype : {"float64", "float32"}
        ``float64`` keeps the simulated arithmetic; ``float32`` is for runtimes or
        accelerators without doubles (weights rounded to float32).
    source : str
        What the policy came from, for the model's metadata.

    Returns
    -------
    onnx.ModelProto
        Checked with ``onnx.checker``; metadata ``formula``, ``layers``, ``state_order``
        and ``source``. Needs the ``onnx`` extra.
    """
    check_exportable(policy, "onnx")
    check_onnx_dtype(dtype)
    onnx = require("onnx", f"{WHERE}: --format onnx")
    from onnx import TensorProto, helper, numpy_helper

    np_dtype = np.float64 if dtype == "float64" else np.float32
    elem = TensorProto.DOUBLE if dtype == "float64" else TensorProto.FLOAT
    inits, nodes = _nodes(policy, np_dtype, helper, numpy_helper)
    graph = helper.make_graph(
        nodes, "pendulab_policy",
        [helper.make_tensor_value_info("z", elem, ["N", 4])],
        [helper.make_tensor_value_info("V", elem, ["N", 1])],
        initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", ONNX_OPSET)],
                              ir_version=ONNX_IR_VERSION, producer_name="pendulab",
                              doc_string=formula(policy))
    for key, value in (("formula", formula(policy)), ("layers", layer_summary(policy)),
                       ("state_order", ",".join(STATE_NAMES)),
                       ("source", source or "policy")):
        model.metadata_props.append(onnx.StringStringEntryProto(key=key, value=value))
    onnx.checker.check_model(model)
    return model
