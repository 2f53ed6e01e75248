"""PyTorch both ways: ``--format torch`` writes ``NAME.pt``, the ``state_dict`` of an
``nn.Sequential``; :func:`import_torch` reads a trained MLP's ``state_dict`` back into a
:class:`~pendulab.controllers.Policy`.

The paper trained with PyTorch a 4-36-10-2 MLP whose output 0 is the mean and output 1
the standard deviation of the action; the deployed controller keeps the mean row only.

How a ``state_dict`` is read: Linear layers are the entries ``PREFIX.weight`` (2-D) with
optional ``PREFIX.bias``. They are taken in order of appearance (a module's registration
order, which is the forward order for ``nn.Sequential`` and for the usual custom
modules), except that ``nn.Sequential``-style numeric prefixes (``0``, ``2``, ``net.10``)
are sorted by number, so a dict re-sorted by key still imports right. Layers whose input
is the trunk's output, after the first such layer, are parallel heads (a mean head and a
std head); their outputs are concatenated in order. A checkpoint dict that wraps the
state_dict (under one of ``CHECKPOINT_KEYS``) is unwrapped. Tensors that are not Linear
layers (e.g. a ``log_std`` parameter) are ignored and listed in
``metadata["ignored_keys"]``.
"""

from __future__ import annotations

import io
import re
from collections import OrderedDict
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.validate import check_choice, check_integer, check_positive
from pendulab.controllers import ACTIVATIONS, Policy
from pendulab.errors import PendulabError
from pendulab.export.common import WHERE, check_exportable, float_arrays, require, shortest
from pendulab.models import STATE_NAMES

__all__ = [
    "CHECKPOINT_KEYS", "EXPORT_NEEDS", "IMPORT_WHERE", "import_torch", "load_state_dict",
    "policy_from_state_dict", "torch_bytes", "torch_note", "torch_sequential",
    "torch_state_dict",
]

IMPORT_WHERE = "import-torch"  # the command, and the start of its option errors
EXPORT_NEEDS = f"{WHERE}: --format torch"  # what needs torch when exporting
CHECKPOINT_KEYS = ("state_dict", "model_state_dict", "policy_state_dict", "model", "policy")

#: One Linear layer of a state_dict: its key prefix, weight (out, in) and bias (out,).
_Linear = tuple[str, np.ndarray, np.ndarray]


# -- export ----------------------------------------------------------------------------
def torch_sequential(policy: Policy) -> Any:
    """``nn.Sequential`` of ``Linear`` (+ ``ReLU``) modules, float64, with the weights.

    It computes ``net(z) = h_m``, ``h_k = a_k(W_k h_{k-1} + b_k)``, ``h_0 = z``; the scale
    and the clip of ``V = clip(s * net(z), -V_lim, V_lim)`` are not modules (PyTorch
    training code applies them itself), so :func:`import_torch` takes them as options.

    Parameters
    ----------
    policy : Policy
        One controller (see :func:`~pendulab.export.common.check_exportable`).

    Returns
    -------
    torch.nn.Sequential
        ``Linear`` modules (float64) with a ``ReLU`` after each ``relu`` layer. Needs the
        ``torch`` extra.
    """
    check_exportable(policy, "torch")
    torch = require("torch", EXPORT_NEEDS)
    modules = []
    for W, b, act in float_arrays(policy):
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


def torch_bytes(policy: Policy) -> bytes:
    """The ``NAME.pt`` file's bytes: ``torch.save`` of :func:`torch_state_dict`."""
    torch = require("torch", EXPORT_NEEDS)
    buf = io.BytesIO()
    torch.save(torch_state_dict(policy), buf)
    return buf.getvalue()


def torch_note(policy: Policy) -> str:
    """What the ``.pt`` file holds and what stays outside it, for the CLI to print."""
    mods = []
    for W, act in zip(policy.weights, policy.activations, strict=True):
        mods.append(f"Linear({np.shape(W)[1]}, {np.shape(W)[0]})")
        if act == "relu":
            mods.append("ReLU()")
    return (f"torch: state_dict of nn.Sequential({', '.join(mods)}), float64; "
            f"output_scale {shortest(policy.output_scale)} and the clip at "
            f"+-{shortest(policy.voltage_limit)} V are applied outside it")


# -- import: the Linear layers of a state_dict, in forward order -----------------------
def _as_numpy(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):
        value = value.detach().cpu().double().numpy()
    return np.asarray(value, dtype=np.float64)


def _unwrap(state_dict: Mapping[str, Any]) -> Mapping[str, Any]:
    """The state_dict inside a checkpoint dict (``{"model_state_dict": ..., "epoch": 3}``)."""
    for key in CHECKPOINT_KEYS:
        inner = state_dict.get(key)
        if isinstance(inner, Mapping) and not any(
                str(k).endswith(".weight") for k in state_dict):
            return inner
    return state_dict


def _linear_layers(state_dict: Mapping[str, Any], source: str
                   ) -> tuple[list[_Linear], list[str]]:
    """``(layers, ignored keys)``: every ``PREFIX.weight`` (+ ``PREFIX.bias``), checked."""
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
            raise PendulabError(f"{source}: {prefix}.bias has no {prefix}.weight")
        if W.ndim != 2:
            raise PendulabError(f"{source}: {prefix}.weight has shape {W.shape}: only "
                                "Linear layers (2-D weight) are supported")
        b = params.get("bias", np.zeros(W.shape[0]))
        if b.shape != (W.shape[0],):
            raise PendulabError(f"{source}: {prefix}.bias has shape {b.shape}, expected "
                                f"({W.shape[0]},)")
        if not (np.all(np.isfinite(W)) and np.all(np.isfinite(b))):
            raise PendulabError(f"{source}: layer {prefix!r} contains NaN or inf")
        layers.append((prefix, W, b))
    if not layers:
        raise PendulabError(f"{source}: no Linear layers found (keys like '0.weight', "
                            "'0.bias')")
    return _forward_order(layers), ignored


def _forward_order(layers: list[_Linear]) -> list[_Linear]:
    """Registration order, except ``nn.Sequential``-style numeric prefixes (``0``, ``2``,
    ``net.10``), sorted by number: a dict re-sorted by key still imports right."""
    numeric = [re.fullmatch(r"(?:(.*)\.)?(\d+)", p) for p, _, _ in layers]
    if all(numeric) and len({m.group(1) for m in numeric}) == 1:
        order = np.argsort([int(m.group(2)) for m in numeric], kind="stable")
        return [layers[i] for i in order]
    return layers


def _trunk_and_heads(layers: list[_Linear], source: str
                     ) -> tuple[list[_Linear], list[_Linear]]:
    """Split a chain into the trunk and the parallel heads that all read its output."""
    n_in = len(STATE_NAMES)
    if layers[0][1].shape[1] != n_in:
        raise PendulabError(f"{source}: the first layer {layers[0][0]!r} takes "
                            f"{layers[0][1].shape[1]} inputs; the policy takes the {n_in} "
                            f"states {list(STATE_NAMES)}")
    trunk: list[_Linear] = []
    heads: list[_Linear] = []
    for prefix, W, b in layers:
        width = trunk[-1][1].shape[0] if trunk else n_in
        if W.shape[1] == width:
            (heads or trunk).append((prefix, W, b))
        elif not heads and trunk and W.shape[1] == (
                trunk[-2][1].shape[0] if len(trunk) > 1 else n_in):
            heads = [trunk.pop(), (prefix, W, b)]  # the last "trunk" layer was a head
        else:
            prev = (heads or trunk)[-1]
            raise PendulabError(f"{source}: layer {prefix!r} takes {W.shape[1]} inputs but "
                                f"{prev[0]!r} gives {prev[1].shape[0]}; not a feed-forward "
                                "chain")
    return trunk, heads


def _output_layer(trunk: list[_Linear], heads: list[_Linear]) -> _Linear:
    """The network's output layer: the heads stacked, or else the trunk's last layer
    (taken off ``trunk``)."""
    if heads:
        return ("+".join(p for p, _, _ in heads), np.concatenate([W for _, W, _ in heads]),
                np.concatenate([b for _, _, b in heads]))
    return trunk.pop()


# -- import: the policy ----------------------------------------------------------------
def policy_from_state_dict(state_dict: Mapping[str, Any], *, output_scale: float = 10.0,
                           voltage_limit: float = 10.0, mean_output: int = 0,
                           hidden_activation: str = "relu", source: str = "state_dict",
                           ) -> Policy:
    """A deterministic policy from the ``state_dict`` of a PyTorch MLP.

    The policy is ``V = clip(s * y[mean_output], -V_lim, V_lim)`` where ``y`` is the
    network's output, ``y = W_m h_{m-1} + b_m``, ``h_k = a(W_k h_{k-1} + b_k)``,
    ``h_0 = z``, with ``a`` = ``hidden_activation``. How the layers are found and ordered
    (trunk, mean and std heads, checkpoint dicts): see :mod:`pendulab.export.torch_io`.

    Parameters
    ----------
    state_dict : mapping of str to tensor or array
        The network's parameters; other tensors (``log_std``) are ignored and listed.
    output_scale : float
        ``s``, volts per unit of network output (the paper: 10).
    voltage_limit : float
        ``V_lim`` in volts.
    mean_output : int
        Which row of ``y`` is the mean action (the paper: 0; row 1 is the std).
    hidden_activation : {"relu", "none"}
        Goes between layers, none after the last (a ``state_dict`` records none).
    source : str
        Where the dict came from, for the errors and ``metadata["source"]``.

    Returns
    -------
    Policy
        With one output; ``metadata`` has the layers, ``network_outputs``, the row kept.

    Examples
    --------
    >>> sd = {"0.weight": np.ones((2, 4)), "0.bias": np.zeros(2)}  # NumPy works too
    >>> p = policy_from_state_dict(sd, output_scale=1.0, mean_output=1)
    >>> p.layer_sizes, p.metadata["network_outputs"]
    ((4, 1), 2)
    """
    hidden_activation = check_choice(IMPORT_WHERE, "--hidden-activation", hidden_activation,
                                     ACTIVATIONS)
    output_scale = check_positive(IMPORT_WHERE, "--output-scale", output_scale)
    voltage_limit = check_positive(IMPORT_WHERE, "--voltage-limit", voltage_limit, "V")
    if not isinstance(state_dict, Mapping):
        raise PendulabError(f"{source}: expected a state_dict (a mapping of names to "
                            f"tensors), got {type(state_dict).__name__}")
    layers, ignored = _linear_layers(_unwrap(state_dict), source)
    trunk, heads = _trunk_and_heads(layers, source)
    last_name, W_last, b_last = _output_layer(trunk, heads)
    n_out = W_last.shape[0]  # the network's outputs: mean (and std)
    row = check_integer(IMPORT_WHERE, "--mean-output", mean_output, low=0, high=n_out - 1)
    weights = [W for _, W, _ in trunk] + [W_last[[row]]]
    biases = [b for _, _, b in trunk] + [b_last[[row]]]
    acts = [hidden_activation] * len(trunk) + ["none"]
    metadata = {"kind": "torch-import", "source": source,
                "layers": [p for p, _, _ in trunk] + [last_name],
                "network_outputs": n_out, "mean_output": row}
    if ignored:
        metadata["ignored_keys"] = ignored
    return Policy(weights, biases, acts, output_scale=output_scale,
                  voltage_limit=voltage_limit, metadata=metadata)


def load_state_dict(path: str | Path) -> Mapping[str, Any]:
    """Read a ``torch.save``-d state_dict safely (``weights_only``: no code is run)."""
    torch = require("torch", IMPORT_WHERE)  # not "--format": import-torch has none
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
    """A policy from a PyTorch ``state_dict`` file, ``V = clip(s * y[mean_output], -V_lim,
    V_lim)`` with ``y`` the network's output; see :func:`policy_from_state_dict`.

    Parameters
    ----------
    path : str or Path
        A file written by ``torch.save(model.state_dict(), path)``; loaded with
        ``weights_only=True`` (no code is run). Needs the ``torch`` extra.
    output_scale, voltage_limit, mean_output, hidden_activation
        As for :func:`policy_from_state_dict`.

    Returns
    -------
    Policy
        ``metadata["source"]`` names the file.
    """
    path = Path(path)
    return policy_from_state_dict(load_state_dict(path), output_scale=output_scale,
                                  voltage_limit=voltage_limit, mean_output=mean_output,
                                  hidden_activation=hidden_activation,
                                  source=f"state_dict file {path.name}")
