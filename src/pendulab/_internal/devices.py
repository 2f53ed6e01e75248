"""CPU devices for JAX: one per usable core, requested before the backend starts.

XLA:CPU runs one scan loop on one thread, so pendulab's batched kernels use several
cores by splitting the batch over several CPU devices (``jax.shard_map``). JAX creates
its CPU devices once, when its backend starts, so the count must be set before the
first JAX operation of the process.
"""

from __future__ import annotations

import os
import warnings

import jax

from pendulab._internal.validate import check_integer

__all__ = ["configure_cpu_devices", "usable_cores"]


def usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return os.cpu_count() or 1


def _backends_started() -> bool:
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # private API moved: assume the worst
        return True


def configure_cpu_devices(n: int | None = None, *, quiet: bool = False) -> int:
    """Ask JAX for ``n`` CPU devices (default: the cores this process may use).

    Must run before the first JAX operation of the process, because XLA creates its CPU
    devices once, when the backend starts. Returns the number of CPU devices JAX will
    have. If the backend has already started with a different count, warns and returns
    the count it has (nothing can change it then); ``quiet=True`` skips the warning
    (the CLI, whose ``main`` may run inside a process that already uses JAX).
    """
    if n is None:
        n = usable_cores()
    n = check_integer("configure_cpu_devices", "n", n, low=1)
    if _backends_started():
        try:
            have = len(jax.devices("cpu"))
        except RuntimeError:
            have = 0
        if have != n and not quiet:
            warnings.warn(f"pendulab.batch.configure_cpu_devices({n}): JAX's backend has "
                          f"already started with {have} CPU device(s); call it right after "
                          f"'import pendulab', before any JAX operation, or set XLA_FLAGS="
                          f"--xla_force_host_platform_device_count={n}", stacklevel=2)
        return have
    jax.config.update("jax_num_cpu_devices", n)
    return n
