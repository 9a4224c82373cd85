"""Compiled programs kept between processes as serialised executables.

A sweep's first chunk in a process pays for tracing its programs in Python and lowering them to
XLA before JAX's persistent compilation cache can even be asked for the compiled code (the cache
is keyed by the lowered module); for a small sweep that is most of its cost.  A
:class:`StoredProgram` skips both: the first call of a layout in a process loads the executable
that an earlier process compiled (``jax.experimental.serialize_executable``), and only a miss
traces, lowers and compiles, then stores the result.  A miss compiles for real, past JAX's cache
(:func:`_compile_uncached` says why), so it costs a compile once per layout and package version.

The store is a folder beside JAX's compilation cache (``STORE_FOLDER`` inside
``jax_compilation_cache_dir``; none when that is unset, so ``VBMSWEEP_COMPILE_CACHE=off`` turns
it off too).  A stored program is the compiled code itself, so rows do not depend on the store.
Its key covers everything that decides the program: the program's name and layout, the abstract
arguments (shapes and dtypes), the source of every module of the package, the jax and jaxlib
versions, ``XLA_FLAGS`` and whether the loop-kernel flag took effect
(:func:`vbmsweep.engine.period.loop_kernels`), the backend, its devices and the host CPU's model
and instruction sets.  An entry that fails to load is removed and compiled again.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pickle
import re
from pathlib import Path
from typing import Any

STORE_FOLDER = "vbmsweep-executables"
"""The store's folder inside JAX's persistent compilation cache folder."""


@functools.lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """sha256 of the package's Python sources (every module under ``vbmsweep/``, by path and
    content): any change to the code gives new keys."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


@functools.lru_cache(maxsize=1)
def host_fingerprint() -> str:
    """The versions, flags, backend, devices and CPU an executable is only valid for."""
    import platform

    import jax
    import jaxlib

    cpu = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            lines = [ln for ln in f if ln.startswith(("model name", "flags", "Features"))]
        cpu = "".join(sorted(set(lines)))
    except OSError:
        pass
    from .period import loop_kernels

    devices = [(d.platform, d.device_kind, d.id) for d in jax.devices()]
    # XLA reads XLA_FLAGS once, when the backend starts: where vbmsweep added its loop-kernel flag
    # after that, the variable holds a flag the compiler does not use, so the key also holds the
    # flag's effect, probed
    parts = (jax.__version__, jaxlib.__version__, os.environ.get("XLA_FLAGS", ""), loop_kernels(), platform.machine(),
             platform.processor(), cpu, jax.default_backend(), repr(devices), repr(jax.config.jax_enable_x64))
    return hashlib.sha256(repr(parts).encode()).hexdigest()


STORE_ENV = "VBMSWEEP_EXECUTABLE_STORE"
"""``off`` keeps no executables in the store (JAX's own compilation cache still works as set)."""


def store_dir() -> Path | None:
    """The store's folder, or None where JAX's persistent compilation cache is off (or
    :data:`STORE_ENV` is ``off``)."""
    import jax

    if os.environ.get(STORE_ENV, "").strip().lower() == "off":
        return None
    folder = jax.config.jax_compilation_cache_dir
    return Path(folder) / STORE_FOLDER if folder else None


def _signature(args) -> str:
    """The arguments' tree, shapes and dtypes: what a layout's calls differ in.  Their shardings
    follow from the layout (its mesh and which inputs vary), so abstract arguments
    (``jax.ShapeDtypeStruct``, :class:`PendingProgram`) give the key real ones do."""
    import jax
    import numpy as np

    leaves, tree = jax.tree.flatten(args)
    return repr((str(tree), [(tuple(np.shape(x)), str(getattr(x, "dtype", type(x).__name__))) for x in leaves]))


class StoredProgram:
    """A ``jax.jit`` program (made by ``build()``, a function of no arguments) whose compiled
    executables are loaded from, and saved to, the store (module docstring).  ``name`` and ``layout`` (a value whose repr, addresses removed, says
    everything besides the arguments that the program depends on) identify the program among the
    package's; calls with tracers (inside another transformation) go to the jitted program."""

    def __init__(self, build, name: str, layout: Any):
        self._build = build
        self._jitted = None
        # a function's repr carries its address, which differs between processes: its name stays
        # (its code is in the code fingerprint)
        self._prefix = (name, re.sub(r" at 0x[0-9a-fA-F]+", "", repr(layout)))
        self._loaded: dict[str, Any] = {}

    @property
    def jitted(self):
        """The ``jax.jit`` program, built on first use: a program loaded from the store is never
        built (building one can mean tracing parts of it for its shardings)."""
        if self._jitted is None:
            self._jitted = self._build()
        return self._jitted

    def __call__(self, *args):
        import jax

        if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(args)):
            return self.jitted(*args)
        sig = _signature(args)
        compiled = self._loaded.get(sig)
        if compiled is not None:
            return compiled(*args)
        compiled, path = self._load(sig)
        if compiled is not None:
            try:  # an entry that loads but does not run (a damaged one) is compiled again
                out = compiled(*args)
                jax.block_until_ready(out)
                self._loaded[sig] = compiled
                return out
            except Exception:
                path.unlink(missing_ok=True)
        compiled = self._loaded[sig] = self._compile_and_store(args, path)
        return compiled(*args)

    def _key(self, sig: str) -> str:
        return hashlib.sha256(repr((*self._prefix, sig, code_fingerprint(), host_fingerprint())).encode()).hexdigest()

    def precompile(self, args, lowered=None):
        """The executable for ``args`` (abstract or real), loaded from the store or compiled into
        it (``lowered``: the program already lowered for them), without running it."""
        sig = _signature(args)
        compiled = self._loaded.get(sig)
        if compiled is None:
            compiled, path = self._load(sig)
            if compiled is None:
                compiled = self._compile_and_store(args, path, lowered)
            self._loaded[sig] = compiled
        return compiled

    def _path(self, sig: str) -> Path | None:
        folder = store_dir()
        if folder is None:
            return None
        return folder / f"{self._prefix[0]}-{code_fingerprint()[:12]}-{self._key(sig)}.bin"

    def _load(self, sig: str):
        """The stored executable and its entry's path (None, path where there is none)."""
        from jax.experimental.serialize_executable import deserialize_and_load

        path = self._path(sig)
        if path is None or not path.exists():
            return None, path
        try:
            payload, in_tree, out_tree = pickle.loads(path.read_bytes())
            return deserialize_and_load(payload, in_tree, out_tree), path
        except Exception:  # a damaged or foreign entry: compile again and replace it
            path.unlink(missing_ok=True)
            return None, path

    def _compile_and_store(self, args, path: Path | None, lowered=None):
        from jax.experimental.serialize_executable import serialize

        lowered = lowered if lowered is not None else self.jitted.lower(*args)
        unstorable = path.with_suffix(".unstorable") if path is not None else None
        if path is None or unstorable.exists():  # JAX's own cache serves it
            return lowered.compile()
        compiled = _compile_uncached(lowered)
        if compiled is None:  # this JAX cannot bypass its cache: run the program, store nothing
            return lowered.compile()
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_bytes(pickle.dumps(serialize(compiled)))
            os.replace(tmp, path)  # atomic: a reader sees the whole entry or none
            _prune(path.parent, self._prefix[0])
        except Exception:  # not storable: a read-only folder, a backend without serialisation, a
            try:  # program with a host callback (its closure does not pickle); the run goes on, and
                tmp.unlink(missing_ok=True)
                unstorable.touch()  # later processes compile it through JAX's cache
            except OSError:
                pass
        return compiled


PRUNE_AFTER_S = 7 * 86400.0
"""Entries of another version of the package's code are removed once this old (a week)."""


def _prune(folder: Path, name: str) -> None:
    """Remove ``name``'s entries written by other versions of the code more than
    :data:`PRUNE_AFTER_S` ago: each version's executables are kept a week after the last
    one it stored, so the store does not grow with every upgrade."""
    import time

    mine = f"{name}-{code_fingerprint()[:12]}-"
    for old in folder.glob(f"{name}-*"):
        try:
            if not old.name.startswith(mine) and time.time() - old.stat().st_mtime > PRUNE_AFTER_S:
                old.unlink()
        except OSError:  # another process removed it first
            pass


def _compile_uncached(lowered):
    """``lowered.compile()`` with JAX's persistent cache bypassed, or None where this JAX offers no
    way to.  An executable that JAX loaded from its own cache serialises into an entry that loads
    but fails when run on the CPU backend (jax 0.10: "Function ... not found"), so only a program
    compiled here is stored."""
    import jax

    try:
        from jax.experimental.compilation_cache.compilation_cache import reset_cache
    except ImportError:
        return None
    was = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    reset_cache()
    try:
        return lowered.compile()
    finally:
        jax.config.update("jax_enable_compilation_cache", was)
        reset_cache()


class PendingProgram:
    """A :class:`StoredProgram` lowered for abstract arguments, to be compiled ahead of its chunks
    (a cluster's workers share a compile this way: :func:`vbmsweep.engine.integrate.compile_share`).
    ``as_text()`` is the lowered module; ``compile()`` loads the executable from the store or
    compiles it into the store, and returns it."""

    def __init__(self, program: StoredProgram, args: tuple):
        self.program, self.args = program, args
        self._lowered = None

    @property
    def lowered(self):
        if self._lowered is None:
            self._lowered = self.program.jitted.lower(*self.args)
        return self._lowered

    def as_text(self) -> str:
        return self.lowered.as_text()

    def compile(self):
        return self.program.precompile(self.args, self._lowered)
