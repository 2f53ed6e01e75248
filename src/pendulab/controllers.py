"""Controllers (state -> volts) and the ``pendulab.policy/1`` file format.

Every controller is a :class:`Policy`: a small feed-forward network

    V = clip(output_scale * net(z), -voltage_limit, voltage_limit)

with ``net`` a stack of affine layers, each followed by ReLU or nothing. The paper's
deployed controller (eq. ``eq:control_implemented``) is 4-36-10-1 with ReLU and
``output_scale = 10``; linear state feedback ``V = -K z`` is one layer with weight ``-K``
and no activation; ``zero`` and ``constant`` are one layer with zero weight.

A Policy is a JAX pytree whose leaves are the weights and biases, so a batch of
controllers (weights with leading axes) simulates under broadcasting or ``vmap``.
ReLU and the clip branch on the *real part* of their input, which is exact for real
numbers and keeps complex-step derivatives exact (the paper's complex-step failure with
ReLU comes from evaluating ``max`` on complex numbers).

The file format is JSON, documented in ``docs/policy-format.md``. One strict schema checks
files (:meth:`Policy.load`) and policies built in Python (``Policy(...)``, :func:`mlp`,
:func:`linear`, ...): every key but ``features`` and ``metadata`` is required, unknown
keys are refused,
every weight is a finite real number (named by its index, ``weights[0][2][1]``), the
layers chain from the 4 states (or their ``features``, :data:`FEATURES`) to the one voltage,
and metadata is plain JSON.
:meth:`Policy.save` checks the same, so it never writes a file that ``load`` rejects.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pendulab._internal.budget import human_bytes
from pendulab._internal.io import atomic_write_text
from pendulab._internal.jsonfile import brief, check_fields, json_value, read_json, real_array
from pendulab._internal.validate import (
    check_choice,
    check_number,
    check_positive,
    out_of_range,
    parse_floats,
)
from pendulab.errors import PendulabError
from pendulab.models import STATE_NAMES

__all__ = ["ACTIVATIONS", "FEATURES", "FORMAT", "KEYS", "LAYER_KEYS", "MAX_FILE_BYTES",
           "REQUIRED_KEYS", "Metadata", "Policy", "constant", "feature_map",
           "is_jax_controller", "linear", "linear_as_mlp", "load_controller", "mlp",
           "random_mlp", "relu", "saturate", "zero"]

FORMAT = "pendulab.policy/1"
ACTIVATIONS = ("relu", "none")
#: The network's input, by name -> its width: ``state``, the 4 states as they are (every
#: balance controller); ``sincos``, ``(x, x_dot, sin alpha, cos alpha, alpha_dot)`` (a
#: swing-up: the angle counts turns on a rig, and hanging is one state, not +/-pi).
FEATURES = {"state": 4, "sincos": 5}
#: The keys of a policy file, in the order pendulab writes them (``features`` only when
#: not ``state``, so that every file written before it is unchanged).
KEYS = ("format", "state_order", "features", "output_scale", "voltage_limit", "layers",
        "metadata")
#: All but ``features`` and ``metadata``: a default for a missing scale, limit or state
#: order would run the controller silently at another gain (``output_scale`` is 10 for the
#: paper's network, 1 for linear feedback) or on permuted states. Every file pendulab
#: wrote has them all; a missing ``features`` is ``state``, what every file before it meant.
REQUIRED_KEYS = ("format", "state_order", "output_scale", "voltage_limit", "layers")
#: The keys of one layer, all required (a missing activation would run as linear).
LAYER_KEYS = ("weight", "bias", "activation")
#: Largest policy file read (the paper's 4-36-10-1 network takes about 20 kB).
MAX_FILE_BYTES = 50_000_000

#: How a layer's fields are named in errors: in a file, and in ``Policy(...)``.
_FILE_FIELDS = ("layers[{}].weight", "layers[{}].bias", "layers[{}].activation")
_PYTHON_FIELDS = ("weights[{}]", "biases[{}]", "activations[{}]")


def is_jax_controller(c: Any) -> bool:
    """Whether ``c`` is a callable registered as a JAX pytree (a :class:`Policy`, the
    swing-up law of :mod:`pendulab.swingup`): a compiled loop can take it as an argument
    and compile it once, whatever its numbers."""
    if not callable(c) or isinstance(c, type):
        return False
    leaves, treedef = jax.tree_util.tree_flatten(c)
    return not (treedef.num_leaves == 1 and leaves and leaves[0] is c)


def feature_map(features: str, z: Any, xp=jnp) -> Any:
    """The network's input of states ``z`` of shape ``(..., 4)`` (:data:`FEATURES`)."""
    if features == "state":
        return z
    return xp.stack([z[..., 0], z[..., 1], xp.sin(z[..., 2]), xp.cos(z[..., 2]),
                     z[..., 3]], axis=-1)


def relu(h: Any, xp=jnp) -> Any:
    """max(h, 0), branching on the real part (exact under complex step)."""
    return xp.where(xp.real(h) > 0, h, 0.0 * h)


def saturate(V: Any, limit: float, xp=jnp) -> Any:
    """clip(V, -limit, limit), branching on the real part (exact under complex step)."""
    re = xp.real(V)
    return xp.where(re > limit, limit + 0.0 * V, xp.where(re < -limit, -limit + 0.0 * V, V))


# -- the schema ----------------------------------------------------------------------
def _layer_list(where: str, field: str, value: Any) -> tuple:
    if not isinstance(value, list | tuple):
        raise out_of_range(where, field, type(value), "a list with one entry per layer")
    return tuple(value)


def _check_layers(where: str, fields: tuple[str, str, str], weights: Any, biases: Any,
                  activations: Any, *, batch: bool, n_in: int = 4
                  ) -> tuple[tuple, tuple, tuple]:
    """The layers' arrays, checked: real and finite, shapes chaining from the ``n_in``
    inputs (the 4 states, or their features) to the 1 voltage; with ``batch``, leading
    axes (a batch of controllers) that broadcast."""
    wf, bf, af = fields
    weights, biases, activations = (_layer_list(where, f.split("[")[0], v) for f, v in
                                    zip(fields, (weights, biases, activations), strict=True))
    counts = (len(weights), len(biases), len(activations))
    if len(set(counts)) != 1 or not weights:
        raise PendulabError(f"{where}: weights, biases and activations have {counts[0]}, "
                            f"{counts[1]} and {counts[2]} entries: need one of each per "
                            "layer, at least one layer")
    axes = " with optional leading batch axes" if batch else ""
    Ws, bs, leading = [], [], []
    for i, (W, b, act) in enumerate(zip(weights, biases, activations, strict=True)):
        W, b = (real_array(where, wf.format(i), W, None if batch else 2),
                real_array(where, bf.format(i), b, None if batch else 1))
        check_choice(where, af.format(i), act, ACTIVATIONS)
        shape = np.shape(W)
        if len(shape) < 2 or (len(shape) > 2 and not batch) or shape[-1] != n_in or \
                shape[-2] < 1:
            raise out_of_range(where, f"{wf.format(i)} shape", shape,
                               f"(out, {n_in}) with out >= 1{axes}")
        n_out = shape[-2]
        if np.ndim(b) < 1 or (np.ndim(b) > 1 and not batch) or np.shape(b)[-1] != n_out:
            raise out_of_range(where, f"{bf.format(i)} shape", np.shape(b), f"({n_out},){axes}")
        Ws.append(W)
        bs.append(b)
        leading += [shape[:-2], np.shape(b)[:-1]]
        n_in = n_out
    if n_in != 1:
        raise out_of_range(where, "outputs of the last layer", n_in, "1 (the voltage)")
    try:
        np.broadcast_shapes(*leading)
    except ValueError:
        raise PendulabError(f"{where}: the batch axes of the layers, "
                            f"{', '.join(map(str, leading))}, do not broadcast") from None
    return tuple(Ws), tuple(bs), tuple(activations)


def _positive(where: str, field: str, value: Any, unit: str | None = None) -> float:
    try:
        return check_positive(where, field, value, unit)
    except OverflowError:  # an integer beyond the doubles (a 400-digit JSON number)
        return check_positive(where, field, math.inf, unit)


def _checked(where: str, fields: tuple[str, str, str], weights: Any, biases: Any,
             activations: Any, scale: Any, limit: Any, metadata: Any, *, batch: bool,
             features: Any = "state"
             ) -> tuple[tuple, tuple, tuple, float, float, dict[str, Any], str]:
    """Every field of a policy checked against the one schema (files and Python)."""
    features = check_choice(where, "features", features, FEATURES)
    Ws, bs, acts = _check_layers(where, fields, weights, biases, activations, batch=batch,
                                 n_in=FEATURES[features])
    scale = _positive(where, "output_scale", scale)
    limit = _positive(where, "voltage_limit", limit, "V")
    if not isinstance(metadata, Mapping):
        raise out_of_range(where, "metadata", brief(metadata), "a JSON object")
    return Ws, bs, acts, scale, limit, json_value(where, "metadata", metadata), features


class Metadata:
    """Free-form metadata carried through JAX transformations but kept out of the
    compilation cache key: all instances compare equal, so two policies with the same
    architecture and different labels share one compiled kernel."""

    __slots__ = ("value",)

    def __init__(self, value: dict[str, Any]) -> None:
        self.value = value

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Metadata)

    def __hash__(self) -> int:
        return 0


@jax.tree_util.register_pytree_node_class
class Policy:
    """A deterministic feed-forward controller, V = clip(scale * net(z), -lim, lim).

    Checked as a policy file is (see the module docstring); weights and biases may have
    leading axes (a batch of controllers) that broadcast together. Errors name the field
    as ``weights[i][row][column]``, ``biases[i]``, ``activations[i]``, ``metadata.key``.
    """

    def __init__(self, weights: Sequence[Any], biases: Sequence[Any],
                 activations: Sequence[str], *, output_scale: float = 10.0,
                 voltage_limit: float = 10.0, metadata: Mapping[str, Any] | None = None,
                 features: str = "state") -> None:
        (self.weights, self.biases, self.activations, self.output_scale, self.voltage_limit,
         self.metadata, self.features) = _checked(
            "Policy", _PYTHON_FIELDS, weights, biases, activations, output_scale,
            voltage_limit, {} if metadata is None else metadata, batch=True,
            features=features)

    # -- pytree ------------------------------------------------------------------
    def tree_flatten(self):
        aux = (self.activations, self.output_scale, self.voltage_limit,
               Metadata(self.metadata), self.features)
        return (self.weights, self.biases), aux

    @classmethod
    def tree_unflatten(cls, aux, children):
        activations, scale, limit, meta, features = aux
        obj = object.__new__(cls)
        obj.features = features
        obj.weights, obj.biases = tuple(children[0]), tuple(children[1])
        obj.activations, obj.output_scale, obj.voltage_limit = activations, scale, limit
        obj.metadata = dict(meta.value)
        return obj

    # -- evaluation --------------------------------------------------------------
    def net(self, z: Any, xp=jnp) -> Any:
        """The network's scalar output (before scale and clip) for z of shape (..., 4)."""
        h = feature_map(self.features, z, xp)
        for W, b, act in zip(self.weights, self.biases, self.activations, strict=True):
            if xp.ndim(W) == 2:
                h = h @ xp.swapaxes(xp.asarray(W), 0, 1) + b
            else:  # a batch of controllers: weights (..., out, in)
                h = (W @ h[..., None])[..., 0] + b
            if act == "relu":
                h = relu(h, xp)
        return h[..., 0]

    def __call__(self, z: Any, xp=jnp) -> Any:
        """Voltage for state(s) z of shape (..., 4) (an array, or a plain list)."""
        shape = np.shape(z)          # the static shape: no cost once compiled
        if len(shape) == 0 or shape[-1] != 4:
            raise out_of_range("Policy", "z.shape", shape,
                               "(..., 4): the last axis is x, x_dot, alpha, alpha_dot")
        if not hasattr(z, "dtype"):
            z = xp.asarray(z, dtype=float)
        if np.dtype(z.dtype).kind in "OSUb":
            raise out_of_range("Policy", "z.dtype", z.dtype, "real numbers")
        return saturate(self.output_scale * self.net(z, xp), self.voltage_limit, xp)

    def scalar(self, z: Sequence[float]) -> float:
        """Voltage for one state on plain floats/NumPy (no JAX dispatch)."""
        return float(self(np.asarray(z, dtype=float), np))

    def require_state(self, where: str) -> None:
        """Refuse, in one line, a policy whose input is not the plain state: for code that
        reads the layers as a network of ``z`` (a feature-aware reader is named)."""
        if self.features != "state":
            raise PendulabError(
                f"{where}: the policy's features = {self.features!r} (a network of "
                "(x, x_dot, sin alpha, cos alpha, alpha_dot)) is not supported here: "
                "allowed 'state'; simulate, lab, rig, evaluate, roa and the C, MATLAB and "
                "NumPy exports run it")

    @property
    def layer_sizes(self) -> tuple[int, ...]:
        return (int(np.shape(self.weights[0])[-1]),
                *(int(np.shape(W)[-2]) for W in self.weights))

    # -- file format ---------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        head = {"format": FORMAT, "state_order": list(STATE_NAMES)}
        if self.features != "state":
            head["features"] = self.features
        return {
            **head,
            "output_scale": self.output_scale,
            "voltage_limit": self.voltage_limit,
            "layers": [{"weight": np.asarray(W, dtype=float).tolist(),
                        "bias": np.asarray(b, dtype=float).tolist(),
                        "activation": a}
                       for W, b, a in zip(self.weights, self.biases, self.activations,
                                          strict=True)],
            "metadata": self.metadata,
        }

    def save(self, path: str | Path) -> None:
        """Write the policy file atomically, after the checks ``load`` makes: a policy
        changed after it was built (a NaN weight, a metadata object JSON cannot hold) is
        refused, and the file is left as it was."""
        if any(np.ndim(W) != 2 for W in self.weights) or any(
                np.ndim(b) != 1 for b in self.biases):
            raise PendulabError("policy save: a batch of policies cannot be one file")
        where = f"policy save {path}"
        try:
            parts = _checked(where, _PYTHON_FIELDS, self.weights, self.biases,
                             self.activations, self.output_scale, self.voltage_limit,
                             self.metadata, batch=False, features=self.features)
            text = json.dumps(_assemble(Policy, *parts).to_dict(), indent=1,
                              allow_nan=False) + "\n"
        except PendulabError as err:
            raise PendulabError(f"{err}; not written") from None
        if len(text.encode("utf-8")) > MAX_FILE_BYTES:
            raise PendulabError(f"{where}: the file would take {human_bytes(len(text))}, "
                                f"more than load reads ({human_bytes(MAX_FILE_BYTES)}); "
                                "not written")
        atomic_write_text(path, text)

    @classmethod
    def from_dict(cls, data: Any, *, source: str = "policy") -> Policy:
        """Parse and validate a ``pendulab.policy/1`` mapping (the strict schema)."""
        if not isinstance(data, Mapping):
            raise PendulabError(f"{source}: expected a JSON object")
        if data.get("format") != FORMAT:
            raise out_of_range(source, "format", brief(data.get("format")), repr(FORMAT))
        check_fields(source, data, KEYS, REQUIRED_KEYS)
        order = data["state_order"]
        if order != list(STATE_NAMES):
            raise out_of_range(source, "state_order", brief(order), str(list(STATE_NAMES)))
        layers = data["layers"]
        if not isinstance(layers, list) or not layers:
            raise out_of_range(source, "layers", brief(layers),
                               "a non-empty list of {weight, bias, activation} objects")
        for i, layer in enumerate(layers):
            if not isinstance(layer, Mapping):
                raise out_of_range(source, f"layers[{i}]", brief(layer),
                                   "an object with weight, bias, activation")
            check_fields(f"{source}: layers[{i}]", layer, LAYER_KEYS, LAYER_KEYS)
        parts = _checked(source, _FILE_FIELDS, *([layer[k] for layer in layers]
                                                 for k in LAYER_KEYS),
                         data["output_scale"], data["voltage_limit"],
                         data.get("metadata", {}), batch=False,
                         features=data.get("features", "state"))
        return _assemble(cls, *parts)

    @classmethod
    def load(cls, path: str | Path) -> Policy:
        """Read a policy file; anything wrong with it is one line naming the file."""
        source = f"policy file {path}"
        return cls.from_dict(read_json(path, source, MAX_FILE_BYTES), source=source)


def _assemble(cls: type[Policy], weights: tuple, biases: tuple, activations: tuple,
              scale: float, limit: float, metadata: dict[str, Any],
              features: str = "state") -> Policy:
    """A Policy of fields already checked (no second pass over the weights)."""
    obj = object.__new__(cls)
    obj.features = features
    obj.weights, obj.biases, obj.activations = weights, biases, activations
    obj.output_scale, obj.voltage_limit, obj.metadata = scale, limit, metadata
    return obj


# -- constructors -------------------------------------------------------------------
def zero() -> Policy:
    """The uncontrolled system, V = 0."""
    return constant(0.0)


def constant(volts: float) -> Policy:
    """A constant voltage (clipped to the limit)."""
    volts = check_number("constant", "volts", volts, unit="V")
    return Policy([np.zeros((1, 4))], [np.array([volts])], ["none"], output_scale=1.0,
                  metadata={"kind": "constant", "volts": volts})


def linear(K: Any, *, voltage_limit: float = 10.0, metadata: Mapping[str, Any] | None = None,
           ) -> Policy:
    """Linear state feedback V = -K z (K of shape (4,) or (1, 4))."""
    K = real_array("linear", "K", K)
    if np.shape(K) not in ((4,), (1, 4)):
        raise out_of_range("linear", "K shape", np.shape(K), "(4,) or (1, 4)")
    if metadata is not None and not isinstance(metadata, Mapping):
        raise out_of_range("linear", "metadata", brief(metadata), "a JSON object")
    return Policy([-K.reshape(1, 4)], [np.zeros(1)], ["none"], output_scale=1.0,
                  voltage_limit=voltage_limit, metadata={"kind": "linear", **(metadata or {})})


def mlp(weights: Sequence[Any], biases: Sequence[Any], *, output_scale: float = 10.0,
        voltage_limit: float = 10.0, metadata: Mapping[str, Any] | None = None,
        features: str = "state") -> Policy:
    """ReLU network (ReLU on every layer but the last), as in the paper."""
    acts = ["relu"] * (len(_layer_list("mlp", "weights", weights)) - 1) + ["none"]
    return Policy(weights, biases, acts, output_scale=output_scale,
                  voltage_limit=voltage_limit, metadata=metadata, features=features)


def random_mlp(key: Any, sizes: Sequence[int] = (4, 36, 10, 1), **kwargs: Any) -> Policy:
    """A network with PyTorch ``nn.Linear`` default init, U(-1/sqrt(in), 1/sqrt(in))."""
    weights, biases = [], []
    for n_in, n_out in itertools.pairwise(sizes):
        key, kw, kb = jax.random.split(key, 3)
        bound = 1.0 / math.sqrt(n_in)
        weights.append(np.asarray(jax.random.uniform(kw, (n_out, n_in), minval=-bound,
                                                     maxval=bound)))
        biases.append(np.asarray(jax.random.uniform(kb, (n_out,), minval=-bound,
                                                    maxval=bound)))
    return mlp(weights, biases, **kwargs)


def linear_as_mlp(K: Any, hidden: Sequence[int] = (36, 10), *, seed: int = 0,
                  noise: float = 1e-3, output_scale: float = 10.0,
                  voltage_limit: float = 10.0) -> Policy:
    """A ReLU network of the paper's shape that computes ``V = -K z`` plus small noise.

    Units 0 and 1 of every hidden layer carry ``relu(-K z / s)`` and ``relu(K z / s)``
    (``s = output_scale``); the output takes their difference, so ``s * net(z) = -K z``,
    plus ``noise``-weighted contributions of the other, random units (PyTorch-style
    init, seeded). A stabilising, deterministic network with the arithmetic of a trained
    one: for tests and benchmarks that must not depend on training.
    """
    K = np.asarray(K, dtype=float).reshape(4)
    if len(hidden) < 1 or min(hidden) < 2:
        raise PendulabError(f"linear_as_mlp: every hidden layer needs >= 2 units, "
                            f"got {tuple(hidden)}")
    rng = np.random.default_rng(seed)
    weights, biases, n_in = [], [], 4
    for layer, n_out in enumerate(hidden):
        bound = 1.0 / math.sqrt(n_in)
        W = rng.uniform(-bound, bound, (n_out, n_in))
        b = rng.uniform(-bound, bound, n_out)
        W[:2], b[:2] = 0.0, 0.0
        if layer == 0:
            W[0], W[1] = -K / output_scale, K / output_scale
        else:
            W[0, 0] = W[1, 1] = 1.0
        weights.append(W)
        biases.append(b)
        n_in = n_out
    weights.append(np.concatenate([[1.0, -1.0], noise * rng.uniform(-1, 1, n_in - 2)])[None])
    biases.append(np.zeros(1))
    return mlp(weights, biases, output_scale=output_scale, voltage_limit=voltage_limit,
               metadata={"kind": "linear_as_mlp", "K": K.tolist(), "seed": seed,
                         "noise": noise})


def load_controller(spec: str | Path) -> Policy:
    """``"zero"``, ``"constant:V"`` or the path of a policy file."""
    text = str(spec)
    if text == "zero":
        return zero()
    if text.startswith("constant:"):
        (volts,) = parse_floats(text.split(":", 1)[1], "constant:<volts>", (1,),
                                where=f"controller {text!r}")
        return constant(volts)
    return Policy.load(text)
