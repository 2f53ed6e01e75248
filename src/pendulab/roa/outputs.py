"""The files of a study's output folder, all written atomically.

* ``run.json``: the study's fingerprint, so a rerun on the folder resumes the same study
  and a different one is refused (:func:`prepare_out`);
* ``chunks/chunk-NNNNNN.npz``: one finished chunk (``z0``, ``labels``, ``fingerprint``,
  ``chunk_index``), the resume state (:func:`save_chunk`, :func:`load_chunk`);
* ``summary.json``, ``samples.npz`` and ``roa.png`` (:func:`write_outputs`), when the
  study is complete.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.io import atomic_write_bytes, atomic_write_text
from pendulab.errors import PendulabError
from pendulab.models import STATE_NAMES
from pendulab.roa.config import FORMAT, ROAConfig
from pendulab.roa.plot import plot_pairplot
from pendulab.roa.result import ROAResult

__all__ = ["CHUNK_DIR", "chunk_path", "load_chunk", "npz_bytes", "prepare_out", "save_chunk",
           "write_outputs"]

#: The folder of the chunk files, inside the output folder.
CHUNK_DIR = "chunks"


def chunk_path(out: Path, k: int) -> Path:
    """The file of chunk ``k``."""
    return out / CHUNK_DIR / f"chunk-{k:06d}.npz"


def npz_bytes(**arrays: Any) -> bytes:
    """``arrays`` as the bytes of an (uncompressed) ``.npz`` file."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def save_chunk(out: Path, k: int, z0: np.ndarray, labels: np.ndarray, fp: str) -> None:
    """Write chunk ``k`` of the study with fingerprint ``fp``."""
    atomic_write_bytes(chunk_path(out, k), npz_bytes(
        z0=z0, labels=labels, fingerprint=np.array(fp), chunk_index=np.array(k)))


def load_chunk(out: Path, fp: str, k: int, size: int, n_sys: int
               ) -> tuple[np.ndarray, np.ndarray] | None:
    """Chunk ``k`` as ``(z0, labels)``, or None when its file is missing or belongs to
    something else (another study, another chunk, another shape)."""
    try:
        with np.load(chunk_path(out, k)) as f:
            if str(f["fingerprint"]) != fp or int(f["chunk_index"]) != k:
                return None
            z0, labels = np.asarray(f["z0"]), np.asarray(f["labels"])
    except (OSError, KeyError, ValueError):  # absent, truncated or foreign: recompute
        return None
    if z0.shape != (size, 4) or labels.shape != (n_sys, size) or labels.dtype != bool:
        return None
    return z0, labels


def prepare_out(out: Path, config: ROAConfig, seed: int, fp: str) -> None:
    """Claim ``out`` for the study (write ``run.json``), or check that it holds it."""
    if out.exists() and not out.is_dir():
        raise PendulabError(f"out: {out} exists and is not a folder")
    run_file = out / "run.json"
    if run_file.exists():
        try:
            old = json.loads(run_file.read_text()).get("fingerprint")
        except (OSError, json.JSONDecodeError, AttributeError):
            old = None
        if old != fp:
            raise PendulabError(f"out: {out} holds a different study (another configuration "
                                "or seed); use a new folder or delete it")
        return
    run = {"format": FORMAT, "fingerprint": fp, "seed": seed, "method": config.method,
           "samples": config.samples, "systems": [s.label for s in config.systems]}
    atomic_write_text(run_file, json.dumps(run, indent=1) + "\n")


def write_outputs(result: ROAResult, out: str | Path, *, plot: bool = True) -> list[Path]:
    """``summary.json``, ``samples.npz`` (z0, labels, systems, chunk, state_order,
    method, seed) and (``plot``) ``roa.png``; returns the paths written."""
    out = Path(out)
    c = result.config
    summary = out / "summary.json"
    atomic_write_text(summary, json.dumps(result.summary(), indent=1) + "\n")
    samples = out / "samples.npz"
    atomic_write_bytes(samples, npz_bytes(
        z0=result.z0, labels=result.labels, systems=np.array([s.label for s in c.systems]),
        chunk=result.chunk_index, state_order=np.array(STATE_NAMES),
        method=np.array(c.method), seed=np.array(result.seed)))
    written = [summary, samples]
    if plot:
        png = out / "roa.png"
        plot_pairplot(result, png)
        written.append(png)
    return written
