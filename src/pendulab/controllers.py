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

The file format is JSON, documented in ``docs/policy-format.md``.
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

from pendulab._internal.io import atomic_write_text
from pendulab._internal.validate import check_choice, check_positive, out_of_range, parse_floats
from pendulab.errors import PendulabError
from pendulab.models import STATE_NAMES

__all__ = ["ACTIVATIONS", "FORMAT", "Policy", "constant", "linear", "linear_as_mlp",
           "load_controller", "mlp", "random_mlp", "relu", "saturate", "zero"]

FORMAT = "pendulab.policy/1"
ACTIVATIONS = ("relu", "none")


def relu(h: Any, xp=jnp) -> Any:
    """max(h, 0), branching on the real part (exact under complex step)."""
    return xp.where(xp.real(h) > 0, h, 0.0 * h)


def saturate(V: Any, limit: float, xp=jnp) -> Any:
    """clip(V, -limit, limit), branching on the real part (exact under complex step)."""
    re = xp.real(V)
    return xp.where(re > limit, limit + 0.0 * V, xp.where(re < -limit, -limit + 0.0 * V, V))


class _Metadata:
    """Free-form metadata carried through JAX transformations but kept out of the
    compilation cache key: all instances compare equal, so two policies with the same
    architecture and different labels share one compiled kernel."""

    __slots__ = ("value",)

    def __init__(self, value: dict[str, Any]) -> None:
        self.value = value

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _Metadata)

    def __hash__(self) -> int:
        return 0


@jax.tree_util.register_pytree_node_class
class Policy:
    """A deterministic feed-forward controller, V = clip(scale * net(z), -lim, lim)."""

    def __init__(self, weights: Sequence[Any], biases: Sequence[Any],
                 activations: Sequence[str], *, output_scale: float = 10.0,
                 voltage_limit: float = 10.0, metadata: Mapping[str, Any] | None = None,
                 ) -> None:
        self.weights = tuple(weights)
        self.biases = tuple(biases)
        self.activations = tuple(activations)
        self.output_scale = float(output_scale)
        self.voltage_limit = float(voltage_limit)
        self.metadata = dict(metadata or {})

    # -- pytree ------------------------------------------------------------------
    def tree_flatten(self):
        aux = (self.activations, self.output_scale, self.voltage_limit,
               _Metadata(self.metadata))
        return (self.weights, self.biases), aux

    @classmethod
    def tree_unflatten(cls, aux, children):
        activations, scale, limit, meta = aux
        obj = object.__new__(cls)
        obj.weights, obj.biases = tuple(children[0]), tuple(children[1])
        obj.activations, obj.output_scale, obj.voltage_limit = activations, scale, limit
        obj.metadata = dict(meta.value)
        return obj

    # -- evaluation --------------------------------------------------------------
    def net(self, z: Any, xp=jnp) -> Any:
        """The network's scalar output (before scale and clip) for z of shape (..., 4)."""
        h = z
        for W, b, act in zip(self.weights, self.biases, self.activations, strict=True):
            if xp.ndim(W) == 2:
                h = h @ xp.swapaxes(xp.asarray(W), 0, 1) + b
            else:  # a batch of controllers: weights (..., out, in)
                h = (W @ h[..., None])[..., 0] + b
            if act == "relu":
                h = relu(h, xp)
        return h[..., 0]

    def __call__(self, z: Any, xp=jnp) -> Any:
        """Voltage for state(s) z of shape (..., 4)."""
        return saturate(self.output_scale * self.net(z, xp), self.voltage_limit, xp)

    def scalar(self, z: Sequence[float]) -> float:
        """Voltage for one state on plain floats/NumPy (no JAX dispatch)."""
        return float(self(np.asarray(z, dtype=float), np))

    @property
    def layer_sizes(self) -> tuple[int, ...]:
        return (int(np.shape(self.weights[0])[-1]),
                *(int(np.shape(W)[-2]) for W in self.weights))

    # -- file format ---------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "state_order": list(STATE_NAMES),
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
        """Write the policy file atomically."""
        if any(np.ndim(W) != 2 for W in self.weights):
            raise PendulabError("policy save: a batch of policies cannot be one file")
        for i, (W, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if not (np.all(np.isfinite(W)) and np.all(np.isfinite(b))):
                raise PendulabError(f"policy save: layer {i} has NaN or inf; not written")
        atomic_write_text(path, json.dumps(self.to_dict(), indent=1) + "\n")

    @classmethod
    def from_dict(cls, data: Any, *, source: str = "policy") -> Policy:
        """Parse and validate a ``pendulab.policy/1`` mapping."""
        def fail(msg: str) -> PendulabError:
            return PendulabError(f"{source}: {msg}")

        if not isinstance(data, Mapping):
            raise fail("expected a JSON object")
        if data.get("format") != FORMAT:
            raise out_of_range(source, "format", data.get("format"), repr(FORMAT))
        order = data.get("state_order", list(STATE_NAMES))
        if list(order) != list(STATE_NAMES):
            raise out_of_range(source, "state_order", order, str(list(STATE_NAMES)))
        layers = data.get("layers")
        if not isinstance(layers, list) or not layers:
            raise fail("field 'layers' must be a non-empty list")
        weights, biases, acts = [], [], []
        n_in = len(STATE_NAMES)
        for i, layer in enumerate(layers):
            if not isinstance(layer, Mapping):
                raise fail(f"layers[{i}] must be an object with weight, bias, activation")
            try:
                W = np.asarray(layer["weight"], dtype=float)
                b = np.asarray(layer["bias"], dtype=float)
            except KeyError as key:
                raise fail(f"layers[{i}] is missing field {key}") from None
            except (TypeError, ValueError):
                raise fail(f"layers[{i}]: weight and bias must be numeric arrays") from None
            act = layer.get("activation", "none")
            if W.ndim != 2 or W.shape[1] != n_in:
                raise fail(f"layers[{i}].weight must have shape (out, {n_in}), "
                           f"got {W.shape}")
            if b.shape != (W.shape[0],):
                raise fail(f"layers[{i}].bias must have shape ({W.shape[0]},), got {b.shape}")
            check_choice(source, f"layers[{i}].activation", act, ACTIVATIONS)
            if not (np.all(np.isfinite(W)) and np.all(np.isfinite(b))):
                raise fail(f"layers[{i}] contains NaN or inf")
            weights.append(W)
            biases.append(b)
            acts.append(act)
            n_in = W.shape[0]
        if n_in != 1:
            raise fail(f"the last layer must have 1 output (the voltage), got {n_in}")
        scale = check_positive(source, "output_scale", data.get("output_scale", 10.0))
        limit = check_positive(source, "voltage_limit", data.get("voltage_limit", 10.0), "V")
        meta = data.get("metadata", {})
        if not isinstance(meta, Mapping):
            raise fail("field 'metadata' must be an object")
        return cls(weights, biases, acts, output_scale=scale, voltage_limit=limit,
                   metadata=meta)

    @classmethod
    def load(cls, path: str | Path) -> Policy:
        path = Path(path)
        try:
            text = path.read_text()
        except FileNotFoundError:
            raise PendulabError(f"policy file {path}: not found") from None
        except OSError as err:
            raise PendulabError(f"policy file {path}: cannot read ({err.strerror})") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise PendulabError(f"policy file {path}: invalid JSON ({err.msg}, line "
                                f"{err.lineno})") from None
        return cls.from_dict(data, source=f"policy file {path}")


# -- constructors -------------------------------------------------------------------
def zero() -> Policy:
    """The uncontrolled system, V = 0."""
    return constant(0.0)


def constant(volts: float) -> Policy:
    """A constant voltage (clipped to the limit)."""
    return Policy([np.zeros((1, 4))], [np.array([float(volts)])], ["none"], output_scale=1.0,
                  metadata={"kind": "constant", "volts": float(volts)})


def linear(K: Any, *, voltage_limit: float = 10.0, metadata: Mapping[str, Any] | None = None,
           ) -> Policy:
    """Linear state feedback V = -K z (K of shape (4,) or (1, 4))."""
    K = np.asarray(K, dtype=float).reshape(1, 4)
    return Policy([-K], [np.zeros(1)], ["none"], output_scale=1.0,
                  voltage_limit=voltage_limit, metadata={"kind": "linear", **(metadata or {})})


def mlp(weights: Sequence[Any], biases: Sequence[Any], *, output_scale: float = 10.0,
        voltage_limit: float = 10.0, metadata: Mapping[str, Any] | None = None) -> Policy:
    """ReLU network (ReLU on every layer but the last), as in the paper."""
    acts = ["relu"] * (len(weights) - 1) + ["none"]
    return Policy(weights, biases, acts, output_scale=output_scale,
                  voltage_limit=voltage_limit, metadata=metadata)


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
