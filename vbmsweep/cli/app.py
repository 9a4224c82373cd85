"""vbmsweep: stability and energy of a buoyancy vehicle's switching depth controller, by simulation
beside the paper's analytic bounds.  'vbmsweep COMMAND --help' shows each command's options."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Sequence

from .common import CliError, os_hint, parse_devices
from .parser import build_parser

COMPILE_CACHE_ENV = "VBMSWEEP_COMPILE_CACHE"
"""Environment variable: ``off`` keeps no compiled programs between runs (see :func:`use_compile_cache`)."""


def default_compile_cache_dir() -> Path:
    """Where compiled programs are kept: ``$XDG_CACHE_HOME/vbmsweep/xla`` (``~/.cache/vbmsweep/xla``)."""
    import os

    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "vbmsweep" / "xla"


def check_loop_kernels_switch() -> None:
    """Refuse a ``VBMSWEEP_LOOP_KERNELS`` other than on or off (vbmsweep's import, which reads it,
    only tells off from anything else: ``vbmsweep._request_loop_kernels``)."""
    import os

    from .. import LOOP_KERNELS_ENV

    if os.environ.get(LOOP_KERNELS_ENV, "").strip().lower() not in ("", "on", "off"):
        raise CliError(f"{LOOP_KERNELS_ENV} = {os.environ[LOOP_KERNELS_ENV]!r} must be on or off")


def use_compile_cache() -> str | None:
    """Keep the compiled programs between runs of the command in JAX's persistent compilation cache,
    so that a second run of a layout loads its programs instead of compiling them (compiling is
    about half of a small sweep's time).  The folder is
    ``$JAX_COMPILATION_CACHE_DIR`` where set, else :func:`default_compile_cache_dir`; every program is
    kept, whatever its compile time.  ``VBMSWEEP_COMPILE_CACHE=off`` keeps none (JAX's own
    ``JAX_COMPILATION_CACHE_DIR`` included); so does a default folder that cannot be written (a
    ``JAX_COMPILATION_CACHE_DIR`` you set is left to JAX as it is: a read-only one is still read).
    Returns the folder in use, or None; any other value of ``VBMSWEEP_COMPILE_CACHE`` than on or
    off (or unset) is a :class:`CliError`.

    Set through the environment, so that the processes this one starts (a local Dask cluster's
    workers) share the folder; also through ``jax.config`` where JAX is already imported.  A cached
    program is the compiled code itself, so rows do not depend on the cache (a test checks them
    bit for bit); its key covers the program, the compile options, the jaxlib version and the CPU
    and its instruction sets, so a node with another CPU compiles for itself."""
    import os

    switch = os.environ.get(COMPILE_CACHE_ENV, "").strip().lower()
    if switch not in ("", "on", "1", "true", "yes", "off", "0", "false", "no"):
        raise CliError(f"{COMPILE_CACHE_ENV} = {os.environ[COMPILE_CACHE_ENV]!r} must be on or off "
                       "(set JAX_COMPILATION_CACHE_DIR to choose the folder)")
    if switch in ("off", "0", "false", "no"):
        if os.environ.pop("JAX_COMPILATION_CACHE_DIR", None) and "jax" in sys.modules:
            import jax

            jax.config.update("jax_compilation_cache_dir", None)
        return None
    folder = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if not folder:  # the default folder: created here, and skipped where it cannot be written
        folder = str(default_compile_cache_dir())
        try:
            os.makedirs(folder, exist_ok=True)
        except OSError:
            return None
        if not os.access(folder, os.W_OK | os.X_OK):
            return None
        os.environ["JAX_COMPILATION_CACHE_DIR"] = folder
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
    if "jax" in sys.modules:  # JAX reads the variables when it is imported: tell one already imported
        from .. import use_compile_cache_dir

        use_compile_cache_dir(folder, float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
                              int(os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"]))
    return folder


def main(argv: Sequence[str] | None = None) -> int:
    from ..engine.params import ParameterError
    from ..sweep import interrupts

    ap = build_parser()
    args = ap.parse_args(argv)
    interrupted = f"vbmsweep {args.command}: interrupted"
    if args.command == "run":
        interrupted += "; re-run to resume (finished chunks are kept)"
    interrupts.set_message(interrupted)
    try:
        check_loop_kernels_switch()
        if args.command != "query":  # query compiles nothing and writes nothing, not even a cache folder
            use_compile_cache()
    except CliError as exc:
        print(f"vbmsweep {args.command}: error: {exc}", file=sys.stderr)
        return 2
    if getattr(args, "devices", None) is not None:
        try:
            parse_devices(args.devices)
        except CliError as exc:
            print(f"vbmsweep {args.command}: error: {exc}", file=sys.stderr)
            return 2
    try:
        import numpy as np

        with np.errstate(all="ignore"):  # an overflow in a user's input is reported as its own error
            rc = args.func(args)
        interrupts.check()  # an interrupt recorded after the command's last safe point
        return rc
    except (CliError, ParameterError) as exc:
        print(f"vbmsweep {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        interrupts.acknowledge()
        print(interrupted, file=sys.stderr)
        return 130
    except OSError as exc:  # the environment: a full disk, a read-only filesystem, a vanished folder
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        what = exc.strerror or str(exc).splitlines()[0]
        hint = os_hint(exc.errno) if args.command == "run" else ""
        print(f"vbmsweep {args.command}: error: {where}{what}{hint}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
