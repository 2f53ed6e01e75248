"""What every export format shares: the checks of the policy and the name, the policy as
the paper's formula, exact number literals, the optional imports, and the writes.

Every exporter computes the whole deployed controller

    h_0 = z,   h_k = a_k(b_k + W_k h_{k-1})  (k = 1 .. m),
    V = clip(s * h_m, -V_lim, V_lim),

with ``a_k`` ReLU or the identity, ``s`` the output scale and ``V_lim`` the voltage limit.
"""

from __future__ import annotations

import keyword
import re
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType

import numpy as np

from pendulab._internal.io import atomic_write_bytes, atomic_write_text
from pendulab._internal.optional import require_package
from pendulab._internal.validate import check_choice, check_positive, out_of_range
from pendulab.controllers import ACTIVATIONS, FEATURES, Policy
from pendulab.errors import PendulabError
from pendulab.models import STATE_NAMES, STATE_UNITS

__all__ = [
    "DEFAULT_NAME", "INSTALL", "MATLAB_MAX_NAME", "PER_LINE", "SINCOS_DOC", "WHERE", "Layer",
    "check_exportable",
    "check_name", "chunks", "float_arrays", "formula", "layer_labels",
    "layer_summary", "literal", "prepare_out_dir", "require", "shortest", "state_doc",
    "write_file",
]

DEFAULT_NAME = "pendulab_policy"
WHERE = "export"  # the command, and the start of every export error
MATLAB_MAX_NAME = 63  # namelengthmax
PER_LINE = 4  # numbers per line in generated C and MATLAB

#: One layer as the generators see it: weight (out, in), bias (out,), activation.
Layer = tuple[np.ndarray, np.ndarray, str]


# -- checks ----------------------------------------------------------------------------
def check_exportable(policy: Policy, fmt: str = "", features: Sequence[str] = ("state",)
                     ) -> None:
    """Refuse what no single-controller target can run: batches, NaN/inf, bad shapes;
    and a policy whose input (``policy.features``) the format ``fmt`` does not compute
    (``features``: the ones it does).

    ``Policy.load`` already validates files; this guards policies built in Python (e.g. a
    batch of controllers from a sweep, weights with leading axes).

    Parameters
    ----------
    policy : Policy
        One controller: 2-D weights ``W_k`` of shape ``(out, in)``, 1-D biases, the first
        layer taking the 4 states and the last giving 1 output (the voltage).

    Raises
    ------
    PendulabError
        One line saying which layer or setting is wrong.
    """
    if not isinstance(policy, Policy):
        raise PendulabError(f"{WHERE}: expected a pendulab Policy, got {type(policy).__name__}")
    if any(np.ndim(W) != 2 for W in policy.weights) or any(
            np.ndim(b) != 1 for b in policy.biases):
        raise PendulabError(f"{WHERE}: a batch of policies cannot be exported; export one "
                            "controller (weights of shape (out, in)) at a time")
    if policy.features not in features:
        raise out_of_range(f"{WHERE} --format {fmt}" if fmt else WHERE, "features",
                           policy.features,
                           f"{' or '.join(map(repr, features))} (the formats c, matlab and "
                           "numpy compute the sincos features)")
    n_in = FEATURES[policy.features]
    for i, (W, b, act) in enumerate(zip(policy.weights, policy.biases, policy.activations,
                                        strict=True)):
        shape = np.shape(W)
        if shape[1] != n_in or np.shape(b) != (shape[0],):
            raise PendulabError(f"{WHERE}: layers[{i}] has weight {shape} and bias "
                                f"{np.shape(b)}; expected (out, {n_in}) and (out,)")
        check_choice(WHERE, f"layers[{i}].activation", act, ACTIVATIONS)
        if not (np.all(np.isfinite(W)) and np.all(np.isfinite(b))):
            raise PendulabError(f"{WHERE}: layers[{i}] contains NaN or inf")
        n_in = shape[0]
    if n_in != 1:
        raise out_of_range(WHERE, "outputs of the last layer", n_in, "1 (the voltage)")
    check_positive(WHERE, "output_scale", policy.output_scale)
    check_positive(WHERE, "voltage_limit", policy.voltage_limit, "V")


def check_name(name: str) -> str:
    """One identifier names the C function, the MATLAB function, the Python module of the
    NumPy evaluator and every file: a letter, then letters, digits or ``_``."""
    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", name or "") or keyword.iskeyword(name) \
            or len(name) > MATLAB_MAX_NAME:
        raise out_of_range(WHERE, "--name", name,
                           f"a letter, then letters, digits or '_', at most "
                           f"{MATLAB_MAX_NAME} characters, not a Python keyword (it names "
                           "the C and MATLAB function)")
    return name


# -- the policy as text ----------------------------------------------------------------
def shortest(x: float) -> str:
    """Shortest text that parses back to the same double, for formulas and messages.

    >>> shortest(10.0), shortest(0.1)
    ('10', '0.1')
    """
    text = repr(float(x))
    return text[:-2] if text.endswith(".0") else text


def literal(x: float) -> str:
    """A C/MATLAB double literal with 17 significant digits: parses back bit-exactly.

    >>> literal(10.0), literal(0.1)
    ('10.0', '0.10000000000000001')
    """
    text = f"{float(x):.17g}"
    if not any(c in text for c in ".en"):  # keep it a floating literal in C
        text += ".0"
    return text


def layer_labels(n_layers: int) -> list[str]:
    """Subscripts as in the paper: hidden layers 1, 2, ..., the output layer ``m``.

    >>> layer_labels(3)
    ['1', '2', 'm']
    """
    return [str(i + 1) for i in range(n_layers - 1)] + ["m"]


def formula(policy: Policy) -> str:
    """The controller as the explicit formula of the paper, with its actual depth.

    The policy computes ``h_k = a_k(b_k + W_k h_{k-1})`` from ``h_0 = z``, then
    ``V = clip(s * h_m, -V_lim, V_lim)``; the paper's network gives
    ``V = clip(10 (b_m + W_m relu(b_2 + W_2 relu(b_1 + W_1 z))), -10, 10)``.

    Parameters
    ----------
    policy : Policy
        The controller (``output_scale`` ``s``, ``voltage_limit`` ``V_lim``).

    Returns
    -------
    str
        ``V = clip(...)``; the scale is left out when it is 1.

    Examples
    --------
    >>> from pendulab.controllers import linear
    >>> formula(linear([-7.0, -9.0, -40.0, -5.0]))
    'V = clip(b_m + W_m z, -10, 10)'
    """
    expr = "z" if policy.features == "state" else "phi(z)"
    labels = layer_labels(len(policy.weights))
    for k, (label, act) in enumerate(zip(labels, policy.activations, strict=True)):
        inner = f"b_{label} + W_{label} {expr}"
        last = k == len(labels) - 1
        if act == "relu":
            expr = f"relu({inner})"
        else:
            expr = inner if last else f"({inner})"
    if policy.output_scale != 1.0:
        expr = f"{shortest(policy.output_scale)} ({expr})"
    lim = shortest(policy.voltage_limit)
    return f"V = clip({expr}, -{lim}, {lim})"


def layer_summary(policy: Policy) -> str:
    """Layer sizes and matrix shapes, e.g. ``4 -> 36 -> 10 -> 1 (W_1 36x4 relu, ...)``.

    >>> from pendulab.controllers import linear
    >>> layer_summary(linear([-7.0, -9.0, -40.0, -5.0]))
    '4 -> 1 (W_m 1x4 none)'
    """
    parts = []
    for label, W, act in zip(layer_labels(len(policy.weights)), policy.weights,
                             policy.activations, strict=True):
        out, n_in = np.shape(W)
        parts.append(f"W_{label} {out}x{n_in} {act}")
    sizes = " -> ".join(str(n) for n in policy.layer_sizes)
    return f"{sizes} ({', '.join(parts)})"


#: The sincos features in the generated files' comments.
SINCOS_DOC = "phi(z) = (x, x_dot, sin(alpha), cos(alpha), alpha_dot)"


def state_doc() -> str:
    """The state vector with units, for the comments of generated files."""
    return ", ".join(f"{n} [{u}]" for n, u in zip(STATE_NAMES, STATE_UNITS, strict=True))


def float_arrays(policy: Policy) -> list[Layer]:
    """The layers as float64 NumPy arrays (the policy may hold JAX arrays)."""
    return [(np.asarray(W, dtype=np.float64), np.asarray(b, dtype=np.float64), a)
            for W, b, a in zip(policy.weights, policy.biases, policy.activations,
                               strict=True)]


def chunks(values: Sequence[str], n: int = PER_LINE) -> list[list[str]]:
    """``values`` in runs of ``n``, for line-wrapped number lists (one empty run if none)."""
    return [list(values[i:i + n]) for i in range(0, len(values), n)] or [[]]


# -- optional packages and files -------------------------------------------------------
#: An optional package: its name in messages, and how to install it (README: install
#: torch on its own, before pendulab's extras; its CPU build is enough for pendulab).
INSTALL = {
    "torch": ("PyTorch", "pip install torch==2.13.0 (the CPU build is enough; see README)"),
    "onnx": ("the 'onnx' package", "pip install 'onnx>=1.15'"),
}


def require(module: str, needed_by: str) -> ModuleType:
    """Import an optional package (``onnx``, ``torch``), or say what needs it and how to
    install it.

    Parameters
    ----------
    module : {"torch", "onnx"}
        The package.
    needed_by : str
        What asked, the start of the error: ``"export: --format torch"``,
        ``"import-torch"``.
    """
    return require_package(module, needed_by, *INSTALL[module])


def prepare_out_dir(out_dir: str | Path) -> Path:
    """Create the output folder (and its parents); a file in the way is an error."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise PendulabError(f"--out {out_dir}: exists and is not a folder")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise PendulabError(f"--out {out_dir}: cannot create the folder "
                            f"({err.strerror or err})") from None
    return out_dir


def write_file(path: Path, data: bytes | str) -> Path:
    """Write ``data`` atomically; an OS error is a one-line error naming the file."""
    try:
        if isinstance(data, str):
            atomic_write_text(path, data)
        else:
            atomic_write_bytes(path, data)
    except OSError as err:
        raise PendulabError(f"--out {path.parent}: cannot write {path.name} "
                            f"({err.strerror or err})") from None
    return path
