"""One kernel per loop (``vbmsweep.LOOP_KERNEL_FLAG``): importing vbmsweep asks for it, the
provenance says whether it took effect, and the rows it computes are the model's (against the
separately dispatched kernels, which compile the same arithmetic through another code generator)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_leap import compare

from vbmsweep import LOOP_KERNELS_ENV
from vbmsweep.cli import main
from vbmsweep.engine import metrics as mx

PROBE = """
import sys
sys.path.insert(0, sys.argv[1])
if sys.argv[3] == "jax-first":  # JAX's backend starts before vbmsweep is imported
    import jax.numpy as jnp
    jnp.zeros(1).block_until_ready()
import numpy as np
import vbmsweep
import jax
jax.config.update("jax_enable_x64", True)
from test_leap import random_runs
from vbmsweep.engine import integrate, metrics as mx, period
from vbmsweep.sweep import store
print("loop_kernels", period.loop_kernels(), store.provenance()["xla_loop_kernels"])
p, steps = random_runs(400, seed=31, horizon_s=600.0)
for engine in ("leap", "per-period"):
    out = integrate.simulate(p, n_periods=steps, engine=engine, chunk_size=256)
    np.savez(f"{sys.argv[2]}-{engine}.npz", **{k: np.asarray(out[k]) for k in mx.METRIC_NAMES})
"""


def probe(tmp_path: Path, mode: str) -> tuple[str, dict]:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", LOOP_KERNELS_ENV)}
    if mode == "off":
        env[LOOP_KERNELS_ENV] = "off"
    out = tmp_path / mode
    proc = subprocess.run([sys.executable, "-c", PROBE, str(Path(__file__).parent), str(out), mode],
                          capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("loop_kernels")][0]
    return line, {e: dict(np.load(f"{out}-{e}.npz")) for e in ("leap", "per-period")}


@pytest.mark.slow
def test_one_kernel_per_loop_is_on_by_import_and_computes_the_same_rows(tmp_path):
    """Imported first, vbmsweep gets one kernel per loop; ``VBMSWEEP_LOOP_KERNELS=off`` or a JAX
    backend started before the import gets separate kernels, and the provenance says which.  Over
    400 random 600 s runs (both engines) the two agree in every count and event and to the leap
    tests' TOL in every continuous metric (two code generators: the last bits may differ)."""
    on_line, on = probe(tmp_path, "default")
    off_line, off = probe(tmp_path, "off")
    first_line, first = probe(tmp_path, "jax-first")
    assert on_line == "loop_kernels True on"
    assert off_line == "loop_kernels False off"
    assert first_line == "loop_kernels False off"
    for engine in ("leap", "per-period"):
        compare(off[engine], on[engine])
        for k in mx.METRIC_NAMES:  # the same code generator: the same rows, bit for bit
            np.testing.assert_array_equal(off[engine][k], first[engine][k], err_msg=k)


def test_a_loop_kernel_switch_that_is_neither_on_nor_off_is_refused(monkeypatch, capsys):
    monkeypatch.setenv(LOOP_KERNELS_ENV, "fast")
    assert main(["bounds", "--b-n", "0.035", "--e-alpha-m", "1", "--json"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "VBMSWEEP_LOOP_KERNELS = 'fast' must be on or off" in err[0], err
