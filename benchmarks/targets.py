"""Issue 45's end-to-end targets, measured in one sitting through ``vbmsweep run`` on this machine.
Writes TARGETS.md.

    python benchmarks/targets.py

Each figure is one fresh ``vbmsweep run EXP --out NEW --no-progress --no-figure`` process,
import, compile (or load), simulate and write included:

- the 10^6-run grid (``experiments/grid-1e6.toml``) with the compile cache warm (a second run),
  against the Numba per-period loop of ``bench_engine.py`` (float64, both cores, best of 5) in
  control periods per second, timed just before;
- the same grid from a cold compile cache, locally and with ``--workers 2``, rows compared;
- a 131 072-run grid (64 U_switch x 64 E0 x 32 Z_ref, not a shipped experiment), warm, against
  ``--no-leap`` (warm too);
- the fixed cost of a 1 000-run sweep: ``benchmarks/fixed_cost.py`` (FIXED_COST.md).

The targets are the issue's: 10 s and 9x Numba for the grid; 15x for the 131 072 runs; 1.15x
for ``--workers 2`` cold.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from pathlib import Path

from fixed_cost import EXE, timed
from provenance import written_by

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

HELD_OUT = """name = "held-out-131072"
seed = 0
horizon_s = 3600.0
ts_s = 0.1
method = "exact"
chunk_size = 65536

[base]
a_m = 0.5
b_n = 0.05

[design.axes]
u_switch_v = { linspace = [1.5, 14.5, 64] }
e0_m = { linspace = [-7.0, 7.0, 64] }
z_ref_m = { linspace = [12.0, 92.0, 32] }
"""


def run(exp: Path, out: Path, cache: Path, *extra: str) -> float:
    shutil.rmtree(out, ignore_errors=True)
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache), "JAX_PLATFORMS": "cpu"}
    return timed([EXE, "run", str(exp), "--out", str(out), "--no-progress", "--no-figure", *extra], env, out.parent)


def same_rows(a: Path, b: Path) -> bool:
    import vbmsweep

    cols = ["run_id", "diverged", "energy_j", "rms_error_m", "brake_releases", "cycle_amplitude_m"]
    return bool(vbmsweep.load(a, columns=cols).equals(vbmsweep.load(b, columns=cols)))


def main() -> int:
    from bench_engine import numba_loop

    work = Path(tempfile.mkdtemp(prefix="vbmsweep-targets-"))
    grid = REPO / "experiments" / "grid-1e6.toml"
    held = work / "held.toml"
    held.write_text(HELD_OUT)
    rows = []
    try:
        cold_local = run(grid, work / "g-cold", work / "c-local")
        warm = run(grid, work / "g-warm", work / "c-local")
        numba = numba_loop(100_000, 3000)
        cold_dask = run(grid, work / "g-dask", work / "c-dask", "--workers", "2")
        identical = same_rows(work / "g-cold", work / "g-dask")
        periods = 1_000_000 * 36_000
        rows.append(("10^6 grid, warm cache", f"{warm:.1f} s", "at most 10 s", warm <= 10.0))
        if numba:
            rows.append(("10^6 grid: periods/s against the Numba loop", f"{periods / warm:.3g} / {numba:.3g} = "
                         f"{periods / warm / numba:.1f}x", "at least 9x", periods / warm / numba >= 9.0))
        rows.append(("10^6 grid, cold: `--workers 2` / local", f"{cold_dask:.1f} / {cold_local:.1f} s = "
                     f"{cold_dask / cold_local:.2f}x (rows identical: {'yes' if identical else 'NO'})",
                     "at most 1.15x", cold_dask / cold_local <= 1.15 and identical))
        run(held, work / "h0", work / "c-local")  # warm both layouts first
        run(held, work / "h1", work / "c-local", "--no-leap")
        leap = run(held, work / "h-leap", work / "c-local")
        plain = run(held, work / "h-plain", work / "c-local", "--no-leap")
        rows.append(("131 072 runs, warm: `--no-leap` / leap", f"{plain:.1f} / {leap:.1f} s = {plain / leap:.1f}x",
                     "at least 15x", plain / leap >= 15.0))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    lines = ["# Issue 45's end-to-end targets", "", written_by("python benchmarks/targets.py") + ".", "",
             "Each figure is one fresh `vbmsweep run ... --no-figure` process (import, compile or load, simulate, "
             "write), measured in one sitting. The fixed cost of a small sweep is in "
             "[`FIXED_COST.md`](FIXED_COST.md); `--workers 2` against the local runner on a 20 000-run sweep with "
             "Monte Carlo plants is in [`DASK.md`](DASK.md).", "",
             "| measurement | figure | target | met |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {'yes' if d else 'no'} |" for a, b, c, d in rows]
    (REPO / "benchmarks" / "TARGETS.md").write_text("\n".join(lines) + "\n")
    print(REPO / "benchmarks" / "TARGETS.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
