"""The fixed cost of a small sweep through ``vbmsweep run``: a 1 000-run sweep's wall time, less
the import of the package and less its compute.  Writes FIXED_COST.md.

    python benchmarks/fixed_cost.py [--repeat 5]

Each figure is the median of ``--repeat`` fresh processes, after one untimed warm-up that fills
the compile cache and the store of executables (a user's second sweep of a layout); the variants
alternate within each repetition, so they share the machine's state.

- *import*: ``python -c "import vbmsweep.sweep.runner, vbmsweep.engine.integrate"`` (the package
  and jax, numpy, which the engine needs);
- *compute*: the chunk's simulation with its executable loaded, timed on a second call in one
  process (the kernel alone);
- *run*: ``vbmsweep run EXP --out NEW --no-progress --no-figure`` (the dataset, its manifest and
  its verification; no figure or report), with the store of executables on, and off
  (``VBMSWEEP_EXECUTABLE_STORE=off``: the programs traced and lowered, then loaded from JAX's
  compile cache);
- *run with report*: the same without ``--no-figure`` (the report and figures a run of at most
  ``AUTO_REPORT_MAX_RUNS`` runs writes).

fixed = run - import - compute, from the medians and from the bests (the machine's noise is
mostly in the import: shared libraries loading).  The issue's target: at most 0.6 s.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from provenance import written_by

REPO = Path(__file__).resolve().parents[1]
EXE = str(Path(sys.executable).with_name("vbmsweep"))

EXPERIMENT = """name = "fixed-cost-1000"
seed = 0
horizon_s = 3600.0
ts_s = 0.1
method = "exact"
chunk_size = 1000

[base]
a_m = 0.5
b_n = 0.035

[design.axes]
u_switch_v = { linspace = [1.0, 14.8, 10] }
e0_m = { linspace = [-10.0, 10.0, 10] }
z_ref_m = { linspace = [10.0, 95.0, 10] }
"""

COMPUTE = """
import sys, time
import vbmsweep
vbmsweep.use_cpu_devices()
from vbmsweep.sweep import runner
from vbmsweep.sweep.config import load
exp = load(sys.argv[1], output=sys.argv[2])
runner.simulate_chunk(exp, 0)
best = min((lambda t0: (runner.simulate_chunk(exp, 0), time.perf_counter() - t0)[1])(time.perf_counter())
           for _ in range(5))
print(best)
"""


def timed(cmd: list[str], env: dict, cwd: Path) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=cwd)  # not the repository: its
    # vbmsweep/ would shadow a --before checkout on sys.path
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{r.stderr[-2000:]}")
    return dt


def _revision(tree: str) -> str:
    r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=tree, capture_output=True, text=True)
    return r.stdout.strip() or "unknown"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--md", default=str(REPO / "benchmarks" / "FIXED_COST.md"))
    ap.add_argument("--before", help="a checkout of an earlier revision, measured beside this one "
                                     "(its run and import through PYTHONPATH)")
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="vbmsweep-fixed-"))
    try:
        exp = work / "k.toml"
        exp.write_text(EXPERIMENT)
        env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(work / "cache"), "JAX_PLATFORMS": "cpu"}
        off = {**env, "VBMSWEEP_EXECUTABLE_STORE": "off"}

        before = {**env, "PYTHONPATH": str(Path(args.before).resolve()),
                  "JAX_COMPILATION_CACHE_DIR": str(work / "cache-before")} if args.before else None

        def run(tag, e, figure=False):
            out = work / f"o-{tag}"
            shutil.rmtree(out, ignore_errors=True)
            exe = [sys.executable, "-m", "vbmsweep.cli"] if e is before else [EXE]
            return timed(exe + ["run", str(exp), "--out", str(out), "--no-progress"] + ([] if figure else ["--no-figure"]), e,
                         work)

        imports = "import vbmsweep.sweep.runner, vbmsweep.engine.integrate"
        run("warm", env, figure=True)
        run("warm-off", off)  # JAX's own cache holds the traced programs too
        names = ["import", "compute", "run", "run, store off", "run with report"]
        if before:
            run("warm-before", before)
            names += ["import (before)", "compute (before)", "run (before)"]
        rows: dict[str, list[float]] = {k: [] for k in names}
        for i in range(args.repeat):
            for tag, e in (("", env), (" (before)", before)):
                if e is None:
                    continue
                rows["import" + tag].append(timed([sys.executable, "-c", imports], e, work))
                r = subprocess.run([sys.executable, "-c", COMPUTE, str(exp), str(work / "o-c")], env=e,
                                   capture_output=True, text=True, check=True, cwd=work)
                rows["compute" + tag].append(float(r.stdout.strip().splitlines()[-1]))
                rows["run" + tag].append(run(f"r{i}{tag.strip()}", e))
            rows["run, store off"].append(run(f"s{i}", off))
            rows["run with report"].append(run(f"f{i}", env, figure=True))
        med = {k: statistics.median(v) for k, v in rows.items()}
        best = {k: min(v) for k, v in rows.items()}

        def fixed_of(stat, k):
            tag = " (before)" if k.endswith("(before)") else ""
            return stat[k] - stat["import" + tag] - stat["compute" + tag]

        kinds = [k for k in names if k.startswith("run")]
        fixed = {k: fixed_of(med, k) for k in kinds}
        fixed_best = {k: fixed_of(best, k) for k in kinds}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    lines = ["# The fixed cost of a small sweep", "",
             written_by(f"python benchmarks/fixed_cost.py --repeat {args.repeat}"
                        + (f" --before {args.before}" if args.before else "")) + ".", "",
             "A 1 000-run sweep (10 U_switch × 10 E0 × 10 Z_ref, one hour each, one chunk) through `vbmsweep run`, "
             f"medians of {args.repeat} fresh processes after a warm-up that fills the compile cache and the store "
             "of executables (a user's second sweep of a layout). fixed = run − import − compute; the target is "
             "at most 0.6 s.", "",
             "| measurement | median [s] | best [s] | spread [s] | fixed, from medians [s] | fixed, from bests [s] |",
             "|---|---:|---:|---:|---:|---:|"]
    for k, v in rows.items():
        f = f"{fixed[k]:.2f} | {fixed_best[k]:.2f}" if k in fixed else " | "
        lines.append(f"| {k} | {med[k]:.2f} | {best[k]:.2f} | {min(v):.2f}–{max(v):.2f} | {f} |")
    lines += ["", "*import*: the package with jax and numpy, as the engine needs them; *compute*: the chunk's "
              "simulation with its executable loaded (best of 5 in one process); *run*: `--no-figure` (dataset, "
              "manifest, verification); *store off*: `VBMSWEEP_EXECUTABLE_STORE=off` (the programs traced, lowered "
              "and loaded from JAX's compile cache); *with report*: the report and figures a small run writes"
              + (f"; *(before)*: the `--before` checkout (code revision {_revision(args.before)}), run through "
                 "`PYTHONPATH` with a compile cache of its own." if args.before else ".")]
    Path(args.md).write_text("\n".join(lines) + "\n")
    print(args.md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
