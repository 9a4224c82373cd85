"""vbmsweep: batched simulation of a VBM depth controller (VSC) against its analytic bounds."""

from __future__ import annotations

__version__ = "0.1.0"


def use_cpu_devices(n: int | None = None) -> int:
    """Expose ``n`` (default: all cores) CPU devices to JAX so batches shard over cores.

    Must run before JAX creates its first array; returns the device count then in effect.
    An explicit call, never done at import (it changes process-wide JAX state)."""
    import os

    import jax

    n = int(n or os.cpu_count() or 1)
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:  # backend already initialised: keep what it has
        pass
    return len(jax.devices())


def use_compile_cache_dir(folder: str, min_compile_time_s: float = 0.0, min_entry_size_bytes: int = 0) -> None:
    """Read and write compiled programs in ``folder`` (JAX's persistent compilation cache), every
    program that compiles for at least ``min_compile_time_s`` (default: all).  Takes effect for
    programs compiled after the call."""
    import jax

    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", int(min_entry_size_bytes))


def load(path, filters=None, columns=None):
    """Rows of a dataset as a pandas DataFrame (see :func:`vbmsweep.store.load`)."""
    from .store import load as _load

    return _load(path, filters=filters, columns=columns)
