import jax
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop every compiled program after each test module: one process compiling the whole
    suite's programs (the leap's per-run-plant programs are large) was seen to crash inside XLA's
    compiler late in the run."""
    yield
    from vbmsweep import integrate, leap

    integrate._batched.cache_clear()
    leap._programs.cache_clear()
    jax.clear_caches()
