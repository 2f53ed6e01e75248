"""What a study will need, estimated before it starts: memory, disk and time.

A study is refused in one line (:mod:`pendulab._internal.budget`) when it would not fit,
before it allocates anything::

    roa: --samples = 1e+09 needs about 1.6e+02 GB of memory, this machine has 10 GB free:
    lower --samples

The estimates (good to a factor of a few, which is all a refusal needs):

* memory: one chunk in the compiled kernel, :data:`KERNEL_BYTES` per sample and system
  dtype byte (the inputs, their padded per-device copies, the final states and voltages,
  the reducer's flags, the gathered results), plus the whole study's samples and labels,
  kept for the final outputs, :data:`KEPT_BYTES` per sample (4 x float64 states, 8 bytes
  of chunk index, one byte per system), about four times over (the chunks' parts, their
  concatenation and the ``samples.npz`` bytes being built and copied). Memory does not
  grow with the duration: the rollout keeps no trajectories.
* disk: the chunk files (states and labels, about 1 kB of header per file) plus
  ``samples.npz`` and up to 1 MB of figure, less the chunk files already there.
* time: samples x systems x plant steps at :data:`STEPS_PER_SECOND` (one core, without the
  early exit, which in the paper's box cuts it several-fold): an upper estimate.
"""

from __future__ import annotations

from pathlib import Path

from pendulab._internal.budget import check_disk, check_memory
from pendulab.roa.config import ROAConfig

__all__ = ["KEPT_BYTES", "KERNEL_BYTES", "STEPS_PER_SECOND", "check_resources",
           "disk_needed", "estimated_seconds", "memory_needed"]

#: Bytes per sample of one chunk in the kernel, per byte of the simulation dtype, plus 64.
KERNEL_BYTES = 64
#: Bytes per sample kept for the final outputs, before the per-system label bytes.
KEPT_BYTES = 40
#: Closed-loop plant steps per second of one core, by dtype (measured ~7e7 in float32 on
#: the project's machine; lower here so the estimate is an upper one).
STEPS_PER_SECOND = {"float32": 4e7, "float64": 2e7}
_CHUNK_FILE_OVERHEAD = 1024
_FIGURE = 1e6


def _largest_chunk(config: ROAConfig) -> int:
    if config.method == "adaptive":
        return min(config.samples, max(config.adaptive.initial, config.adaptive.per_round))
    return min(config.samples, config.chunk_size)


def memory_needed(config: ROAConfig) -> tuple[float, float]:
    """``(one chunk in the kernel, the kept samples and labels)``, in bytes."""
    itemsize = 4 if config.dtype == "float32" else 8
    chunk = _largest_chunk(config) * (KERNEL_BYTES * itemsize + 64)
    kept = 4 * config.samples * (KEPT_BYTES + len(config.systems))
    return float(chunk), float(kept)


def disk_needed(config: ROAConfig, out: Path | None = None) -> float:
    """Bytes the study will write to ``out`` (chunk files already there subtracted)."""
    n_chunks = (config.adaptive.rounds(config.samples) if config.method == "adaptive"
                else -(-config.samples // config.chunk_size))
    per_sample = 32 + len(config.systems)
    need = (config.samples * per_sample + n_chunks * _CHUNK_FILE_OVERHEAD
            + config.samples * (per_sample + 8) + _FIGURE)
    if out is not None and (out / "chunks").is_dir():
        need -= sum(p.stat().st_size for p in (out / "chunks").glob("chunk-*.npz"))
    return max(0.0, float(need))


def estimated_seconds(config: ROAConfig) -> float:
    """An upper estimate of the study's compute time on one core (see the module)."""
    steps = config.samples * len(config.systems) * config.n_plant_steps
    return steps / STEPS_PER_SECOND[config.dtype]


def check_resources(config: ROAConfig, out: str | Path | None = None, *,
                    where: str = "run_study", samples_flag: str = "samples",
                    chunk_flag: str = "chunk_size") -> None:
    """Refuse (one line, :class:`~pendulab.errors.PendulabError`) a study whose memory or
    disk need exceeds what this machine has; ``*_flag`` name the inputs to change (the
    command line passes ``--samples``, ``--chunk-size``)."""
    chunk, kept = memory_needed(config)
    if chunk > kept:
        flag, value = chunk_flag, config.chunk_size
        if config.method == "adaptive":
            flag, value = samples_flag, config.samples
    else:
        flag, value = samples_flag, config.samples
    check_memory(where, flag, value, chunk + kept, f"lower {flag}")
    if out is not None:
        check_disk(where, samples_flag, config.samples, disk_needed(config, Path(out)), out,
                   f"lower {samples_flag} or free space")
