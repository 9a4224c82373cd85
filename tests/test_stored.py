"""Compiled programs kept between processes as serialised executables (vbmsweep.engine.stored)."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vbmsweep.engine import stored


@pytest.fixture
def store(tmp_path):
    """A compile cache folder of the test's own (the suite's is restored after it)."""
    folder = tmp_path / "cache"
    jax.config.update("jax_compilation_cache_dir", str(folder))
    yield folder / stored.STORE_FOLDER
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])


def _program(scale=2.0):
    return lambda: jax.jit(lambda x, y: (jnp.sin(x) * scale + y, {"s": jnp.sum(x)}))


def test_a_second_program_loads_the_first_ones_executable(store, monkeypatch):
    x, y = jnp.linspace(0.0, 1.0, 7), jnp.float64(0.5)
    a = stored.StoredProgram(_program(), "t", ("layout", 1))
    out_a = a(x, y)
    entries = list(store.iterdir())
    assert len(entries) == 1
    compiled = []
    monkeypatch.setattr(jax.stages.Lowered, "compile", lambda self, *k, **kw: compiled.append(1))
    b = stored.StoredProgram(_program(), "t", ("layout", 1))  # a fresh process would build this
    out_b = b(x, y)
    assert not compiled  # loaded, not compiled
    assert np.array_equal(out_a[0], out_b[0]) and np.array_equal(out_a[1]["s"], out_b[1]["s"])
    assert list(store.iterdir()) == entries


def test_the_key_covers_layout_arguments_and_code(store, monkeypatch):
    x, y = jnp.linspace(0.0, 1.0, 7), jnp.float64(0.5)
    stored.StoredProgram(_program(), "t", ("layout", 1))(x, y)
    stored.StoredProgram(_program(), "t", ("layout", 2))(x, y)  # another layout
    stored.StoredProgram(_program(), "t", ("layout", 1))(jnp.ones(8), y)  # another shape
    assert len(list(store.iterdir())) == 3
    monkeypatch.setattr(stored, "code_fingerprint", lambda: "edited")  # the package's code changed
    stored.StoredProgram(_program(), "t", ("layout", 1))(x, y)
    assert len(list(store.iterdir())) == 4
    # a function's address in the layout's repr does not split the key
    f = lambda: None  # noqa: E731
    k1 = stored.StoredProgram(_program(), "t", (f,))._prefix
    g = lambda: None  # noqa: E731
    g.__qualname__ = f.__qualname__
    assert k1 == stored.StoredProgram(_program(), "t", (g,))._prefix


def test_a_damaged_entry_is_compiled_again_and_replaced(store):
    x, y = jnp.linspace(0.0, 1.0, 7), jnp.float64(0.5)
    want = stored.StoredProgram(_program(), "t", 0)(x, y)
    (entry,) = store.iterdir()
    entry.write_bytes(b"not an executable")
    got = stored.StoredProgram(_program(), "t", 0)(x, y)
    assert np.array_equal(want[0], got[0])
    assert entry.stat().st_size > 1000


def test_without_a_compile_cache_nothing_is_stored(tmp_path):
    jax.config.update("jax_compilation_cache_dir", None)
    try:
        assert stored.store_dir() is None
        out = stored.StoredProgram(_program(3.0), "t", 0)(jnp.zeros(3), jnp.float64(1.0))
        assert np.allclose(out[0], 1.0)
    finally:
        jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])


def test_engine_rows_from_a_stored_executable_are_bit_identical(store):
    # the lane engine's and the per-period engine's programs, built again as a new process would
    # (their per-process caches cleared), load from the store and give the same rows bit for bit
    from vbmsweep.engine import integrate, leap
    from vbmsweep.engine.metrics import METRIC_NAMES
    from vbmsweep.engine.params import make_params, n_periods

    p, _ = make_params(u_switch_v=np.linspace(3.0, 14.0, 6), e0_m=np.linspace(-4.0, 4.0, 6), horizon_s=300.0)
    rows = {}
    for attempt in (0, 1):
        integrate._batched.cache_clear()
        leap._programs.cache_clear()
        for engine in ("leap", "per-period"):
            rows[attempt, engine] = integrate.simulate(p, n_periods=n_periods(300.0, 0.1), engine=engine)
    names = sorted(q.name for q in store.iterdir())
    assert any(n.startswith("leap-first-") for n in names) and any(n.startswith("per-period-") for n in names)
    for engine in ("leap", "per-period"):
        for k in METRIC_NAMES:
            np.testing.assert_array_equal(rows[0, engine][k], rows[1, engine][k], err_msg=f"{engine} {k}")


@pytest.mark.slow
def test_an_entry_stored_after_a_jax_cache_hit_runs_in_a_new_process(tmp_path):
    # JAX's own persistent cache holds the program (fingerprint A stored it), the store misses
    # under a new fingerprint B: what B stores must run in a fresh process (an executable JAX had
    # loaded from its cache serialised into an entry that failed there), with the same rows
    import subprocess
    import sys

    script = (
        "import sys, numpy as np, vbmsweep, jax\n"
        "jax.config.update('jax_enable_x64', True)\n"
        "import vbmsweep.engine.stored as s\n"
        "s.code_fingerprint = lambda: sys.argv[1]\n"
        "from vbmsweep.engine.integrate import simulate\n"
        "from vbmsweep.engine.params import make_params\n"
        "p, _ = make_params(u_switch_v=np.linspace(3.0, 14.0, 4), e0_m=np.linspace(-3.0, 3.0, 4), horizon_s=60.0)\n"
        "np.save(sys.argv[2], simulate(p, n_periods=600, engine='leap')['rms_error_m'])\n")
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "cache"), "JAX_PLATFORMS": "cpu",
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0", "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}
    out = []
    for i, fp in enumerate("AABB"):
        r = subprocess.run([sys.executable, "-c", script, fp, str(tmp_path / f"{i}.npy")], env=env,
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
        out.append(np.load(tmp_path / f"{i}.npy"))
    assert len(list((tmp_path / "cache" / stored.STORE_FOLDER).glob("leap-first-*.bin"))) == 2
    for o in out[1:]:
        np.testing.assert_array_equal(o, out[0])


def test_a_program_that_cannot_be_stored_runs_and_is_marked(store):
    # a host callback's closure does not pickle: the run goes on, and a marker sends later
    # processes to JAX's own compile cache instead of compiling past it every time
    def build():
        def f(x):
            jax.debug.callback(lambda v: None, x[0])
            return x * 2.0
        return jax.jit(f)

    out = stored.StoredProgram(build, "cb", 0)(jnp.arange(3.0))
    assert np.array_equal(out, [0.0, 2.0, 4.0])
    names = [p.name for p in store.iterdir()]
    assert len(names) == 1 and names[0].endswith(".unstorable"), names
    assert np.array_equal(stored.StoredProgram(build, "cb", 0)(jnp.arange(3.0)), out)


def test_entries_of_other_code_versions_are_pruned_after_a_week(store, monkeypatch):
    import time

    x, y = jnp.linspace(0.0, 1.0, 7), jnp.float64(0.5)
    monkeypatch.setattr(stored, "code_fingerprint", lambda: "a" * 64)
    stored.StoredProgram(_program(), "t", 0)(x, y)
    (old,) = store.iterdir()
    week = time.time() - stored.PRUNE_AFTER_S - 60
    os.utime(old, (week, week))
    monkeypatch.setattr(stored, "code_fingerprint", lambda: "b" * 64)
    stored.StoredProgram(_program(), "t", 1)(x, y)  # a new version stores: the old entry goes
    names = [p.name for p in store.iterdir()]
    assert len(names) == 1 and names[0].startswith("t-bbbbbbbbbbbb-"), names
