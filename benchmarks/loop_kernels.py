"""One kernel per loop (``vbmsweep.LOOP_KERNEL_FLAG``) against XLA's separately dispatched kernels,
side by side in one run, on shipped experiments; written to benchmarks/LOOP_KERNELS.md.

    python benchmarks/loop_kernels.py                      # leap: grid sample, paper-fig9, uncertainty, quickstart
    python benchmarks/loop_kernels.py --pairs 3 --per-period

XLA reads the flag when JAX's backend starts, so each measurement is a fresh process
(``VBMSWEEP_LOOP_KERNELS=on`` or ``off``): it compiles once, then times ``--reps`` runs of the
experiment (compile excluded) and reports their median.  The two modes alternate, the order
reversed every other pair (this machine's speed drifts between minutes).  Rows: how many runs'
switch_count and diverged differ between the modes (they round differently; both agree with each
other to the leap tests' tolerance over 600 s, tests/test_loop_kernels.py).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent

CHILD = """
import json, sys, time
sys.path.insert(0, sys.argv[1])
import numpy as np
import vbmsweep
vbmsweep.use_cpu_devices()
from bench_leap import experiment_params
from pathlib import Path
from vbmsweep.integrate import loop_kernels, simulate
name, sample, leap, reps, dump = sys.argv[2], int(sys.argv[3]), sys.argv[4] == "leap", int(sys.argv[5]), sys.argv[6]
exp, params, steps = experiment_params(Path(sys.argv[1]).parent / "experiments" / f"{name}.toml", sample or None, seed=3)
run = lambda: simulate(params, n_periods=steps, chunk_size=exp.chunk_size, leap=leap)
t0 = time.perf_counter(); out = run(); first = time.perf_counter() - t0
times = []
for _ in range(reps):
    t0 = time.perf_counter(); out = run(); times.append(time.perf_counter() - t0)
np.savez(dump, switch_count=np.asarray(out["switch_count"]), diverged=np.asarray(out["diverged"]))
print(json.dumps({"loop_kernels": loop_kernels(), "first_s": first, "times_s": times, "runs": len(params.K2),
                  "periods": float(np.sum(np.round(np.asarray(params.horizon_s) / np.asarray(params.ts_s))))}))
"""


def measure(name: str, sample: int, engine: str, mode: str, reps: int, dump: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["VBMSWEEP_LOOP_KERNELS"] = mode
    proc = subprocess.run([sys.executable, "-c", CHILD, str(HERE), name, str(sample), engine, str(reps), str(dump)],
                          capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise SystemExit(f"{name} {engine} {mode}: {proc.stderr[-2000:]}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    if out["loop_kernels"] != (mode == "on"):
        raise SystemExit(f"{name} {engine} {mode}: the child reports loop_kernels = {out['loop_kernels']}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=2, help="alternating on/off pairs per case")
    ap.add_argument("--reps", type=int, default=3, help="timed runs per process (median reported)")
    ap.add_argument("--grid-sample", type=int, default=65536)
    ap.add_argument("--per-period", action="store_true", help="also the per-period engine (quickstart)")
    ap.add_argument("--out", default=str(HERE / "LOOP_KERNELS.md"))
    args = ap.parse_args()
    if args.pairs < 1 or args.reps < 1:
        raise SystemExit("--pairs and --reps must be >= 1")
    sys.path.insert(0, str(HERE))
    from bench_engine import machine

    cases = [("grid-1e6", args.grid_sample, "leap"), ("paper-fig9", 0, "leap"), ("uncertainty", 0, "leap"),
             ("quickstart", 0, "leap")]
    if args.per_period:
        cases.append(("quickstart", 0, "per-period"))
    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"vbmsweep-loop-kernels-{os.getpid()}"
    tmp.mkdir(exist_ok=True)
    lines = []
    for name, sample, engine in cases:
        res = {"on": [], "off": []}
        for i in range(args.pairs):
            for mode in (("off", "on") if i % 2 == 0 else ("on", "off")):
                r = measure(name, sample, engine, mode, args.reps, tmp / f"{mode}.npz")
                res[mode].append(r)
                print(name, engine, mode, [round(t, 3) for t in r["times_s"]], flush=True)
        on, off = np.load(tmp / "on.npz"), np.load(tmp / "off.npz")
        differ = {k: int(np.sum(on[k] != off[k])) for k in ("switch_count", "diverged")}
        med = {m: [float(np.median(r["times_s"])) for r in res[m]] for m in res}
        runs, periods = res["on"][0]["runs"], res["on"][0]["periods"]
        ratio = float(np.median(med["off"]) / np.median(med["on"]))
        lines.append(f"| {name}{f' ({sample} runs)' if sample else ''} | {engine} | "
                     f"{', '.join(f'{t:.2f}' for t in med['off'])} | {', '.join(f'{t:.2f}' for t in med['on'])} | "
                     f"**{ratio:.2f}x** | {runs / np.median(med['on']):,.0f} | {periods / np.median(med['on']):.3g} | "
                     f"{np.median([r['first_s'] for r in res['off']]):.1f} / {np.median([r['first_s'] for r in res['on']]):.1f} | "
                     f"{differ['switch_count']} / {differ['diverged']} |")
    text = "\n".join([
        "# One kernel per loop",
        "",
        f"Measured with `python benchmarks/loop_kernels.py --pairs {args.pairs} --reps {args.reps}"
        f"{' --per-period' if args.per_period else ''}`.",
        "",
        "Machine: " + ", ".join(f"{k} {v}" for k, v in machine().items()),
        "",
        "Each figure is one fresh process (both CPU devices), the median of its timed runs in seconds, compile "
        "excluded; the modes alternate. `off`: XLA dispatches each fused operation of a loop as its own kernel "
        "(`VBMSWEEP_LOOP_KERNELS=off`); `on`: each loop is compiled into one function (`vbmsweep.LOOP_KERNEL_FLAG`, "
        "the default).",
        "",
        "| experiment | engine | off, s | on, s | off / on | runs/s (on) | periods/s (on) | first run incl. compile, s (off / on) | runs differing: switch_count / diverged |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
        *lines,
        "",
    ])
    Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
