"""Export a policy to the rig's toolchains, and import controllers trained in PyTorch.

The lab runs the controller outside Python: in a C real-time loop, in a Simulink MATLAB
Function block (QUARC), or through an inference runtime. Every exporter writes the *whole*
deployed controller of the paper's eq. ``eq:control_implemented``, including the output
scale and the voltage clip,

    V = clip(s * (b_m + W_m relu(b_2 + W_2 relu(b_1 + W_1 z))), -V_lim, V_lim),

because a target that re-implements the scale or the clip by hand is where a factor of 10
or a missing saturation slips in. Weights are written so they parse back to the identical
doubles (17 significant digits), and each generated file says which formula it computes.

Formats (``FORMATS``):

- ``c``: ``NAME.h`` + ``NAME.c``, C99, weights as ``static const`` arrays, one function
  ``double NAME(const double z[4])``, no allocation, no libm;
- ``matlab``: ``NAME.m``, ``function V = NAME(z) %#codegen`` with fixed-size arrays only;
- ``onnx``: ``NAME.onnx`` built with the ``onnx`` helper API (input ``z`` [N, 4], output
  ``V`` [N, 1]); needs the ``onnx`` extra;
- ``numpy``: ``NAME.npz`` (weights, biases, activations, scale, limit) and ``NAME.py``, a
  standalone evaluator that needs only NumPy;
- ``torch``: ``NAME.pt``, the ``state_dict`` of an ``nn.Sequential`` of ``Linear``/``ReLU``
  modules; needs the ``torch`` extra.

:func:`import_torch` goes the other way: the paper trained with PyTorch a 4-36-10-2 MLP
whose output 0 is the mean and output 1 the standard deviation of the action; the deployed
controller keeps the mean row only. Every bad input raises :class:`PendulabError`.

Documentation: ``docs/export.md``.
"""

from __future__ import annotations

import io
import keyword
import math
import re
from collections import OrderedDict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.io import atomic_write_bytes, atomic_write_text
from pendulab.controllers import ACTIVATIONS, Policy
from pendulab.errors import PendulabError
from pendulab.models import STATE_NAMES, STATE_UNITS

FORMATS = ("c", "matlab", "onnx", "numpy", "torch")
DEFAULT_NAME = "pendulab_policy"
ONNX_DTYPES = ("float64", "float32")
ONNX_OPSET = 17
ONNX_IR_VERSION = 8  # the IR of opset 17; newer IRs are refused by older runtimes
_MATLAB_MAX_NAME = 63  # namelengthmax
_PER_LINE = 4  # numbers per line in generated C and MATLAB


# -- checks and description ------------------------------------------------------------
def check_exportable(policy: Policy) -> None:
    """Refuse what no single-controller target can run: batches, NaN/inf, bad shapes.

    ``Policy.load`` already validates files; this guards policies built in Python (e.g. a
    batch of controllers from a sweep, weights with leading axes).
    """
    if not isinstance(policy, Policy):
        raise PendulabError(f"export: expected a pendulab Policy, got {type(policy).__name__}")
    if any(np.ndim(W) != 2 for W in policy.weights) or any(
            np.ndim(b) != 1 for b in policy.biases):
        raise PendulabError("export: a batch of policies cannot be exported; export one "
                            "controller (weights of shape (out, in)) at a time")
    n_in = len(STATE_NAMES)
    for i, (W, b, act) in enumerate(zip(policy.weights, policy.biases, policy.activations,
                                        strict=True)):
        shape = np.shape(W)
        if shape[1] != n_in or np.shape(b) != (shape[0],):
            raise PendulabError(f"export: layers[{i}] has weight {shape} and bias "
                                f"{np.shape(b)}; expected (out, {n_in}) and (out,)")
        if act not in ACTIVATIONS:
            raise PendulabError(f"export: layers[{i}].activation must be one of "
                                f"{ACTIVATIONS}, got {act!r}")
        if not (np.all(np.isfinite(W)) and np.all(np.isfinite(b))):
            raise PendulabError(f"export: layers[{i}] contains NaN or inf")
        n_in = shape[0]
    if n_in != 1:
        raise PendulabError(f"export: the last layer must have 1 output (the voltage), "
                            f"got {n_in}")
    for label, value in (("output_scale", policy.output_scale),
                         ("voltage_limit", policy.voltage_limit)):
        if not (math.isfinite(value) and value > 0):
            raise PendulabError(f"export: {label} must be a finite number > 0, got {value!r}")


def _num(x: float) -> str:
    """Shortest text that parses back to the same double, for formulas and messages."""
    text = repr(float(x))
    return text[:-2] if text.endswith(".0") else text


def _lit(x: float) -> str:
    """A C/MATLAB double literal with 17 significant digits: parses back bit-exactly."""
    text = f"{float(x):.17g}"
    if not any(c in text for c in ".en"):  # keep it a floating literal in C
        text += ".0"
    return text


def _layer_labels(n_layers: int) -> list[str]:
    """Subscripts as in the paper: hidden layers 1, 2, ..., the output layer ``m``."""
    return [str(i + 1) for i in range(n_layers - 1)] + ["m"]


def formula(policy: Policy) -> str:
    """The controller as the explicit formula of the paper, with its actual depth.

    The paper's network gives ``V = clip(10 (b_m + W_m relu(b_2 + W_2 relu(b_1 + W_1 z))),
    -10, 10)``; linear state feedback gives ``V = clip(b_m + W_m z, -10, 10)``.
    """
    expr = "z"
    labels = _layer_labels(len(policy.weights))
    for k, (label, act) in enumerate(zip(labels, policy.activations, strict=True)):
        inner = f"b_{label} + W_{label} {expr}"
        last = k == len(labels) - 1
        if act == "relu":
            expr = f"relu({inner})"
        else:
            expr = inner if last else f"({inner})"
    if policy.output_scale != 1.0:
        expr = f"{_num(policy.output_scale)} ({expr})"
    lim = _num(policy.voltage_limit)
    return f"V = clip({expr}, -{lim}, {lim})"


def layer_summary(policy: Policy) -> str:
    """Layer sizes and matrix shapes, e.g. ``4 -> 36 -> 10 -> 1 (W_1 36x4 relu, ...)``."""
    parts = []
    for label, W, act in zip(_layer_labels(len(policy.weights)), policy.weights,
                             policy.activations, strict=True):
        out, n_in = np.shape(W)
        parts.append(f"W_{label} {out}x{n_in} {act}")
    sizes = " -> ".join(str(n) for n in policy.layer_sizes)
    return f"{sizes} ({', '.join(parts)})"


def _check_name(name: str) -> str:
    """One identifier names the C function, the MATLAB function and every file."""
    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", name or "") or keyword.iskeyword(name) \
            or len(name) > _MATLAB_MAX_NAME:
        raise PendulabError(f"--name must be a letter followed by letters, digits or '_' "
                            f"(at most {_MATLAB_MAX_NAME} characters; it names the C and "
                            f"MATLAB function), got {name!r}")
    return name


def _state_doc() -> str:
    return ", ".join(f"{n} [{u}]" for n, u in zip(STATE_NAMES, STATE_UNITS, strict=True))


def _arrays(policy: Policy) -> list[tuple[np.ndarray, np.ndarray, str]]:
    return [(np.asarray(W, dtype=np.float64), np.asarray(b, dtype=np.float64), a)
            for W, b, a in zip(policy.weights, policy.biases, policy.activations,
                               strict=True)]


def _chunks(values: Sequence[str], n: int = _PER_LINE) -> list[list[str]]:
    return [list(values[i:i + n]) for i in range(0, len(values), n)] or [[]]


# -- C ---------------------------------------------------------------------------------
def c_source(policy: Policy, name: str = DEFAULT_NAME, *, source: str = "") -> tuple[str, str]:
    """``(header, source)`` of a C99 implementation of the whole policy.

    Why this shape: a real-time loop must not allocate, must not depend on libm, and must
    compute exactly what was simulated. Weights are ``static const`` (they go to read-only
    memory and the compiler may fold them), the hidden activations live in fixed-size
    stack arrays, and ReLU and the clip are written like :mod:`pendulab.controllers`: a
    NaN state propagates to a NaN voltage, so the caller's NaN guard sees it.
    """
    check_exportable(policy)
    name = _check_name(name)
    guard = f"{name.upper()}_H"
    layers = _arrays(policy)
    doc = [
        f"Generated by pendulab from {source or 'a policy'}; do not edit.",
        "",
        f"    {formula(policy)}",
        "",
        f"layers {layer_summary(policy)},",
        "relu(h) = max(h, 0) elementwise, clip(v, lo, hi) = min(max(v, lo), hi).",
        f"z = ({_state_doc()}), alpha = 0 upright; V in volts.",
    ]
    comment = "/*\n" + "".join(f" * {line}".rstrip() + "\n" for line in doc) + " */\n"
    header = (
        f"{comment}"
        f"#ifndef {guard}\n#define {guard}\n\n"
        f"#ifdef __cplusplus\nextern \"C\" {{\n#endif\n\n"
        f"#define {name.upper()}_N_STATES 4\n"
        f"#define {name.upper()}_OUTPUT_SCALE {_lit(policy.output_scale)}\n"
        f"#define {name.upper()}_VOLTAGE_LIMIT {_lit(policy.voltage_limit)}\n\n"
        f"/* Motor voltage for state z = (x, x_dot, alpha, alpha_dot), SI units.\n"
        f" * Pure function: no allocation, no globals written, no libm; re-entrant. */\n"
        f"double {name}(const double z[4]);\n\n"
        f"#ifdef __cplusplus\n}}\n#endif\n\n#endif /* {guard} */\n"
    )
    labels = _layer_labels(len(layers))
    lines = [comment, f"#include \"{name}.h\"\n"]
    for label, (W, b, _act) in zip(labels, layers, strict=True):
        out, n_in = W.shape
        rows = []
        for row in W:
            chunks = _chunks([_lit(v) for v in row])
            if len(chunks) == 1:
                rows.append(f"    {{{', '.join(chunks[0])}}}")
            else:
                body = ",\n        ".join(", ".join(c) for c in chunks)
                rows.append(f"    {{\n        {body}\n    }}")
        lines.append(f"static const double {name}_W_{label}[{out}][{n_in}] = {{\n"
                     + ",\n".join(rows) + "\n};\n")
        body = ",\n    ".join(", ".join(c) for c in _chunks([_lit(v) for v in b]))
        lines.append(f"static const double {name}_b_{label}[{out}] = {{\n    {body}\n}};\n")
    fn = [f"double {name}(const double z[4])\n{{"]
    for label, (W, _b, _a) in zip(labels, layers, strict=True):
        fn.append(f"    double h_{label}[{W.shape[0]}];")
    fn += ["    double v;", "    int i, j;", ""]
    prev = "z"
    for label, (W, _b, act) in zip(labels, layers, strict=True):
        out, n_in = W.shape
        rhs = f"b_{label} + W_{label} {prev}"
        fn.append(f"    /* h_{label} = {f'relu({rhs})' if act == 'relu' else rhs} */")
        fn.append(f"    for (i = 0; i < {out}; ++i) {{")
        fn.append(f"        double acc = {name}_b_{label}[i];")
        fn.append(f"        for (j = 0; j < {n_in}; ++j) {{")
        fn.append(f"            acc += {name}_W_{label}[i][j] * {prev}[j];")
        fn.append("        }")
        if act == "relu":  # like pendulab: keeps NaN, maps h <= 0 to (signed) zero
            fn.append(f"        h_{label}[i] = (acc > 0.0) ? acc : 0.0 * acc;")
        else:
            fn.append(f"        h_{label}[i] = acc;")
        fn.append("    }")
        prev = f"h_{label}"
    lim = _lit(policy.voltage_limit)
    fn += [
        "",
        f"    v = {_lit(policy.output_scale)} * {prev}[0];",
        f"    if (v > {lim}) {{",
        f"        v = {lim};",
        f"    }} else if (v < -{lim}) {{",
        f"        v = -{lim};",
        "    }",
        "    return v;",
        "}",
    ]
    lines.append("\n".join(fn) + "\n")
    return header, "\n".join(lines)


# -- MATLAB ----------------------------------------------------------------------------
def _matlab_matrix(var: str, M: np.ndarray) -> str:
    """``var = [ ... ];`` one matrix row per line, long rows continued with ``...``."""
    rows = []
    for row in np.atleast_2d(M):
        chunks = [", ".join(c) for c in _chunks([_lit(v) for v in row])]
        rows.append("    " + ", ...\n    ".join(chunks))
    return f"{var} = [\n" + "\n".join(rows) + "\n];\n"


def matlab_source(policy: Policy, name: str = DEFAULT_NAME, *, source: str = "") -> str:
    """A MATLAB function file computing the whole policy, for a MATLAB Function block.

    Why this shape: Simulink Coder / QUARC generate C from a MATLAB Function block only
    for code-generation-compatible MATLAB, so the file uses fixed-size double arrays and
    nothing else (no cell arrays, structs, ``load`` or dynamic sizing), and carries the
    ``%#codegen`` pragma so MATLAB's code analyser checks it. Weights are literals so the
    block needs no workspace variables or parameter files. ReLU and the clip keep NaN, as
    in pendulab.
    """
    check_exportable(policy)
    name = _check_name(name)
    layers = _arrays(policy)
    labels = _layer_labels(len(layers))
    lim = _lit(policy.voltage_limit)
    out = [
        f"function V = {name}(z) %#codegen",
        f"%{name.upper()} Motor voltage of the pendulab controller for state z.",
        f"%   V = {name}(z) with z = [x; x_dot; alpha; alpha_dot] (4 elements, SI units:",
        "%   m, m/s, rad, rad/s; alpha = 0 upright) returns the voltage in volts:",
        "%",
        f"%       {formula(policy)}",
        "%",
        f"%   layers {layer_summary(policy)}.",
        f"%   Generated by pendulab from {source or 'a policy'}; do not edit.",
        "%   Code-generation compatible (MATLAB Function block, Simulink Coder, QUARC).",
        "",
    ]
    for label, (W, b, _a) in zip(labels, layers, strict=True):
        out.append(_matlab_matrix(f"W_{label}", W))
        out.append(_matlab_matrix(f"b_{label}", b.reshape(-1, 1)))
    out.append("zc = double(z(:));")
    prev = "zc"
    for label, (_W, _b, act) in zip(labels, layers, strict=True):
        out.append(f"h_{label} = W_{label} * {prev} + b_{label};")
        if act == "relu":
            out.append(f"h_{label}(h_{label} < 0) = 0;")
        prev = f"h_{label}"
    out += [
        f"V = {_lit(policy.output_scale)} * {prev}(1);",
        f"if V > {lim}",
        f"    V = {lim};",
        f"elseif V < -{lim}",
        f"    V = -{lim};",
        "end",
        "end",
    ]
    return "\n".join(out) + "\n"


# -- ONNX ------------------------------------------------------------------------------
def _require(module: str, fmt: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        extra = "onnx" if fmt == "onnx" else "torch"
        raise PendulabError(f"--format {fmt} needs the {module!r} package: "
                            f"pip install 'pendulab[{extra}]'") from None


def onnx_model(policy: Policy, dtype: str = "float64", *, source: str = ""):
    """An ONNX ``ModelProto``: input ``z`` [N, 4] -> output ``V`` [N, 1], scale and clip in.

    Built from ``Gemm`` (``transB = 1``: the file format's ``out x in`` layout), ``Relu``,
    ``Mul`` and ``Clip`` with the ``onnx`` helper API, so no deep-learning framework is
    needed to produce it. ``float64`` keeps the simulated arithmetic; ``float32`` is for
    runtimes or accelerators without doubles (weights rounded to float32).
    """
    check_exportable(policy)
    if dtype not in ONNX_DTYPES:
        raise PendulabError(f"--onnx-dtype must be one of {ONNX_DTYPES}, got {dtype!r}")
    onnx = _require("onnx", "onnx")
    from onnx import TensorProto, helper, numpy_helper

    np_dtype = np.float64 if dtype == "float64" else np.float32
    elem = TensorProto.DOUBLE if dtype == "float64" else TensorProto.FLOAT
    inits, nodes = [], []
    prev = "z"
    labels = _layer_labels(len(policy.weights))
    for label, (W, b, act) in zip(labels, _arrays(policy), strict=True):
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


# -- NumPy -----------------------------------------------------------------------------
def numpy_arrays(policy: Policy) -> dict[str, np.ndarray]:
    """The ``.npz`` contents: ``weight_k``, ``bias_k``, ``activations``, scale, limit.

    Plain arrays (strings as fixed-width unicode) so ``np.load`` needs no pickle.
    """
    check_exportable(policy)
    data: dict[str, np.ndarray] = {}
    for k, (W, b, _a) in enumerate(_arrays(policy)):
        data[f"weight_{k}"] = W
        data[f"bias_{k}"] = b
    data["activations"] = np.array(policy.activations, dtype=str)
    data["output_scale"] = np.array(policy.output_scale)
    data["voltage_limit"] = np.array(policy.voltage_limit)
    data["state_order"] = np.array(STATE_NAMES, dtype=str)
    data["formula"] = np.array(formula(policy))
    return data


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

    def __call__(self, z):
        z = np.asarray(z, dtype=np.float64)
        h = z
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
    """The standalone ``NAME.py`` next to ``NAME.npz``: the rig's PC may lack JAX."""
    return NUMPY_EVALUATOR.format(formula=formula(policy), layers=layer_summary(policy),
                                  name=_check_name(name))


# -- PyTorch ---------------------------------------------------------------------------
def torch_sequential(policy: Policy):
    """``nn.Sequential`` of ``Linear`` (+ ``ReLU``) modules, float64, with the weights.

    It computes ``net(z)``; the scale and clip are not modules (PyTorch training code
    applies them itself), so ``import_torch`` takes them as options.
    """
    check_exportable(policy)
    torch = _require("torch", "torch")
    modules = []
    for W, b, act in _arrays(policy):
        lin = torch.nn.Linear(W.shape[1], W.shape[0], dtype=torch.float64)
        with torch.no_grad():
            lin.weight.copy_(torch.from_numpy(W))
            lin.bias.copy_(torch.from_numpy(b))
        modules.append(lin)
        if act == "relu":
            modules.append(torch.nn.ReLU())
    return torch.nn.Sequential(*modules)


def torch_state_dict(policy: Policy) -> OrderedDict:
    """The ``state_dict`` of :func:`torch_sequential` (keys ``0.weight``, ``2.weight``...)."""
    return OrderedDict((k, v.detach().clone()) for k, v in
                       torch_sequential(policy).state_dict().items())


_CHECKPOINT_KEYS = ("state_dict", "model_state_dict", "policy_state_dict", "model", "policy")


def _as_numpy(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):
        value = value.detach().cpu().double().numpy()
    return np.asarray(value, dtype=np.float64)


def policy_from_state_dict(state_dict: Mapping[str, Any], *, output_scale: float = 10.0,
                           voltage_limit: float = 10.0, mean_output: int = 0,
                           hidden_activation: str = "relu", source: str = "state_dict",
                           ) -> Policy:
    """A deterministic policy from the ``state_dict`` of a PyTorch MLP.

    Linear layers are the entries ``PREFIX.weight`` (2-D) with optional ``PREFIX.bias``.
    They are taken in order of appearance (a module's registration order, which is the
    forward order for ``nn.Sequential`` and for the usual custom modules), except that
    ``nn.Sequential``-style numeric prefixes (``0``, ``2``, ``net.10``) are sorted by number,
    so a dict re-sorted by key still imports right. Layers whose input is the trunk's
    output, after the first such layer, are parallel heads (a mean head and a std head);
    their outputs are concatenated in order. Of the final output vector, row
    ``mean_output`` is the mean: the paper's lab controller drops the standard deviation.
    A ``state_dict`` records no activations: ``hidden_activation`` (the paper: ReLU) goes
    between layers, none after the last. Tensors that are not Linear layers (e.g. a
    ``log_std`` parameter) are ignored and listed in ``metadata["ignored_keys"]``.
    """
    def fail(msg: str) -> PendulabError:
        return PendulabError(f"{source}: {msg}")

    if hidden_activation not in ACTIVATIONS:
        raise PendulabError(f"--hidden-activation must be one of {ACTIVATIONS}, got "
                            f"{hidden_activation!r}")
    for label, value in (("--output-scale", output_scale), ("--voltage-limit", voltage_limit)):
        if not (math.isfinite(value) and value > 0):
            raise PendulabError(f"{label} must be a finite number > 0, got {value!r}")
    if not isinstance(state_dict, Mapping):
        raise fail(f"expected a state_dict (a mapping of names to tensors), got "
                   f"{type(state_dict).__name__}")
    for key in _CHECKPOINT_KEYS:  # a checkpoint dict wrapping the state_dict
        inner = state_dict.get(key)
        if isinstance(inner, Mapping) and not any(
                str(k).endswith(".weight") for k in state_dict):
            state_dict = inner
            break
    prefixes: dict[str, dict[str, np.ndarray]] = {}
    ignored: list[str] = []
    for key, value in state_dict.items():
        key = str(key)
        prefix, _, leaf = key.rpartition(".")
        if leaf in ("weight", "bias") and hasattr(value, "shape"):
            prefixes.setdefault(prefix, {})[leaf] = _as_numpy(value)
        else:
            ignored.append(key)
    layers = []
    for prefix, params in prefixes.items():
        W = params.get("weight")
        if W is None:
            raise fail(f"{prefix}.bias has no {prefix}.weight")
        if W.ndim != 2:
            raise fail(f"{prefix}.weight has shape {W.shape}: only Linear layers (2-D "
                       f"weight) are supported")
        b = params.get("bias", np.zeros(W.shape[0]))
        if b.shape != (W.shape[0],):
            raise fail(f"{prefix}.bias has shape {b.shape}, expected ({W.shape[0]},)")
        if not (np.all(np.isfinite(W)) and np.all(np.isfinite(b))):
            raise fail(f"layer {prefix!r} contains NaN or inf")
        layers.append((prefix, W, b))
    if not layers:
        raise fail("no Linear layers found (keys like '0.weight', '0.bias')")
    numeric = [re.fullmatch(r"(?:(.*)\.)?(\d+)", p) for p, _, _ in layers]
    if all(numeric) and len({m.group(1) for m in numeric}) == 1:
        layers = [layers[i] for i in np.argsort([int(m.group(2)) for m in numeric],
                                                kind="stable")]
    n_in = len(STATE_NAMES)
    if layers[0][1].shape[1] != n_in:
        raise fail(f"the first layer {layers[0][0]!r} takes {layers[0][1].shape[1]} "
                   f"inputs; the policy takes the {n_in} states {list(STATE_NAMES)}")
    trunk: list[tuple[str, np.ndarray, np.ndarray]] = []
    heads: list[tuple[str, np.ndarray, np.ndarray]] = []
    for prefix, W, b in layers:
        width = trunk[-1][1].shape[0] if trunk else n_in
        if W.shape[1] == width:
            (heads or trunk).append((prefix, W, b))
        elif not heads and trunk and W.shape[1] == (
                trunk[-2][1].shape[0] if len(trunk) > 1 else n_in):
            heads = [trunk.pop(), (prefix, W, b)]  # the last "trunk" layer was a head
        else:
            prev = (heads or trunk)[-1]
            raise fail(f"layer {prefix!r} takes {W.shape[1]} inputs but {prev[0]!r} gives "
                       f"{prev[1].shape[0]}; not a feed-forward chain")
    if heads:
        W_last = np.concatenate([W for _, W, _ in heads])
        b_last = np.concatenate([b for _, _, b in heads])
        last_name = "+".join(p for p, _, _ in heads)
    else:
        _, W_last, b_last = trunk.pop()
        last_name = layers[-1][0]
    n_out = W_last.shape[0]
    if isinstance(mean_output, bool) or not (0 <= int(mean_output) < n_out):
        raise PendulabError(f"--mean-output must be in [0, {n_out - 1}] (the network has "
                            f"{n_out} outputs), got {mean_output!r}")
    weights = [W for _, W, _ in trunk] + [W_last[[int(mean_output)]]]
    biases = [b for _, _, b in trunk] + [b_last[[int(mean_output)]]]
    acts = [hidden_activation] * len(trunk) + ["none"]
    metadata = {"kind": "torch-import", "source": source,
                "layers": [p for p, _, _ in trunk] + [last_name],
                "network_outputs": n_out, "mean_output": int(mean_output)}
    if ignored:
        metadata["ignored_keys"] = ignored
    return Policy(weights, biases, acts, output_scale=output_scale,
                  voltage_limit=voltage_limit, metadata=metadata)


def load_state_dict(path: str | Path) -> Mapping[str, Any]:
    """Read a ``torch.save``-d state_dict safely (``weights_only``: no code is run)."""
    torch = _require("torch", "torch")
    path = Path(path)
    if not path.is_file():
        raise PendulabError(f"state_dict file {path}: not found")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for bad or unsafe files
        msg = " ".join(str(err).split())[:200]
        raise PendulabError(f"state_dict file {path}: cannot load with torch.load("
                            f"weights_only=True); save model.state_dict(), not the module "
                            f"({type(err).__name__}: {msg})") from None


def import_torch(path: str | Path, *, output_scale: float = 10.0, voltage_limit: float = 10.0,
                 mean_output: int = 0, hidden_activation: str = "relu") -> Policy:
    """A policy from a PyTorch ``state_dict`` file; see :func:`policy_from_state_dict`."""
    path = Path(path)
    return policy_from_state_dict(load_state_dict(path), output_scale=output_scale,
                                  voltage_limit=voltage_limit, mean_output=mean_output,
                                  hidden_activation=hidden_activation,
                                  source=f"state_dict file {path.name}")


# -- writing ---------------------------------------------------------------------------
@dataclass
class ExportReport:
    """What :func:`export_policy` did, for the CLI to print."""

    formula: str
    layers: str
    files: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _prepare_out_dir(out_dir: Path) -> Path:
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise PendulabError(f"--out {out_dir}: exists and is not a folder")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise PendulabError(f"--out {out_dir}: cannot create the folder "
                            f"({err.strerror or err})") from None
    return out_dir


def _write(path: Path, data: bytes | str) -> Path:
    try:
        if isinstance(data, str):
            atomic_write_text(path, data)
        else:
            atomic_write_bytes(path, data)
    except OSError as err:
        raise PendulabError(f"--out {path.parent}: cannot write {path.name} "
                            f"({err.strerror or err})") from None
    return path


def parse_formats(formats: str | Iterable[str]) -> list[str]:
    """``"c,matlab"``, ``["c", "onnx"]`` or ``"all"`` -> a list of known formats."""
    items = [formats] if isinstance(formats, str) else list(formats)
    out: list[str] = []
    for item in items:
        for fmt in str(item).replace(" ", "").lower().split(","):
            if not fmt:
                continue
            for f in (FORMATS if fmt == "all" else (fmt,)):
                if f not in FORMATS:
                    raise PendulabError(f"--format must be one of {', '.join(FORMATS)} "
                                        f"(or all, or a comma-separated list), got {fmt!r}")
                if f not in out:
                    out.append(f)
    if not out:
        raise PendulabError(f"--format: give at least one of {', '.join(FORMATS)}")
    return out


def export_policy(policy: Policy, formats: str | Iterable[str], out_dir: str | Path, *,
                  name: str = DEFAULT_NAME, onnx_dtype: str = "float64",
                  source: str = "") -> ExportReport:
    """Write ``policy`` in each of ``formats`` into ``out_dir`` (atomic writes).

    Everything is generated and checked before the first file is written, so a bad
    option or a missing extra leaves no partial export behind.
    """
    fmts = parse_formats(formats)
    check_exportable(policy)
    name = _check_name(name)
    if onnx_dtype not in ONNX_DTYPES:
        raise PendulabError(f"--onnx-dtype must be one of {ONNX_DTYPES}, got {onnx_dtype!r}")
    out_dir = Path(out_dir)
    pending: list[tuple[Path, bytes | str]] = []
    notes: list[str] = []
    for fmt in fmts:
        if fmt == "c":
            header, src = c_source(policy, name, source=source)
            pending += [(out_dir / f"{name}.h", header), (out_dir / f"{name}.c", src)]
        elif fmt == "matlab":
            pending.append((out_dir / f"{name}.m", matlab_source(policy, name, source=source)))
        elif fmt == "onnx":
            model = onnx_model(policy, onnx_dtype, source=source)
            pending.append((out_dir / f"{name}.onnx", model.SerializeToString()))
            notes.append(f"onnx: input 'z' [N, 4] {onnx_dtype} -> output 'V' [N, 1]")
        elif fmt == "numpy":
            buf = io.BytesIO()
            np.savez(buf, **numpy_arrays(policy))
            pending += [(out_dir / f"{name}.npz", buf.getvalue()),
                        (out_dir / f"{name}.py", numpy_evaluator(policy, name))]
        elif fmt == "torch":
            torch = _require("torch", "torch")
            buf = io.BytesIO()
            torch.save(torch_state_dict(policy), buf)
            pending.append((out_dir / f"{name}.pt", buf.getvalue()))
            mods = []
            for W, act in zip(policy.weights, policy.activations, strict=True):
                mods.append(f"Linear({np.shape(W)[1]}, {np.shape(W)[0]})")
                if act == "relu":
                    mods.append("ReLU()")
            notes.append(f"torch: state_dict of nn.Sequential({', '.join(mods)}), float64; "
                         f"output_scale {_num(policy.output_scale)} and the clip at "
                         f"+-{_num(policy.voltage_limit)} V are applied outside it")
    _prepare_out_dir(out_dir)
    report = ExportReport(formula(policy), layer_summary(policy), notes=notes)
    for path, data in pending:
        report.files.append(_write(path, data))
    return report


def export_file(policy_path: str | Path, formats: str | Iterable[str],
                out_dir: str | Path | None = None, **kwargs: Any) -> ExportReport:
    """Load a policy file and export it; ``out_dir`` defaults to the file's folder."""
    policy_path = Path(policy_path)
    policy = Policy.load(policy_path)
    target = policy_path.parent if out_dir is None else Path(out_dir)
    return export_policy(policy, formats, target, source=policy_path.name, **kwargs)
