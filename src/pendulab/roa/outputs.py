"""The files of a study's output folder, all written atomically.

* ``run.json``: the study's fingerprint, so a rerun on the folder resumes the same study
  and a different one is refused (:func:`prepare_out`);
* ``chunks/chunk-NNNNNN.npz``: one finished chunk (``z0``, ``labels``, ``fingerprint``,
  ``chunk_index`` and ``sha256``, the :func:`chunk_checksum` of them), the resume state
  (:func:`save_chunk`, :func:`load_chunk`). A chunk is used again only when it reads in
  full, matches its checksum and holds this chunk's seeded samples; otherwise it is
  reported in one line and recomputed;
* ``samples.npz``, ``roa.png`` and, last, ``summary.json`` (:func:`write_outputs`) when
  the study is complete: ``summary.json`` is the "complete" marker, so a failure while
  writing the others (a full disk) never leaves it without them.
"""

from __future__ import annotations

import hashlib
import json
import struct
import zipfile
import zlib
from pathlib import Path

import numpy as np

from pendulab._internal.io import atomic_write_bytes, atomic_write_text, npz_bytes, read_npz
from pendulab.errors import PendulabError
from pendulab.models import STATE_NAMES
from pendulab.roa.config import FORMAT, ROAConfig, warn
from pendulab.roa.plot import plot_pairplot
from pendulab.roa.result import ROAResult

__all__ = ["CHUNK_DIR", "chunk_checksum", "chunk_path", "load_chunk", "npz_bytes",
           "prepare_out", "save_chunk", "write_outputs"]

#: The folder of the chunk files, inside the output folder.
CHUNK_DIR = "chunks"


def chunk_path(out: Path, k: int) -> Path:
    """The file of chunk ``k``."""
    return out / CHUNK_DIR / f"chunk-{k:06d}.npz"


def chunk_checksum(fp: str, k: int, z0: np.ndarray, labels: np.ndarray) -> str:
    """SHA-256 of chunk ``k``'s content: the study, the index and the two arrays (dtype,
    shape and bytes), so any change to a stored chunk is seen on load."""
    h = hashlib.sha256(f"{fp}:{int(k)}".encode())
    for a in (z0, labels):
        a = np.ascontiguousarray(a)
        h.update(f":{a.dtype.str}:{a.shape}:".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_chunk(out: Path, k: int, z0: np.ndarray, labels: np.ndarray, fp: str) -> None:
    """Write chunk ``k`` of the study with fingerprint ``fp``, with its checksum."""
    atomic_write_bytes(chunk_path(out, k), npz_bytes(
        z0=z0, labels=labels, fingerprint=np.array(fp), chunk_index=np.array(k),
        sha256=np.array(chunk_checksum(fp, k, z0, labels))))


#: What reading a damaged ``.npz`` can raise: a truncated or garbled zip (BadZipFile,
#: "Bad CRC-32"), an empty file (EOFError), a garbled .npy header (ValueError), a
#: missing member (KeyError), a garbled compressed member (zlib.error), zip headers that
#: claim an unsupported method or encryption (NotImplementedError, RuntimeError), and
#: unreadable files (OSError).
_DAMAGE = (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError, zlib.error,
           struct.error, NotImplementedError, RuntimeError)


def _chunk_problem(f: dict[str, np.ndarray], fp: str, k: int, z0: np.ndarray,
                   n_sys: int) -> str | None:
    """What is wrong with the arrays of chunk ``k`` (None: nothing)."""
    if "sha256" not in f:
        return "it has no checksum (an older pendulab or not a chunk file)"
    missing = {"z0", "labels", "fingerprint", "chunk_index"} - set(f)
    if missing:
        return f"it lacks {', '.join(sorted(missing))}"
    got_z0, labels = f["z0"], f["labels"]
    if str(f["fingerprint"]) != fp:
        return "it belongs to another study"
    if f["chunk_index"].shape != () or int(f["chunk_index"]) != k:
        return f"it holds chunk {f['chunk_index']}, not {k}"
    if (got_z0.shape != z0.shape or got_z0.dtype != z0.dtype
            or labels.shape != (n_sys, len(z0)) or labels.dtype != bool):
        return (f"its arrays have shapes {got_z0.shape} and {labels.shape}, expected "
                f"{z0.shape} and {(n_sys, len(z0))}")
    if str(f["sha256"]) != chunk_checksum(fp, k, got_z0, labels):
        return "its content does not match its checksum"
    if not np.array_equal(got_z0, z0):
        return "its initial states are not this chunk's seeded samples"
    return None


def load_chunk(out: Path, fp: str, k: int, z0: np.ndarray, n_sys: int) -> np.ndarray | None:
    """The labels (n_sys, m) of chunk ``k``, whose samples must be ``z0`` (m, 4), or None
    when it is to be computed: its file is missing, or it is damaged or foreign, which is
    reported (one :class:`~pendulab.roa.config.ROAWarning` line naming the file)."""
    path = chunk_path(out, k)
    try:
        arrays = read_npz(path)
        problem = _chunk_problem(arrays, fp, k, np.asarray(z0), n_sys)
    except FileNotFoundError:
        return None
    except (*_DAMAGE, TypeError) as err:  # TypeError: a member of a foreign dtype
        detail = " ".join(str(err).split()) or "no detail"
        problem = f"it cannot be read ({type(err).__name__}: {detail})"
    if problem is None:
        return arrays["labels"]
    warn(f"roa: chunk file {path} is damaged or foreign: {problem}; recomputing it")
    return None


def prepare_out(out: Path, config: ROAConfig, seed: int, fp: str) -> None:
    """Claim ``out`` for the study (write ``run.json``), or check that it holds it."""
    if out.exists() and not out.is_dir():
        raise PendulabError(f"out: {out} exists and is not a folder")
    run_file = out / "run.json"
    if run_file.exists():
        try:
            old = json.loads(run_file.read_text()).get("fingerprint")
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError) as e:
            # damaged, not different: say so, since the folder's chunks may be another
            # study's and are not ours to overwrite
            why = e.strerror if isinstance(e, OSError) else "truncated or not JSON"
            raise PendulabError(
                f"out: {run_file} is damaged ({why}), so which study {out} holds is "
                f"unknown; delete {run_file} to resume this study there (chunks of "
                "another study are then detected and recomputed), or use a new folder"
                ) from None
        if old != fp:
            raise PendulabError(f"out: {out} holds a different study (another configuration "
                                "or seed); use a new folder or delete it")
        return
    run = {"format": FORMAT, "fingerprint": fp, "seed": seed, "method": config.method,
           "samples": config.samples, "systems": [s.label for s in config.systems]}
    atomic_write_text(run_file, json.dumps(run, indent=1) + "\n")


def write_outputs(result: ROAResult, out: str | Path, *, plot: bool = True) -> list[Path]:
    """``samples.npz`` (z0, labels, systems, chunk, state_order, method, seed),
    (``plot``) ``roa.png`` and, last, ``summary.json`` (the "complete" marker); returns
    the paths written."""
    out = Path(out)
    c = result.config
    samples = out / "samples.npz"
    atomic_write_bytes(samples, npz_bytes(
        z0=result.z0, labels=result.labels, systems=np.array([s.label for s in c.systems]),
        chunk=result.chunk_index, state_order=np.array(STATE_NAMES),
        method=np.array(c.method), seed=np.array(result.seed)))
    written = [samples]
    if plot:
        png = out / "roa.png"
        plot_pairplot(result, png)
        written.append(png)
    summary = out / "summary.json"
    atomic_write_text(summary, json.dumps(result.summary(), indent=1) + "\n")
    return [summary, *written]
