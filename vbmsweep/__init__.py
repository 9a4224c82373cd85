"""vbmsweep: batched simulation of a VBM depth controller (VSC) against its analytic bounds."""

from __future__ import annotations

LOOP_KERNELS_ENV = "VBMSWEEP_LOOP_KERNELS"
"""``on`` (default) or ``off``: whether importing vbmsweep asks XLA's CPU backend to compile each
loop as one kernel (:func:`_request_loop_kernels`)."""

LOOP_KERNEL_FLAG = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000000000"
"""XLA's CPU backend (jaxlib >= 0.7) runs a loop as a sequence of separately dispatched kernels, one
per fused operation, unless the loop's estimated bytes accessed are under this threshold: then it
is compiled into one function.  The engines' loops carry tens of (lanes,) arrays and run a few
microseconds per iteration, so the dispatch is a large share of their time (docs/engine.md, "One
kernel per loop").  The two compile the same arithmetic
through different code generators, so rows differ in the last bits (and one-hour runs by the
amplified rounding the leap's rows already show against the per-period engine's); the dataset's
provenance records which one computed it (``xla_loop_kernels``)."""


def _request_loop_kernels() -> None:
    """Add :data:`LOOP_KERNEL_FLAG` to ``XLA_FLAGS`` unless the user turned it off
    (``VBMSWEEP_LOOP_KERNELS=off``; the CLI refuses any value but on and off) or already sets
    XLA's backend options.  XLA reads the variable once, when JAX's backend starts: where that
    happened before this import the flag does not take effect, and
    :func:`vbmsweep.engine.period.loop_kernels` says so."""
    import os

    flags = os.environ.get("XLA_FLAGS", "")
    if os.environ.get(LOOP_KERNELS_ENV, "").strip().lower() == "off" or "xla_backend_extra_options" in flags:
        return
    os.environ["XLA_FLAGS"] = f"{flags} {LOOP_KERNEL_FLAG}".strip()


_request_loop_kernels()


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
    """Rows of a dataset as a pandas DataFrame (see :func:`vbmsweep.sweep.store.load`)."""
    from .sweep.store import load as _load

    return _load(path, filters=filters, columns=columns)


_API = ("run", "open", "Dataset", "CompareResult")


def _version() -> str:
    """The installed distribution's version (pyproject.toml is its one source)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("vbmsweep")
    except PackageNotFoundError:  # imported from a source tree that was never installed
        return "0+unknown"


def __getattr__(name: str):
    """``vbmsweep.__version__`` and ``vbmsweep.run``, ``vbmsweep.open``, ``vbmsweep.Dataset``
    (:mod:`vbmsweep.api`), computed or imported on first use: ``import vbmsweep`` stays light, so
    the command's Ctrl-C handler is in place within milliseconds of the start."""
    if name == "__version__":
        return _version()
    if name in _API:
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module 'vbmsweep' has no attribute {name!r}")
