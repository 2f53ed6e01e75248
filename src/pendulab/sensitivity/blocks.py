"""The finished blocks of a global analysis on an executor, kept on disk so that a rerun
computes only the missing ones (``pendulab sensitivity global --executor ...``).

A block (one unit of :func:`pendulab.sensitivity.closed_loop.evaluate_on`) is stored as
``<folder>/<key>.npz`` with its values ``Y`` (and gradients ``G``) and its key: the
SHA-256 of what the block computes (the pickled closed loop, the block's parameter sets,
the rows kept, with or without gradients, and pendulab's version). Another system,
sample or version gives another key, so a stored block is only ever reused for the very
computation that made it. A damaged file (truncated, a flipped bit: ``read_npz`` checks
every member's CRC, and the key is compared) is reported in one warning line and the
block computed again. Files are written atomically.
"""

from __future__ import annotations

import hashlib
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.io import atomic_write_bytes, npz_bytes, read_npz
from pendulab._internal.version import VERSION
from pendulab.errors import warn

__all__ = ["BlockStore"]


class BlockStore:
    """Stored block values in ``folder`` (created on the first save)."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)

    @staticmethod
    def key(unit: tuple[Any, ...]) -> str:
        """The key of ``unit`` = ``(system, block, keep, with_grad)``."""
        system, block, keep, with_grad = unit
        h = hashlib.sha256(pickle.dumps(system, protocol=5))
        a = np.ascontiguousarray(block, dtype=float)
        h.update(f"{a.shape} {int(keep)} {bool(with_grad)} {VERSION}\n".encode())
        h.update(a.tobytes())
        return h.hexdigest()

    def _path(self, key: str) -> Path:
        return self.folder / f"block-{key[:32]}.npz"

    def load(self, key: str) -> tuple[np.ndarray, np.ndarray | None] | None:
        """The stored ``(Y, G)`` of ``key``, or None (not stored, or damaged: warned)."""
        path = self._path(key)
        if not path.exists():
            return None
        try:
            data = read_npz(path)
            if str(data["key"]) != key:
                raise ValueError("another block's key")
            return data["Y"], data.get("G")
        except Exception as err:  # any failure to read it back is a damaged file
            warn(f"sensitivity block {path}: damaged ({type(err).__name__}: {err}); "
                 "computing it again")
            return None

    def save(self, key: str, value: tuple[np.ndarray, np.ndarray | None]) -> None:
        """Store a block's ``(Y, G)`` (``G`` None without gradients)."""
        Y, G = value
        arrays = {"key": np.array(key), "Y": np.asarray(Y)}
        if G is not None:
            arrays["G"] = np.asarray(G)
        atomic_write_bytes(self._path(key), npz_bytes(**arrays))
