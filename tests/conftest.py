import atexit
import os
import shutil
import tempfile

# One JAX compilation cache for the session, its subprocesses included (they inherit the
# environment): the CLI tests start fresh processes that compile the programs the suite has already
# compiled, and the module fixture below drops the in-memory ones.  A temporary folder, so a clean
# checkout starts cold and no stale entry outlives the session; a user's own cache folder is kept.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _CACHE = tempfile.mkdtemp(prefix="vbmsweep-test-xla-")
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import jax  # noqa: E402
import pytest  # noqa: E402

import vbmsweep  # noqa: E402,F401  (first: its import asks XLA for one kernel per loop, read when JAX's backend starts)

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop every compiled program after each test module: one process compiling the whole
    suite's programs (the leap's per-run-plant programs are large) was seen to crash inside XLA's
    compiler late in the run."""
    yield
    from vbmsweep.engine import integrate, leap

    integrate._batched.cache_clear()
    leap._programs.cache_clear()
    jax.clear_caches()
